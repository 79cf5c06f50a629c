"""Where does the residual live? Tests of the residual against every input the data has.

After the effect search, the residual of the calibrated model is tested against each input:
each tendon's encoder reading ``q1_mm``, ``q2_mm`` (and its motion direction), ``rot_deg``,
``ins_mm`` when they move, time ``t_s``, the tensions ``T1_N``, ``T2_N`` (measured, else the
model's), the tip pose ``x_mm``, ``y_mm``, ``phi_deg`` (measured) and the pairs ``(q1, q2)``,
``(x, y)``.
Every time block is predicted from all the other blocks in turn (K-fold over the blocks of
time, as ``hysteresis_shape.py`` does), so every usable row is scored once, and the
predictions are scored as paired held-out loss gains (``structure.held_out_gain``); whatever a
test chooses from the data (a period) it chooses again in every fold from that fold's
training rows only. (With only the search's three held-out blocks, a real structure in
120-180 poses often stayed below ``t_min``: the t statistic of a real structure grows with the
square root of the rows scored.) The residuals are those of the physics fitted on the
search's training blocks; its few parameters barely shrink the training rows' residuals:

- **smooth**: each row's residual predicted by its ``K_NEIGHBOURS`` nearest rows of the other
  blocks in that input (inputs scaled to their range);
- **periodic**: the generalised Lomb-Scargle periodogram (:func:`periodogram`) of the training
  residual against that input picks a period (its peak refined on a fine grid); the residual map's periodic basis (a sine and
  cosine of it and of its second harmonic, each times [1, q1, q2]), fitted on the training
  rows, predicts the held-out rows;
- **hysteretic** (a tendon's reading): the smooth prediction from neighbours that moved in the
  same direction against the one from any neighbour; the gain of the first over the second;
- **time**: the smooth test along ``t_s``;
- **pairs** ``(q1, q2)``, ``(x, y)``: smooth, by the residual map's two-input basis (products of
  Legendre polynomials up to degree ``PAIR_DEGREE``, ridge ``PAIR_RIDGE``) fitted on the other
  blocks (in two dimensions a row's nearest neighbours are too far apart to predict it).

A test counts (``significant``) when its paired t statistic reaches ``t_min``, its gain is at
least ``min_relative`` of the held-out loss, and the structure it explains is not small
against the noise floor: ``size_mm`` (the held-out RMS of the position residual it explains,
from the explained variance, so the noise of the prediction does not inflate it) at least
``MIN_SIZE_OF_NOISE`` times the 2-D noise RMS. The best significant test says where the
residual lives: its inputs, its kind (periodic or hysteretic where that test explains nearly
as much as the smooth one along the same input) and its size.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import residual_map as rm
from .fit import Loss
from .structure import CHANNELS, WINSOR, Gain, held_out_gain

K_NEIGHBOURS = 5
MIN_SIZE_OF_NOISE = 0.5  #: least size of a reported structure, in 2-D camera noise RMS (sqrt(2) sigma)
SPECIFIC_SHARE = 0.7  #: a periodic/hysteretic test explaining this share of the smooth one names the kind
PERIOD_MIN_SPACINGS = 6.0  #: shortest period tried, in median spacings of the training rows along the input
PERIOD_MAX_RANGE = 0.35  #: longest period tried, as a share of the input's range (longer is "smooth")
N_FREQ = 400
REFINE_SHARE, REFINE_STEPS = 0.05, 51  #: the periodogram's peak refined on a fine grid within +-5 %
PAIR_DEGREE = 4  #: degree of the smooth basis a pair of inputs is tested with
PAIR_RIDGE = 0.03  #: its ridge weight per row (basis columns in [-1, 1]): a workspace is no box, a fold's
#                     rows may lie where the other blocks have none, and an unpenalised polynomial shoots off there
PARSIMONY_SHARE = 0.8  #: a single input explaining this share of a pair's gain is named instead of the pair


@dataclass(frozen=True)
class InputTest:
    """One test of the residual against ``inputs``: its kind, held-out gain and what it explains."""

    inputs: tuple[str, ...]
    kind: str  # "smooth" | "periodic" | "hysteretic" | "time"
    gain: Gain
    size_mm: float  # held-out RMS of the 2-D position residual the test explains
    size_deg: float  # same, heading
    significant: bool
    period: float | None = None  # in the input's unit (periodic)

    def as_dict(self) -> dict:
        d = {"inputs": list(self.inputs), "kind": self.kind, "gain": self.gain.gain, "share": self.gain.relative,
             "t_stat": self.gain.t_stat, "size_mm": self.size_mm, "size_deg": self.size_deg,
             "significant": self.significant}
        if self.period is not None:
            d["period"] = self.period
        return d


@dataclass(frozen=True)
class Location:
    """Every test, and the best significant one (None: the residual has no structure we can place)."""

    tests: tuple[InputTest, ...]
    best: InputTest | None
    min_size_mm: float
    extras: dict = field(default_factory=dict)

    def unexplained_entry(self) -> dict:
        """The fields of report.json's ``unexplained`` entry that say where the residual lives."""
        b = self.best
        d = {"inputs": list(b.inputs), "kind": b.kind, "size_mm": b.size_mm, "size_deg": b.size_deg}
        if b.period is not None:
            d["period"] = b.period
            unit = b.inputs[0].rsplit("_", 1)[-1]
            d[f"period_{unit}"] = b.period
        d["evidence"] = {
            "test": b.as_dict(),
            "min_size_mm": self.min_size_mm,
            "tests": [t.as_dict() for t in sorted(self.tests, key=lambda t: -t.gain.gain)[:8]],
        }
        return d


