"""Rig files: ``rigs/<name>.toml`` -> a frozen :class:`RigConfig`.

A rig file says which driver runs the bench and how the loop treats it:

.. code-block:: toml

    name = "bench-a"
    description = "what this rig is"
    driver = "my_lab.tdscr_driver:open_rig"   # package.module:factory (importable on sys.path)
    realtime = true                           # the loop is paced by the wall clock (deadline statistics)

    [settings]          # handed to the factory as it is (the factory checks it)
    port = 7700

    [sensors]           # what the estimator is told about the sensors (sensor_spec.py tables);
    [sensors.encoders]  # omitted: the driver says (the simulated drivers: the plant file's)
    resolution_mm = 0.001
    [sensors.camera]
    rate_hz = 30.0

    [safety]            # actuator.SafetySettings fields that differ from the defaults
    watchdog_timeout_s = 0.1

    [deadline]          # realtime rigs: what the loop does with its deadlines and faults
    miss_streak_hold = 3     # this many missed deadlines in a row: hold and raise an alarm
    late_start_hold_periods = 0.25  # a step beginning this late (periods) holds instead of the MPC (0: never)
    record_queue_steps = 4096  # the recording writer's queue; a step that finds it full is dropped (counted)
    fault_abort_s = 2.0      # a device fault that lasts this long ends the run (exit code names it)
    realtime_priority = 0    # 1..99: the control process under SCHED_FIFO at this priority (rig/priority.py)
    control_cpus = [1]       # the CPUs of the control process's threads (rig/priority.pin; omitted: every CPU)
    helper_cpus = [0]        # the CPUs of the recording writer process (omitted: every CPU)

Paths inside ``[settings]`` are the factory's business; it gets the rig file's folder
(``RigContext.base_dir``) to resolve them. Every problem is a one-line
:class:`~tdscr_ctrl.errors.DescriptionError` naming the file and the key.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

from .. import schema
from ..actuator import SafetySettings
from ..description import read_toml
from ..errors import DescriptionError
from ..schema import Range
from ..sensor_spec import SensorSpec, load_sensor_spec, parse_sensor_spec

_TOP = {"name", "description", "driver", "realtime", "settings", "sensors", "safety", "deadline"}
_DRIVER = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*:[A-Za-z_][A-Za-z0-9_]*$")


@dataclass(frozen=True)
class DeadlineSettings:
    """What a real-time loop does with its deadlines, its recording queue and device faults."""

    miss_streak_hold: int = 3  # consecutive missed deadlines that hold the catheter (alarm)
    late_start_hold_periods: float = 0.0  # a step beginning later than this (periods) holds, no MPC (0: never)
    record_queue_steps: int = 4096  # bounded queue of the recording writer thread (steps)
    fault_abort_s: float = 2.0  # a device fault lasting this long (host clock) ends the run
    realtime_priority: int = 0  # 1..99: every thread of the control process under SCHED_FIFO (0: normal)
    control_cpus: tuple[int, ...] = ()  # CPUs of the control process's threads (rig/priority.pin; (): every CPU)
    helper_cpus: tuple[int, ...] = ()  # CPUs of the recording writer process (and a simulated device's) ((): every)
    budget_mpc: bool = True  # the MPC's QP stops in time for the step's deadline (its iterate used when it checks out)
    mpc_reserve_ms: float = 0.8  # ... this long before the deadline: the MPC's own work after its QP, the safety and send stages
    camera_per_step: int = 1  # the filter applies at most this many camera samples per step (a burst waits; 0: all),
    #   and at least one more than a control period brings on average (loop.frames_per_step_cap)
    camera_after_send: bool = True  # ... after the step's send (TipEstimator.prepare): they reach the next step's estimate
    camera_idle_fraction: float = 0.5  # ... when this share of a period is left after the send, else the next step's

    def __post_init__(self):
        for name in ("miss_streak_hold", "record_queue_steps", "realtime_priority", "camera_per_step"):
            schema.whole("<deadline>", f"deadline.{name}", getattr(self, name), DEADLINE_RANGES[name])
        for name in CPU_KEYS:
            object.__setattr__(self, name, cpu_list("<deadline>", f"deadline.{name}", getattr(self, name)))
        for name in ("fault_abort_s", "late_start_hold_periods", "mpc_reserve_ms", "camera_idle_fraction"):
            schema.number("<deadline>", f"deadline.{name}", getattr(self, name), DEADLINE_RANGES[name])


#: the [deadline] keys that are lists of CPU numbers (not numbers: parsed by cpu_list)
CPU_KEYS = ("control_cpus", "helper_cpus")
MAX_CPU = 4095  #: the largest CPU number a rig file may name


def cpu_list(path, key: str, value) -> tuple[int, ...]:
    """A list of distinct CPU numbers 0..MAX_CPU as a sorted tuple (one-line DescriptionError otherwise)."""
    if not isinstance(value, (list, tuple)) or not all(isinstance(c, int) and not isinstance(c, bool)
                                                         and 0 <= c <= MAX_CPU for c in value):
        raise DescriptionError(path, key, f"must be a list of CPU numbers 0..{MAX_CPU}, e.g. [1], got {value!r}")
    if len(set(value)) != len(value):
        raise DescriptionError(path, key, f"names a CPU twice: {list(value)!r}")
    return tuple(sorted(int(c) for c in value))


#: physical ranges of a rig file's [deadline] numbers (tdscr_ctrl.schema)
DEADLINE_RANGES = {
    "miss_streak_hold": Range(1, 1_000_000, "missed deadlines in a row before the loop holds"),
    "record_queue_steps": Range(1, 100_000_000, "steps the recording writer's queue holds"),
    "fault_abort_s": Range(0.0, 3600.0, "how long a device fault may last before the run ends", low_open=True),
    "late_start_hold_periods": Range(0.0, 1.0, "periods a step may begin late and still run the MPC (0: always)"),
    "realtime_priority": Range(0, 99, "a SCHED_FIFO priority (0: normal scheduling)"),
    "camera_per_step": Range(0, 1000, "camera samples the filter applies per control step (0: all)"),
    "mpc_reserve_ms": Range(0.0, 1000.0, "the time kept after the MPC for the safety layer and the send"),
    "camera_idle_fraction": Range(0.0, 1.0, "the share of a period left after the send for the step's camera frames (0: always)"),
}
#: physical ranges of a rig file's [safety] numbers (actuator.SafetySettings; tdscr_ctrl.schema)
SAFETY_RANGES = {
    "watchdog_timeout_s": Range(0.0, 10.0, "hold when no valid setpoint came for this long", low_open=True),
    "max_step_s": Range(0.0, 10.0, "the time a setpoint's rate-limited step may cover", low_open=True),
    "bisection_steps": Range(1, 100, "model evaluations per clipped setpoint"),
    "model_tol": Range(0.0, 0.5, "a fraction below a limit", low_open=True),
    "keep_reports": Range(0, 10_000_000, "safety reports kept"),
    "residual_tol_mm": Range(0.0, 1.0, "a tendon residual accepted by the warm-started model", low_open=True),
    "encoder_rate_factor": Range(0.0, 1000.0, "an encoder this much faster than its rate limit is a glitch",
                                 low_open=True),
    "encoder_tol_mm": Range(0.0, 100.0, "quantisation and noise of an encoder", low_open=True),
    "clock_jump_periods": Range(0.0, 1e6, "control periods the clock may run ahead", low_open=True),
}


@dataclass(frozen=True)
class RigConfig:
    """A parsed rig file (see the module docstring)."""

    name: str
    path: str
    driver: str  # "package.module:factory"
    realtime: bool = False
    description: str = ""
    settings: Mapping[str, Any] = field(default_factory=dict)
    sensors: SensorSpec | None = None  # None: the driver says
    safety: SafetySettings = field(default_factory=SafetySettings)
    deadline: DeadlineSettings = field(default_factory=DeadlineSettings)

    @property
    def base_dir(self) -> Path:
        return Path(self.path).resolve().parent

    def to_dict(self) -> dict:
        """JSON-able summary for the recording's static data."""
        return {"name": self.name, "file": self.path, "driver": self.driver, "realtime": self.realtime,
                "settings": dict(self.settings), "safety": self.safety.__dict__, "deadline": self.deadline.__dict__}


