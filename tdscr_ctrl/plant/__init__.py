"""The simulated catheter: truth description with hidden effects, servos, sensors, excitation.

Data flow (each arrow one call)::

    models/plants/<name>.toml --load_plant--> SimulatedPlant
        .actuator (SimDrive, an Actuator)  <- SafeActuator(...).send(Setpoint)
            servo (servo.py) -> drift/backlash (model/effects.py) -> directions (rule 8)
            -> truth model fk (model/catheter.py: compliance, coupling, tip load inside)
        .actuator.read()  -> quantised encoders (sensors.py)
        .camera.poll(t)   -> camera_from_base + noise/dropouts/outliers, with latency

The plant keeps its own truth description and model, never the controller's.
"""

from __future__ import annotations

from pathlib import Path

from .config import PlantConfig, ServoSettings, load_plant_config, parse_plant
from .excitation import ExcitationRun, ExcitationSettings, excitation_targets, run_excitation, simulate_excitation
from .simulated import SimDrive, SimulatedPlant

__all__ = [
    "ExcitationRun", "ExcitationSettings", "PlantConfig", "ServoSettings", "SimDrive", "SimulatedPlant",
    "excitation_targets", "load_plant", "load_plant_config", "parse_plant", "run_excitation", "simulate_excitation",
]


def load_plant(path: str | Path, *, seed: int | None = None, control_rate_hz: float = 1000.0) -> SimulatedPlant:
    """Load ``models/plants/<name>.toml`` into a ready :class:`SimulatedPlant` (straight, t = 0).

    ``seed`` replaces the file's seed; ``control_rate_hz`` sets the integration step
    (the encoders are read at the control rate by whoever drives the plant).
    """
    return SimulatedPlant(load_plant_config(path), seed=seed, control_rate_hz=control_rate_hz)