def _scaled(u: np.ndarray, ref: np.ndarray) -> np.ndarray:
    lo, hi = np.min(ref, axis=0), np.max(ref, axis=0)
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    return (u - lo) / span


def knn_predict(u_tr: np.ndarray, z_tr: np.ndarray, u_h: np.ndarray, k: int = K_NEIGHBOURS,
                group_tr: np.ndarray | None = None, group_h: np.ndarray | None = None) -> np.ndarray:
    """Mean residual of the k nearest training rows (inputs (n, d), scaled to the training range);
    with groups, only training rows of the held-out row's own group count."""
    a = _scaled(np.atleast_2d(u_tr.T).T, np.atleast_2d(u_tr.T).T)
    b = _scaled(np.atleast_2d(u_h.T).T, np.atleast_2d(u_tr.T).T)
    d2 = ((b[:, None, :] - a[None, :, :]) ** 2).sum(axis=2)
    if group_tr is not None:
        d2 = np.where(group_h[:, None] == group_tr[None, :], d2, np.inf)
    k = min(k, a.shape[0])
    idx = np.argpartition(d2, k - 1, axis=1)[:, :k]
    ok = np.isfinite(np.take_along_axis(d2, idx, axis=1))
    w = ok / np.maximum(ok.sum(axis=1, keepdims=True), 1)
    return np.einsum("nk,nkc->nc", w, z_tr[idx])


