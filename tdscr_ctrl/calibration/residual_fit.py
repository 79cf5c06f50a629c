"""Fit the data-driven ``residual_map`` (residual_map.py) to the residual the structure test placed.

The map is fitted to ``measured - predicted`` (camera pose, mm/deg) of the physics on the
given rows (the training blocks, or all usable rows for the written model), by ridge least
squares per channel, the deviations from the fit winsorised at ``WINSOR`` robust sigmas of
themselves and refitted (camera outliers do not bend it). Its uncertainty is the RMS over the fitted rows of the prediction's standard
deviation ``sqrt(diag(A Cov A^T))``, ``Cov = s^2 (A^T A + lam I)^-1`` with ``s`` the robust
residual scale of the fit. Only structure along the encoder readings or the tip pose becomes a
map. Readings do not depend on the physics' parameters, and the pose only through a model that
is already close, so the map and the physics are fitted in turn (the physics on the data with
the map, at the current model's pose, subtracted).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .. import residual_map as rm
from .locate import InputTest
from .structure import WINSOR

RIDGE = 1e-6  #: ridge weight per row, relative to the basis' mean square
MAPPABLE = ("q1_mm", "q2_mm", "x_mm", "y_mm", "phi_deg")


def mappable(test: InputTest | None) -> str | None:
    """Why a located structure cannot become a map (None: it can)."""
    if test is None:
        return "no structure located"
    if test.kind == "time":
        return "a structure in time does not carry over to other runs: no map"
    if any(n not in MAPPABLE for n in test.inputs):
        return (f"the structure lives in {', '.join(test.inputs)}; a map is built only on the encoder readings"
                f" and the tip pose ({', '.join(MAPPABLE)})")
    return None


def map_values(q_enc_mm: np.ndarray, pose: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The map's inputs at every row: encoder readings and (if given) the model's camera pose (n, 3)."""
    q = np.atleast_2d(q_enc_mm)
    out = {f"q{j + 1}_mm": q[:, j] for j in range(q.shape[1])}
    if pose is not None:
        out.update(x_mm=pose[:, 0], y_mm=pose[:, 1], phi_deg=pose[:, 2])
    return out


def channels_of(test: InputTest) -> np.ndarray:
    """Channels (x, y, phi) whose held-out loss the structure test lowered: the map corrects only those."""
    per = test.gain.per_channel
    if not per:
        return np.ones(3, dtype=bool)
    return np.array([per.get(c, 0.0) > 0 for c in ("x", "y", "phi")])


def fit_map(test: InputTest, q_enc_mm: np.ndarray, dirs: np.ndarray, meas_minus_pred: np.ndarray,
            rows: np.ndarray, channels: np.ndarray | None = None, pose: np.ndarray | None = None) -> rm.ResidualMap:
    """A residual map of ``test``'s inputs and kind fitted on ``rows`` (see the module docstring);
    ``channels`` (3 booleans, default :func:`channels_of`) are corrected, the others left at zero;
    ``pose`` (n, 3): the model's camera pose at every row, for a map of the pose."""
    values = map_values(q_enc_mm, pose)
    q = np.atleast_2d(q_enc_mm)
    rng = tuple((float(values[n][rows].min()), float(values[n][rows].max())) for n in test.inputs)
    q_rng = tuple((float(q[rows, j].min()), float(q[rows, j].max())) for j in range(q.shape[1]))
    kind = test.kind if test.kind in rm.KINDS else "smooth"
    degree = 6 if len(test.inputs) == 1 else 4
    m = rm.ResidualMap(tuple(test.inputs), kind, rng, q_rng, float(test.period or 0.0), 2, degree, None)
    sub = {k: v[rows] for k, v in values.items()}
    A = rm.basis(m, sub, dirs[rows])
    r = np.asarray(meas_minus_pred, float)[rows]
    lam = RIDGE * len(A) * max(float(np.mean(A**2)), 1e-300)
    H = A.T @ A + lam * np.eye(A.shape[1])
    coef = np.linalg.solve(H, A.T @ r)
    for _ in range(2):  # winsorise the deviations from the fit (camera outliers), refit
        e = r - A @ coef
        s = np.maximum(1.4826 * np.median(np.abs(e), axis=0), 1e-12)
        coef = np.linalg.solve(H, A.T @ (A @ coef + np.clip(e, -WINSOR * s, WINSOR * s)))
    keep = channels_of(test) if channels is None else np.asarray(channels, bool)
    coef[:, ~keep] = 0.0
    e = r - A @ coef
    s = 1.4826 * np.median(np.abs(e), axis=0) * keep
    Hinv = np.linalg.inv(H)
    lev = np.einsum("ij,jk,ik->i", A, Hinv, A)
    sd = tuple(float(np.sqrt(np.mean(lev)) * sc) for sc in s)
    return rm.ResidualMap(m.inputs, kind, rng, q_rng, m.period, m.harmonics, m.degree, coef, sd)


