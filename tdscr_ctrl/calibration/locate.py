"""Where does the residual live? Tests of the residual against every input the data has.

After the effect search, the residual of the calibrated model is tested against each input:
each tendon's encoder reading ``q1_mm``, ``q2_mm`` (and its motion direction), ``rot_deg``,
``ins_mm`` when they move, time ``t_s``, the tensions ``T1_N``, ``T2_N`` (measured, else the
model's), the tip pose ``x_mm``, ``y_mm``, ``phi_deg`` (measured) and the pairs ``(q1, q2)``,
``(x, y)``.
All tests are fitted on the training rows and scored on the held-out rows (the search's
blocks of time), as paired held-out loss gains (``structure.held_out_gain``):

- **smooth**: each held-out row's residual predicted by its ``K_NEIGHBOURS`` nearest training
  rows in that input (inputs scaled to their range);
- **periodic**: the Lomb-Scargle periodogram (``scipy.signal.lombscargle``) of the training
  residual against that input picks a period (its peak refined on a fine grid); the residual map's periodic basis (a sine and
  cosine of it and of its second harmonic, each times [1, q1, q2]), fitted on the training
  rows, predicts the held-out rows;
- **hysteretic** (a tendon's reading): the smooth prediction from neighbours that moved in the
  same direction against the one from any neighbour; the gain of the first over the second;
- **time**: the smooth test along ``t_s``.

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
from scipy.signal import lombscargle

from ..model import residual_map as rm
from .fit import Loss
from .structure import CHANNELS, WINSOR, Gain, held_out_gain

K_NEIGHBOURS = 5
MIN_SIZE_OF_NOISE = 0.5  #: least size of a reported structure, in 2-D camera noise RMS (sqrt(2) sigma)
SPECIFIC_SHARE = 0.7  #: a periodic/hysteretic test explaining this share of the smooth one names the kind
PERIOD_MIN_SPACINGS = 6.0  #: shortest period tried, in median spacings of the training rows along the input
PERIOD_MAX_RANGE = 0.35  #: longest period tried, as a share of the input's range (longer is "smooth")
N_FREQ = 400
REFINE_SHARE, REFINE_STEPS = 0.05, 201  #: the periodogram's peak refined on a fine grid within +-5 %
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


def best_period(u: np.ndarray, z: np.ndarray) -> tuple[float | None, float]:
    """Period (input units) of the strongest Lomb-Scargle peak of the residual channels, and its
    normalised power (summed over channels); None when the input cannot resolve a period."""
    uu = np.unique(u)  # rows may repeat a reading (a pose visited again): spacing of distinct values
    span = float(uu[-1] - uu[0]) if uu.size else 0.0
    spacing = span / (uu.size - 1) if uu.size > 2 else 0.0
    p_min, p_max = max(PERIOD_MIN_SPACINGS * spacing, 1e-12), PERIOD_MAX_RANGE * span
    if not span > 0 or p_min >= p_max:
        return None, 0.0
    w = 2 * np.pi / np.geomspace(p_max, p_min, N_FREQ)
    power = np.zeros(N_FREQ)
    for c in range(z.shape[1]):
        y = z[:, c] - np.mean(z[:, c])
        if np.std(y) > 0:
            power += lombscargle(u, y, w, normalize=True)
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


def refine_period(name: str, period: float, inputs: dict[str, np.ndarray], train: np.ndarray, z_tr: np.ndarray) -> float:
    """The periodogram's peak on a fine grid within +- REFINE_SHARE of the coarse one (the peak of a short
    record is broad, and a small period error adds up over the range)."""
    u = inputs[name][train]
    p_max = PERIOD_MAX_RANGE * float(np.ptp(u))
    grid = np.unique(np.minimum(period * (1.0 + np.linspace(-REFINE_SHARE, REFINE_SHARE, REFINE_STEPS)), p_max))
    w = 2 * np.pi / grid
    power = np.zeros(w.size)
    for c in range(z_tr.shape[1]):
        y = z_tr[:, c] - np.mean(z_tr[:, c])
        if np.std(y) > 0:
            power += lombscargle(u, y, w, normalize=True)
    return float(grid[int(np.argmax(power))])


def _lsq_predict(A_tr, z_tr, A_h):
    beta, *_ = np.linalg.lstsq(A_tr, z_tr, rcond=None)
    return A_h @ beta


def _explained(z_h: np.ndarray, pred: np.ndarray, sigma: np.ndarray) -> tuple[float, float]:
    """Held-out RMS the prediction explains: sqrt(max(0, mean z^2 - mean (z - pred)^2)) per channel, in units."""
    e = np.clip(np.mean(z_h**2, axis=0) - np.mean((z_h - pred) ** 2, axis=0), 0.0, None) * sigma**2
    return float(np.sqrt(e[0] + e[1])), float(np.sqrt(e[2]))


def locate(
    inputs: dict[str, np.ndarray], directions: dict[str, np.ndarray], z_train: np.ndarray, z_hold: np.ndarray,
    train: np.ndarray, held: np.ndarray, sigma: np.ndarray, noise_pos_mm: float, f_scale: float, loss: Loss,
    t_min: float = 3.0, min_relative: float = 0.03,
) -> Location:
    """Run every test (see the module docstring) on scaled camera residuals (n, 3) of the train/held rows.

    ``inputs``: name -> value per data row (continuous); ``directions``: reading name -> its
    motion direction per row (+1/-1); ``sigma``: the residual scales (mm, mm, deg).
    """
    zt = np.clip(z_train[:, :3], -WINSOR, WINSOR)
    zh = z_hold[:, :3]
    sig = np.asarray(sigma, float)[:3]
    min_size = MIN_SIZE_OF_NOISE * np.sqrt(2.0) * noise_pos_mm
    tests: list[InputTest] = []

    def score(names, kind, pred, period=None, base=None):
        g = held_out_gain(zh if base is None else zh - base, zh - pred, f_scale, loss, CHANNELS[:3], t_min, min_relative)
        size_mm, size_deg = _explained(zh, pred, sig)
        sig_ok = bool(g.significant and (size_mm >= min_size or size_deg >= MIN_SIZE_OF_NOISE * sig[2]))
        tests.append(InputTest(tuple(names), kind, g, size_mm, size_deg, sig_ok, period))
        return tests[-1]

    for name, u in inputs.items():
        u_tr, u_h = u[train], u[held]
        if not (np.all(np.isfinite(u_tr)) and np.all(np.isfinite(u_h))) or np.ptp(u_tr) <= 0:
            continue
        smooth = knn_predict(u_tr, zt, u_h)
        kind = "time" if name == "t_s" else "smooth"
        sm = score((name,), kind, smooth)
        if name == "t_s":
            continue
        period, _ = best_period(u_tr, zt)
        if period is not None:
            period = refine_period(name, period, inputs, train, zt)
            pred = _lsq_predict(periodic_basis(name, period, inputs, train, train), zt,
                                periodic_basis(name, period, inputs, held, train))
            score((name,), "periodic", pred, period)
        d = directions.get(name)
        if d is not None and len(np.unique(d[train])) > 1:
            same_dir = knn_predict(u_tr, zt, u_h, group_tr=d[train], group_h=d[held])
            h = score((name,), "hysteretic", same_dir, base=smooth)  # gain over the direction-blind smooth fit
            # its size: what the direction split explains on its own
            _ = sm, h
    for pair in (("q1_mm", "q2_mm"), ("x_mm", "y_mm")):
        if all(n in inputs for n in pair):
            U = np.column_stack([inputs[n] for n in pair])
            score(pair, "smooth", knn_predict(U[train], zt, U[held]))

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
    return top
