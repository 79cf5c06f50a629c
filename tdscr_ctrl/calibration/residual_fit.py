"""Fit the data-driven ``residual_map`` (residual_map.py) to the residual the structure test placed.

The map is fitted to ``measured - predicted`` (camera pose, mm/deg) of the physics on the
given rows (the training blocks, or all usable rows for the written model), by ridge least
squares per channel, the deviations from the fit winsorised at ``WINSOR`` robust sigmas of
themselves and refitted (camera outliers do not bend it). A camera map's capacity (per channel: the
polynomial degree, the ridge weight, whether it is corrected at all) is chosen by leave-one-training-
block-out prediction (:func:`camera_capacity`). Its uncertainty is the RMS over the fitted rows of the prediction's standard
deviation ``sqrt(diag(A Cov A^T))``, ``Cov = s^2 (A^T A + lam I)^-1`` with ``s`` the robust
residual scale of the fit. Only structure along the encoder readings or the tip pose becomes a
map. Readings do not depend on the physics' parameters, and the pose only through a model that
is already close, so the map and the physics are fitted in turn (the physics on the data with
the map, at the current model's pose, subtracted).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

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


def default_degree(test: InputTest) -> int:
    """The polynomial degree of a camera map of ``test``'s inputs when no capacity was chosen."""
    return 6 if len(test.inputs) == 1 else 4


def fit_map(test: InputTest, q_enc_mm: np.ndarray, dirs: np.ndarray, meas_minus_pred: np.ndarray,
            rows: np.ndarray, channels: np.ndarray | None = None, pose: np.ndarray | None = None,
            degree=None, ridge=None, uncertainty: bool = True) -> rm.ResidualMap:
    """A residual map of ``test``'s inputs and kind fitted on ``rows`` (see the module docstring);
    ``channels`` (3 booleans, default :func:`channels_of`) are corrected, the others left at zero;
    ``pose`` (n, 3): the model's camera pose at every row, for a map of the pose; ``degree`` and
    ``ridge`` (per row, relative to the basis' mean square), each one value or one per channel x, y,
    phi: its capacity (:func:`camera_capacity` chooses them from the data; default
    :func:`default_degree`, ``RIDGE``). Channels of different degrees (a two-input map only) share
    the basis of the highest, a lower one with zeros beyond its degree. ``uncertainty`` False: ``sd``
    left at zero (a map fitted only to predict left-out blocks)."""
    values = map_values(q_enc_mm, pose)
    q = np.atleast_2d(q_enc_mm)
    rng = tuple((float(values[n][rows].min()), float(values[n][rows].max())) for n in test.inputs)
    q_rng = tuple((float(q[rows, j].min()), float(q[rows, j].max())) for j in range(q.shape[1]))
    kind = test.kind if test.kind in rm.KINDS else "smooth"
    keep = channels_of(test) if channels is None else np.asarray(channels, bool)
    degrees = np.broadcast_to(np.asarray(default_degree(test) if degree is None else degree, int), (3,))
    ridges = np.broadcast_to(np.asarray(RIDGE if ridge is None else ridge, float), (3,))
    top = int(degrees[keep].max()) if keep.any() else int(degrees.max())
    m = rm.ResidualMap(tuple(test.inputs), kind, rng, q_rng, float(test.period or 0.0), 2, top, None)
    sub = {k: v[rows] for k, v in values.items()}
    A_all = rm.basis(m, sub, dirs[rows])
    col_deg = rm.column_degrees(m)
    r = np.asarray(meas_minus_pred, float)[rows]
    coef = np.zeros((A_all.shape[1], 3))
    sd = [0.0, 0.0, 0.0]
    for c in np.flatnonzero(keep):
        cols = np.ones(A_all.shape[1], bool) if col_deg is None else col_deg <= degrees[c]
        A = A_all[:, cols]
        H = A.T @ A + ridges[c] * len(A) * max(float(np.mean(A**2)), 1e-300) * np.eye(A.shape[1])
        cc = np.linalg.solve(H, A.T @ r[:, c])
        for _ in range(2):  # winsorise the deviations from the fit (camera outliers), refit
            e = r[:, c] - A @ cc
            s = max(1.4826 * float(np.median(np.abs(e))), 1e-12)
            cc = np.linalg.solve(H, A.T @ (A @ cc + np.clip(e, -WINSOR * s, WINSOR * s)))
        coef[cols, c] = cc
        if not uncertainty:
            continue
        lev = np.einsum("ij,jk,ik->i", A, np.linalg.inv(H), A)
        sd[c] = float(np.sqrt(np.mean(lev)) * 1.4826 * np.median(np.abs(r[:, c] - A @ cc)))
    return rm.ResidualMap(m.inputs, kind, rng, q_rng, m.period, m.harmonics, m.degree, coef, tuple(sd),
                          ridge=tuple(float(v) for v in ridges), channel_degrees=tuple(int(v) for v in degrees))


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