def map_correction(m: rm.ResidualMap, q_enc_mm: np.ndarray, dirs: np.ndarray, warn: bool = False,
                   pose: np.ndarray | None = None) -> np.ndarray:
    """The map's correction (n, 3) at every row (zero outside its range)."""
    return rm.evaluate(m, map_values(q_enc_mm, pose), dirs, warn)


def tendon_of(test: InputTest | None, n_segments: int) -> int | None:
    """The tendon (0-based) a located structure acts through, when it lives in one tendon's reading
    alone: a drive-side error of that tendon, which the model's own Jacobian carries to the pose."""
    if test is None or test.kind == "time" or len(test.inputs) != 1:
        return None
    name = test.inputs[0]
    if name in ("q1_mm", "q2_mm") and int(name[1]) <= n_segments:
        return int(name[1]) - 1
    return None


def fit_tendon_map(test: InputTest, j: int, q_enc_mm: np.ndarray, dirs: np.ndarray, meas_minus_pred: np.ndarray,
                   J_q: np.ndarray, rows: np.ndarray, sigma: np.ndarray,
                   previous: rm.ResidualMap | None = None) -> rm.ResidualMap:
    """A map of tendon ``j``'s displacement (mm) along its reading: the camera residual ``meas - pred``
    (n, 3) at ``rows`` ~ ``J_q[:, :, j] * basis @ coef`` with ``J_q`` (n, 3, nseg) the model's d pose / d q
    (``Evaluator.pose_q_jacobian``), channels weighted by ``sigma`` (mm, mm, deg). With ``previous``
    (already in the prediction) the step is added to its coefficients (a Gauss-Newton step)."""
    values = map_values(q_enc_mm)
    q = np.atleast_2d(q_enc_mm)
    name = f"q{j + 1}_mm"
    kind = test.kind if test.kind in rm.KINDS else "smooth"
    if previous is not None:
        m = previous
    else:
        rng = ((float(values[name][rows].min()), float(values[name][rows].max())),)
        q_rng = tuple((float(q[rows, k].min()), float(q[rows, k].max())) for k in range(q.shape[1]))
        m = rm.ResidualMap((name,), kind, rng, q_rng, float(test.period or 0.0), 2, 6, None, (0.0,), f"tendon{j + 1}")
    B = rm.basis(m, {k: v[rows] for k, v in values.items()}, dirs[rows])
    sig = np.asarray(sigma, float)[:3]
    A = (J_q[rows][:, :3, j][:, :, None] * B[:, None, :]) / sig[None, :, None]  # (n, 3, k)
    A = A.reshape(-1, B.shape[1])
    r = (np.asarray(meas_minus_pred, float)[rows] / sig[None, :]).ravel()
    ok = np.isfinite(r) & np.all(np.isfinite(A), axis=1)
    A, r = A[ok], r[ok]
    lam = RIDGE * len(A) * max(float(np.mean(A**2)), 1e-300)
    H = A.T @ A + lam * np.eye(A.shape[1])
    step = np.linalg.solve(H, A.T @ r)
    for _ in range(2):  # winsorise the deviations (camera outliers), refit
        e = r - A @ step
        s = max(1.4826 * float(np.median(np.abs(e))), 1e-12)
        step = np.linalg.solve(H, A.T @ (A @ step + np.clip(e, -WINSOR * s, WINSOR * s)))
    e = r - A @ step
    s = 1.4826 * float(np.median(np.abs(e)))
    Hinv = np.linalg.inv(H)
    lev = np.einsum("ij,jk,ik->i", B, Hinv, B)  # variance of the map's value per unit residual variance
    sd = (float(np.sqrt(np.mean(lev)) * s),)
    coef = step[:, None] if previous is None else np.asarray(previous.coef, float) + step[:, None]
    return rm.ResidualMap(m.inputs, m.kind, m.range, m.q_range_mm, m.period, m.harmonics, m.degree, coef, sd,
                          m.acts_on)


