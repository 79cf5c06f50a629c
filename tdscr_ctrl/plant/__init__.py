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

from .config import PlantConfig, ServoSettings, load_plant_config, parse_plant
from .excitation import ExcitationRun, ExcitationSettings, excitation_targets, run_excitation, simulate_excitation
from .simulated import SimDrive, SimulatedPlant, load_plant

__all__ = [
    "ExcitationRun", "ExcitationSettings", "PlantConfig", "ServoSettings", "SimDrive", "SimulatedPlant",
    "excitation_targets", "load_plant", "load_plant_config", "parse_plant", "run_excitation", "simulate_excitation",
]

