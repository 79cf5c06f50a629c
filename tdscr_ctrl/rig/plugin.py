"""Loading a rig's driver: ``driver = "package.module:factory"`` -> an open :class:`RigDriver`.

A factory is a plain function ``factory(settings, context) -> RigDriver``: ``settings``
is the rig file's ``[settings]`` table (the factory checks it and raises
:class:`~tdscr_ctrl.errors.InputError` or ``DescriptionError`` with one line),
``context`` a :class:`RigContext` (control rate, seed, the controller's description, the
rig file's folder). docs/hardware.md says what the returned actuator and camera must do.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from ..actuator import Actuator, Camera
from ..description import Description
from ..errors import DescriptionError, InputError
from ..sensor_spec import SensorSpec
from .config import RigConfig, load_rig


@dataclass(frozen=True)
class RigContext:
    """What a factory is told: the loop's rate (Hz), a seed (None: the driver's own), the
    controller's description (the limits the safety layer enforces), the rig file's folder."""

    rig: RigConfig
    control_rate_hz: float
    description: Description
    seed: int | None = None

    @property
    def base_dir(self) -> Path:
        return self.rig.base_dir

    def resolve(self, p: str | Path) -> Path:
        """A path of the rig's ``[settings]``, relative to the rig file."""
        p = Path(p)
        return p if p.is_absolute() else self.base_dir / p


@dataclass(frozen=True)
class Fault:
    """A device fault the loop holds on: ``kind`` names it (exit codes in faults.py)."""

    kind: str  # "connection" | "device_error" | "heartbeat" | ...
    message: str
    t_s: float = math.nan  # host clock (the driver's now()) when the fault was detected

    def __str__(self) -> str:
        return f"{self.kind}: {self.message}"


@dataclass(eq=False)
class RigDriver:
    """An open rig: what a factory returns.

    ``actuator`` and ``camera`` implement the protocols of tdscr_ctrl/actuator.py;
    ``sensors`` describes the sensors (None: the rig file must say); ``truth`` gives the
    simulation's truth for scoring (``now() -> (pose_base, drive, tension_N)``,
    ``shape_mm()``; None on hardware); ``health() -> Fault | None`` says whether the
    device may be commanded now; ``alarms() -> list[str]`` drains non-fatal warnings
    (e.g. a clock disagreement); ``close()`` releases the device. ``info`` is recorded.
    """

    actuator: Actuator
    camera: Camera
    sensors: SensorSpec | None = None
    truth: Any = None
    name: str = ""
    health: Callable[[], Fault | None] | None = None
    alarms: Callable[[], list[str]] | None = None
    close: Callable[[], None] = lambda: None
    info: dict = field(default_factory=dict)

    def __enter__(self) -> "RigDriver":
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False


def load_factory(spec: str, where: str = "<rig>") -> Callable:
    """Import ``package.module:factory`` (one-line errors naming what is missing)."""
    mod_name, _, attr = spec.partition(":")
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as exc:
        raise DescriptionError(where, "driver", f"cannot import module {mod_name!r}: {exc}") from None
    fn = getattr(mod, attr, None)
    if not callable(fn):
        raise DescriptionError(where, "driver", f"module {mod_name!r} has no callable {attr!r}")
    return fn


def open_rig(rig: RigConfig | str | Path, *, control_rate_hz: float, description: Description,
             seed: int | None = None) -> tuple[RigConfig, RigDriver]:
    """Load the rig file (or take the config), call its factory, check what came back."""
    cfg = rig if isinstance(rig, RigConfig) else load_rig(rig)
    factory = load_factory(cfg.driver, cfg.path)
    drv = factory(dict(cfg.settings), RigContext(cfg, float(control_rate_hz), description, seed))
    if not isinstance(drv, RigDriver):
        raise InputError(f"{cfg.path}: the factory {cfg.driver} returned a {type(drv).__name__}, not a RigDriver")
    missing = [n for n in ("send", "read", "now", "wait_until") if not callable(getattr(drv.actuator, n, None))]
    if missing or not callable(getattr(drv.camera, "poll", None)):
        drv.close()
        what = ", ".join(missing) + ("" if callable(getattr(drv.camera, "poll", None)) else " camera.poll")
        raise InputError(f"{cfg.path}: the driver {cfg.driver} lacks {what.strip(', ')} (Actuator/Camera protocols)")
    if cfg.sensors is None and drv.sensors is None:
        drv.close()
        raise DescriptionError(cfg.path, "sensors", "missing: the driver does not describe its sensors, "
                                                    "so the rig file must ([sensors.encoders], [sensors.camera])")
    return cfg, drv
