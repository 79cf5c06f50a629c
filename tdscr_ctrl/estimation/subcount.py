"""Sub-count encoder reading (optional, ``FilterSettings.encoder_fit_steps``; docs/estimation.md)."""

from __future__ import annotations

from collections import deque

import numpy as np


class SubcountFit:
    """Where inside its count each encoder is now (mm, within +-half a count), and the share
    of the quantisation variance left: a least-squares line through the last ``steps``
    readings, evaluated now and clipped to the count the encoder shows.

    A drive at rest (or creeping, less than a count per step) gets 0 and the full variance: its
    count errors are one and the same. A moving one gets the ramp the staircase of counts
    samples; with independent count errors the line's end point keeps
    ``1/n + (n-1)^2/4 / sum((i - mean)^2)`` of the variance (0.42 for n = 8). ``steps`` < 3: off.
    """

    def __init__(self, steps: int, count_mm: float):
        self.steps = int(steps)
        self.count_mm = float(count_mm)
        self._hist: deque[tuple[float, np.ndarray]] = deque(maxlen=max(self.steps, 1))
        self._const: tuple[np.ndarray, np.ndarray] | None = None  # (zero, one) while the fit is off
        i = np.arange(max(self.steps, 3))  # with independent count errors, the share of their variance the fit keeps
        self.share = 1.0 / i.size + ((i.size - 1) / 2.0) ** 2 / float(np.sum((i - i.mean()) ** 2))

    def _off(self, q_enc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self._const
        if c is None or c[0].shape != q_enc.shape:
            zero, full = np.zeros_like(q_enc), np.ones_like(q_enc)
            zero.flags.writeable = full.flags.writeable = False
            c = self._const = (zero, full)
        return c

    @property
    def on(self) -> bool:
        return self.steps >= 3

    def __call__(self, q_enc: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        n = self.steps
        if n < 3:  # (off: nothing to correct; read-only arrays, the same every step)
            return self._off(q_enc)
        zero, full = np.zeros_like(q_enc), np.ones_like(q_enc)
        self._hist.append((t, q_enc.copy()))
        if len(self._hist) < n:
            return zero, full
        ts = np.array([h[0] for h in self._hist]) - t
        qs = np.array([h[1] for h in self._hist]) - q_enc
        A = np.column_stack([np.ones_like(ts), ts])
        (c0, slope) = np.linalg.lstsq(A, qs, rcond=None)[0]
        dt = (ts[-1] - ts[0]) / (n - 1)
        moving = np.abs(slope) * dt >= self.count_mm
        half = 0.5 * self.count_mm
        return np.where(moving, np.clip(c0, -half, half), 0.0), np.where(moving, self.share, 1.0)
