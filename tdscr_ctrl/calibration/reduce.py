"""Long recorded runs -> the informative rows a calibration needs, in time order.

A recorded run (camera frames of a closed-loop follow, ``tdscr simulate --sample frames``)
holds thousands of rows, most of them near-copies: consecutive frames of a slowly moving
tip, or frames of a tip at rest. The calibration's cost grows with the rows of the
encoder *sequence* (the drive effects and motion directions are evaluated along it) and
with the rows it fits, so a long run is reduced first, to at most ``max_rows`` rows:

1. the encoder sequence: the turning points of every tendon. Between two kept rows every
   tendon then moves monotonically, and for a monotonic move the backlash play operator
   and the motion direction (CONVENTIONS rule 8) depend only on its end points: at every
   kept row they come out exactly as in the full run, for any play width. A run whose
   drives jitter (a closed loop) has more turning points than half the budget; then
   reversals up to the smallest tolerance of ``REVERSAL_TOLS_MM`` that fits are ignored
   (the reduction reports it: an error of that size in the sequence);
2. around each reversal, where backlash and direction effects show: the rows at which
   the tendon has travelled ``AFTER_REVERSAL_MM`` from its turning point, and the row
   before it;
3. one row per pose cluster: the tendon space (and each motion-direction combination) is
   cut into cells, as fine as the budget allows, and each cell keeps its most settled
   row (slowest encoder motion, nearest the cell's median time as a tie-break), so that a
   tip at rest is one row, not hundreds;
4. the first and the last row.

Time order and times are kept (drift is a function of time). With a drift the tendon is
the reading plus a creep, so it may turn where the reading does not (while a drive holds):
the play state at a kept row can then differ from the full run's by the creep between two
kept rows (micrometres for a drift of micrometres per second). Rows without a camera
pose are dropped unless they are turning points (their encoder readings set the state).
Only a stream of frames is reduced: settled rows (one per pose) are informative already.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..conventions import directions_from_sequence
from ..data import MeasuredData
from .sampling import detect_sampling

MAX_ROWS = 600  #: rows a reduced run keeps at most (and a stream longer than the calibration's max_rows is reduced)
REVERSAL_TOLS_MM = (0.0, 0.001, 0.002, 0.005, 0.01)  #: the smallest that leaves half the budget is used
AFTER_REVERSAL_MM = (0.01, 0.02, 0.04, 0.08, 0.16)  #: travel after a turning point at which a row is kept


@dataclass(frozen=True)
class Reduction:
    """What :func:`reduce_run` kept (indices into the original rows, time order)."""

    rows: np.ndarray
    n_in: int
    turning_points: int
    around_reversals: int
    clusters: int
    cell_mm: float
    reversal_tol_mm: float

    def note(self) -> str:
        tol = "" if self.reversal_tol_mm == 0 else f" (reversals under {self.reversal_tol_mm:g} mm ignored)"
        return (f"long run reduced from {self.n_in} to {self.rows.size} rows: {self.turning_points} tendon"
                f" turning points (the encoder sequence{tol}), {self.around_reversals} rows around reversals,"
                f" {self.clusters} pose clusters of {self.cell_mm:.3g} mm")


def turning_points(q_mm: np.ndarray, tol_mm: float = 0.0) -> list[np.ndarray]:
    """Rows (indices) at which a tendon's reading turns, one sorted array per column of ``q_mm`` (N, k).

    A turning point is the extreme reading of a run of motion in one direction that is
    followed by a motion of more than ``tol_mm`` the other way (a zig-zag filter, so
    encoder jitter below the tolerance does not count).
    """
    q = np.atleast_2d(np.asarray(q_mm, dtype=float))
    per: list[np.ndarray] = []
    for c in range(q.shape[1]):
        out: list[int] = []
        x = q[:, c]
        ext_i, ext_v, direction = 0, x[0], 0
        for i in range(1, x.size):
            v = x[i]
            if direction >= 0 and v > ext_v or direction <= 0 and v < ext_v:
                if direction == 0 and abs(v - x[0]) <= tol_mm:
                    continue
                if direction == 0:
                    direction = 1 if v > x[0] else -1
                ext_i, ext_v = i, v
            elif abs(v - ext_v) > tol_mm:
                out.append(ext_i)
                direction = -direction if direction else (1 if v > ext_v else -1)
                ext_i, ext_v = i, v
        per.append(np.asarray(out, dtype=int))
    return per


def _after_reversals(q: np.ndarray, turns_per: list[np.ndarray]) -> np.ndarray:
    keep: list[int] = []
    for c, turns in enumerate(turns_per):
        x = q[:, c]
        for t in turns:
            keep.append(max(t - 1, 0))
            nxt = turns[turns > t]
            end = int(nxt[0]) if nxt.size else x.size
            travel = np.abs(x[t:end] - x[t])
            for d in AFTER_REVERSAL_MM:
                j = int(np.searchsorted(np.maximum.accumulate(travel), d))
                if j < travel.size:
                    keep.append(t + j)
    return np.unique(np.asarray(keep, dtype=int))


def _speed(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    dq = np.abs(np.gradient(q, axis=0)).max(axis=1)
    dt = np.gradient(t)
    return dq / np.where(dt > 0, dt, np.inf)


def _clusters(q: np.ndarray, dirs: np.ndarray, t: np.ndarray, speed: np.ndarray, rows: np.ndarray,
              cell_mm: float) -> np.ndarray:
    """One row per occupied cell of (tendon cells of ``cell_mm``, directions): the slowest,
    then the one nearest the cell's mean time."""
    cell = np.floor(q[rows] / cell_mm).astype(np.int64)
    key = np.column_stack([cell, dirs[rows]])
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    t_mean = np.bincount(inv, weights=t[rows]) / np.bincount(inv)
    order = np.lexsort((np.abs(t[rows] - t_mean[inv]), speed[rows], inv))
    first = np.r_[True, inv[order][1:] != inv[order][:-1]]
    return np.sort(rows[order[first]])


