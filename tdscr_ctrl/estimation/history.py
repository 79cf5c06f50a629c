"""The estimator's short memory: per control step the model pose, the cumulative model-error
variance, the model-pose noise and the tendon positions, so that a late camera sample is
applied at the instant it was taken (interpolated between the two buffered steps around it)."""

from __future__ import annotations

from bisect import bisect_right
from typing import Callable

import numpy as np


class StepHistory:
    """Buffered control steps (time-ordered): ``t`` (s), model pose ``m`` (mm, deg), cumulative
    model-error variance ``C`` (8,), model-pose noise ``Qe`` (3x3), drive-side tendon position
    ``q`` and the tendon position the model used ``qt`` (mm).

    A step rewritten after the fact (a flip the camera placed in the past) may keep its model
    pose to be solved (:meth:`mark`): ``resolve(qt, directions) -> pose | None`` solves it when a
    camera sample is applied next to it (:meth:`at`), so that a flip costs the solves of the steps
    the camera samples fall between, not of every buffered step."""

    def __init__(self, resolve: Callable[[np.ndarray, np.ndarray], np.ndarray | None] | None = None) -> None:
        self.t: list[float] = []
        self.m: list[np.ndarray] = []
        self.C: list[np.ndarray] = []
        self.Qe: list[np.ndarray] = []
        self.q: list[np.ndarray] = []
        self.qt: list[np.ndarray] = []
        self.todo: list[np.ndarray | None] = []  # per step: the directions its pose is still to be solved with
        self.resolve = resolve

    def __bool__(self) -> bool:
        return bool(self.t)

    def append(self, t: float, m: np.ndarray, C: np.ndarray, Qe: np.ndarray, q: np.ndarray, qt: np.ndarray) -> None:
        self.t.append(t)
        self.m.append(m)
        self.C.append(C)
        self.Qe.append(Qe)
        self.q.append(q)
        self.qt.append(qt)
        self.todo.append(None)

    def mark(self, i: int, qt: np.ndarray, directions: np.ndarray) -> None:
        """Step ``i`` is the model at tendon positions ``qt`` with ``directions`` from now on; its
        pose is solved when it is read (:meth:`at`)."""
        self.qt[i] = qt
        self.todo[i] = np.array(directions, dtype=float)

    def _fresh(self, i: int) -> None:
        s = self.todo[i]
        if s is not None:
            self.todo[i] = None
            pose = self.resolve(self.qt[i], s)
            if pose is not None:
                self.m[i] = pose

    @property
    def last(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(m, C, Qe) of the newest step."""
        return self.m[-1], self.C[-1], self.Qe[-1]

    def lerp_q(self, buf: list, t: float) -> np.ndarray:
        """``buf`` (``self.q`` or ``self.qt``) at time ``t``, linear between the buffered steps."""
        i = bisect_right(self.t, t) - 1
        if i < 0:
            return buf[0]
        if i >= len(self.t) - 1:
            return buf[-1]
        w = (t - self.t[i]) / (self.t[i + 1] - self.t[i])
        return buf[i] + w * (buf[i + 1] - buf[i])

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Model pose, cumulative C and Q_e at time t, linear between the buffered steps."""
        i = bisect_right(self.t, t) - 1
        if i >= len(self.t) - 1:
            self._fresh(len(self.t) - 1)
            return self.m[-1], self.C[-1], self.Qe[-1]
        self._fresh(max(i, 0))
        self._fresh(i + 1)
        t0, t1 = self.t[i], self.t[i + 1]
        w = (t - t0) / (t1 - t0)
        lerp = lambda a, b: a + w * (b - a)  # noqa: E731
        # a reversal is detected at a step: a sample taken before that step is before it
        C = lerp(self.C[i], self.C[i + 1]) if self.C[i][6] == self.C[i + 1][6] else self.C[i]
        return lerp(self.m[i], self.m[i + 1]), C, lerp(self.Qe[i], self.Qe[i + 1])

    def since(self, t0: float) -> range:
        """Indices of the buffered steps after ``t0``."""
        return range(bisect_right(self.t, t0), len(self.t))

    def trim(self, t_min: float) -> None:
        """Forget the steps before ``t_min`` (keeping one at or before it), in blocks (amortised O(1))."""
        n = bisect_right(self.t, t_min) - 1
        if n > 64:
            del self.t[:n], self.m[:n], self.C[:n], self.Qe[:n], self.q[:n], self.qt[:n], self.todo[:n]
