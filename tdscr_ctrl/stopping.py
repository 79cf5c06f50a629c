"""Stop requests from the operating system: SIGINT and SIGTERM end a closed-loop run cleanly.

While :func:`stop_on_signals` is active, SIGINT and SIGTERM do not interrupt the program
where it happens to be (half-way through a recorder batch, say); they set a
:class:`StopRequest` that the loop reads once per control period: it holds the catheter,
leaves the loop, and the recording is closed with its footer. The command then exits
with ``128 + signal number`` (130 for SIGINT, 143 for SIGTERM), as a shell expects.

OSQP catches SIGINT itself while it solves and returns the status ``interrupted``: the
MPC reports that as a *stop* (``stop:interrupted``), and the loop turns it into the same
request (:meth:`StopRequest.request` with SIGINT).
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from dataclasses import dataclass

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@dataclass
class StopRequest:
    """Set once a stop was asked for: ``signal_name`` ("SIGINT", "SIGTERM"; "" while running)."""

    signum: int = 0
    signal_name: str = ""
    count: int = 0  # how many stop signals arrived

    @property
    def requested(self) -> bool:
        return self.signum != 0

    def request(self, signum: int) -> None:
        self.count += 1
        if not self.signum:
            self.signum = int(signum)
            self.signal_name = signal.Signals(signum).name

    @property
    def exit_code(self) -> int:
        """128 + the signal number (0 when no stop was requested)."""
        return 128 + self.signum if self.signum else 0


@contextmanager
def stop_on_signals(stop: StopRequest | None = None):
    """Within the block, SIGINT and SIGTERM set ``stop`` (yielded) instead of interrupting;
    the previous handlers come back afterwards. Outside the main thread (where Python
    cannot install handlers) the block runs with the handlers as they are."""
    stop = stop if stop is not None else StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS}

    def handler(signum, frame):
        stop.request(signum)

    for s in STOP_SIGNALS:
        signal.signal(s, handler)
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def exit_code_for(signal_name: str) -> int:
    """The exit code of a run stopped by ``signal_name`` ("SIGINT" -> 130, "SIGTERM" -> 143)."""
    return 128 + signal.Signals[signal_name].value
