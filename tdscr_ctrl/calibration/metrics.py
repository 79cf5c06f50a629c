"""Tip-pose error figures of a prediction against measurements (mm, deg)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class Metrics:
    """Mean and largest tip position error (mm) and heading error (deg) over ``n_rows`` rows."""

    pos_mae_mm: float
    ang_mae_deg: float
    pos_max_mm: float
    ang_max_deg: float
    n_rows: int

    def as_dict(self) -> dict:
        return asdict(self)


def pose_errors(predicted: np.ndarray, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row-wise position error |(dx, dy)| (mm) and absolute heading error (deg)."""
    d = np.asarray(predicted, float) - np.asarray(measured, float)
    return np.hypot(d[:, 0], d[:, 1]), np.abs(d[:, 2])


def metrics(predicted: np.ndarray, measured: np.ndarray) -> Metrics:
    pos, ang = pose_errors(predicted, measured)
    if pos.size == 0:
        return Metrics(float("nan"), float("nan"), float("nan"), float("nan"), 0)
    return Metrics(float(pos.mean()), float(ang.mean()), float(pos.max()), float(ang.max()), int(pos.size))


def reduction(before: Metrics, after: Metrics) -> dict[str, float]:
    """Share by which each figure fell (0.7 = 70 % lower)."""
    out = {}
    for k in ("pos_mae_mm", "ang_mae_deg", "pos_max_mm", "ang_max_deg"):
        b, a = getattr(before, k), getattr(after, k)
        out[k] = float(1.0 - a / b) if b > 0 else 0.0
    return out