def parse_rig(data: Mapping[str, Any], path: str = "<rig>") -> RigConfig:
    """Check a rig file's tables (tdscr_ctrl/schema.py) and build the :class:`RigConfig`."""
    if not isinstance(data, Mapping):
        raise DescriptionError(path, "-", "a rig file is a TOML table")
    if "driver" not in data:
        raise DescriptionError(path, "driver", "missing: say which factory opens the rig, "
                                               "e.g. driver = \"tdscr_ctrl.rig.simulated:open_simulated\"")
    schema.keys(path, data, ("driver",), _TOP - {"driver"}, "", "a rig file")
    name = schema.text(path, "name", data.get("name", Path(path).stem))
    if not name:
        raise DescriptionError(path, "name", "must be a non-empty string, got ''")
    driver = schema.text(path, "driver", data["driver"])
    if not _DRIVER.match(driver):
        raise DescriptionError(path, "driver", f"must be \"package.module:factory\", got {driver!r}")
    realtime = schema.flag(path, "realtime", data.get("realtime", False))
    desc = schema.text(path, "description", data.get("description", ""))
    settings = schema.table(path, data.get("settings", {}), "settings")  # the factory checks its own settings
    sensors = None
    if "sensors" in data:
        s = data["sensors"]
        schema.keys(path, s, (), ("encoders", "camera"), "sensors.", "[sensors] ([sensors.encoders], [sensors.camera])")
        try:
            sensors = parse_sensor_spec(s.get("encoders"), s.get("camera"), path)
        except DescriptionError as exc:
            raise DescriptionError(path, f"sensors.{exc.key}", exc.problem) from None
    safety = schema.settings(path, data.get("safety", {}), SafetySettings, SAFETY_RANGES, "safety.")
    dl = dict(schema.table(path, data.get("deadline", {}), "deadline"))
    cpus = {k: cpu_list(path, f"deadline.{k}", dl.pop(k)) for k in CPU_KEYS if k in dl}
    deadline = replace(schema.settings(path, dl, DeadlineSettings, DEADLINE_RANGES, "deadline."), **cpus)
    return RigConfig(name=name, path=str(path), driver=driver, realtime=realtime, description=desc,
                     settings=dict(settings), sensors=sensors, safety=safety, deadline=deadline)


