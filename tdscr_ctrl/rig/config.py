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
    record_queue_steps = 4096  # the recording writer's queue; a step that finds it full is dropped (counted)
    fault_abort_s = 2.0      # a device fault that lasts this long ends the run (exit code names it)

Paths inside ``[settings]`` are the factory's business; it gets the rig file's folder
(``RigContext.base_dir``) to resolve them. Every problem is a one-line
:class:`~tdscr_ctrl.errors.DescriptionError` naming the file and the key.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

from ..actuator import SafetySettings
from ..description import read_toml
from ..errors import DescriptionError
from ..sensor_spec import SensorSpec, parse_sensor_spec

_TOP = {"name", "description", "driver", "realtime", "settings", "sensors", "safety", "deadline"}
_DRIVER = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*:[A-Za-z_][A-Za-z0-9_]*$")


@dataclass(frozen=True)
class DeadlineSettings:
    """What a real-time loop does with its deadlines, its recording queue and device faults."""

    miss_streak_hold: int = 3  # consecutive missed deadlines that hold the catheter (alarm)
    record_queue_steps: int = 4096  # bounded queue of the recording writer thread (steps)
    fault_abort_s: float = 2.0  # a device fault lasting this long (host clock) ends the run

    def __post_init__(self):
        for name in ("miss_streak_hold", "record_queue_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise DescriptionError("<deadline>", f"deadline.{name}", f"must be a whole number >= 1, got {v!r}")
        v = self.fault_abort_s
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
            raise DescriptionError("<deadline>", "deadline.fault_abort_s", f"must be a positive number of seconds, got {v!r}")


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


def _dataclass_table(cls, table, path: str, key: str):
    if not isinstance(table, Mapping):
        raise DescriptionError(path, key, f"must be a table, got {table!r}")
    allowed = {f.name: f for f in fields(cls)}
    for k in sorted(set(table) - set(allowed)):
        raise DescriptionError(path, f"{key}.{k}", f"unknown key (allowed: {', '.join(sorted(allowed))})")
    values = {}
    for k, v in table.items():
        default = getattr(cls(), k)
        if isinstance(default, bool):
            if not isinstance(v, bool):
                raise DescriptionError(path, f"{key}.{k}", f"must be true or false, got {v!r}")
        elif isinstance(default, int):
            if isinstance(v, bool) or not isinstance(v, int):
                raise DescriptionError(path, f"{key}.{k}", f"must be a whole number, got {v!r}")
        elif isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            raise DescriptionError(path, f"{key}.{k}", f"must be a finite number, got {v!r}")
        values[k] = v
    try:
        return cls(**values)
    except DescriptionError as exc:
        raise DescriptionError(path, exc.key, exc.problem) from None
    except Exception as exc:  # the dataclass's own checks (TdscrError subclasses): one line, this file
        raise DescriptionError(path, key, str(exc)) from None


def parse_rig(data: Mapping[str, Any], path: str = "<rig>") -> RigConfig:
    """Check a rig file's tables and build the :class:`RigConfig`."""
    if not isinstance(data, Mapping):
        raise DescriptionError(path, "-", "a rig file is a TOML table")
    for k in sorted(set(data) - _TOP):
        raise DescriptionError(path, k, f"unknown key (allowed: {', '.join(sorted(_TOP))})")
    name = data.get("name", Path(path).stem)
    if not isinstance(name, str) or not name:
        raise DescriptionError(path, "name", f"must be a non-empty string, got {name!r}")
    if "driver" not in data:
        raise DescriptionError(path, "driver", "missing: say which factory opens the rig, "
                                               "e.g. driver = \"tdscr_ctrl.rig.simulated:open_simulated\"")
    driver = data["driver"]
    if not isinstance(driver, str) or not _DRIVER.match(driver):
        raise DescriptionError(path, "driver", f"must be \"package.module:factory\", got {driver!r}")
    realtime = data.get("realtime", False)
    if not isinstance(realtime, bool):
        raise DescriptionError(path, "realtime", f"must be true or false, got {realtime!r}")
    desc = data.get("description", "")
    if not isinstance(desc, str):
        raise DescriptionError(path, "description", f"must be a string, got {desc!r}")
    settings = data.get("settings", {})
    if not isinstance(settings, Mapping):
        raise DescriptionError(path, "settings", f"must be a table, got {settings!r}")
    sensors = None
    if "sensors" in data:
        s = data["sensors"]
        if not isinstance(s, Mapping):
            raise DescriptionError(path, "sensors", f"must be a table with [sensors.encoders] / [sensors.camera], got {s!r}")
        for k in sorted(set(s) - {"encoders", "camera"}):
            raise DescriptionError(path, f"sensors.{k}", "unknown key (allowed: camera, encoders)")
        try:
            sensors = parse_sensor_spec(s.get("encoders"), s.get("camera"), path)
        except DescriptionError as exc:
            raise DescriptionError(path, f"sensors.{exc.key}", exc.problem) from None
    safety = _dataclass_table(SafetySettings, data.get("safety", {}), path, "safety")
    deadline = _dataclass_table(DeadlineSettings, data.get("deadline", {}), path, "deadline")
    return RigConfig(name=name, path=str(path), driver=driver, realtime=realtime, description=desc,
                     settings=dict(settings), sensors=sensors, safety=safety, deadline=deadline)


def load_rig(path: str | Path) -> RigConfig:
    """Read and check ``rigs/<name>.toml``."""
    return parse_rig(read_toml(path, "rig file"), str(path))
