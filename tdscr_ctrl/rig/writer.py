"""Recording off the control thread: a writer thread behind a bounded queue (where the
writer cannot be its own process: rig/writer_process.py, the default of a real-time run).

:class:`ThreadedRecorder` has the recorder's ``log_step`` and ``log_pending(pending, sample,
score)`` (loop.PendingStep: the record less the scoring of the truth and the reference
sample, which happen on the writer thread); the control thread only puts the step into a
queue (``put_nowait``: it never waits). A writer thread takes them out, builds the
pending ones and hands the records to the real recorder (``RunRecorder.log_step``,
which builds and writes the batches). A step that finds the queue full is dropped and
counted (``dropped``); the recording then lacks that step (its reader sees a gap in the
step numbers). ``close()`` drains the queue and joins the thread; an error of the writer
is raised there, on the control thread, once the run is over.

*Idle gating* (rig/idle.py): with a ``gate``, the writer takes a step out of the queue only
while the control thread sleeps until its next period and the time left before it wakes
is longer than the writer's typical (median of the last 64) time per step; paused for
longer than ``starve_s`` it works anyway, and it does not wait for the gate at all while
``backlog_steps`` or more steps are queued (default a quarter of the queue): a loop that
seldom sleeps long enough (every step late) must not fill the queue and drop steps the
writer had the time to write. ``close()`` drains the queue without the gate.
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

    def __init__(self, recorder, max_queue_steps: int = 4096, *, gate=None, starve_s: float = 0.25,
                 backlog_steps: int | None = None):
        self.recorder = recorder
        self._q: queue.Queue = queue.Queue(maxsize=int(max_queue_steps))
        self.backlog_steps = max(1, int(max_queue_steps) // 4) if backlog_steps is None else int(backlog_steps)
        self.ungated = 0  # steps written without waiting for the gate (a backlog)
        self.dropped = 0
        self.written = 0
        self.error: BaseException | None = None
        self.gate = gate  # a rig.idle.IdleGate (None: write at once)
        self.starve_s = float(starve_s)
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

    def log_pending(self, pending, sample, score) -> None:
        """Queue a loop.PendingStep: its record is built on the writer thread."""
        self.log_step(_Deferred(lambda: pending.build(sample, score)))

    # ---- writer thread ------------------------------------------------------------------------
    def _wait_for_idle(self) -> None:
        g = self.gate
        if g is None:
            return
        t_start = time.perf_counter()
        while not self._closed:
            if self._q.qsize() + 1 >= self.backlog_steps:  # (+1: the step in hand) a backlog: write now
                self.ungated += 1
                return
            left = self.starve_s - (time.perf_counter() - t_start)
            if left <= 0:
                return
            if g.wait(min(left, 0.01)):  # (and look at the backlog again every 10 ms)
                cost = sorted(self._cost)[len(self._cost) // 2]
                if g.time_left_s() > cost:
                    return
                time.sleep(min(max(g.time_left_s(), 0.0), 0.01) + 1e-4)  # too little time left: the next sleep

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
        self.gate = None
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
