"""The reference over the horizon of every step of a run, sampled before the clock starts.

On a real-time rig the loop's ``read`` stage samples the reference over the MPC's horizon
every step (``loop.path_reference``: the trajectory's rows and the path's own point at each
arc length, then the plan's tendon directions; ~0.3 ms of Python and numpy calls here).
Those values depend on the query times alone, and the query times of a run are known in
advance: step ``k`` of a run whose reference was never slowed (``loop.run_loop``: ``tau =
(k - held) dt - lag``, ``lag`` 0 unless a supervisor slowed it) asks for ``j dt + look``
with ``j = k - held``, the same for every run of that trajectory, rate and horizon.

:class:`PrecomputedReference` calls the very same sampler on each of those query arrays
before the run and keeps the answers under the query's bytes; in the loop a query with the
same bytes gets a copy of its answer, any other query (a slowed reference, the writer's
batches) is sampled as before. A hit is therefore the sampler's own answer to the same
input, bitwise (tested); ``hits`` and ``misses`` count the two among the ``dirs_at`` calls (the
loop's, one a step; a writer's batches ask ``sample`` only).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np


def step_queries(duration_s: float, period_s: float, look_s: np.ndarray) -> list[np.ndarray]:
    """The query times of the steps of a run never slowed: ``j * period_s + look_s`` for
    ``j = 0 .. floor(duration_s / period_s)``, as the loop forms them (float64, in its order of
    operations: ``tau + 1.0 * look`` with ``tau = j * period_s - 0.0``)."""
    look = np.asarray(look_s, dtype=float)
    n = int(math.floor(float(duration_s) / float(period_s) + 1e-9)) + 1
    return [(j * period_s - 0.0) + 1.0 * look for j in range(n)]


class PrecomputedReference:
    """``sample(t) -> (ref (n, 3), u (n, 4))`` and ``dirs_at(t) -> (n, 2)`` answered from a
    table built before the run for ``queries`` (arrays of times, s), else by the samplers."""

    def __init__(self, sample: Callable, dirs_at: Callable, queries):
        self._sample, self._dirs_at = sample, dirs_at
        self._table: dict[bytes, tuple] = {}
        self._shape = None
        for q in queries:
            q = np.asarray(q, dtype=float)
            self._shape = q.shape
            ref, u = sample(q)
            self._table[q.tobytes()] = (np.asarray(ref), np.asarray(u), np.asarray(dirs_at(q)))
        self.hits = 0  # dirs_at calls answered from the table (the loop's steps)
        self.misses = 0  # ... sampled

    def __len__(self) -> int:
        return len(self._table)

    def _get(self, t_s):
        if isinstance(t_s, np.ndarray) and t_s.dtype == np.float64 and t_s.shape == self._shape:
            return self._table.get(t_s.tobytes())
        return None

    def __call__(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        got = self._get(t_s)
        if got is None:
            return self._sample(t_s)
        return got[0].copy(), got[1].copy()

    def dirs_at(self, t_s) -> np.ndarray:
        got = self._get(t_s)
        if got is None:
            self.misses += 1
            return self._dirs_at(t_s)
        self.hits += 1
        return got[2].copy()
