"""The filter's algebra: state, anchors, the exact multi-step transition (written out: F is
a block pattern) and the update (filterpy's ``update``, Joseph form).

State ``s = [x, y, phi, b_x, b_y, b_phi]`` (mm, mm, deg): the tip pose and the model error
``b``. ``F = [[0, I], [0, I]]`` is idempotent and the process noise adds up, so the
transition from any instant to any later one is a single step with the model-error variance
accumulated in between (docs/estimation.md, "Latency: exact, in closed form").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.linalg import _umath_linalg  # the LAPACK solve behind np.linalg.solve (see solve)


_Z3 = np.zeros((3, 3))
_I3 = np.eye(3)
F = np.block([[_Z3, _I3], [_Z3, _I3]])  # pose_j = m_j + b_i (+ noise); b_j = b_i (+ noise)
H = np.hstack([_I3, _Z3])
_I6 = np.eye(6)
ZERO3 = np.zeros(3)  # (not to be written to)


@dataclass(frozen=True)
class Measurement:
    """A camera sample ready to apply: base-frame pose, its noise, and the model at t_taken."""

    t_s: float
    t_arrival_s: float
    z: np.ndarray  # (3,) base frame
    R: np.ndarray  # (3, 3)
    m: np.ndarray  # (3,) model pose at t_taken
    C: np.ndarray  # (8,) at t_taken: discounted cumulative model-error variance, random walk (3) and
    # reversal renewals (3), the number of reversals so far (see bias_noise), the tendon travel so far (mm)
    Qe: np.ndarray  # (3, 3) model-pose noise at t_taken


@dataclass(frozen=True)
class Anchor:
    """Filter state at the t_taken of an applied sample (or at the start / a re-acquisition).

    ``lam`` scales the bias random walk per axis (noise adaptation); ``num``/``den`` are the
    running sums it is the ratio of.
    """

    t_s: float
    C: np.ndarray  # (8,) as Measurement.C
    x: np.ndarray  # (6,)
    P: np.ndarray  # (6, 6)
    lam: np.ndarray  # (3,)
    num: np.ndarray  # (3,)
    den: np.ndarray  # (3,)
    meas: Measurement | None = None  # the sample that produced it (None: start or re-acquisition)


def wrap1_deg(angle_deg: float) -> float:
    """:func:`~tdscr_ctrl.conventions.wrap_deg` of one float, in Python floats: the same operations
    (IEEE float64; Python's ``%`` of floats is numpy's ``remainder``), without numpy's scalar overhead."""
    return (angle_deg + 180.0) % 360.0 - 180.0


def decay(Ca: np.ndarray, Cb: np.ndarray, keep: float) -> float:
    """Factor by which the model error is kept from Ca to Cb: keep ** (reversals in between)."""
    n = Cb[6] - Ca[6]
    return 1.0 if n == 0 else keep**n


def bias_noise(Ca: np.ndarray, Cb: np.ndarray, lam: np.ndarray, keep: float) -> tuple[float, np.ndarray]:
    """(decay, diagonal of the model-error noise) accumulated from Ca to Cb (C = [D_rw, D_rev, N])."""
    f = decay(Ca, Cb, keep)
    if f == 1.0:  # (1.0 * C is C: the same numbers without the products)
        return f, lam * (Cb[:3] - Ca[:3]) + (Cb[3:6] - Ca[3:6])
    return f, lam * (Cb[:3] - f * f * Ca[:3]) + (Cb[3:6] - f * f * Ca[3:6])


def gap_noise(a: Anchor, t: float, C: np.ndarray, sb2: np.ndarray, travel_mm: float, gap_after_s: float) -> np.ndarray:
    """Extra model-error variance (diagonal) at time ``t`` (cumulative C) when the camera has been
    silent since anchor ``a`` for longer than ``gap_after_s``: the tendon travel after that
    allowance, ``d`` (the travel since the anchor, the allowance's share taken out in proportion
    to time), moves a smooth model error of a-priori size ``sb2`` per ``travel_mm`` of travel
    by ``sb2 (d / travel_mm)^2``. Zero when off (``gap_after_s`` = 0) or within the allowance."""
    dt = t - a.t_s
    if gap_after_s <= 0.0 or dt <= gap_after_s:
        return ZERO3
    d = (C[7] - a.C[7]) * (1.0 - gap_after_s / dt) / travel_mm
    return sb2 * (d * d)


