"""Faults a plant file can inject: ``[[fault]]`` tables -> wrappers around the plant's drive, camera and the MPC's solver.

Each fault acts over a window of the plant's clock, ``[start_s, start_s + duration_s)``
(``duration_s`` omitted: to the end of the run), so that tests, demos and users can
reproduce it without patching code::

    [[fault]]
    kind = "camera_loss"          # no camera frame taken in the window arrives
    start_s = 12.0
    duration_s = 1.0

    [[fault]]
    kind = "camera_time_offset"   # every frame's t_taken_s stamp is off by offset_s (its arrival is not)
    offset_s = 0.1

    [[fault]]
    kind = "encoder_glitch"       # a read returns q1 or q2 off by +-size_mm, with this probability
    probability = 0.2
    size_mm = 3.6

    [[fault]]
    kind = "solver"               # the MPC's QP answers: "fail" (not solved), "nan" or "wild" (marked solved)
    mode = "wild"
    start_s = 12.0
    duration_s = 1.0

    [[fault]]
    kind = "actuator_clock"       # the drive's clock reads NaN, back_s in the past ("backwards"),
    mode = "nan"                  # or forward_s ahead ("forward")

Random draws (which read glitches, the wild answers) come from the plant's seed. The
wrappers keep the protocols (``Actuator``, ``Camera``, ``MPC.solve``): what sits above
them (safety layer, estimator, loop) cannot tell a fault from a bad day on a bench.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from .. import schema
from ..errors import DescriptionError
from ..mpc import QPAnswer
from ..schema import PROBABILITY, Range
from ..signals import CameraSample, EncoderState

#: per kind: the keys it takes beyond kind/start_s/duration_s, with their defaults
FAULT_KEYS: dict[str, dict[str, Any]] = {
    "camera_loss": {},
    "camera_time_offset": {"offset_s": None},
    "encoder_glitch": {"probability": None, "size_mm": 3.6},
    "solver": {"mode": None},
    "actuator_clock": {"mode": None, "back_s": 0.5, "forward_s": 0.5},
}
MODES = {"solver": ("fail", "nan", "wild"), "actuator_clock": ("nan", "backwards", "forward")}
#: physical ranges of the numbers of a [[fault]] (file units; tdscr_ctrl.schema)
FAULT_RANGES = {
    "start_s": Range(0.0, 1e6, "a time on the plant's clock from the run's start, within 1e6 s"),
    "duration_s": Range(0.0, 1e6, "the fault's window (omitted: to the end of the run)", low_open=True),
    "offset_s": Range(-10.0, 10.0, "a camera time-stamp error, within 10 s either way"),
    "probability": PROBABILITY,
    "size_mm": Range(0.0, 100.0, "an encoder glitch, within a drive's stroke", low_open=True),
    "back_s": Range(0.0, 1e3, "a clock jump back, within 1000 s", low_open=True),
    "forward_s": Range(0.0, 1e3, "a clock jump forward, within 1000 s", low_open=True),
}
WILD_MM = 30.0  #: scale of a wild solver answer (mm / deg per input)


@dataclass(frozen=True)
class Fault:
    """One ``[[fault]]``: its ``kind``, window (plant clock, s) and its kind's settings."""

    kind: str
    start_s: float = 0.0
    duration_s: float = math.inf
    settings: Mapping[str, Any] = field(default_factory=dict)

    def active(self, t_s: float) -> bool:
        """Whether the fault acts at plant time ``t_s`` (s)."""
        return self.start_s <= t_s < self.start_s + self.duration_s

    def __getitem__(self, key: str):
        return self.settings[key]


def parse_faults(raw, path: str) -> tuple[Fault, ...]:
    """``[[fault]]`` tables of a plant file -> :class:`Fault` s (DescriptionError names the bad key;
    tdscr_ctrl/schema.py: kinds and physical ranges)."""
    if raw is None:
        return ()
    out = []
    for i, t in enumerate(schema.tables(path, raw, "fault"), 1):
        where = f"fault[{i}]"
        if "kind" not in t:
            raise DescriptionError(path, f"{where}.kind", f"missing (one of {', '.join(FAULT_KEYS)})")
        kind = schema.text(path, f"{where}.kind", t["kind"], FAULT_KEYS)
        schema.keys(path, t, ("kind",), ("start_s", "duration_s", *FAULT_KEYS[kind]), f"{where}.", f"a {kind} fault")
        values: dict[str, Any] = {}
        for key, default in {"start_s": 0.0, "duration_s": math.inf, **FAULT_KEYS[kind]}.items():
            if key not in t:
                if default is None:
                    raise DescriptionError(path, f"{where}.{key}", f"missing (a {kind} fault needs it)")
                values[key] = default
            elif key == "mode":
                values[key] = schema.text(path, f"{where}.mode", t[key], MODES[kind])
            else:
                values[key] = schema.number(path, f"{where}.{key}", t[key], FAULT_RANGES[key])
        start, duration = values.pop("start_s"), values.pop("duration_s")
        out.append(Fault(kind, start, duration, values))
    return tuple(out)