def cv_prediction(fit_one, predict_one, blocks: list[np.ndarray], n_rows: int) -> np.ndarray:
    """Each block's rows predicted by a map fitted on the other blocks: ``fit_one(rows) -> map``,
    ``predict_one(map, rows) -> (n, C)``; (n_rows, C), NaN outside the blocks."""
    out = None
    for k, held in enumerate(blocks):
        pred = predict_one(fit_one(np.concatenate([b for i, b in enumerate(blocks) if i != k])), held)
        if out is None:
            out = np.full((n_rows, pred.shape[1]), np.nan)
        out[held] = pred
    return out


def _cv(fit_one, predict_one, meas_minus_pred: np.ndarray, blocks: list[np.ndarray], sigma: np.ndarray) -> float:
    """Leave-one-training-block-out error (winsorised squared, sigma units) of a map fitted by ``fit_one(rows)``."""
    r = np.asarray(meas_minus_pred, float)
    rows = np.concatenate(blocks)
    e = (r[rows] - cv_prediction(fit_one, predict_one, blocks, len(r))[rows]) / np.asarray(sigma, float)[:3]
    e = e[np.all(np.isfinite(e), axis=1)]
    return float(np.sum(np.minimum(e**2, WINSOR**2)))


PERIOD_SCAN = np.linspace(-0.08, 0.08, 81)  #: relative period offsets a tendon map's period is scanned over
FOLD_SCAN = np.linspace(-0.03, 0.03, 13)  #: the same in each fold of the map-keep decision, about the scanned period


def tendon_period(test: InputTest, j: int, q_enc_mm, dirs, meas_minus_pred, J_q, rows, sigma,
                  scan: np.ndarray = PERIOD_SCAN) -> float:
    """The period (near the test's) whose periodic tendon map fits ``rows`` best: through the model's
    Jacobian the map has the physics' shape, so its fit pins the period better than a periodogram of the
    pose channels (whose amplitude varies over the workspace)."""
    sig = np.asarray(sigma, float)[:3]
    best, best_sse = test.period, np.inf
    for p in test.period * (1.0 + scan):
        m = fit_tendon_map(replace(test, period=float(p)), j, q_enc_mm, dirs, meas_minus_pred, J_q, rows, sigma)
        values = {k: v[rows] for k, v in map_values(q_enc_mm).items()}
        pred = J_q[rows][:, :3, j] * rm.evaluate(m, values, dirs[rows], warn=False)[:, :1]
        e = (np.asarray(meas_minus_pred, float)[rows] - pred) / sig
        sse = float(np.nansum(np.minimum(e**2, WINSOR**2)))
        if sse < best_sse:
            best, best_sse = float(p), sse
    return best