def periodogram(u: np.ndarray, z: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Generalised Lomb-Scargle periodogram (a floating mean; Zechmeister & Kuerster 2009) of the
    residual channels ``z`` (n, C) against ``u`` (n,) at angular frequencies ``w`` (F,): per frequency,
    the share of each channel's variance a least-squares sine and cosine explain, summed over the
    channels (a constant channel adds nothing)."""
    a = w[:, None] * u[None, :]
    c, s = np.cos(a), np.sin(a)
    c -= c.mean(axis=1, keepdims=True)
    s -= s.mean(axis=1, keepdims=True)
    y = z - z.mean(axis=0)
    yy = np.einsum("nc,nc->c", y, y)
    live = yy > 0
    if not np.any(live):
        return np.zeros(w.size)
    y = y[:, live] / np.sqrt(yy[live])
    cc, ss, cs = np.einsum("fn,fn->f", c, c), np.einsum("fn,fn->f", s, s), np.einsum("fn,fn->f", c, s)
    yc, ys = c @ y, s @ y  # (F, C)
    det = np.maximum(cc * ss - cs * cs, 1e-300)
    return ((ss[:, None] * yc**2 - 2 * cs[:, None] * yc * ys + cc[:, None] * ys**2) / det[:, None]).sum(axis=1)


def period_grid(u: np.ndarray) -> np.ndarray | None:
    """Angular frequencies (rad per input unit) of the periods an input can resolve: from
    ``PERIOD_MIN_SPACINGS`` spacings of its distinct values to ``PERIOD_MAX_RANGE`` of its range
    (None: none)."""
    uu = np.unique(u)  # rows may repeat a reading (a pose visited again): spacing of distinct values
    span = float(uu[-1] - uu[0]) if uu.size else 0.0
    spacing = span / (uu.size - 1) if uu.size > 2 else 0.0
    p_min, p_max = max(PERIOD_MIN_SPACINGS * spacing, 1e-12), PERIOD_MAX_RANGE * span
    if not span > 0 or p_min >= p_max:
        return None
    return 2 * np.pi / np.geomspace(p_max, p_min, N_FREQ)


def fold_periodogram(u: np.ndarray, z: np.ndarray, label: np.ndarray, n_blocks: int, w: np.ndarray) -> np.ndarray:
    """:func:`periodogram` of every fold at once: row k (< ``n_blocks``) leaves out the rows of block k
    (``label``: each row's block), the last row takes them all -> (n_blocks + 1, F). The sines and
    cosines are computed once; each fold's sums are the total less its block's."""
    order = np.argsort(label, kind="stable")
    u, z, label = u[order], z[order], label[order]
    starts = np.searchsorted(label, np.arange(n_blocks))
    a = w[:, None] * u[None, :]
    c, s = np.cos(a), np.sin(a)

    def folds(M):  # (..., n) -> (..., nb + 1): sums over each fold's rows
        B = np.add.reduceat(M, starts, axis=-1)
        T = B.sum(axis=-1, keepdims=True)
        return np.concatenate([T - B, T], axis=-1)

    n = folds(np.ones(u.size))
    sc, ss_ = folds(c), folds(s)
    cc = folds(c * c) - sc**2 / n
    ss = folds(s * s) - ss_**2 / n
    cs = folds(c * s) - sc * ss_ / n
    det = np.maximum(cc * ss - cs * cs, 1e-300)
    power = np.zeros((w.size, n_blocks + 1))
    for ch in range(z.shape[1]):
        y = z[:, ch]
        sy = folds(y)
        yy = folds(y * y) - sy**2 / n
        yc = folds(c * y) - sy * sc / n
        ys = folds(s * y) - sy * ss_ / n
        e = (ss * yc**2 - 2 * cs * yc * ys + cc * ys**2) / det
        power += np.where(yy > 1e-12 * max(float(np.max(yy)), 1e-300), e / np.maximum(yy, 1e-300), 0.0)
    return power.T


def best_period(u: np.ndarray, z: np.ndarray) -> tuple[float | None, float]:
    """Period (input units) of the strongest periodogram peak of the residual channels, and its
    power (explained variance shares, summed over channels); None when the input cannot resolve a period."""
    w = period_grid(u)
    if w is None:
        return None, 0.0
    power = periodogram(u, z, w)
    i = int(np.argmax(power))
    return float(2 * np.pi / w[i]), float(power[i])


def periodic_basis(name: str, period: float, inputs: dict[str, np.ndarray], rows: np.ndarray,
                   ref: np.ndarray) -> np.ndarray:
    """A constant and the residual map's periodic basis along ``name`` (its sines and cosines times
    [1, q1, q2]: a periodic drive error moves the pose by a pose-dependent amount) at ``rows``;
    readings scaled over the ``ref`` rows."""
    qn = [n for n in ("q1_mm", "q2_mm") if n in inputs]
    m = rm.ResidualMap((name,), "periodic", ((float(np.min(inputs[name][ref])), float(np.max(inputs[name][ref]))),),
                       tuple((float(np.min(inputs[n][ref])), float(np.max(inputs[n][ref]))) for n in qn), period, 2)
    A = rm.basis(m, {k: v[rows] for k, v in inputs.items()}, np.ones((rows.size, len(qn))))
    return np.column_stack([np.ones(rows.size), A])


def pair_basis(names: tuple[str, str], inputs: dict[str, np.ndarray], rows: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """A constant and the residual map's two-input smooth basis (products of Legendre polynomials up
    to degree ``PAIR_DEGREE``) at ``rows``, the inputs scaled over the ``ref`` rows."""
    rng = tuple((float(np.min(inputs[n][ref])), float(np.max(inputs[n][ref]))) for n in names)
    m = rm.ResidualMap(tuple(names), "smooth", rng, (), 0.0, 2, PAIR_DEGREE)
    A = rm.basis(m, {n: inputs[n][rows] for n in names}, np.zeros((rows.size, 0)))
    return np.column_stack([np.ones(rows.size), A])


def refine_period(name: str, period: float, inputs: dict[str, np.ndarray], train: np.ndarray, z_tr: np.ndarray) -> float:
    """The periodogram's peak on a fine grid within +- REFINE_SHARE of the coarse one (the peak of a short
    record is broad, and a small period error adds up over the range)."""
    u = inputs[name][train]
    p_max = PERIOD_MAX_RANGE * float(np.ptp(u))
    grid = np.unique(np.minimum(period * (1.0 + np.linspace(-REFINE_SHARE, REFINE_SHARE, REFINE_STEPS)), p_max))
    power = periodogram(u, z_tr, 2 * np.pi / grid)
    return float(grid[int(np.argmax(power))])


def _lsq_predict(A_tr, z_tr, A_h, ridge: float = 0.0):
    """Least squares of ``z_tr`` on the columns of ``A_tr`` (the first a constant), predicted at ``A_h``;
    ``ridge``: weight per row of a penalty on every coefficient but the constant's."""
    if ridge <= 0:
        beta, *_ = np.linalg.lstsq(A_tr, z_tr, rcond=None)
        return A_h @ beta
    D = np.diag(np.r_[0.0, np.ones(A_tr.shape[1] - 1)]) * ridge * A_tr.shape[0]
    return A_h @ np.linalg.solve(A_tr.T @ A_tr + D, A_tr.T @ z_tr)


