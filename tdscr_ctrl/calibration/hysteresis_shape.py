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
from .fit import robust_loss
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
    z_off = r_off / sigma
    Jz = J_j / sigma
    w0 = max(float(width_mm), 1e-4)
    rows = np.concatenate(blocks)
    label = np.concatenate([np.full(b.size, i) for i, b in enumerate(blocks)])
    nb = len(blocks)
    zr, Jr = z_off[rows], Jz[rows]

    def per_block(v: np.ndarray) -> np.ndarray:
        """Sum over the channels and the rows of each block -> (nb,)."""
        return np.bincount(label, weights=v.sum(axis=1), minlength=nb)

    def folds(stats: list[np.ndarray]) -> list[np.ndarray]:
        """Per block: the statistics of all other blocks (the fit that predicts it), then of all."""
        return [np.append(st.sum() - st, st.sum()) for st in stats]

    # play: its amplitude is its width (slope 1 after the play is taken up): only a constant tendon
    # shift c is free; z = rem + c J. Dahl: z = z_off + (lag unit + c) J, lag and c linear.
    bb = folds([per_block(Jr * Jr)])[0]
    best_p = best_d = None  # per fold (nb + 1: the last is the fit on all rows)
    widths, lengths = w0 * np.geomspace(0.25, 4.0, 25), w0 * np.geomspace(0.05, 20.0, 30)
    plays = list((backlash_sequence(np.repeat(u_mm[:, None], widths.size, axis=1), widths) - u_mm[:, None]).T)
    dahls = list((hysteresis_sequence(np.repeat(u_mm[:, None], lengths.size, axis=1), 1.0, lengths)
                  - u_mm[:, None]).T)
    for k, off in enumerate(plays):
        rem = zr + Jr * off[rows, None]
        br, rr = folds([per_block(Jr * rem), per_block(rem * rem)])
        c = -br / bb
        sse = rr + 2 * c * br + c * c * bb
        cand = (sse, np.full(nb + 1, k), c)
        best_p = cand if best_p is None else tuple(np.where(sse < best_p[0], x, y) for x, y in zip(cand, best_p))
    for k, unit_all in enumerate(dahls):
        unit = unit_all[rows]
        a = Jr * unit[:, None]
        aa, ab, az, bz, zz = folds([per_block(a * a), per_block(a * Jr), per_block(a * zr), per_block(Jr * zr),
                                    per_block(zr * zr)])
        det = aa * bb - ab * ab
        lag = -(bb * az - ab * bz) / det
        c = -(aa * bz - ab * az) / det
        sse = zz + 2 * (lag * az + c * bz) + lag * lag * aa + 2 * lag * c * ab + c * c * bb
        cand = (sse, np.full(nb + 1, k), lag, c)
        best_d = cand if best_d is None else tuple(np.where(sse < best_d[0], x, y) for x, y in zip(cand, best_d))
    z_p = np.full_like(z_off, np.nan)
    z_d = np.full_like(z_off, np.nan)
    for i, b in enumerate(blocks):  # each block predicted by the fits on the others
        z_p[b] = z_off[b] + Jz[b] * (plays[int(best_p[1][i])][b] + best_p[2][i])[:, None]
        z_d[b] = z_off[b] + Jz[b] * (best_d[2][i] * dahls[int(best_d[1][i])][b] + best_d[3][i])[:, None]
    w, L, lag = widths[int(best_p[1][-1])], lengths[int(best_d[1][-1])], best_d[2][-1]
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
