"""Is there structure left in the residuals? Generic regressions on q, time and direction.

The residuals of a model are regressed, channel by channel, on a generic basis of the
features a missing effect can depend on: Legendre polynomials of each encoder reading
(``q1``, ``q2``) and their products (``q1*q2``), of time (``t``, with time x q terms: a
drift acts through the kinematics), and the motion direction of each tendon with its
interactions with q (``dir1``, ``dir2``). Fitted on the training rows, scored on the held-out
rows: a basis that lowers the held-out loss found real structure; one that only fits noise
raises it. The gain of the union of all groups is the *explainable* structure that the
effect search compares candidate effects with; the gain of each group alone says what the
remaining structure correlates with (reported as ``unexplained``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.polynomial import legendre

from ..conventions import directions_from_sequence
from .fit import Loss, robust_loss

CHANNELS = ("x", "y", "phi", "T1", "T2")
WINSOR = 3.0  #: residuals are clipped at this many sigmas before the regression (outliers)
RIDGE = 1e-3  #: ridge weight per row (keeps the generic fit well posed)


@dataclass(frozen=True)
class Gain:
    """Held-out effect of a correction: loss reduction (sigma^2 units), share, paired t statistic."""

    gain: float
    relative: float
    t_stat: float
    n_rows: int
    significant: bool = False
    per_channel: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class StructureTest:
    """The better of the union of all groups and the best group alone (``all``), each group alone,
    and the RMS of the fitted correction (file units)."""

    all: Gain
    groups: dict[str, Gain]
    explained_rms: dict[str, float]

    def correlates_with(self) -> list[str]:
        sig = [(g.gain, name) for name, g in self.groups.items() if g.significant]
        return [name for _, name in sorted(sig, reverse=True)]


def feature_table(t_s: np.ndarray, q_enc_mm: np.ndarray, usable: np.ndarray) -> dict[str, np.ndarray]:
    """Features normalised to [-1, 1] over the usable rows: q1, q2, t and the encoder directions."""
    q = np.atleast_2d(q_enc_mm)
    dirs = directions_from_sequence(q, deadband_mm=1e-9)
    out: dict[str, np.ndarray] = {}

    def norm(a):
        lo, hi = np.min(a[usable]), np.max(a[usable])
        return np.zeros_like(a) if hi - lo <= 0 else 2.0 * (a - lo) / (hi - lo) - 1.0

    for j in range(q.shape[1]):
        out[f"q{j + 1}"] = norm(q[:, j])
        out[f"dir{j + 1}"] = dirs[:, j].astype(float)
    out["t"] = norm(np.asarray(t_s, float))
    return out


def _P(x, deg):
    return legendre.legvander(x, deg)[:, 1:]  # P1..Pdeg


Q_DEGREE = 8  #: Legendre degree in each encoder reading (resolves ~4 periods over the stroke)


def group_basis(f: dict[str, np.ndarray], nseg: int) -> dict[str, np.ndarray]:
    """Basis columns of every group (rows = all rows of the data)."""
    g: dict[str, np.ndarray] = {}
    q1 = f["q1"]
    g["q1"] = _P(q1, Q_DEGREE)
    if nseg > 1:
        q2 = f["q2"]
        g["q2"] = _P(q2, Q_DEGREE)
        P1, P2 = _P(q1, 3), _P(q2, 3)
        g["q1*q2"] = np.column_stack([P1[:, a] * P2[:, b] for a in range(3) for b in range(3)])
    t = f["t"]
    cols = [_P(t, 4)] + [(t * f[f"q{j}"])[:, None] for j in range(1, nseg + 1)]
    g["t"] = np.column_stack(cols)
    for j in range(1, nseg + 1):
        d, qj = f[f"dir{j}"], f[f"q{j}"]
        other = f["q2" if j == 1 else "q1"] if nseg > 1 else None
        cols = [d[:, None], d[:, None] * _P(qj, 3)] + ([(d * other)[:, None]] if other is not None else [])
        g[f"dir{j}"] = np.column_stack(cols)
    return g


def _fit_predict(Phi_tr, z_tr, Phi_h):
    """Winsorised ridge regression of each channel; returns the held-out prediction (n_h, C)."""
    A = np.column_stack([np.ones(len(Phi_tr)), Phi_tr])
    B = np.column_stack([np.ones(len(Phi_h)), Phi_h])
    zc = np.clip(z_tr, -WINSOR, WINSOR)
    lam = RIDGE * len(A)
    H = A.T @ A + lam * np.eye(A.shape[1])
    beta = np.linalg.solve(H, A.T @ zc)
    return B @ beta


def held_out_gain(z_h: np.ndarray, z_h_new: np.ndarray, f_scale: float, loss: Loss, channels, t_min: float,
                  min_relative: float) -> Gain:
    """Paired comparison of two held-out residual sets (n, C): positive gain = the new one is better."""
    a = robust_loss(z_h, f_scale, loss)
    b = robust_loss(z_h_new, f_scale, loss)
    d = (a - b).sum(axis=1)
    n = d.size
    total = float(a.sum())
    gain = float(d.sum())
    sd = float(np.std(d, ddof=1)) if n > 1 else 0.0
    t = gain / n / (sd / np.sqrt(n)) if sd > 0 else (np.inf if gain > 0 else 0.0)
    rel = gain / total if total > 0 else 0.0
    per = {c: float((a[:, i] - b[:, i]).sum()) for i, c in enumerate(channels)}
    return Gain(gain, rel, float(t), n, bool(t >= t_min and rel >= min_relative and gain > 0), per)


def structure_test(
    z_train: np.ndarray, z_hold: np.ndarray, basis: dict[str, np.ndarray], train: np.ndarray, held: np.ndarray,
    sigma: np.ndarray, f_scale: float, loss: Loss, t_min: float = 3.0, min_relative: float = 0.05,
) -> StructureTest:
    """Generic-basis test of residual structure (scaled residuals of the train/held-out rows)."""
    C = z_train.shape[1]
    channels = CHANNELS[:C]
    groups: dict[str, Gain] = {}
    for name, Phi in basis.items():
        pred = _fit_predict(Phi[train], z_train, Phi[held])
        groups[name] = held_out_gain(z_hold, z_hold - pred, f_scale, loss, channels, t_min, min_relative)
    Phi_all = np.column_stack(list(basis.values()))
    pred = _fit_predict(Phi_all[train], z_train, Phi_all[held])
    g_all = held_out_gain(z_hold, z_hold - pred, f_scale, loss, channels, t_min, min_relative)
    best = max(groups, key=lambda k: groups[k].gain)
    if groups[best].gain > g_all.gain:  # the union over-fits noise more than one group alone
        g_all = groups[best]
        pred = _fit_predict(basis[best][train], z_train, basis[best][held])
    corr = pred * sigma[None, :]
    rms = {"pos_mm": float(np.sqrt(np.mean(corr[:, 0] ** 2 + corr[:, 1] ** 2))), "ang_deg": float(np.sqrt(np.mean(corr[:, 2] ** 2)))}
    return StructureTest(g_all, groups, rms)
