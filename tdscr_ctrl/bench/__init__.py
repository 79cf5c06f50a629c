"""Benchmarks behind ``tdscr bench``: every figure is timed here, in this run, on this machine.

Each area has a module with ``run(quick: bool) -> list[Row]``; ``SECTIONS`` lists them in
print order. A row is one measured quantity: the median and p95 of repeated timings
(or a plain value such as an error or a share), with its unit and, where it has one,
its ratio to a named baseline measured in the same run.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

#: section name -> module (each: run(quick) -> list[Row])
SECTIONS: dict[str, str] = {
    "model": "tdscr_ctrl.bench.model",
    "plant": "tdscr_ctrl.bench.plant",
    "recording": "tdscr_ctrl.bench.recording",
    "estimation": "tdscr_ctrl.bench.estimation",
    "control": "tdscr_ctrl.bench.control",
    "calibration": "tdscr_ctrl.bench.calibration",
}


@dataclass(frozen=True)
class Row:
    section: str
    name: str
    median: float
    unit: str
    p95: float | None = None
    n: int | None = None
    ratio: float | None = None  # baseline_median / median (>1: faster than the baseline)
    baseline: str | None = None
    note: str = ""
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)


def time_calls(fn: Callable[[], object], repeat: int, warmup: int = 2) -> np.ndarray:
    """Wall-clock seconds of ``repeat`` calls of ``fn`` after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    out = np.empty(repeat)
    for i in range(repeat):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return out


def timing_row(section: str, name: str, seconds: np.ndarray, unit: str = "ms", **kw) -> Row:
    scale = {"s": 1.0, "ms": 1e3, "us": 1e6}[unit]
    s = np.asarray(seconds, dtype=float) * scale
    return Row(section, name, float(np.median(s)), unit, float(np.percentile(s, 95)), int(s.size), **kw)