def _explained(z_h: np.ndarray, pred: np.ndarray, sigma: np.ndarray) -> tuple[float, float]:
    """Held-out RMS the prediction explains: sqrt(max(0, mean z^2 - mean (z - pred)^2)) per channel, in units."""
    e = np.clip(np.mean(z_h**2, axis=0) - np.mean((z_h - pred) ** 2, axis=0), 0.0, None) * sigma**2
    return float(np.sqrt(e[0] + e[1])), float(np.sqrt(e[2]))


def cv_predict(blocks: list[np.ndarray], predict) -> np.ndarray:
    """Every block predicted from all the others: ``predict(train_rows, held_rows) -> (n_held, C)``
    for each block in turn; returns the predictions of the concatenated blocks' rows, in that order."""
    out = []
    for k, held in enumerate(blocks):
        train = np.concatenate([b for i, b in enumerate(blocks) if i != k])
        out.append(predict(train, held))
    return np.concatenate(out, axis=0)


def locate(
    inputs: dict[str, np.ndarray], directions: dict[str, np.ndarray], z: np.ndarray, blocks: list[np.ndarray],
    sigma: np.ndarray, noise_pos_mm: float, f_scale: float, loss: Loss, t_min: float = 3.0,
    min_relative: float = 0.03, scored: np.ndarray | None = None,
) -> Location:
    """Run every test (see the module docstring) on scaled camera residuals ``z`` (N, >=3) of the data rows.

    ``blocks``: the data rows of each time block (every block is predicted from the others and
    scored); ``scored`` (N,) bool: rows whose prediction counts (default: all; the caller leaves out
    wild camera points, which enter the fits only clipped at ``WINSOR``); ``inputs``: name -> value
    per data row (continuous); ``directions``: reading name -> its motion direction per row (+1/-1);
    ``sigma``: the residual scales (mm, mm, deg).
    """
    blocks = [np.asarray(b, int) for b in blocks if np.asarray(b).size]
    zc = np.clip(np.asarray(z, float)[:, :3], -WINSOR, WINSOR)
    rows = np.concatenate(blocks)
    ok = np.ones(rows.size, bool) if scored is None else np.asarray(scored, bool)[rows]
    zh = np.asarray(z, float)[rows, :3][ok]
    sig = np.asarray(sigma, float)[:3]
    min_size = MIN_SIZE_OF_NOISE * np.sqrt(2.0) * noise_pos_mm
    tests: list[InputTest] = []

    def score(names, kind, pred, period=None, base=None):
        pred = pred[ok]
        g = held_out_gain(zh if base is None else zh - base[ok], zh - pred, f_scale, loss, CHANNELS[:3], t_min,
                          min_relative)
        size_mm, size_deg = _explained(zh, pred, sig)
        sig_ok = bool(g.significant and (size_mm >= min_size or size_deg >= MIN_SIZE_OF_NOISE * sig[2]))
        tests.append(InputTest(tuple(names), kind, g, size_mm, size_deg, sig_ok, period))
        return tests[-1]

    def knn(U, group=None):
        return cv_predict(blocks, lambda tr, h: knn_predict(U[tr], zc[tr], U[h], group_tr=None if group is None
                                                            else group[tr], group_h=None if group is None else group[h]))

    label = np.concatenate([np.full(b.size, i) for i, b in enumerate(blocks)])
    position = {int(r): i for i, r in enumerate(rows)}

    def periodic(name):
        """The periodic test along ``name``: each fold's period from its own training rows (coarse
        grid of every fold at once, then refined), its fit predicting the left-out block."""
        w = period_grid(inputs[name][rows])
        if w is None:
            return None, None
        peaks = 2 * np.pi / w[np.argmax(fold_periodogram(inputs[name][rows], zc[rows], label, len(blocks), w), axis=1)]

        def fold(tr, h):
            k = label[position[int(h[0])]]
            period = refine_period(name, float(peaks[k]), inputs, tr, zc[tr])
            return _lsq_predict(periodic_basis(name, period, inputs, tr, tr), zc[tr],
                                periodic_basis(name, period, inputs, h, tr))

        return cv_predict(blocks, fold), refine_period(name, float(peaks[-1]), inputs, rows, zc[rows])

    for name, u in inputs.items():
        if not np.all(np.isfinite(u[rows])) or np.ptp(u[rows]) <= 0:
            continue
        smooth = knn(u)
        score((name,), "time" if name == "t_s" else "smooth", smooth)
        if name == "t_s":
            continue
        pred, period = periodic(name)  # the period reported: from every row
        if pred is not None:
            score((name,), "periodic", pred, period)
        d = directions.get(name)
        if d is not None and len(np.unique(d[rows])) > 1:
            score((name,), "hysteretic", knn(u, d), base=smooth)  # gain over the direction-blind smooth fit
    for pair in (("q1_mm", "q2_mm"), ("x_mm", "y_mm")):
        if all(n in inputs for n in pair):  # in two dimensions neighbours are far apart: a smooth basis
            score(pair, "smooth", cv_predict(blocks, lambda tr, h, pair=pair: _lsq_predict(
                pair_basis(pair, inputs, tr, tr), zc[tr], pair_basis(pair, inputs, h, tr), PAIR_RIDGE)))

    best = _best(tests)
    return Location(tuple(tests), best, float(min_size))


