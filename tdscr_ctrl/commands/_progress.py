"""Progress of a long ``tdscr`` job on stderr (``--quiet``: none), results stay on stdout.

:class:`Progress` is called with messages (it prefixes the elapsed time); inside
:meth:`Progress.working` a heartbeat line says what is still running whenever nothing was
said for ``every_s`` seconds (Ipopt, a benchmark section, a calibration fit: work whose
length is not known in advance); :meth:`Progress.bar` is a tqdm bar with its ETA for work
that is counted (poses, steps).
"""

from __future__ import annotations

import sys
import threading
import time
from contextlib import contextmanager

from tqdm import tqdm

HEARTBEAT_S = 3.0  #: the longest silence of a long job [s]


class Progress:
    def __init__(self, name: str, quiet: bool = False, every_s: float = HEARTBEAT_S, stream=None):
        self.name, self.quiet, self.every_s = name, bool(quiet), float(every_s)
        self.stream = stream if stream is not None else sys.stderr
        self.t0 = time.perf_counter()
        self._last = self.t0
        self._lock = threading.Lock()

    def elapsed_s(self) -> float:
        return time.perf_counter() - self.t0

    def __call__(self, msg: str) -> None:
        if self.quiet:
            return
        with self._lock:
            print(f"[{self.name} {self.elapsed_s():6.1f} s] {msg}", file=self.stream, flush=True)
            self._last = time.perf_counter()

    @contextmanager
    def working(self, what: str, eta_s: float | None = None):
        """A heartbeat while the block runs: ``still working: <what> (N s so far[, about M s left])``."""
        if self.quiet:
            yield self
            return
        stop = threading.Event()
        start = time.perf_counter()

        def beat():
            while not stop.wait(0.25):
                if time.perf_counter() - self._last >= self.every_s:
                    so_far = time.perf_counter() - start
                    left = ""
                    if eta_s:
                        left = (f", about {eta_s - so_far:.0f} s left" if so_far < eta_s
                                else ", longer than the estimate")
                    self(f"still working: {what} ({so_far:.0f} s so far{left})")

        th = threading.Thread(target=beat, name=f"tdscr-{self.name}-progress", daemon=True)
        th.start()
        try:
            yield self
        finally:
            stop.set()
            th.join()

    def bar(self, total: float, desc: str, unit: str = "it"):
        """A tqdm bar on stderr (disabled with --quiet); refreshed at least every second, with its ETA."""
        return tqdm(total=total, desc=desc, unit=unit, file=self.stream, disable=self.quiet, mininterval=1.0,
                    maxinterval=self.every_s, leave=False, dynamic_ncols=True)
