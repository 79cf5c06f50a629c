"""How the rows of a data file were sampled: a stream of frames, or settled poses.

CONVENTIONS rule 8 sets a tendon's friction direction by its last motion. A file gives the
encoder readings only at its rows, so the last motion is read from the row order. That is
exact for a *stream* (rows at the camera rate: while a drive holds, consecutive rows repeat
its reading) but not for *settled poses* (one row per pose, taken after the drive has come
to rest): with a ``drift`` the tendon keeps creeping while its drive holds, so at a settled
row the last motion is the creep, whatever the direction the drive approached the pose from.
(The simulated plant does exactly this; row order alone mispredicts a drifting tendon by
several mm.) For settled rows the drive sequence is therefore read as "move to the reading,
hold, take the picture": a hold at the same reading is put before every row. Without a
drift a hold changes nothing (no motion: directions and backlash state stay), so the
choice only matters for drift.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from ..data import MeasuredData

Sampling = Literal["settled", "stream"]
SETTLED_MIN_DT_S = 0.15  #: rows at least this far apart (median) may be settled poses
SETTLED_MOVED_SHARE = 0.8  #: ... when the drives moved between at least this share of rows


def detect_sampling(data: MeasuredData) -> Sampling:
    """``settled`` for one row per pose (rows far apart in time, the drives moved between
    nearly all of them), else ``stream`` (rows at a frame rate, readings repeating while a drive holds)."""
    t = np.asarray(data.t_s, float)
    if t.size < 3:
        return "stream"
    dt = np.diff(t)
    moved = np.any(np.abs(np.diff(np.asarray(data.q_mm, float), axis=0)) > 0.0, axis=1)
    if np.median(dt) >= SETTLED_MIN_DT_S and moved.mean() >= SETTLED_MOVED_SHARE:
        return "settled"
    return "stream"


def with_holds(q_enc_mm: np.ndarray, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The drive sequence of settled rows: every row preceded by a hold at its own reading.

    Returns (q (2N, k), t (2N,)); row i of the data is entry 2i+1, its hold 2i, half-way in
    time between the previous row and this one.
    """
    q = np.atleast_2d(np.asarray(q_enc_mm, float))
    t = np.asarray(t_s, float)
    gap = np.diff(t, prepend=t[0] - (t[1] - t[0] if t.size > 1 else 1.0))
    q2 = np.repeat(q, 2, axis=0)
    t2 = np.repeat(t, 2)
    t2[0::2] = t - 0.5 * np.maximum(gap, 0.0)
    return q2, t2