def reduce_run(data: MeasuredData, max_rows: int = MAX_ROWS, *, reversal_tol_mm: float | None = None) -> Reduction:
    """The rows of ``data`` to keep (see the module docstring), at most ``max_rows`` where the
    turning points allow (they are all kept: the sequence needs them). ``reversal_tol_mm``
    None: the smallest of ``REVERSAL_TOLS_MM`` whose turning points fill at most half the budget."""
    n = len(data)
    q = np.asarray(data.q_mm, dtype=float)
    t = np.asarray(data.t_s, dtype=float)
    has_pose = np.all(np.isfinite(data.pose()), axis=1)
    for tol in ((reversal_tol_mm,) if reversal_tol_mm is not None else REVERSAL_TOLS_MM):
        turns_per = turning_points(q, tol)
        turns = np.unique(np.concatenate(turns_per)).astype(int)
        if turns.size <= max_rows // 2:
            break
    around = _after_reversals(q, turns_per)
    around = around[has_pose[around]]
    fixed = np.unique(np.r_[turns, around, 0, n - 1]).astype(int)
    dirs = directions_from_sequence(q, deadband_mm=max(tol, 1e-9))
    speed = _speed(q, t)
    budget = max(max_rows - fixed.size, 0)
    candidates = np.flatnonzero(has_pose)
    candidates = candidates[~np.isin(candidates, fixed)]
    span = float(np.max(np.ptp(q, axis=0))) or 1.0
    cell, chosen = span, np.zeros(0, int)
    if budget and candidates.size:
        # the finest cells whose clusters fit the budget (bisection on a log scale)
        lo, hi = span / 2000.0, span
        for _ in range(30):
            mid = np.sqrt(lo * hi)
            c = _clusters(q, dirs, t, speed, candidates, mid)
            if c.size > budget:
                lo = mid
            else:
                hi, cell, chosen = mid, mid, c
            if hi / lo < 1.02:
                break
        if chosen.size == 0:
            chosen = _clusters(q, dirs, t, speed, candidates, span)
    rows = np.unique(np.r_[fixed, chosen]).astype(int)
    return Reduction(rows, n, int(turns.size), int(around.size), int(chosen.size), float(cell), float(tol))


def reduce_for_calibration(data: MeasuredData, settings, say=None):
    """``(data, settings)`` for the calibration: a stream longer than ``settings.max_rows``
    reduced to its informative rows (the reduction noted in ``data.notes``, the sampling fixed
    to ``stream`` as detected on the whole run); shorter or settled data unchanged (settled
    rows beyond ``max_rows`` are thinned evenly by the pipeline, as before)."""
    if len(data) <= settings.max_rows or (settings.sampling or detect_sampling(data)) != "stream":
        return data, settings
    red = reduce_run(data, min(MAX_ROWS, settings.max_rows))
    if say is not None:
        say(red.note())
    out = data.take(red.rows)
    out = replace(out, notes=tuple(data.notes) + (red.note(),))
    return out, replace(settings, sampling="stream")
