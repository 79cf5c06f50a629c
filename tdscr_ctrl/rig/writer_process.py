"""Recording in its own process: the writer no longer shares the control process's interpreter lock.

During a real-time run (rig/session.py) :class:`ProcessRecorder` stands in for
recording.sink.RunRecorder. ``log_static`` is kept until :meth:`ProcessRecorder.start`
forks the writer process (``os.fork`` through multiprocessing's "fork" context: the
child inherits the run's reference sampler and scorer, which are closures and cannot be
pickled), which opens the real RunRecorder, logs the static data and then, step by step,
builds each record (the scoring of the truth and the reference sample:
loop.PendingStep.build) and writes it with RunRecorder's flush semantics.

The control thread's share, per step (``log_pending``): the step's plain data are kept in
a batch; every ``batch_steps`` steps the batch is pickled and written to a pipe that never
blocks (``O_NONBLOCK``; what the pipe cannot take yet waits in a bounded backlog, written
at the next batch). A batch that finds ``max_backlog_steps`` steps waiting is dropped and
counted (``dropped``; the recording then lacks those steps, its reader sees a gap in the
step numbers). With :meth:`defer_to_idle` (a real-time run: rig/session.py) the batch is
not pickled inside a step but in the loop's sleep: the loop's actuator (rig/monitor.TimedBackend)
calls :meth:`idle` with the time it is about to sleep, and as many of the batch's steps go as
their pickling (estimated from the hand-offs so far) fits in that time with ``IDLE_MARGIN_S`` to
spare; a batch that reached ``idle_batch_steps`` (a loop too late to sleep) goes inside the step. Every
hand-off's wall time and where it happened are kept (:meth:`handoff_summary`). ``cpus``: the CPUs the writer runs on (rig/priority.pin; the session gives it the
rig's ``[deadline] helper_cpus``). ``realtime_priority``: the writer's own SCHED_FIFO priority (the session
gives it 1 when the control process runs under real-time scheduling, rig/priority.py:
the loop and the device come first, the writer before the machine's other processes; at
normal priority, on a loaded machine, it fell behind and dropped steps); 0: normal.

Crash safety: the writer sees the end of the pipe when the control process ends in any
way (a SIGKILL included) and then writes what it has and closes the file
(``/run/end``: "interrupted: ..."): a SIGKILL of the control process loses at most the
unsent batch and the backlog; SIGINT/SIGTERM of the process group are the control
process's (the writer ignores them and writes to the end). ``close()`` sends the rest,
waits for the writer and raises its error (DataError) on the control thread, once the
run is over. Without :meth:`start` (a run that never reached its loop) everything is
written in this process (a plain RunRecorder).
"""

from __future__ import annotations

import atexit
import copyreg
import fcntl
import io
import multiprocessing as mp
import os
import pickle
import select
import signal
import struct
import time
from collections import deque

import numpy as np

from ..errors import DataError
from ..recording.sink import RunRecorder
from .priority import pin, raise_priority

_LEN = struct.Struct("<Q")  # frame header: the pickled message's length (bytes)
#: the pipe's buffer is raised to this (Linux F_SETPIPE_SZ; the default is 64 KiB), a few seconds of steps
PIPE_BYTES = 1 << 20
#: close() waits this long for the writer to finish the file
CLOSE_TIMEOUT_S = 60.0
#: a hand-off in the loop's sleep leaves at least this much of the sleep (s) (ProcessRecorder.idle)
IDLE_MARGIN_S = 3e-4
#: the first estimate of a hand-off's cost per step (s), before one was measured
FIRST_COST_PER_STEP_S = 2e-4
_OPEN: set["ProcessRecorder"] = set()


@atexit.register
def _end_open_writers() -> None:
    """At interpreter exit the writers get the end of their pipe (and close their files) before
    multiprocessing joins them."""
    for r in list(_OPEN):
        r._close_pipe()


