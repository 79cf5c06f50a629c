"""Tendon reversals along a path: where each tendon changes its direction of motion, merged into
runs of at least ``min_run_mm``, and placed where the tip's jump (the model's friction flip) runs along the path.
"""

from __future__ import annotations

import math

import numpy as np

from ..model.catheter import CatheterModel
from .moves import model_reference


REVERSAL_MIN_MOVE_MM = 0.005  #: a planned reversal moves the tendon back at least this much (> the loop's 1.5 um deadband)


def reversal_moves(dirs: np.ndarray) -> np.ndarray:
    """(K, 2) least tendon move into each knot: REVERSAL_MIN_MOVE_MM where the planned direction
    changes (the model's friction flips only when the tendon really moves back, so a plan that
    reverses a tendon on paper but holds it would be scored with a direction it does not have),
    0 elsewhere."""
    d = np.asarray(dirs)
    out = np.zeros(d.shape)
    out[1:] = np.where(d[1:] != d[:-1], REVERSAL_MIN_MOVE_MM, 0.0)
    return out


def direction_plan(dirs: np.ndarray, s_mm: np.ndarray, min_run_mm: float) -> np.ndarray:
    """The tendon directions the plan keeps: runs of one direction shorter than ``min_run_mm``
    of path (the IK flips back and forth where the friction gap makes neither direction
    consistent) are merged into the run before them."""
    out = np.asarray(dirs, dtype=int).copy()
    for j in range(out.shape[1]):
        changed = True
        while changed:
            changed = False
            d = out[:, j]
            starts = np.flatnonzero(np.concatenate([[True], d[1:] != d[:-1]]))
            ends = np.concatenate([starts[1:], [len(d)]])
            for a, b in zip(starts[1:], ends[1:]):  # the first run stays (it sets the approach)
                if s_mm[b - 1] - s_mm[a] < min_run_mm:
                    out[a:b, j] = out[a - 1, j]
                    changed = True
                    break
    return out


def reversal_jumps(model: CatheterModel, u: np.ndarray, dirs: np.ndarray, tendon: int, p=None) -> np.ndarray:
    """(K, 2) jump (x_mm, z_mm) of the model's tip if ``tendon`` (0-based) reversed at each knot:
    tip with that tendon's direction flipped minus tip as planned, at the same inputs (the
    friction of CONVENTIONS 8 flips at once, so this is what the tip does in no time)."""
    flipped = np.array(dirs, dtype=int)
    flipped[:, tendon] *= -1
    a = model_reference(model, u, dirs, p)
    b = model_reference(model, u, flipped, p)
    return b[:, :2] - a[:, :2]


def place_reversals(model: CatheterModel, u: np.ndarray, dirs: np.ndarray, s_mm: np.ndarray, tangent: np.ndarray,
                    window_mm: float, drop_mm: float = math.inf,
                    p=None) -> tuple[np.ndarray, list[tuple[int, float, float, float]]]:
    """Move each planned reversal within ``window_mm`` of path to the knot where the model's
    tip jump has the smallest component *across* the path (``tangent`` (K, 2) unit path
    tangents): a jump along the path only changes the progress, one across it leaves the
    corridor's centre. Reversals of one tendon keep their order. A reversal whose smallest
    jump across the path exceeds ``drop_mm`` is not made: the tendon keeps its direction (and
    the other inputs follow the path alone). Returns the new directions and, per reversal,
    (tendon, s before, s after (NaN: dropped), |jump across| there) in mm."""
    out = np.array(dirs, dtype=int)
    moved = []
    nrm = np.column_stack([tangent[:, 1], -tangent[:, 0]])
    for j in range(out.shape[1]):
        revs = list(np.flatnonzero(out[1:, j] != out[:-1, j]) + 1)
        for n, b in enumerate(revs):
            lo_k = revs[n - 1] + 1 if n > 0 else 1
            hi_k = revs[n + 1] - 1 if n + 1 < len(revs) else len(s_mm) - 1
            cand = np.flatnonzero((np.abs(s_mm - s_mm[b]) <= window_mm) & (np.arange(len(s_mm)) >= lo_k)
                                  & (np.arange(len(s_mm)) <= hi_k))
            if cand.size == 0 or out[b, j] == out[b - 1, j]:  # (no longer a reversal: an earlier one was dropped)
                continue
            d_new = out.copy()
            d_new[:, j] = out[b, j]  # the new direction at every candidate knot: the jump is new minus old
            jump = -reversal_jumps(model, u[cand], d_new[cand], j, p)
            across = np.abs(np.sum(jump * nrm[cand], axis=1))
            best = int(cand[np.argmin(across + 1e-9 * np.abs(cand - b))])
            new, old = out[b, j], out[b - 1, j]
            if across.min() > drop_mm:
                end = revs[n + 1] if n + 1 < len(revs) else len(s_mm)
                out[b:end, j] = old
                moved.append((j + 1, float(s_mm[b]), math.nan, float(across.min())))
                continue
            if best < b:
                out[best:b, j] = new
            elif best > b:
                out[b:best, j] = old
            revs[n] = best
            moved.append((j + 1, float(s_mm[b]), float(s_mm[best]), float(across.min())))
    return out, moved


def monotone_projection(q: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """The closest-by-running-extremum sequence that moves each tendon only in its planned direction."""
    out = np.asarray(q, dtype=float).copy()
    for k in range(1, len(out)):
        for j in range(out.shape[1]):
            if dirs[k, j] > 0:
                out[k, j] = max(out[k, j], out[k - 1, j])
            else:
                out[k, j] = min(out[k, j], out[k - 1, j])
    return out