def _best(tests: list[InputTest]) -> InputTest | None:
    sig = [t for t in tests if t.significant and t.kind in ("smooth", "time")]
    specific = [t for t in tests if t.significant and t.kind in ("periodic", "hysteretic")]
    if not sig and not specific:
        return None
    if not sig:
        return max(specific, key=lambda t: t.gain.gain)
    top = max(sig, key=lambda t: t.gain.gain)
    singles = [t for t in sig if len(t.inputs) == 1]
    if len(top.inputs) > 1 and singles:  # one input that explains nearly as much as a pair is the simpler account
        one = max(singles, key=lambda t: t.gain.gain)
        if one.gain.gain >= PARSIMONY_SHARE * top.gain.gain:
            top = one
    # a periodic fit along the same input that explains nearly as much names the kind
    per = [t for t in specific if t.inputs == top.inputs and t.kind == "periodic"
           and t.gain.gain >= SPECIFIC_SHARE * top.gain.gain]
    if per:
        return per[0]
    # a direction split that adds significantly to the smooth fit along the same input
    hyst = [t for t in specific if t.inputs == top.inputs and t.kind == "hysteretic"]
    if hyst:
        h = hyst[0]
        return InputTest(h.inputs, "hysteretic", top.gain, top.size_mm, top.size_deg, True, None)
    # a single-input structure that a periodic fit along another input explains better
    per_any = [t for t in specific if t.kind == "periodic" and t.gain.gain >= top.gain.gain]
    if per_any:
        return max(per_any, key=lambda t: t.gain.gain)
    # a direction split along another input whose smooth fit plus split explains more (a lag by direction
    # barely shows to a direction-blind neighbour fit along its own reading)
    smooth_gain = {t.inputs: t.gain.gain for t in tests if t.kind == "smooth"}
    hyst_any = [t for t in specific if t.kind == "hysteretic"
                and smooth_gain.get(t.inputs, 0.0) + t.gain.gain >= top.gain.gain]
    if hyst_any:
        return max(hyst_any, key=lambda t: smooth_gain.get(t.inputs, 0.0) + t.gain.gain)
    return top
