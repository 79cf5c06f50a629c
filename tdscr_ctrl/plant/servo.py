"""Servo dynamics of the drives: position loops with a first-order lag and a rate limit.

Each drive follows its setpoint ``r`` with ``dx/dt = clip((r - x) / tau, -v_max, v_max)``:
a first-order lag of time constant ``tau`` whose speed saturates at ``v_max``. For a
constant setpoint the solution is exact in closed form (constant speed while the error
is above ``v_max tau``, exponential after), so a step of any length is exact and
monotone towards the setpoint (no overshoot, hence no spurious tendon reversals).
"""

from __future__ import annotations

import numpy as np


def servo_step(x, r, dt_s: float, tau_s: float, v_max) -> np.ndarray:
    """Drive positions after ``dt_s`` seconds of following the constant setpoints ``r``.

    ``x``, ``r`` and ``v_max`` are arrays of the same shape (units of the drive, per
    second for ``v_max``); ``tau_s`` > 0 is the lag time constant.
    """
    x = np.asarray(x, dtype=float)
    e = np.asarray(r, dtype=float) - x
    a = np.abs(e)
    band = np.asarray(v_max, dtype=float) * tau_s  # error below which the lag is linear
    t_sat = np.maximum(a - band, 0.0) / np.asarray(v_max, dtype=float)  # time at full speed
    sat = dt_s <= t_sat
    # saturated for the whole step: move at full speed
    a_sat = a - np.asarray(v_max, dtype=float) * dt_s
    # reaches the linear band within the step, then decays exponentially
    a_lin = np.minimum(a, band) * np.exp(-(dt_s - t_sat) / tau_s)
    a_new = np.where(sat, a_sat, a_lin)
    return x + np.sign(e) * (a - a_new)