def renewed(C: np.ndarray, reversals: int, keep2: float, rev2: np.ndarray) -> np.ndarray:
    """Cumulative model-error variance C after ``reversals`` tendon reversals: each keeps the
    share ``keep2 = reversal_keep^2`` of the model error's variance and renews it by ``rev2``."""
    C = C.copy()
    for _ in range(reversals):
        C[:6] *= keep2
        C[3:6] += rev2
        C[6] += 1.0
    return C


def transition(a: Anchor, m: np.ndarray, C: np.ndarray, Qe: np.ndarray, keep: float, extra: np.ndarray = ZERO3
               ) -> tuple[np.ndarray, np.ndarray]:
    """Exact multi-step prediction from an anchor to an instant with model pose m, cumulative C:
    ``x = F x_a + [m, 0]``, ``P = F P_a F^T + Q`` with ``F = f [[0, I], [0, I]]`` (f: the decay of
    the reversals in between) and ``Q = [[dC + Q_e, dC], [dC, dC]]``, written out (F P F^T has
    the one block ``f^2 P_bb`` four times). ``extra``: more model-error variance (:func:`gap_noise`)."""
    f, q = bias_noise(a.C, C, a.lam, keep)
    if extra is not ZERO3:  # (q + 0 is q: q is a sum of variances, never -0)
        q = q + extra
    b = a.x[3:] if f == 1.0 else f * a.x[3:]
    Pbb = a.P[3:, 3:] if f == 1.0 else (f * f) * a.P[3:, 3:]
    blk = Pbb + np.diag(q)
    P = np.empty((6, 6))
    P[:3, :3] = blk + Qe
    P[:3, 3:] = P[3:, :3] = P[3:, 3:] = blk
    x = np.empty(6)
    x[:3] = m + b
    x[3:] = b
    return x, 0.5 * (P + P.T)


