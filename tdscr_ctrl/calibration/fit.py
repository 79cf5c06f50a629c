"""Robust least squares of chosen parameters on chosen rows, with uncertainties.

Residuals are ``(predicted - measured) / sigma`` per channel (x, y in mm and phi in deg
share ``Noise.pos_mm`` / ``Noise.ang_deg``; tensions ``Noise.T_N`` when the data has
them), so one loss scale serves all channels. The loss is robust (``soft_l1`` by default,
quadratic up to ``f_scale`` sigmas, linear beyond): a few % of wild camera points pull
the fit by little. Parameters are optimised in units of their typical size
(``candidates.FIT_SCALES``) inside their physical bounds, with
``scipy.optimize.least_squares`` (trust-region reflective) and the evaluator's Jacobian.

Rows on two friction branches: where a drive reverses by about the width of its play, whether
the tendon moved back (and its Coulomb friction flipped, CONVENTIONS rule 8) rests on the
play's last micrometres, and the predicted tensions and pose of that row jump between the two
branches as the fitted play crosses the reversal: a step in the loss on which a fit stops on
the side it started. A row whose direction changes when the play moves by
``FitSettings.play_band_mm`` is scored on both branches and the closer one is taken
(``Evaluator.other_branch``): the loss is continuous across the reversal, and elsewhere it is
the model's.

Uncertainties: ``cov = s^2 (J^T J)^-1`` with the loss-weighted Jacobian at the solution and
``s^2`` the robust residual variance; the same matrix gives correlations and the
condition number that say what the data cannot separate.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from scipy.optimize import least_squares

from ..errors import SolverError
from .evaluate import Evaluator

Loss = Literal["soft_l1", "huber", "linear"]
T_FLOOR_N = 1e-3  #: tension sigma never below 1 mN (a tension sensor's resolution, not a perfect one)
_BAD_RESIDUAL = 1e3  # stands in for a non-finite prediction (the step is then rejected)
#: least first-order loss decrease (sigma^2 units per typical size) into the interior from a bound a fit
#: stopped on, for a second start inside (stuck_on_bound); below it no held-out test could tell the gain
BOUND_RESTART_GAIN = 1.0
RESTART_STEP = 1.0  #: how far inside the bound (typical sizes) the second fit starts
#: a row whose friction direction changes when the play moves by this (mm) is scored on both branches:
#: 10 encoder counts of 1 um, above the micrometres by which a fitted play is off while a fit converges
PLAY_BAND_MM = 0.01


@dataclass(frozen=True)
class Noise:
    """Residual scales (1 sigma): camera position (mm), heading (deg), tension (N)."""

    pos_mm: float
    ang_deg: float
    T_N: float | None = None

    def vector(self, with_tension: bool, nseg: int) -> np.ndarray:
        v = [self.pos_mm, self.pos_mm, self.ang_deg]
        if with_tension:
            v += [self.T_N] * nseg
        return np.asarray(v, dtype=float)


@dataclass(frozen=True)
class FitSettings:
    loss: Loss = "soft_l1"
    f_scale: float = 2.0  #: residual size (in sigmas) where the robust loss turns linear
    max_nfev: int = 30
    xtol: float = 1e-4  #: in typical sizes of the parameters: far below what matters
    ftol: float = 1e-6
    use_tension: bool = True  #: fit tension readings too when the data has them
    play_band_mm: float = PLAY_BAND_MM  #: rows this close to their play's edge: both friction branches (0: off)


@dataclass(frozen=True)
class FitResult:
    """A fitted point of the parameter table. ``sd``/``corr`` refer to the ``free`` parameters."""

    values: dict[str, float]
    free: tuple[str, ...]
    sd: dict[str, float]
    corr: np.ndarray
    condition: float  #: condition number of J^T J in typical-size units
    cost: float  #: robust loss on the fitted rows (sigma^2 units)
    n_residuals: int
    nfev: int
    status: int
    message: str
    seconds: float
    noise: Noise
    sd_conditioning: dict[str, float] = field(default_factory=dict)  #: sd at unit residual variance
    extra: dict = field(default_factory=dict)

    def strongly_correlated(self, limit: float = 0.95) -> list[tuple[str, str, float]]:
        out = []
        for i in range(len(self.free)):
            for j in range(i + 1, len(self.free)):
                r = float(self.corr[i, j])
                if np.isfinite(r) and abs(r) >= limit:
                    out.append((self.free[i], self.free[j], r))
        return out


def robust_loss(z: np.ndarray, f_scale: float, loss: Loss = "soft_l1") -> np.ndarray:
    """The loss of each scaled residual (sigma^2 units): ~z^2 for |z| << f_scale."""
    z2 = np.asarray(z, dtype=float) ** 2
    if loss == "linear":
        return z2
    s = z2 / f_scale**2
    if loss == "soft_l1":
        return f_scale**2 * 2.0 * (np.sqrt(1.0 + s) - 1.0)
    a = np.abs(z) / f_scale  # huber
    return f_scale**2 * np.where(a <= 1.0, a * a, 2.0 * a - 1.0)


def uses_tension(ev: Evaluator, settings: FitSettings) -> bool:
    return settings.use_tension and ev.T_measured is not None


def _scaled(ev: Evaluator, pr, rows, sig: np.ndarray, with_T: bool):
    r = pr.pose - ev.measured[rows]
    J = pr.J_pose
    if with_T:
        r = np.concatenate([r, pr.T_N - ev.T_measured[rows]], axis=1)
        if J is not None:
            J = np.concatenate([J, pr.J_T], axis=1)
    z = r / sig
    if J is not None:
        J = J / sig[None, :, None]
    return z, J


def residuals(ev: Evaluator, values, rows, noise: Noise, settings: FitSettings, jac_names=()):
    """Scaled residuals (n, C) at ``rows`` and, for ``jac_names``, their Jacobian (n, C, k); a row at
    its play's edge (``settings.play_band_mm``) on the friction branch that fits it better."""
    rows = np.asarray(rows)
    with_T = uses_tension(ev, settings)
    sig = noise.vector(with_T, ev.nseg)
    z, J = _scaled(ev, ev.predict(values, rows, jac_names), rows, sig, with_T)
    alt = ev.other_branch(values, settings.play_band_mm) if settings.play_band_mm > 0 else None
    if alt is not None:
        dirs = ev.tendon_mm(values, with_dirs=True)[1]
        two = np.flatnonzero(np.any(alt[rows] != dirs[rows], axis=1))
        if two.size:
            r2 = rows[two]
            z2, J2 = _scaled(ev, ev.predict(values, r2, jac_names, friction=alt[r2]), r2, sig, with_T)
            better = (robust_loss(z2, settings.f_scale, settings.loss).sum(axis=1)
                      < robust_loss(z[two], settings.f_scale, settings.loss).sum(axis=1))
            z[two[better]] = z2[better]
            if J is not None:
                J[two[better]] = J2[better]
    return z, J