def fork_available() -> bool:
    """Whether this platform can fork the writer (multiprocessing's "fork" start method)."""
    return "fork" in mp.get_all_start_methods()


class ProcessRecorder:
    """See the module docstring. ``task_name`` and ``logs_dir`` as RunRecorder's."""

    __exit__ = RunRecorder.__exit__  # the same statuses as the recorder it stands in for

    def __init__(self, task_name: str, logs_dir="logs", *, batch_steps: int = 8, max_backlog_steps: int = 4096,
                 realtime_priority: int = 0, cpus: tuple[int, ...] = (), idle_batch_steps: int = 16):
        self.task_name, self.logs_dir = str(task_name), logs_dir
        self.batch_steps = max(1, int(batch_steps))
        self.idle_batch_steps = max(1, int(idle_batch_steps))  # deferred: a batch this long goes inside a step
        self._deferred = False  # defer_to_idle: batches go in the loop's sleep (idle)
        self._cost_per_step_s = FIRST_COST_PER_STEP_S  # a hand-off's pickling and write, per step (running estimate)
        self.handoffs: list[tuple[float, bool]] = []  # per hand-off of a batch: (wall s, in the loop's sleep)
        self.max_backlog_steps = max(1, int(max_backlog_steps))
        self.realtime_priority = int(realtime_priority)
        self.cpus = tuple(cpus)  # the writer process's CPUs (rig/priority.pin; (): those of the control process)
        self.dropped = 0  # steps the backlog could not take
        self.sent = 0  # steps handed to the pipe
        self.written = 0  # steps the writer wrote (known once closed)
        self.writer_cpu_s = float("nan")  # the writer process's CPU time (known once closed)
        self._calls: list = []  # (method, args, kwargs) before the writer started
        self._batch: list = []
        self._backlog: deque = deque()  # (frame bytes, steps in it)
        self._backlog_steps = 0
        self._offset = 0  # bytes of the backlog's first frame already written
        self._proc = None
        self._fd = -1
        self._result = None
        self._path = None
        self._local: RunRecorder | None = None  # never started: the recording is written in this process
        self._sample = self._score = None
        self._closed = False
        self.error = ""

    # ---- before the run ---------------------------------------------------------------------
    def log_static(self, *args, **kwargs) -> None:
        self._call("log_static", args, kwargs)

    def start(self, sample, score) -> None:
        """Fork the writer (it inherits ``sample(t) -> (ref, u)`` and ``score(t, truth_world)``, the
        functions every step's record is built with) and wait until it has opened the file."""
        if self._proc is not None or self._local is not None or self._closed:
            raise DataError("recording: the writer process was started already (or the recording is closed)")
        self._sample, self._score = sample, score
        ctx = mp.get_context("fork")
        r, w = os.pipe()
        res_r, res_w = ctx.Pipe(duplex=False)
        try:
            fcntl.fcntl(w, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        except (OSError, AttributeError):  # not Linux, or above /proc/sys/fs/pipe-max-size: the default
            pass
        self._proc = ctx.Process(target=_writer_main, name="tdscr-recording-writer",
                                 args=(r, w, res_w, self.task_name, self.logs_dir, self._calls, sample, score,
                                       self.realtime_priority, self.cpus))
        self._proc.start()
        os.close(r)
        res_w.close()
        self._result, self._calls = res_r, []
        self._fd = w
        os.set_blocking(w, False)
        _OPEN.add(self)
        kind, *rest = self._receive(CLOSE_TIMEOUT_S)
        if kind != "path":
            self._close_pipe()
            self._proc.join(CLOSE_TIMEOUT_S)
            raise DataError(f"recording: the writer process could not open the recording: {rest[0]}")
        self._path = rest[0]

    # ---- control thread -----------------------------------------------------------------------
    def log_pending(self, pending, sample, score) -> None:
        """One step's data (loop.PendingStep: picklable); its record is built in the writer with
        the ``sample`` and ``score`` it was started with."""
        if self._proc is None:
            self._local_recorder().log_step(pending.build(sample, score))
            return
        if sample != self._sample or score != self._score:
            raise DataError("recording: a step was logged with another sampler or scorer than the writer process "
                            "was started with")
        self._batch.append(pending)
        if len(self._batch) >= (self.idle_batch_steps if self._deferred else self.batch_steps):
            self._handoff(in_sleep=False)

    def defer_to_idle(self) -> None:
        """Hand the batches over in the loop's sleep (:meth:`idle`), not inside its steps."""
        self._deferred = True

    def idle(self, sleep_s: float) -> None:
        """The loop is about to sleep ``sleep_s``: hand the batch over if that fits (module docstring)."""
        if self._proc is None or self._fd < 0:
            return
        n = min(len(self._batch), int((sleep_s - IDLE_MARGIN_S) / self._cost_per_step_s)) if self._batch else 0
        if n > 0:
            self._handoff(in_sleep=True, n=n)
        elif self._backlog:
            self._pump()

    def handoff_summary(self) -> dict:
        """The hand-offs of batches so far: how many in the loop's sleep and inside a step, and the
        wall time of each (s: median, p99, max) of both."""
        if not self.handoffs:
            return {}
        d = np.array([h[0] for h in self.handoffs], float)
        return {"in_sleep": int(sum(1 for h in self.handoffs if h[1])),
                "in_step": int(sum(1 for h in self.handoffs if not h[1])),
                "wall_s": (float(np.median(d)), float(np.percentile(d, 99)), float(d.max()))}

    def _handoff(self, in_sleep: bool, n: int | None = None) -> None:
        """Hand over the batch's first ``n`` steps (None: all), timed."""
        n = len(self._batch) if n is None else n
        rest, self._batch = self._batch[n:], self._batch[:n]
        t = time.perf_counter()
        self._send_batch()
        d = time.perf_counter() - t
        self._batch = rest
        self.handoffs.append((d, in_sleep))
        self._cost_per_step_s = 0.8 * self._cost_per_step_s + 0.2 * d / n

    def log_step(self, rec) -> None:
        """A finished StepRecord (no scoring left to do)."""
        if self._proc is None:
            self._local_recorder().log_step(rec)
            return
        self._batch.append(_Built(rec))
        if len(self._batch) >= (self.idle_batch_steps if self._deferred else self.batch_steps):
            self._handoff(in_sleep=False)

    # ---- after the run --------------------------------------------------------------------------
    def flush(self) -> None:
        """Hand the unsent steps to the writer now (the loop has ended)."""
        if self._proc is not None:
            self._send_batch(force=True)

    def log_report(self, report: dict) -> None:
        self._call("log_report", (report,), {})

    def close(self, status: str = "completed") -> None:
        """Send what is left, let the writer finish the file, raise its error (DataError) if it had one."""
        if self._closed:
            return
        self._closed = True
        if self._proc is None:
            self._local_recorder().close(status)
            return
        try:
            self._send_batch(force=True)
            self._frame(("close", str(status)), 0, force=True)
            self._drain(CLOSE_TIMEOUT_S)
        finally:
            self._close_pipe()
        got = self._receive(CLOSE_TIMEOUT_S)
        self._proc.join(CLOSE_TIMEOUT_S)
        if self._proc.is_alive():
            self._proc.terminate()
        self._result.close()
        if got[0] == "ok":
            self.written, self.writer_cpu_s = int(got[1]), float(got[2])
            return
        self.written = int(got[2]) if len(got) > 2 else 0
        self.error = str(got[1])
        raise DataError(f"recording: the writer process failed: {self.error}")

    @property
    def path(self):
        if self._proc is None:
            return self._local_recorder().path
        return self._path

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "ProcessRecorder":
        return self

    # ---- internals ------------------------------------------------------------------------------
    def _local_recorder(self) -> RunRecorder:
        if self._local is None:
            self._local = RunRecorder(self.task_name, self.logs_dir)
            for name, args, kwargs in self._calls:
                getattr(self._local, name)(*args, **kwargs)
            self._calls = []
        return self._local

    def _call(self, name: str, args, kwargs) -> None:
        if self._local is not None:
            getattr(self._local, name)(*args, **kwargs)
        elif self._proc is None:
            self._calls.append((name, args, kwargs))
        else:
            self._send_batch(force=True)
            self._frame(("call", name, args, kwargs), 0, force=True)
            self._drain(CLOSE_TIMEOUT_S)

    def _send_batch(self, force: bool = False) -> None:
        if not self._batch:
            return
        batch, self._batch = self._batch, []
        self._frame(("steps", batch), len(batch), force=force)

    def _frame(self, msg, n_steps: int, force: bool = False) -> None:
        if self._fd < 0:  # the writer is gone (its error is raised by close)
            self.dropped += n_steps
            return
        if not force and self._backlog_steps + n_steps > self.max_backlog_steps:
            self.dropped += n_steps
            self._pump()
            return
        data = _dumps(msg)
        self._backlog.append((_LEN.pack(len(data)) + data, n_steps))
        self._backlog_steps += n_steps
        self.sent += n_steps
        self._pump()

    def _pump(self) -> None:
        """Write as much of the backlog as the pipe takes now (never waits)."""
        while self._backlog:
            frame, n = self._backlog[0]
            try:
                k = os.write(self._fd, memoryview(frame)[self._offset:])
            except BlockingIOError:
                return
            except (BrokenPipeError, OSError):  # the writer ended: its error comes with close()
                self.dropped += self._backlog_steps
                self.sent -= self._backlog_steps
                self._backlog.clear()
                self._backlog_steps = 0
                self._close_pipe()
                return
            self._offset += k
            if self._offset >= len(frame):
                self._backlog.popleft()
                self._backlog_steps -= n
                self._offset = 0

    def _drain(self, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        while self._backlog and self._fd >= 0:
            left = end - time.monotonic()
            if left <= 0:
                raise DataError(f"recording: the writer process took no data for {timeout_s:g} s")
            select.select([], [self._fd], [], min(left, 0.5))
            self._pump()

    def _close_pipe(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        _OPEN.discard(self)

    def _receive(self, timeout_s: float):
        try:
            if self._result.poll(timeout_s):
                return self._result.recv()
        except (EOFError, OSError):
            pass
        return ("error", "the writer process ended without a word (killed?)", 0)


def _array(values, dtype: str, shape: tuple) -> np.ndarray:
    return np.array(values, dtype=dtype).reshape(shape)


def _reduce_array(a: np.ndarray):
    return _array, (a.tolist(), a.dtype.str, a.shape)


#: small arrays as lists: numpy's own pickling costs ~10x more per (3,) array, on the control thread
_TABLE = copyreg.dispatch_table.copy()
_TABLE[np.ndarray] = _reduce_array


def _dumps(msg) -> bytes:
    f = io.BytesIO()
    p = pickle.Pickler(f, protocol=pickle.HIGHEST_PROTOCOL)
    p.dispatch_table = _TABLE
    p.dump(msg)
    return f.getvalue()


class _Built:
    """A StepRecord that needs no building (ProcessRecorder.log_step)."""

    __slots__ = ("rec",)

    def __init__(self, rec):
        self.rec = rec

    def build(self, sample, score):
        return self.rec


def _batch_scorer(score):
    """``score_many`` of a score that is the ``step`` of a scorer with ``step_many`` (scoring.PathScorer), else None."""
    owner = getattr(score, "__self__", None)
    if getattr(score, "__func__", None) is getattr(type(owner), "step", object()):
        return getattr(owner, "step_many", None)
    return None


def _build(steps: list, sample, score, many) -> list:
    """The records of a batch: a batch of loop.PendingSteps at once when the scorer scores batches."""
    kind = type(steps[0]) if steps else None
    if many is not None and hasattr(kind, "build_many") and all(type(p) is kind for p in steps):
        return kind.build_many(steps, sample, many)
    return [p.build(sample, score) for p in steps]


#: after building what the pipe held the writer waits this long (s) before it reads again: the control
#: thread hands over a step or two per period (ProcessRecorder.idle); built as they came they cost the writer
#: 0.70-0.74 ms of CPU a step, gathered for 0.1 s 0.41-0.45 (2000 steps at 250 Hz, interleaved); the pipe
#: holds seconds of steps
GATHER_S = 0.1
#: the writer builds at most this many steps at once (it takes what the pipe holds: the further behind, the
#: larger its batches, the cheaper each step)
MAX_BUILD_STEPS = 256


def _messages(fd: int):
    """The messages of the pipe, in order; consecutive "steps" messages that are already in the pipe come
    joined into one (up to MAX_BUILD_STEPS); None once the pipe ended (a cut-off frame is lost)."""
    buf, steps = bytearray(), []
    while True:
        frames, n = [], 0
        while len(buf) - n >= _LEN.size and len(buf) - n - _LEN.size >= _LEN.unpack_from(buf, n)[0]:
            size = _LEN.unpack_from(buf, n)[0]
            frames.append(bytes(buf[n + _LEN.size:n + _LEN.size + size]))
            n += _LEN.size + size
        del buf[:n]
        for body in frames:
            msg = pickle.loads(body)
            if msg[0] == "steps":
                steps += msg[1]
                if len(steps) >= MAX_BUILD_STEPS:
                    yield ("steps", steps)
                    steps = []
                continue
            if steps:
                yield ("steps", steps)
                steps = []
            yield msg
        if steps and not select.select([fd], [], [], 0)[0]:  # nothing more waiting: build what came
            yield ("steps", steps)
            steps = []
            time.sleep(GATHER_S)  # (then what came meanwhile is built at once: fewer, larger builds)
        data = os.read(fd, PIPE_BYTES)
        if not data:
            if steps:
                yield ("steps", steps)
            yield None
            return
        buf += data


def _writer_main(r: int, w: int, result, task_name, logs_dir, calls, sample, score, priority: int,
                 cpus: tuple = ()) -> None:
    """The writer process: open the recording, replay the static calls, write every step until told to close
    (or until the pipe ends: the control process is gone)."""
    os.close(w)  # (the parent's end: else the pipe never ends)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the process group's signals are the control process's
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise_priority(priority)  # (refused: normal priority; the threads rerun starts inherit it)
    pin(cpus)  # (refused or absent: the CPUs it was forked with; inherited by rerun's threads too)
    written = 0
    many = _batch_scorer(score)
    try:
        rec = RunRecorder(task_name, logs_dir)
    except BaseException as exc:
        result.send(("error", f"{type(exc).__name__}: {exc}", 0))
        return
    result.send(("path", rec.path))
    try:
        for name, args, kwargs in calls:
            getattr(rec, name)(*args, **kwargs)
        for msg in _messages(r):
            if msg is None:  # the pipe ended: the control process is gone
                rec.close("interrupted: the control process ended without closing the recording")
                break
            if msg[0] == "steps":
                for x in _build(msg[1], sample, score, many):
                    rec.log_step(x)
                    written += 1
            elif msg[0] == "call":
                getattr(rec, msg[1])(*msg[2], **msg[3])
            else:  # ("close", status)
                rec.close(msg[1])
                break
    except BaseException as exc:
        try:
            rec.close(f"error: recording writer: {type(exc).__name__}: {exc}")
        finally:
            result.send(("error", f"{type(exc).__name__}: {exc}", written))
        return
    cpu = os.times()
    result.send(("ok", written, cpu.user + cpu.system))
