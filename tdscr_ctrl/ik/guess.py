"""The paper's initial guess (eq. 19): two constant-curvature arcs solved for the segment angles.

Given the target (x, phi), eq. (19) with ``phi = theta_I + theta_II`` leaves one unknown,
``theta_I``, on the interval where both segments stay within the bending limit. The
arcs are those of the model's geometry (:func:`tdscr_ctrl.model.geometry.chain_step`
with no axis offset, i.e. eq. 19 exactly). The equation can have several roots (an
S-shape and a C-shape reach the same pose): the interval is sampled, every sign change
is a root, refined by safeguarded Newton steps, and the root with the least total
bending (theta_I^2 + theta_II^2) is taken. Without a root (the target is outside the
PCC workspace) the sample closest in x is returned, with ``found = 0``.

The paper starts its iteration from first-cell angles theta / n (:func:`first_cell_angles`).
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from ..model.geometry import chain_step
from ..function_cache import key_of
from .compiled import compile_cached

PCC_SAMPLES = 41  #: samples of theta_I on its feasible interval
PCC_NEWTON = 4  #: safeguarded Newton steps on the chosen bracket


def pcc_x(theta1, theta2, L1, L2):
    """Eq. (19): tip offset of two arcs of lengths L1, L2 (any length unit) and angles theta (rad)."""
    x, y, th = chain_step(0.0, 0.0, 0.0, theta1, L1, 0.0)
    x, _, _ = chain_step(x, y, th, theta2, L2, 0.0)
    return x


@lru_cache(maxsize=None)
def pcc_guess_function(samples: int = PCC_SAMPLES) -> ca.Function:
    """``pcc_guess(x_mm, phi_deg, theta_max_rad, L1_mm, L2_mm) -> (theta (2,) rad, found)``."""
    x_t, phi_deg, tmax, L1, L2 = (ca.SX.sym(n) for n in ("x_mm", "phi_deg", "theta_max", "L1_mm", "L2_mm"))
    phi = ca.fmin(ca.fmax(phi_deg * np.pi / 180.0, -2 * tmax), 2 * tmax)
    lo = ca.fmax(-tmax, phi - tmax)
    hi = ca.fmin(tmax, phi + tmax)
    th = [lo + (hi - lo) * k / (samples - 1) for k in range(samples)]
    f = [pcc_x(t, phi - t, L1, L2) - x_t for t in th]
    big = 1e30
    best_score, best_root, best_a, best_b = big, lo, lo, hi
    near_err, near_th = big, lo
    for k in range(samples):
        closer = ca.fabs(f[k]) < near_err
        near_err = ca.if_else(closer, ca.fabs(f[k]), near_err)
        near_th = ca.if_else(closer, th[k], near_th)
    for k in range(samples - 1):
        a, b, fa, fb = th[k], th[k + 1], f[k], f[k + 1]
        bracket = fa * fb <= 0
        den = ca.if_else(ca.fabs(fb - fa) > 0, fb - fa, 1.0)
        root = ca.if_else(ca.fabs(fb - fa) > 0, a - fa * (b - a) / den, a)
        score = ca.if_else(bracket, root**2 + (phi - root) ** 2, big)
        better = score < best_score
        best_score = ca.if_else(better, score, best_score)
        best_root = ca.if_else(better, root, best_root)
        best_a = ca.if_else(better, a, best_a)
        best_b = ca.if_else(better, b, best_b)
    found = best_score < big
    t = ca.SX.sym("t")
    g = pcc_x(t, phi - t, L1, L2) - x_t
    gfun = ca.Function("g", [t, x_t, phi_deg, tmax, L1, L2], [g, ca.jacobian(g, t)])
    r = best_root
    for _ in range(PCC_NEWTON):
        gv, dg = gfun(r, x_t, phi_deg, tmax, L1, L2)
        step = ca.if_else(ca.fabs(dg) > 1e-12, gv / ca.if_else(ca.fabs(dg) > 1e-12, dg, 1.0), 0.0)
        r = ca.fmin(ca.fmax(r - step, best_a), best_b)
    theta1 = ca.if_else(found, r, near_th)
    theta = ca.vertcat(theta1, phi - theta1)
    return ca.Function(
        "pcc_guess", [x_t, phi_deg, tmax, L1, L2], [theta, found],
        ["x_mm", "phi_deg", "theta_max_rad", "L1_mm", "L2_mm"], ["theta", "found"],
    )


_COMPILED: dict[tuple, object] = {}


def compiled_pcc_guess(desc, enabled: bool = True):
    """``f(x_mm, phi_deg) -> (theta (2,) rad,)`` for one description's lengths and bending limit, compiled (cached)."""
    key = (float(desc.bending_limit_deg), desc.segments[0].length_mm, desc.segments[1].length_mm, enabled)
    f = _COMPILED.get(key)
    if f is None:
        def build():
            xs, ps = ca.SX.sym("x_mm"), ca.SX.sym("phi_deg")
            th = pcc_guess_function()(x_mm=xs, phi_deg=ps, theta_max_rad=float(np.radians(key[0])), L1_mm=key[1],
                                      L2_mm=key[2])["theta"]
            return ca.Function("pcc_guess_c", [xs, ps], [th], ["x_mm", "phi_deg"], ["theta"])

        f = _COMPILED[key] = compile_cached(build, name="pcc_guess_c", key=key_of("pcc_guess_c", repr(key[:3])),
                                            purpose="PCC guess", enabled=enabled)
    return f


def first_cell_angles(theta_rad, cells) -> np.ndarray:
    """The paper's start: a segment of angle theta and n cells starts with first-cell angle theta / n."""
    return np.asarray(theta_rad, dtype=float) / np.asarray(cells, dtype=float)