def fit(
    ev: Evaluator,
    values0: dict[str, float],
    free: tuple[str, ...],
    rows: np.ndarray,
    noise: Noise,
    settings: FitSettings = FitSettings(),
    restart: bool = True,
) -> FitResult:
    """Fit the ``free`` parameters of ``values0`` to the measurements at ``rows``.

    A fit that stops on a bound although the cost falls into the interior (:func:`stuck_on_bound`)
    is fitted once more from ``RESTART_STEP`` typical sizes inside that bound, as a fresh start
    (``restart``: whether it may); the lower cost is kept."""
    t0 = time.perf_counter()
    rows = np.asarray(rows)
    free = tuple(free)
    specs = [ev.table[n] for n in free]
    typ = np.array([s.typical for s in specs])
    lo = np.array([s.lower for s in specs])
    hi = np.array([s.upper for s in specs])
    x0 = np.clip(np.array([values0[n] for n in free]), lo, hi)

    def values_of(u):
        v = dict(values0)
        for n, x in zip(free, x0 + u * typ):
            v[n] = float(x)
        return v

    def fun(u):
        z, _ = residuals(ev, values_of(u), rows, noise, settings)
        z = z.ravel()
        return np.where(np.isfinite(z), z, _BAD_RESIDUAL)

    def jac(u):
        _, J = residuals(ev, values_of(u), rows, noise, settings, free)
        J = J.reshape(-1, len(free)) * typ[None, :]
        return np.where(np.isfinite(J), J, 0.0)

    if not free:
        z = fun(np.zeros(0))
        cost = float(np.sum(robust_loss(z, settings.f_scale, settings.loss)))
        return FitResult(dict(values0), (), {}, np.zeros((0, 0)), 1.0, cost, z.size, 1, 0, "nothing to fit",
                         time.perf_counter() - t0, noise)
    lb, ub = (lo - x0) / typ, (hi - x0) / typ

    def solve(u0):
        try:
            return least_squares(
                fun, u0, jac=jac, bounds=(lb, ub), method="trf", loss=settings.loss,
                f_scale=settings.f_scale, max_nfev=settings.max_nfev, xtol=settings.xtol, ftol=settings.ftol,
                x_scale=1.0,
            )
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise SolverError(f"least squares of {', '.join(free)} failed: {exc}", problem=free, answer=None) from exc

    res = solve(np.zeros(len(free)))
    inward = stuck_on_bound(res.x, 2.0 * res.grad, lb, ub) if restart else np.zeros(len(free), bool)
    if inward.any():  # stopped on a bound the cost falls away from: a second fit from inside it
        u1 = res.x.copy()
        u1[inward] = np.where(res.x[inward] <= lb[inward], np.minimum(lb[inward] + RESTART_STEP, ub[inward]),
                              np.maximum(ub[inward] - RESTART_STEP, lb[inward]))
        again = fit(ev, values_of(u1), free, rows, noise, settings, restart=False)
        if again.cost < float(np.sum(robust_loss(res.fun, settings.f_scale, settings.loss))):
            return replace(again, nfev=again.nfev + int(res.nfev), seconds=time.perf_counter() - t0,
                           extra={**again.extra, "restarted_from_bound": [n for n, i in zip(free, inward) if i]})
    values = values_of(res.x)
    z = res.fun
    cost = float(np.sum(robust_loss(z, settings.f_scale, settings.loss)))
    m, k = z.size, len(free)
    s2 = cost / max(m - k, 1)
    Jw = res.jac  # loss-weighted: J^T J is the Gauss-Newton Hessian of the robust cost
    H = Jw.T @ Jw
    ev_ = np.linalg.eigvalsh(H) if k else np.ones(1)
    condition = float(ev_.max() / max(ev_.min(), 1e-300))
    cov_u = s2 * np.linalg.pinv(H, rcond=1e-12)
    sd_u = np.sqrt(np.clip(np.diag(cov_u), 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov_u / np.outer(sd_u, sd_u)
    sd = {n: float(s * t) for n, s, t in zip(free, sd_u, typ)}
    sd1 = np.sqrt(np.clip(np.diag(cov_u), 0.0, None) / max(s2, 1e-300))
    sd_cond = {n: float(s * t) for n, s, t in zip(free, sd1, typ)}
    return FitResult(values, free, sd, corr, condition, cost, m, int(res.nfev), int(res.status), str(res.message),
                     time.perf_counter() - t0, noise, sd_cond)


def stuck_on_bound(u: np.ndarray, grad: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                   min_gain: float = BOUND_RESTART_GAIN) -> np.ndarray:
    """Parameters (in typical sizes) that a fit left on a bound although the cost falls into the interior
    by more than ``min_gain`` (sigma^2 units) per typical size at first order: not a minimum there.

    A trust-region-reflective step from a point on a bound is cut at the bound when the Gauss-Newton
    step of the coupled parameters points out of it; the cut step is ~0, which the ``ftol``/``xtol``
    tests then take for convergence (a compliance starting at its neutral 0 = its lower bound, whose
    mu and EI move with it, stopped at 0 after 2 evaluations with the training loss lower at 0.1)."""
    u, g = np.asarray(u, float), np.asarray(grad, float)
    at_lo = u <= lb + 1e-6  # (least_squares starts 1e-10 inside a bound)
    at_hi = u >= ub - 1e-6
    return (at_lo & (g < -min_gain)) | (at_hi & (g > min_gain))


def estimate_noise(z_pos_mm: np.ndarray, z_ang_deg: np.ndarray, z_T_N: np.ndarray | None = None) -> Noise:
    """Robust 1-sigma of raw residuals (median absolute deviation about 0, x and y pooled)."""

    def mad(a):
        a = np.asarray(a, dtype=float).ravel()
        a = a[np.isfinite(a)]
        return float(1.4826 * np.median(np.abs(a))) if a.size else 1.0

    floor = 1e-4  # 0.1 um, 1e-4 deg: below any camera; keeps noise-free data finite
    T = None if z_T_N is None else max(mad(z_T_N), T_FLOOR_N)
    return Noise(max(mad(z_pos_mm), floor), max(mad(z_ang_deg), floor), T)