class FaultyDrive:
    """The plant's drive (an ``Actuator``) with encoder glitches and clock faults."""

    def __init__(self, inner, faults: tuple[Fault, ...], clock, rng: np.random.Generator):
        self.inner = inner
        self.description = inner.description
        self.faults = faults
        self._clock = clock
        self.rng = rng
        self.glitches = 0

    def send(self, setpoint) -> None:
        self.inner.send(setpoint)

    def read(self) -> EncoderState:
        enc = self.inner.read()
        t = self._clock()
        for f in self.faults:
            if f.kind == "encoder_glitch" and f.active(t) and self.rng.random() < f["probability"]:
                a = enc.as_array()
                a[int(self.rng.integers(2))] += f["size_mm"] * (1.0 if self.rng.random() < 0.5 else -1.0)
                self.glitches += 1
                enc = EncoderState(enc.t_s, (float(a[0]), float(a[1])), float(a[2]), float(a[3]))
        return enc

    def now(self) -> float:
        t = self.inner.now()
        for f in self.faults:
            if f.kind == "actuator_clock" and f.active(self._clock()):
                if f["mode"] == "forward":
                    return t + f["forward_s"]
                return math.nan if f["mode"] == "nan" else t - f["back_s"]
        return t

    def wait_until(self, t_s: float) -> None:
        self.inner.wait_until(t_s)


class FaultyCamera:
    """The plant's camera (a ``Camera``) with losses and time-stamp offsets; ``take`` passes through."""

    def __init__(self, inner, faults: tuple[Fault, ...]):
        self.inner = inner
        self.faults = faults
        self.lost = 0

    def __getattr__(self, name):  # take(), frames, dropouts, ... of the plant's camera
        return getattr(self.inner, name)

    def poll(self, t_s: float) -> list[CameraSample]:
        out = []
        for s in self.inner.poll(t_s):
            if any(f.kind == "camera_loss" and f.active(s.t_taken_s) for f in self.faults):
                self.lost += 1
                continue
            for f in self.faults:
                if f.kind == "camera_time_offset" and f.active(s.t_taken_s):
                    s = CameraSample(s.t_taken_s + f["offset_s"], s.t_arrival_s, s.x_mm, s.y_mm, s.phi_deg, s.valid)
            out.append(s)
        return out


def apply_plant_faults(plant) -> None:
    """Wrap ``plant.actuator`` and ``plant.camera`` in the faults of its file (after each ``reset``)."""
    faults = tuple(getattr(plant.config, "faults", ()) or ())
    drive = getattr(plant.actuator, "inner", plant.actuator)
    if not faults:
        plant.actuator = drive
        return
    rng = np.random.default_rng([int(plant.seed), 0xFA17])
    if any(f.kind in ("encoder_glitch", "actuator_clock") for f in faults):
        drive = FaultyDrive(drive, faults, lambda: plant.t_s, rng)
    plant.actuator = drive
    if any(f.kind in ("camera_loss", "camera_time_offset") for f in faults):
        plant.camera = FaultyCamera(plant.camera, faults)
    plant.fault_rng = rng


def attach_solver_faults(mpc, plant) -> None:
    """Make ``mpc.solve`` (the MPC's seam to its QP solver) answer as the plant's solver faults say;
    mode "fail" fails the qpsolvers fallback too (``mpc.solve_fallback``), so the step holds
    with ``hold:QP fault: solver failed; fallback fault: solver failed``."""
    faults = tuple(f for f in (getattr(getattr(plant, "config", None), "faults", ()) or ()) if f.kind == "solver")
    if not faults:
        return

    real = mpc.solve
    rng = getattr(plant, "fault_rng", None) or np.random.default_rng([int(plant.seed), 0x501])

    def solve(qp, P, A, time_limit_s=None):
        ans = real(qp, P, A, time_limit_s)
        f = next((f for f in faults if f.active(plant.t_s)), None)
        if f is None:
            return ans
        n = qp.q.shape[0]
        if f["mode"] == "fail":
            return QPAnswer(None, "fault: solver failed", ans.iterations, ans.qp_time_s, ans.backend)
        x = np.full(n, np.nan) if f["mode"] == "nan" else rng.normal(0.0, WILD_MM, n)
        return QPAnswer(x, "solved", ans.iterations, ans.qp_time_s, ans.backend)

    real_fallback = mpc.solve_fallback

    def solve_fallback(qp):  # a failing solver fails its fallback too: the step holds, named
        f = next((f for f in faults if f.active(plant.t_s)), None)
        if f is not None and f["mode"] == "fail":
            return QPAnswer(None, "fault: solver failed", 0, 0.0, "qpsolvers")
        return real_fallback(qp)

    mpc.solve = solve
    mpc.solve_fallback = solve_fallback
