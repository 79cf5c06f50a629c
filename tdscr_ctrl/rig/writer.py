"""Recording off the control thread: a writer thread behind a bounded queue.

:class:`ThreadedRecorder` has the recorder's ``log_step``; the control thread only puts
the step record into a queue (``put_nowait``: it never waits). A writer thread takes
them out and hands them to the real recorder (``RunRecorder.log_step``, which builds and
writes the batches). A step that finds the queue full is dropped and counted
(``dropped``); the recording then lacks that step (its reader sees a gap in the step
numbers). ``close()`` drains the queue and joins the thread; an error of the writer is
raised there, on the control thread, once the run is over.
"""

from __future__ import annotations

import queue
import threading

from ..errors import DataError

_STOP = object()


class ThreadedRecorder:
    """A non-blocking front of ``recorder`` (anything with ``log_step(StepRecord)``)."""

    def __init__(self, recorder, max_queue_steps: int = 4096):
        self.recorder = recorder
        self._q: queue.Queue = queue.Queue(maxsize=int(max_queue_steps))
        self.dropped = 0
        self.written = 0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="tdscr-recording-writer", daemon=True)
        self._thread.start()
        self._closed = False

    def log_step(self, rec) -> None:
        if self.error is not None:  # the writer failed: keep the control thread going, count the loss
            self.dropped += 1
            return
        try:
            self._q.put_nowait(rec)
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        while True:
            rec = self._q.get()
            if rec is _STOP:
                return
            if self.error is not None:
                self.dropped += 1
                continue
            try:
                self.recorder.log_step(rec)
                self.written += 1
            except BaseException as exc:  # kept and raised on the control thread by close()
                self.error = exc

    def close(self, timeout_s: float = 30.0) -> None:
        """Write what is queued, stop the thread; raise the writer's error if it had one."""
        if self._closed:
            return
        self._closed = True
        self._q.put(_STOP)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise DataError(f"recording: the writer thread did not finish within {timeout_s:g} s")
        if self.error is not None:
            raise DataError(f"recording: the writer thread failed: {self.error}") from self.error
