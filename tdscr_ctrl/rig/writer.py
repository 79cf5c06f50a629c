"""Recording off the control thread: a writer thread behind a bounded queue.

:class:`ThreadedRecorder` has the recorder's ``log_step`` and ``log_deferred(build)``;
the control thread only puts the step (or ``build``, a function that makes the step
record: the scoring of the truth and the reference sample happen there, loop._record)
into a queue (``put_nowait``: it never waits). A writer thread takes them out, builds
what was deferred and hands the records to the real recorder (``RunRecorder.log_step``,
which builds and writes the batches). A step that finds the queue full is dropped and
counted (``dropped``); the recording then lacks that step (its reader sees a gap in the
step numbers). ``close()`` drains the queue and joins the thread; an error of the writer
is raised there, on the control thread, once the run is over.

*Idle gating.* Python threads share one interpreter lock: a writer that works while the
control thread computes a step takes turns with it (every ``sys.getswitchinterval()``)
and stretches the step. So the control thread tells the writer when it sleeps until its
next period (:meth:`resume` with the time it wakes, :meth:`pause` when it is up again:
rig/monitor.TimedBackend.wait_until); the writer takes a step out of the queue only
while the control thread sleeps and the time left before it wakes is longer than the
writer's typical (median of the last 64) time per step. A writer paused for longer than
``starve_s`` works anyway (the loop never sleeps when every step is late: the queue
would only fill and drop).
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque

from ..errors import DataError

_STOP = object()


class ThreadedRecorder:
    """A non-blocking front of ``recorder`` (anything with ``log_step(StepRecord)``)."""

    def __init__(self, recorder, max_queue_steps: int = 4096, *, gated: bool = False, starve_s: float = 0.25):
        self.recorder = recorder
        self._q: queue.Queue = queue.Queue(maxsize=int(max_queue_steps))
        self.dropped = 0
        self.written = 0
        self.error: BaseException | None = None
        self.gated = bool(gated)
        self.starve_s = float(starve_s)
        self._idle = threading.Event()
        self._idle.set()
        self._wake_perf = float("inf")  # perf_counter time the control thread wakes (inf: not sleeping on a schedule)
        self._cost = deque([0.0], maxlen=64)  # the writer's recent times per step (s)
        self._thread = threading.Thread(target=self._run, name="tdscr-recording-writer", daemon=True)
        self._thread.start()
        self._closed = False

    # ---- control thread ---------------------------------------------------------------------
    def log_step(self, rec) -> None:
        if self.error is not None:  # the writer failed: keep the control thread going, count the loss
            self.dropped += 1
            return
        try:
            self._q.put_nowait(rec)
        except queue.Full:
            self.dropped += 1

    def log_deferred(self, build) -> None:
        """Queue ``build() -> StepRecord``: it is called on the writer thread."""
        self.log_step(_Deferred(build))

    def resume(self, sleep_s: float) -> None:
        """The control thread sleeps for about ``sleep_s``: the writer may work until it wakes."""
        if self.gated:
            self._wake_perf = time.perf_counter() + max(0.0, float(sleep_s))
            self._idle.set()

    def pause(self) -> None:
        """The control thread is computing: the writer waits (after the step it is writing)."""
        if self.gated:
            self._idle.clear()

    # ---- writer thread ------------------------------------------------------------------------
    def _wait_for_idle(self) -> None:
        if not self.gated:
            return
        t_start = time.perf_counter()
        while not self._closed:
            left = self.starve_s - (time.perf_counter() - t_start)
            if left <= 0 or (self._idle.wait(left) and self._room()):
                return
            if self._idle.is_set():  # asleep, but too little time left before it wakes: wait for the next sleep
                time.sleep(min(max(self._wake_perf - time.perf_counter(), 0.0), 0.01) + 1e-4)

    def _room(self) -> bool:
        cost = sorted(self._cost)[len(self._cost) // 2]
        return time.perf_counter() + cost < self._wake_perf

    def _run(self) -> None:
        while True:
            rec = self._q.get()
            if rec is _STOP:
                return
            self._wait_for_idle()
            if self.error is not None:
                self.dropped += 1
                continue
            t0 = time.perf_counter()
            try:
                if isinstance(rec, _Deferred):
                    rec = rec.build()
                self.recorder.log_step(rec)
                self.written += 1
            except BaseException as exc:  # kept and raised on the control thread by close()
                self.error = exc
            self._cost.append(time.perf_counter() - t0)

    def close(self, timeout_s: float = 60.0) -> None:
        """Write what is queued, stop the thread; raise the writer's error if it had one."""
        if self._closed:
            return
        self._closed = True
        self.gated = False
        self._idle.set()
        self._q.put(_STOP)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise DataError(f"recording: the writer thread did not finish within {timeout_s:g} s")
        if self.error is not None:
            raise DataError(f"recording: the writer thread failed: {self.error}") from self.error


class _Deferred:
    __slots__ = ("build",)

    def __init__(self, build):
        self.build = build