def load_rig(path: str | Path) -> RigConfig:
    """Read and check ``rigs/<name>.toml``."""
    return parse_rig(read_toml(path, "rig file"), str(path))


def rig_sensors(cfg: RigConfig) -> SensorSpec:
    """The sensors a rig file describes without opening its driver: its ``[sensors.encoders]`` /
    ``[sensors.camera]``, else the tables of its simulated plant's file (``settings.plant``, relative
    to the rig file). A driver that describes its sensors only when it connects (a device) needs them
    in the rig file for this."""
    if cfg.sensors is not None:
        return cfg.sensors
    plant = cfg.settings.get("plant")
    if isinstance(plant, str):
        p = Path(plant)
        return load_sensor_spec(p if p.is_absolute() else cfg.base_dir / p)
    raise DescriptionError(cfg.path, "sensors", "missing: the rig's driver describes its sensors only when it "
                                                "connects; give [sensors.encoders] and [sensors.camera], or a "
                                                "sensor or plant file")


def load_sensors(path: str | Path) -> SensorSpec:
    """The sensors of a sensor or plant file (its ``[encoders]`` / ``[camera]`` tables) or of a rig
    file (one with a ``driver``: :func:`rig_sensors`)."""
    data = read_toml(path)
    if isinstance(data, Mapping) and "driver" in data:
        return rig_sensors(parse_rig(data, str(path)))
    return load_sensor_spec(path)