def choose_map(loc_tests, best: InputTest, n_segments: int, q_enc_mm: np.ndarray, dirs_enc: np.ndarray,
               dirs: np.ndarray, meas_minus_pred: np.ndarray, J_q: np.ndarray, pose: np.ndarray,
               blocks: list[np.ndarray], sigma: np.ndarray) -> tuple[str, InputTest, dict[str, float]]:
    """Where a map of ``best`` acts and with which kind: ("tendon", test) for a shift of the tendon whose
    reading it lives in (each kind the structure tests tried along it: smooth, periodic with its period,
    hysteretic), or ("camera", best); the one that predicts best leave-one-training-block-out (the
    held-out blocks stay unseen). Returns also every candidate's error."""
    errs: dict[str, float] = {}
    values = map_values(q_enc_mm, pose)
    cam = _cv(lambda rows: fit_map(best, q_enc_mm, dirs, meas_minus_pred, rows, pose=pose),
              lambda m, rows: rm.evaluate(m, {k: v[rows] for k, v in values.items()}, dirs[rows], warn=False),
              meas_minus_pred, blocks, sigma)
    errs[f"camera {best.kind}"] = cam
    choice = ("camera", best, cam)
    j = tendon_of(best, n_segments)
    if j is not None:
        name = f"q{j + 1}_mm"
        for t in loc_tests:
            if t.inputs != (name,) or t.kind not in rm.KINDS or (t.kind == "periodic" and not t.period):
                continue
            if t.kind == "periodic":
                t = replace(t, period=tendon_period(t, j, q_enc_mm, dirs_enc, meas_minus_pred, J_q,
                                                    np.concatenate(blocks), sigma))
            err = _cv(lambda rows, t=t: fit_tendon_map(t, j, q_enc_mm, dirs_enc, meas_minus_pred, J_q, rows, sigma),
                      lambda m, rows: J_q[rows][:, :3, j] * rm.evaluate(m, {k: v[rows] for k, v in values.items()},
                                                                        dirs_enc[rows], warn=False)[:, :1],
                      meas_minus_pred, blocks, sigma)
            errs[f"tendon{j + 1} {t.kind}"] = err
            if err < choice[2]:
                choice = ("tendon", t, err)
    return choice[0], choice[1], errs


def cv_map_correction(m: rm.ResidualMap, test: InputTest, q_enc_mm: np.ndarray, dirs: np.ndarray,
                      meas_minus_pred: np.ndarray, J_q: np.ndarray, pose: np.ndarray, blocks: list[np.ndarray],
                      sigma: np.ndarray) -> np.ndarray:
    """What a map of ``m``'s kind and target adds to the camera pose at each block's rows (n, 3), fitted
    on the other blocks to ``meas_minus_pred`` of the physics without a map (the map-keep decision:
    every block scored, none predicted by a map that saw it). A tendon map goes through ``J_q`` (the
    physics' d pose / d q) and a periodic one has its period chosen again in each fold; a camera map
    corrects the channels ``m`` corrects, on ``pose`` (the physics' camera pose) and ``dirs``. ``test``
    carries the period the training blocks chose (``tendon_period``); each fold rescans +-3 % about it."""
    values = map_values(q_enc_mm, pose)
    n = len(meas_minus_pred)
    if m.tendon is not None:
        j = m.tendon

        def fit_one(rows):
            t = test
            if t.kind == "periodic":
                t = replace(t, period=tendon_period(t, j, q_enc_mm, dirs, meas_minus_pred, J_q, rows, sigma, FOLD_SCAN))
            return fit_tendon_map(t, j, q_enc_mm, dirs, meas_minus_pred, J_q, rows, sigma)

        def predict_one(mk, rows):
            return J_q[rows][:, :3, j] * rm.evaluate(mk, {k: v[rows] for k, v in values.items()}, dirs[rows],
                                                     warn=False)[:, :1]
    else:
        channels = np.any(np.asarray(m.coef) != 0, axis=0)

        def fit_one(rows):
            return fit_map(test, q_enc_mm, dirs, meas_minus_pred, rows, channels, pose)

        def predict_one(mk, rows):
            return rm.evaluate(mk, {k: v[rows] for k, v in values.items()}, dirs[rows], warn=False)
    return cv_prediction(fit_one, predict_one, blocks, n)
