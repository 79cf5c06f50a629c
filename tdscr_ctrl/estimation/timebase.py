"""The camera's time base checked against the encoders: the camera's tip motion between two
frames is compared with the model's tip motion (from the encoders) over the same interval
shifted by a trial offset; the offset that explains the camera's motion best is the error of
the camera's stamps (``t_taken_s``). A model error that changes slowly cancels in the
differences, so this works with an uncalibrated model as long as the catheter moves.

:class:`TimeBase` is fed every control step's model pose and every finite camera sample
(base frame), and says ``offset_s`` (true instant minus stamp, s), whether the motion seen
so far is enough to tell (``informed``), and whether the stamps are off by more than the
tolerance (``wrong``)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

#: trial offsets of the camera's stamps (s): +-0.2 s in 5 ms steps (refined by a parabola)
OFFSETS_S = np.round(np.arange(-0.2, 0.2001, 0.005), 6)
#: memory of the comparison (camera frame pairs, exponential forgetting)
MEMORY_FRAMES = 90
#: a time base off by more than this is wrong (half of the 100 ms the loop must not follow)
TOLERANCE_S = 0.05
#: the model's motion between the compared frames must add up to this many camera noise
#: variances before the offset is trusted (a catheter at rest tells nothing)
MIN_MOTION = 200.0
#: a frame pair's squared, noise-normalised residual counts at most this much (outliers)
CLIP = 50.0
#: the noise variance a residual is normalised by is at least this (mm^2, mm^2, deg^2): the model's
#: own frame-to-frame errors (quantisation, reversal transients) where the camera is near perfect
NOISE_FLOOR = (0.05**2, 0.05**2, 0.2**2)
_ZERO = int(np.argmin(np.abs(OFFSETS_S)))  # the trial offset 0
#: the best offset must beat the median trial offset by this share of the median cost to be informed
CONTRAST = 0.3
#: ... and this many frame pairs must have been compared (a third of the memory, ~1 s at 30 Hz): the
#: first few pairs of a run, moving off from rest, cannot tell 5 ms trial offsets apart
MIN_PAIRS = MEMORY_FRAMES // 3


def _median(v: np.ndarray) -> float:
    """``np.median`` of an odd number of values (the trial offsets), without its overhead: the middle one."""
    if v.size % 2 == 0 or np.isnan(v).any():
        return float(np.median(v))
    h = v.size // 2
    return float(np.partition(v, h)[h])


@dataclass(frozen=True)
class TimeBaseState:
    """What :class:`TimeBase` says now: the stamps' offset (s; the camera's true instant minus its
    stamp), ``informed`` (enough motion seen), ``wrong`` (informed and off by more than the tolerance)."""

    offset_s: float
    informed: bool
    wrong: bool


class TimeBase:
    """Online estimate of the camera stamps' offset from the encoders' motion (module docstring).

    ``noise_var``: the camera's noise variance per axis in the base frame (x, y, phi).
    """

    def __init__(self, noise_var: np.ndarray, history_s: float = 1.0):
        self._w = 1.0 / np.maximum(np.asarray(noise_var, dtype=float), NOISE_FLOOR)
        self._history_s = float(history_s) + float(np.max(np.abs(OFFSETS_S)))
        self._ts = np.empty(1024)  # model poses in time order, compacted when full (amortised O(1))
        self._ms = np.empty((3, 1024))  # (one row per axis: each interpolated as it is stored)
        self._n = 0
        self._pending: deque[tuple[float, np.ndarray]] = deque()
        self._prev: tuple[float, np.ndarray] | None = None
        self._cost = np.zeros(OFFSETS_S.size)
        self._motion = 0.0
        self._pairs = 0
        self._alpha = 1.0 / MEMORY_FRAMES
        self._state = TimeBaseState(0.0, False, False)

    @property
    def state(self) -> TimeBaseState:
        """What the check says now (the comparisons that are due made first: :meth:`settle`)."""
        self.settle()
        return self._state

    def settle(self) -> None:
        """Make the comparisons that are due: each finite sample once the model poses stored cover
        its latest trial instant, in the order the samples came. :meth:`add_model` only stores the
        pose (and settles what was due before it, before it may compact the poses); the comparisons
        wait for this call (a control loop's work between the steps, ``TipEstimator.prepare``) or
        for the first read of :attr:`state`: whoever reads the state sees the same as when each
        comparison is made at the step that makes it due."""
        if self._pending and self._n:
            t_s = self._ts[self._n - 1]
            while self._pending and self._pending[0][0] + OFFSETS_S[-1] <= t_s:
                self._compare(*self._pending.popleft())

    def add_model(self, t_s: float, m: np.ndarray) -> None:
        """The model's pose (mm, deg, base frame) at a control step (stored; the comparisons it
        makes due wait for :meth:`settle`)."""
        self.settle()  # (what the poses stored so far made due: before they may be compacted)
        if self._n == self._ts.size:  # keep what the history needs, at the front
            k = int(np.searchsorted(self._ts, t_s - self._history_s))
            if k == 0:  # (a control rate above 1024 poses per history: grow)
                ms = np.empty((3, 2 * self._n))
                ms[:, :self._n] = self._ms
                self._ts, self._ms = np.resize(self._ts, 2 * self._n), ms
            else:
                keep = self._n - k
                self._ts[:keep], self._ms[:, :keep] = self._ts[k:self._n], self._ms[:, k:self._n]
                self._n = keep
        self._ts[self._n] = t_s
        self._ms[:, self._n] = m
        self._n += 1

    def add_sample(self, t_taken_s: float, z: np.ndarray) -> None:
        """A finite camera pose (mm, deg, base frame) stamped ``t_taken_s``; compared once the
        encoders cover its latest trial instant."""
        self._pending.append((float(t_taken_s), np.asarray(z, dtype=float)))

    def _model_at(self, t: np.ndarray, t_first: float, t_last: float) -> np.ndarray | None:
        """The model's poses interpolated at the instants ``t`` (None when the history does not
        cover ``t_first`` .. ``t_last``, the earliest and the latest of them)."""
        ts, M = self._ts[: self._n], self._ms[:, : self._n]
        if ts.size < 2 or t_first < ts[0] or t_last > ts[-1]:
            return None
        return np.column_stack([np.interp(t, ts, M[i]) for i in range(3)])

    def _compare(self, t: float, z: np.ndarray) -> None:
        prev, self._prev = self._prev, (t, z)
        if prev is None or not t > prev[0] or t - prev[0] > 0.5:
            return
        t_now, t_before = t + OFFSETS_S, prev[0] + OFFSETS_S  # (the frame before is the earlier)
        both = self._model_at(np.concatenate([t_now, t_before]), float(t_before[0]), float(t_now[-1]))
        if both is None:
            return
        now, before = both[:OFFSETS_S.size], both[OFFSETS_S.size:]
        dz = z - prev[1]
        dm = now - before
        r = dz[None, :] - dm
        r[:, 2] = (r[:, 2] + 180.0) % 360.0 - 180.0
        cost = np.minimum((r * r * self._w).sum(axis=1), CLIP)
        zero = _ZERO
        a = self._alpha
        self._cost = (1.0 - a) * self._cost + a * cost
        self._motion += float((dm[zero] ** 2 * self._w).sum())
        self._pairs += 1
        k = int(self._cost.argmin())
        offset = float(OFFSETS_S[k])
        if 0 < k < OFFSETS_S.size - 1:  # a parabola through the minimum and its neighbours
            c0, c1, c2 = self._cost[k - 1], self._cost[k], self._cost[k + 1]
            den = c0 - 2.0 * c1 + c2
            if den > 0:
                offset += 0.5 * (c0 - c2) / den * float(OFFSETS_S[1] - OFFSETS_S[0])
        med = _median(self._cost)
        informed = (self._motion >= MIN_MOTION and self._pairs >= MIN_PAIRS and 0 < k < OFFSETS_S.size - 1
                    and med - float(self._cost[k]) >= CONTRAST * med)
        self._state = TimeBaseState(float(offset), bool(informed), bool(informed and abs(offset) > TOLERANCE_S))
