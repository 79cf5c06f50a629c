"""The host's wall clock: ``time.monotonic`` from an epoch, and waiting for it.

Every real-time driver of this package keeps its time in this base (seconds since the
driver was opened); what the loop, the safety layer and the filter see is in it.
"""

from __future__ import annotations

import time


class WallClock:
    """Seconds of ``time.monotonic`` since construction; ``sleep_until`` blocks until a time."""

    def __init__(self):
        self.epoch_monotonic_s = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self.epoch_monotonic_s

    def from_monotonic(self, t_monotonic_s: float) -> float:
        return t_monotonic_s - self.epoch_monotonic_s

    def sleep_until(self, t_s: float) -> None:
        """Return once ``now() >= t_s`` (at once if it already is: a late loop is not slowed further)."""
        while True:
            left = t_s - self.now()
            if left <= 0.0:
                return
            time.sleep(left)