def predict_pose(a: Anchor, m: np.ndarray, C: np.ndarray, Qe: np.ndarray, keep: float, extra: np.ndarray = ZERO3
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pose part of :func:`transition` (the estimate of every control step): (pose, bias,
    pose covariance) = (m + f b, f b, f^2 P_bb + dC + Q_e)."""
    f, q = bias_noise(a.C, C, a.lam, keep)
    if extra is not ZERO3:  # (q + 0 is q: q is a sum of variances, never -0)
        q = q + extra
    b = a.x[3:] if f == 1.0 else f * a.x[3:]
    Pbb = a.P[3:, 3:]
    cov = (Pbb if f == 1.0 else (f * f) * Pbb) + Qe
    cov = 0.5 * (cov + cov.T)
    cov[0, 0] += q[0]
    cov[1, 1] += q[1]
    cov[2, 2] += q[2]
    return m + b, b, cov


def solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.linalg.solve(A, b)`` for a vector ``b``: the same LAPACK routine and numbers without the
    wrapper's checks (which cost more than a 3x3 solve); a singular ``A`` goes to np.linalg.solve,
    which raises as before."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore", under="ignore"):
        x = _umath_linalg.solve1(A, b, signature="dd->d")
    return x if np.isfinite(x).all() else np.linalg.solve(A, b)


def _pose_residual(a: Anchor, meas: Measurement, keep: float, extra: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The sample's residual from the pose part of anchor ``a``'s prediction (heading wrapped)
    and its covariance ``S`` (the prediction's pose covariance plus R)."""
    pose, _, cov = predict_pose(a, meas.m, meas.C, meas.Qe, keep, extra)
    y = meas.z - pose
    y[2] = wrap1_deg(float(y[2]))
    return y, cov + meas.R


def distance2(a: Anchor, meas: Measurement, keep: float, extra: np.ndarray = ZERO3) -> float:
    """Squared Mahalanobis distance of a sample from the prediction of anchor ``a`` (the gate's and
    the hypothesis tests' measure), from the pose part of the prediction only."""
    y, S = _pose_residual(a, meas, keep, extra)
    return float(y @ solve(S, y))


def distance2_and_nll(a: Anchor, meas: Measurement, keep: float, extra: np.ndarray = ZERO3) -> tuple[float, float]:
    """(:func:`distance2`, -2 log of the sample's likelihood up to a constant: the distance plus
    ``log det S``). Hypotheses with different covariances (a flip renews the model error) are
    compared with the second, not the distance alone."""
    y, S = _pose_residual(a, meas, keep, extra)
    d2 = float(y @ solve(S, y))
    return d2, d2 + float(np.linalg.slogdet(S)[1])


def innovation(x: np.ndarray, P: np.ndarray, meas: Measurement
               ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Heading-unwrapped measurement, its innovation, squared Mahalanobis distance, and the
    innovation covariance ``S = P[:3, :3] + R`` (for :func:`update`)."""
    z = meas.z.copy()
    z[2] = x[2] + wrap1_deg(float(z[2] - x[2]))  # the camera may wrap phi to [-180, 180)
    y = z - x[:3]
    S = P[:3, :3] + meas.R
    d2 = float(y @ solve(S, y))
    return z, y, d2, S


_kf_update = None  #: filterpy.kalman.update once :func:`load` imported it


def load():
    """filterpy's Kalman update, imported on the first call: filterpy.kalman loads scipy.stats (~1.3 s),
    which only a filter needs. An estimator calls this when it is built, so that no control step pays it."""
    global _kf_update
    if _kf_update is None:
        from filterpy.kalman import update as kf_update
        _kf_update = kf_update
    return _kf_update


def update(x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray, S: np.ndarray | None = None
           ) -> tuple[np.ndarray, np.ndarray]:
    """The Kalman update with a camera pose ``z`` (filterpy's ``update``, Joseph form), symmetrised.
    filterpy's own products in its order (the same numbers) without its argument handling, the
    products with ``H = [I, 0]`` on the left (``H x``, ``H P H^T``, ``P H^T``) as the slices they
    are (the same numbers, the sign of an exact zero aside; tests/test_kalman_shortcuts.py);
    ``S = P[:3, :3] + R`` if not given (:func:`innovation` made it); the inverse of S by the LAPACK
    routine behind ``np.linalg.inv`` without its wrapper; a singular S goes to filterpy itself
    (its fallback)."""
    y = z - x[:3]
    if S is None:
        S = P[:3, :3] + R
    with np.errstate(invalid="ignore", divide="ignore", over="ignore", under="ignore"):
        S_inv = _umath_linalg.inv(S, signature="d->d")
    if not np.isfinite(S_inv).all():
        x, P = (_kf_update or load())(x, P, z, R, H)
        return x, 0.5 * (P + P.T)
    K = np.dot(P[:, :3], S_inv)
    x = x + np.dot(K, y)
    I_KH = _I6 - np.dot(K, H)
    P = np.dot(np.dot(I_KH, P), I_KH.T) + np.dot(np.dot(K, R), K.T)
    return x, 0.5 * (P + P.T)


def reacquired(z: np.ndarray, m: np.ndarray, Pb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A restart on a camera pose ``z`` (model pose ``m``): pose z, model error ``z - m``, both with
    covariance ``Pb`` (they are one and the same uncertainty)."""
    return np.concatenate([z, z - m]), np.block([[Pb, Pb], [Pb, Pb]])


def prior(m: np.ndarray, Sb: np.ndarray, Qe: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The a-priori state: pose = model pose, model error 0 with covariance ``Sb``."""
    return np.concatenate([m, ZERO3]), np.block([[Sb + Qe, Sb], [Sb, Sb]])
