"""When the control thread sleeps: the gate the helper threads of a real-time run work through.

Python threads share one interpreter lock. A helper thread (the recording writer, a
driver's receiver) that runs while the loop computes a step takes turns with it every
``sys.getswitchinterval()`` and stretches the step; one that runs while the loop sleeps
until its next period costs it nothing. The loop's actuator (rig/monitor.TimedBackend)
says :meth:`IdleGate.sleeping` before it sleeps (with how long) and :meth:`working` when it
is up again; helpers call :meth:`wait` before a piece of work. A helper never waits longer
than the timeout it gives (a loop that never sleeps, every step late, must not starve it).
"""

from __future__ import annotations

import math
import threading
import time


class IdleGate:
    """See the module docstring. ``enabled`` False (the default until a run starts): never closed."""

    def __init__(self):
        self._open = threading.Event()
        self._open.set()
        self.enabled = False
        self.wake_perf = math.inf  # perf_counter time the control thread wakes (inf: not sleeping on a schedule)

    def sleeping(self, sleep_s: float) -> None:
        """The control thread sleeps for about ``sleep_s``: helpers may work until it wakes."""
        self.wake_perf = time.perf_counter() + max(0.0, float(sleep_s))
        self._open.set()

    def working(self) -> None:
        """The control thread computes: helpers wait (after the piece of work they are in)."""
        if self.enabled:
            self.wake_perf = math.inf
            self._open.clear()

    def wait(self, timeout_s: float) -> bool:
        """Block until the control thread sleeps, at most ``timeout_s``; True if it does."""
        return self._open.wait(timeout_s)

    @property
    def is_open(self) -> bool:
        return self._open.is_set()

    def time_left_s(self) -> float:
        """How long the control thread still sleeps (inf when it is not on a schedule)."""
        return self.wake_perf - time.perf_counter()

    def release(self) -> None:
        """The run is over: open for good."""
        self.enabled = False
        self.wake_perf = math.inf
        self._open.set()
