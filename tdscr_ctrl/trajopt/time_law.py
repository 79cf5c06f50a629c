"""Time laws of a path: arc length over time with speed ramps, slower at the corners."""

from __future__ import annotations

import math

import numpy as np


def _ramp_duration_s(length_mm: float, speed_mm_s: float, ramp_s: float) -> float:
    """Duration of each speed ramp (s): ``ramp_s``, or less on a path too short for two."""
    return min(ramp_s, length_mm / speed_mm_s)


def _ramp_acceleration(length_mm: float, speed_mm_s: float, ramp_s: float) -> float:
    """Acceleration of the speed ramps (mm/s^2; inf without ramps), shared by both time laws."""
    ramp = _ramp_duration_s(length_mm, speed_mm_s, ramp_s)
    return speed_mm_s / ramp if ramp > 0 else math.inf


def corner_time_law(length_mm: float, speed_mm_s: float, ramp_s: float, dt_s: float,
                    corners: list[tuple[float, float]], slow_fraction_per_90deg: float,
                    slow_width_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Knot times and arc lengths of :func:`path_time_law` with the speed lowered at each
    corner (arc length mm, heading jump deg): by ``slow_fraction_per_90deg`` x |jump| / 90 deg
    (at most 90 %) at the corner, recovering in a Gaussian of half-width ``slow_width_mm``.
    A tip turns fastest at a corner (the tendons move most per mm of path there), where the
    filter's model error changes fastest too."""
    if not corners or slow_fraction_per_90deg <= 0:
        return path_time_law(length_mm, speed_mm_s, ramp_s, dt_s)
    s = np.linspace(0.0, length_mm, max(2000, int(length_mm / 0.01)) + 1)
    a = _ramp_acceleration(length_mm, speed_mm_s, ramp_s)
    v = np.minimum(speed_mm_s, np.sqrt(2.0 * a * np.minimum(s, length_mm - s)))  # the ramps of path_time_law
    f = np.ones_like(s)
    for s_c, jump in corners:
        depth = min(0.9, slow_fraction_per_90deg * abs(jump) / 90.0)
        f = np.minimum(f, 1.0 - depth * np.exp(-(((s - s_c) / slow_width_mm) ** 2)))
    v = v * f
    vm = 0.5 * (v[1:] + v[:-1])
    dt_seg = np.diff(s) / np.maximum(vm, 1e-9)
    t = np.concatenate([[0.0], np.cumsum(dt_seg)])
    n = max(2, int(math.ceil(t[-1] / dt_s)))
    tk = np.linspace(0.0, t[-1], n + 1)
    return tk, np.clip(np.interp(tk, t, s), 0.0, length_mm)


def path_time_law(length_mm: float, speed_mm_s: float, ramp_s: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Knot times (from 0) and arc lengths: constant speed with linear speed ramps of ``ramp_s`` at both ends."""
    ramp = _ramp_duration_s(length_mm, speed_mm_s, ramp_s)
    T = length_mm / speed_mm_s + ramp  # each ramp costs half its duration at full speed
    n = max(2, int(math.ceil(T / dt_s)))
    t = np.linspace(0.0, T, n + 1)
    s = np.empty_like(t)
    a = _ramp_acceleration(length_mm, speed_mm_s, ramp_s)
    for i, ti in enumerate(t):
        if ti < ramp:
            s[i] = 0.5 * a * ti**2
        elif ti > T - ramp:
            s[i] = length_mm - 0.5 * a * (T - ti) ** 2
        else:
            s[i] = 0.5 * a * ramp**2 + speed_mm_s * (ti - ramp)
    return t, np.clip(s, 0.0, length_mm)
