"""The simulated plant as a rig driver (``rigs/simulated.toml``, ``rigs/simulated_realtime.toml``).

``open_simulated(settings, context)``: ``settings.plant`` is a plant file
(models/plants/*.toml, relative to the rig file), ``settings.clock`` is ``"simulated"``
(the plant's own clock: ``wait_until`` integrates the dynamics, as ``tdscr follow``
without a rig) or ``"wall"`` (the plant advances with the host's monotonic clock:
``wait_until`` sleeps, every call first brings the plant to the present). Both drive
the same :class:`~tdscr_ctrl.plant.SimulatedPlant` with the same code.
"""

from __future__ import annotations

from ..errors import DescriptionError
from ..plant import load_plant
from ..plant.simulated import PlantTruth
from ..signals import CameraSample, EncoderState, Setpoint
from .plugin import RigContext, RigDriver
from .wallclock import WallClock

_KEYS = {"plant", "clock"}


class WallClockPlant:
    """A SimulatedPlant advancing in wall-clock time (an Actuator and a Camera).

    The plant's time is the wall clock's (s since opening); a call first integrates the
    plant to now, so a setpoint acts from the moment it is sent and a reading is of now.
    """

    def __init__(self, plant):
        self.plant = plant
        self.description = plant.actuator.description
        self.clock = WallClock()

    def _catch_up(self) -> None:
        t = self.clock.now()
        if t > self.plant.t_s:
            self.plant.advance(t)

    def send(self, setpoint: Setpoint) -> None:
        self._catch_up()
        self.plant.actuator.send(setpoint)

    def read(self) -> EncoderState:
        self._catch_up()
        return self.plant.actuator.read()

    def now(self) -> float:
        return self.clock.now()

    def wait_until(self, t_s: float) -> None:
        self.clock.sleep_until(t_s)
        self._catch_up()

    def poll(self, t_s: float) -> list[CameraSample]:
        self._catch_up()
        return self.plant.camera.poll(t_s)


def open_simulated(settings: dict, context: RigContext) -> RigDriver:
    """Open the simulated plant of ``settings.plant`` on the clock of ``settings.clock``."""
    path = context.rig.path
    for k in sorted(set(settings) - _KEYS):
        raise DescriptionError(path, f"settings.{k}", f"unknown key (allowed: {', '.join(sorted(_KEYS))})")
    if "plant" not in settings or not isinstance(settings["plant"], str):
        raise DescriptionError(path, "settings.plant", "missing: the plant file, e.g. \"../models/plants/default.toml\"")
    clock = settings.get("clock", "simulated")
    if clock not in ("simulated", "wall"):
        raise DescriptionError(path, "settings.clock", f"must be \"simulated\" or \"wall\", got {clock!r}")
    if (clock == "wall") != context.rig.realtime:
        raise DescriptionError(path, "realtime", f"settings.clock = {clock!r} needs realtime = {clock == 'wall'}")
    plant_path = context.resolve(settings["plant"])
    plant = load_plant(plant_path, seed=context.seed, control_rate_hz=context.control_rate_hz)
    if clock == "wall":
        w = WallClockPlant(plant)
        actuator, camera = w, w
    else:
        actuator, camera = plant.actuator, plant.camera
    return RigDriver(actuator=actuator, camera=camera, sensors=plant.sensors, truth=PlantTruth(plant),
                     name=plant.name, info={"plant": str(plant_path), "seed": plant.seed, "clock": clock})
