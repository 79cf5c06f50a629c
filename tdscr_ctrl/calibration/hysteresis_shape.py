"""Is a found backlash a play, or a smooth (friction, Dahl-like) hysteresis?

Both lag the tendon behind its drive by direction, and both reach the same offset after a
long travel; they differ only just after a reversal, as a function of the drive's travel
``s`` since it:

- a **play** of width ``w`` (``effects.backlash_sequence``): the tendon does not move until
  the play is taken up, then follows with slope 1: offset ``d (w/2 - min(s, w))``;
- a **Dahl loop** of lag ``a`` and length ``l`` (``plant/unmodelled.hysteresis_sequence``):
  the tendon moves at once, its offset approaches ``-d a`` as ``exp(-s / l)``.

The test takes the calibrated model with the backlash switched off, carries a tendon offset
to the pose through the model's Jacobian ``d pose / d q_j``, fits each shape (with a
constant tendon shift) on the training rows, each over its own grid of the shape parameter
(play: width; Dahl: length, its lag linear), and compares their held-out losses row by row
(paired t, ``structure.held_out_gain``), each time block predicted from the others. One shape is preferred only when the held-out rows
say so (t >= ``t_min`` and the held-out criterion pays for the Dahl's extra parameter);
otherwise the data does not resolve the shape after a reversal (too few poses within a few
play widths of a reversal), and the report says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..model.effects import backlash_sequence
from ..plant.unmodelled import hysteresis_sequence
from .structure import held_out_gain

PLAY, SMOOTH, UNDECIDED = "play", "smooth", "undecided"


@dataclass(frozen=True)
class ShapeTest:
    """Play against Dahl loop for one tendon's hysteresis (held-out scores)."""

    segment: int
    shape: str  # play | smooth | undecided
    play_width_mm: float
    dahl_lag_mm: float
    dahl_length_mm: float
    play_loss: float  # held-out robust loss of the play fit
    dahl_loss: float
    t_stat: float  # paired t of (play - Dahl) per held-out row: > 0 favours the Dahl loop
    rows_near_reversal: int  # scored rows within 3 play widths of travel after a reversal

    def note(self) -> str:
        if self.shape == PLAY:
            return (f"a play: after a reversal the tendon stays put over {self.play_width_mm:.3g} mm, then follows"
                    f" (held-out loss {self.play_loss:.1f} vs {self.dahl_loss:.1f} for a smooth Dahl loop, t {-self.t_stat:.1f})")
        if self.shape == SMOOTH:
            return (f"not a play: the tendon moves at once after a reversal and its lag approaches"
                    f" {self.dahl_lag_mm:.3g} mm smoothly over ~{self.dahl_length_mm:.3g} mm of travel (a friction/Dahl"
                    f" hysteresis, e.g. of the sheath; held-out loss {self.dahl_loss:.1f} vs {self.play_loss:.1f} for a"
                    f" play, t {self.t_stat:.1f}); the library has no smooth hysteresis, backlash stands in for it")
        return (f"the data does not tell a play from a smooth (Dahl-like) hysteresis: a smooth loop (lag"
                f" {self.dahl_lag_mm:.3g} mm over ~{self.dahl_length_mm:.3g} mm) fits as well (held-out loss"
                f" {self.dahl_loss:.1f} vs {self.play_loss:.1f} for the play, paired t {self.t_stat:+.1f});"
                f" {self.rows_near_reversal} rows lie within 3 play widths after a reversal: poses"
                f" spaced more finely after reversals would decide")

    def as_dict(self) -> dict:
        return {"shape": self.shape, "play_width_mm": self.play_width_mm, "dahl_lag_mm": self.dahl_lag_mm,
                "dahl_length_mm": self.dahl_length_mm, "play_held_out_loss": self.play_loss,
                "dahl_held_out_loss": self.dahl_loss, "t_stat": self.t_stat,
                "rows_near_reversal": self.rows_near_reversal, "note": self.note()}


