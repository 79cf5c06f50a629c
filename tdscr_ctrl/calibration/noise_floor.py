"""The noise floor: how small a residual can get, from the sensors' description and from the data.

Three estimates of the camera's 1-sigma noise (position per axis in mm, heading in deg):

- ``sensor``: the ``[camera]`` table of a sensor, plant or rig file (``--sensors FILE``):
  ``noise_xy_mm``, ``noise_phi_deg`` (``sensor_spec.py``);
- ``repeated``: consecutive rows whose encoder readings repeat exactly (a camera stream while
  the drives hold): the spread of their pose differences, over sqrt(2);
- ``differences``: along slow motion (consecutive rows whose readings moved by at most
  ``slow_mm``), the spread of the third-order differences of the pose, which cancel any
  smooth motion up to its third derivative and leave ``C(6, 3) = 20`` sigma^2 of white noise.

The floor the calibration compares its held-out residual with is the sensor's when given,
else the data's (the repeated rows first), else none: the fit's own residual scale is then
reported as an upper bound only. Robust spreads throughout (median absolute deviation), so
a few wild camera frames do not inflate the floor.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from math import comb

import numpy as np

from ..data import MeasuredData
from ..sensor_spec import SensorSpec

MAD_TO_SD = 1.4826
MIN_SAMPLES = 20  #: differences or repeated-row deviations an estimate from the data needs
SLOW_MM = 0.1  #: consecutive readings within this (each drive) count as slow motion
DIFF_ORDER = 3
#: a held-out residual up to this multiple of the noise floor is "at the noise floor"
EXPLAINED_RATIO = 1.3


@dataclass(frozen=True)
class NoiseEstimate:
    """One estimate of the camera noise: 1-sigma per axis (mm), heading (deg), from ``n`` samples."""

    pos_mm: float
    ang_deg: float
    method: str  # "sensor" | "repeated" | "differences" | "fit_residual"
    n: int
    note: str = ""

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class NoiseFloor:
    """The estimates that were possible and the one used as the floor (None: no floor known)."""

    sensor: NoiseEstimate | None
    repeated: NoiseEstimate | None
    differences: NoiseEstimate | None

    @property
    def floor(self) -> NoiseEstimate | None:
        return self.sensor or self.repeated or self.differences

    def as_dict(self) -> dict:
        f = self.floor
        return {
            "sensor": None if self.sensor is None else self.sensor.as_dict(),
            "repeated_rows": None if self.repeated is None else self.repeated.as_dict(),
            "differences": None if self.differences is None else self.differences.as_dict(),
            "used": None if f is None else f.method,
            "pos_mm": None if f is None else f.pos_mm,
            "ang_deg": None if f is None else f.ang_deg,
        }


def _mad(a: np.ndarray) -> float:
    a = np.asarray(a, float).ravel()
    a = a[np.isfinite(a)]
    return float(MAD_TO_SD * np.median(np.abs(a - np.median(a)))) if a.size else float("nan")


def _readings(data: MeasuredData) -> np.ndarray:
    cols = [np.asarray(data.q_mm, float)]
    for extra in (data.rot_deg, data.ins_mm):
        if extra is not None:
            cols.append(np.asarray(extra, float).reshape(-1, 1))
    return np.column_stack(cols)


def from_repeated_rows(data: MeasuredData) -> NoiseEstimate | None:
    """Spread of the pose between consecutive rows with identical encoder readings (the pose did not
    move, so the difference of two frames is the camera's noise twice: sigma = sd / sqrt(2))."""
    u = _readings(data)
    d = np.diff(data.pose(), axis=0)
    same = np.all(u[1:] == u[:-1], axis=1) & np.all(np.isfinite(d), axis=1)
    if same.sum() < MIN_SAMPLES:
        return None
    d = d[same] / np.sqrt(2.0)
    groups = int(np.sum(same[1:] & ~same[:-1]) + same[0])
    return NoiseEstimate(_mad(d[:, :2]), _mad(d[:, 2]), "repeated", int(same.sum()),
                         f"{int(same.sum())} pairs of consecutive rows with identical encoder readings ({groups} holds)")


def from_differences(data: MeasuredData, slow_mm: float = SLOW_MM, order: int = DIFF_ORDER) -> NoiseEstimate | None:
    """Spread of ``order``-th differences of the pose along windows of slow motion."""
    u = _readings(data)
    pose = data.pose()
    n = len(u)
    if n <= order:
        return None
    step = np.max(np.abs(np.diff(u, axis=0)), axis=1)  # (n-1,)
    moving = step > 0
    slow = step <= slow_mm
    # a window of order+1 rows: every step slow and at least one step moving (a hold is "repeated")
    w = np.lib.stride_tricks.sliding_window_view
    ok = np.all(w(slow, order), axis=1) & np.any(w(moving, order), axis=1)
    d = np.diff(pose, n=order, axis=0)
    ok &= np.all(np.isfinite(d), axis=1)
    if ok.sum() < MIN_SAMPLES:
        return None

    scale = np.sqrt(comb(2 * order, order))
    d = d[ok]
    return NoiseEstimate(_mad(d[:, :2]) / scale, _mad(d[:, 2]) / scale, "differences", int(ok.sum()),
                         f"order-{order} differences over {int(ok.sum())} windows of slow motion (<= {slow_mm} mm per row)")


def from_sensors(spec: SensorSpec, source: str = "") -> NoiseEstimate:
    c = spec.camera
    return NoiseEstimate(float(c.noise_xy_mm), float(c.noise_phi_deg), "sensor", 0,
                         f"[camera] noise_xy_mm, noise_phi_deg of {source or 'the sensor description'}")


def noise_floor(data: MeasuredData, sensors: SensorSpec | None = None, sensors_source: str = "") -> NoiseFloor:
    """Every estimate of the camera noise that this data (and sensor description) allows."""
    return NoiseFloor(
        None if sensors is None else from_sensors(sensors, sensors_source),
        from_repeated_rows(data),
        from_differences(data),
    )


def robust_axis_sd(residual: np.ndarray) -> tuple[float, float]:
    """Robust 1-sigma of residuals (n, 3): x and y pooled (mm), heading (deg); about zero."""
    r = np.asarray(residual, float)
    r = r[np.all(np.isfinite(r), axis=1)]
    if r.size == 0:
        return float("nan"), float("nan")
    return (float(MAD_TO_SD * np.median(np.abs(r[:, :2]))), float(MAD_TO_SD * np.median(np.abs(r[:, 2]))))


def verdict(residual_held_out: np.ndarray, floor: NoiseEstimate | None, fit_scale: tuple[float, float]) -> dict:
    """Held-out residual against the noise floor: explained (at the floor) or not, in words."""
    pos, ang = robust_axis_sd(residual_held_out)
    out = {"held_out_pos_sd_mm": pos, "held_out_ang_sd_deg": ang, "limit_ratio": EXPLAINED_RATIO}
    if floor is None:
        out.update(floor=None, pos_ratio=None, ang_ratio=None, explained=None,
                   text=(f"held-out residual {pos:.3g} mm / {ang:.3g} deg per axis; no noise floor known"
                         f" (no sensor description, no repeated rows or slow motion in the data): the fit's own"
                         f" residual scale {fit_scale[0]:.3g} mm / {fit_scale[1]:.3g} deg is only an upper bound"))
        return out
    rp = pos / floor.pos_mm if floor.pos_mm > 0 else float("inf")
    ra = ang / floor.ang_deg if floor.ang_deg > 0 else float("inf")
    ok = bool(rp <= EXPLAINED_RATIO and ra <= EXPLAINED_RATIO)
    what = "explained (at the noise floor)" if ok else "not explained"
    out.update(floor=floor.method, pos_ratio=rp, ang_ratio=ra, explained=ok,
               text=(f"held-out residual {pos:.3g} mm against a camera noise of {floor.pos_mm:.3g} mm"
                     f" ({rp:.2f}x), heading {ang:.3g} deg against {floor.ang_deg:.3g} deg ({ra:.2f}x)"
                     f" [{floor.method}]: {what}"))
    return out