#: capacities a camera map is chosen from (leave-one-training-block-out): polynomial degrees by number
#: of inputs and ridge weights per row. A block of time is a stretch of the excitation's path, so a
#: left-out block lies partly where the other blocks have few rows: a map must predict a little outside
#: what it saw, and there a high degree with almost no ridge shoots off (a cubic image distortion over a
#: 120 x 100 mm workspace: degree 4 at ridge 1e-6 left 1.6x the noise held out, degree 3 at 0.03 1.0x)
CAMERA_DEGREES = {1: (2, 4, 6), 2: (2, 3, 4)}
CAMERA_RIDGES = (1e-6, 1e-3, 1e-2, 3e-2, 1e-1)


@dataclass(frozen=True)
class Capacity:
    """The per-channel degree and ridge and the corrected channels a camera map is fitted with, and why."""

    degree: tuple[int, int, int]  # per channel x, y, phi
    ridge: tuple[float, float, float]  # per channel x, y, phi
    channels: np.ndarray  # (3,) bool: x, y, phi
    cv_error: float  # leave-one-training-block-out error of the chosen map (winsorised, sigma^2 units)
    cv_none: np.ndarray  # (3,) the same per channel without any correction
    cv_map: np.ndarray  # (3,) the same per channel with the chosen capacity


def camera_capacity(test: InputTest, q_enc_mm: np.ndarray, dirs: np.ndarray, meas_minus_pred: np.ndarray,
                    pose: np.ndarray | None, blocks: list[np.ndarray], sigma: np.ndarray,
                    channels: np.ndarray | None = None) -> Capacity:
    """The capacity of a camera map of ``test`` that predicts left-out training blocks best.

    Each channel (fitted independently of the others) is predicted block by block from maps fitted on
    the other ``blocks`` at every degree of ``CAMERA_DEGREES`` (a periodic map: its one basis; a
    one-input map: one degree for all channels, the one its channels predict best with) and ridge of
    ``CAMERA_RIDGES``, and takes the one that predicts it best. A channel is corrected only where its
    map beats no correction by more than the price of a parameter, ``n ln(E0/E) > ln n`` (among
    ``channels``, default :func:`channels_of`). Nothing of the held-out blocks is used."""
    r = np.asarray(meas_minus_pred, float)
    rows = np.concatenate(blocks)
    sig = np.asarray(sigma, float)[:3]
    allowed = channels_of(test) if channels is None else np.asarray(channels, bool)
    ok = np.all(np.isfinite(r[rows]), axis=1)
    n = int(ok.sum())

    def err(pred):  # (n, 3) per row, winsorised, sigma^2 units
        e = ((r[rows] - pred[rows]) / sig)[ok]
        return np.minimum(e**2, WINSOR**2)

    none = err(np.zeros_like(r)).sum(axis=0)
    degrees = (default_degree(test),) if test.kind == "periodic" else CAMERA_DEGREES[min(len(test.inputs), 2)]
    values = map_values(q_enc_mm, pose)
    grid = [(deg, lam) for deg in degrees for lam in CAMERA_RIDGES]
    per_row = np.array([err(np.nan_to_num(cv_prediction(
        lambda fit_rows, deg=deg, lam=lam: fit_map(test, q_enc_mm, dirs, r, fit_rows, np.ones(3, bool), pose, deg, lam,
                                                   False),
        lambda m, pr: rm.evaluate(m, {k: v[pr] for k, v in values.items()}, dirs[pr], warn=False),
        blocks, len(r)))) for deg, lam in grid])  # (n_grid, n, 3)
    per = per_row.sum(axis=1)  # (n_grid, 3)
    if len(test.inputs) == 2:  # each channel its own degree and ridge
        pick = np.argmin(per, axis=0)
    else:  # one degree for all channels (the basis has no nested degrees), each channel its ridge
        of = {d: [i for i, g in enumerate(grid) if g[0] == d] for d in degrees}
        d_best = min(degrees, key=lambda d: float(np.sum(np.minimum(per[of[d]].min(axis=0), none))))
        pick = np.array([of[d_best][int(np.argmin(per[of[d_best], c]))] for c in range(3)])
    e = per[pick, np.arange(3)]
    with np.errstate(divide="ignore"):
        use = allowed & (n * np.log(none / np.maximum(e, 1e-300)) > np.log(max(n, 2)))
    return Capacity(tuple(int(grid[i][0]) for i in pick), tuple(float(grid[i][1]) for i in pick), use,
                    float(np.sum(np.where(use, e, none))), none, e)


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
    cam = camera_capacity(best, q_enc_mm, dirs, meas_minus_pred, pose, blocks, sigma).cv_error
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
            return fit_map(test, q_enc_mm, dirs, meas_minus_pred, rows, channels, pose, m.channel_degrees or m.degree,
                           m.ridge or None)

        def predict_one(mk, rows):
            return rm.evaluate(mk, {k: v[rows] for k, v in values.items()}, dirs[rows], warn=False)
    return cv_prediction(fit_one, predict_one, blocks, n)