def _ls(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.lstsq(A, b, rcond=None)[0]


def travel_since_reversal(u: np.ndarray) -> np.ndarray:
    """Drive travel (mm) since the last reversal of a sequence ``u`` (N,); inf before the first."""
    s = np.full(u.shape, np.inf)
    d_prev, acc = 0.0, np.inf
    for i in range(1, u.size):
        du = u[i] - u[i - 1]
        if du != 0.0:
            d = math.copysign(1.0, du)
            acc = abs(du) if (d != d_prev and d_prev != 0.0) else acc + abs(du)
            d_prev = d
        s[i] = acc
    return s


def shape_test(u_mm: np.ndarray, r_off: np.ndarray, J_j: np.ndarray, sigma: np.ndarray, blocks: list[np.ndarray],
               width_mm: float, segment: int, f_scale: float, loss, t_min: float) -> ShapeTest:
    """Play vs Dahl loop for tendon ``segment``, cross-validated over time ``blocks`` (each block's
    rows predicted by the fits on all other blocks: every usable row is scored once).

    ``u_mm`` (N,): the tendon's drive-side displacement without the backlash, over the whole
    sequence; ``r_off`` (N, 3): predicted - measured pose of the model with the backlash off;
    ``J_j`` (N, 3): d pose / d q_j; ``sigma`` (3,): noise per channel; ``width_mm``: the fitted play.
    """
    from .fit import robust_loss

    z_off = r_off / sigma
    Jz = J_j / sigma
    w0 = max(float(width_mm), 1e-4)
    plays = [(w, backlash_sequence(u_mm[:, None], w)[:, 0] - u_mm) for w in w0 * np.geomspace(0.25, 4.0, 25)]
    dahls = [(L, hysteresis_sequence(u_mm, 1.0, L) - u_mm) for L in w0 * np.geomspace(0.05, 20.0, 30)]

    def fit(train: np.ndarray):
        """Best play (its amplitude is its width: slope 1 after the play is taken up; only a constant
        tendon shift free) and best Dahl loop (lag linear, plus the constant) on ``train``."""
        best_p = best_d = None
        Jt = Jz[train].reshape(-1, 1)
        for w, off in plays:
            rem = z_off + Jz * off[:, None]
            c0 = _ls(Jt, -rem[train].ravel())[0]
            sse = float(((rem[train] + c0 * Jz[train]) ** 2).sum())
            if best_p is None or sse < best_p[0]:
                best_p = (sse, w, off, c0)
        for L, unit in dahls:
            A = np.column_stack([(Jz * unit[:, None])[train].ravel(), Jz[train].ravel()])
            lag, c0 = _ls(A, -z_off[train].ravel())
            sse = float(((z_off[train] + Jz[train] * (lag * unit[train] + c0)[:, None]) ** 2).sum())
            if best_d is None or sse < best_d[0]:
                best_d = (sse, L, unit, lag, c0)
        return best_p, best_d

    rows = np.concatenate(blocks)
    z_p = np.full_like(z_off, np.nan)
    z_d = np.full_like(z_off, np.nan)
    for b in blocks:
        train = rows[~np.isin(rows, b)]
        (_, _, off, c_p), (_, _, unit, lag, c_d) = fit(train)
        z_p[b] = z_off[b] + Jz[b] * (off[b] + c_p)[:, None]
        z_d[b] = z_off[b] + Jz[b] * (lag * unit[b] + c_d)[:, None]
    (_, w, _, _), (_, L, _, lag, _) = fit(rows)
    g = held_out_gain(z_p[rows], z_d[rows], f_scale, loss, ("x", "y", "phi"), t_min, 0.0)
    Sp = float(robust_loss(z_p[rows], f_scale, loss).sum())
    Sd = float(robust_loss(z_d[rows], f_scale, loss).sum())
    n_res = 3 * rows.size
    crit = n_res * math.log(max(Sp, 1e-300) / max(Sd, 1e-300)) - math.log(max(n_res, 2))
    if g.t_stat >= t_min and crit > 0:
        shape = SMOOTH
    elif -g.t_stat >= t_min and Sp < Sd:
        shape = PLAY
    else:
        shape = UNDECIDED
    near = int(np.sum(travel_since_reversal(u_mm)[rows] <= 3.0 * w))
    return ShapeTest(segment, shape, float(w), abs(float(lag)), float(L), Sp, Sd, float(g.t_stat), near)
