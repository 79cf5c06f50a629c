"""Why a step of the control thread took long: what the scheduler, the collector and the memory did in it.

A real-time step that takes tens of milliseconds instead of one or two is rarely its own
computing: the thread was *runnable but not running* (preempted, or its CPU's real-time
budget used up: Linux throttles SCHED_FIFO tasks for the rest of each second once they
used ``sched_rt_runtime_us`` of it, 50 ms of 1 s by default), the interpreter's cyclic
garbage collector stopped every thread, or the step touched new memory (page faults).
:class:`StallProbe` reads, at the start and at the end of each step (rig/monitor.py):

- ``cpu_s``: the time the control thread ran on a CPU (``time.thread_time``): the step's own computing;
- ``desched_s``: the time it waited on a run queue (``/proc/self/task/<tid>/schedstat``, its second
  field, ns; Linux only, NaN elsewhere) — preemption and real-time throttling;
- derived (rig/monitor.stall_summary): the step's wall time less ``cpu_s`` and ``desched_s`` is time
  the thread was neither on a CPU nor runnable: with a voluntary switch in the step it slept
  (``blocked``: the interpreter lock, another thread of the process held it, or I/O); without one,
  Linux saw it run but did not count the time as its CPU time (``stolen``: in a virtual machine,
  the hypervisor ran something else on that CPU — steal time, excluded from a task's CPU time);
- ``invol`` / ``vol``: its involuntary / voluntary context switches (``getrusage(RUSAGE_THREAD)``;
  a voluntary one inside a step is a wait for the interpreter lock or I/O);
- ``faults``: its page faults, minor + major (same call);
- ``gc_s``: the time the collector ran in the step, on any thread (``gc.callbacks``), and
  the collections of the oldest generation (``gc_full``).

Each read costs a few microseconds (one ``pread`` of an open file, one ``getrusage``).
"""

from __future__ import annotations

import gc
import math
import os
import resource
import threading
import time

#: the fields of one step's sample, in order
FIELDS = ("cpu_s", "desched_s", "invol", "vol", "faults", "gc_s", "gc_full")


class GcClock:
    """Total collector time (s) and full collections since :meth:`install`, on every thread."""

    def __init__(self):
        self.total_s = 0.0
        self.full = 0
        self.count = 0
        self.longest_s = 0.0
        self._t0 = math.nan
        self._installed = False

    def _cb(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        if math.isnan(self._t0):
            return
        d = time.perf_counter() - self._t0
        self._t0 = math.nan
        self.total_s += d
        self.count += 1
        self.longest_s = max(self.longest_s, d)
        if info.get("generation") == 2:
            self.full += 1

    def install(self) -> None:
        if not self._installed:
            gc.callbacks.append(self._cb)
            self._installed = True

    def remove(self) -> None:
        if self._installed:
            try:
                gc.callbacks.remove(self._cb)
            except ValueError:
                pass
            self._installed = False


class StallProbe:
    """Per-thread counters of the calling thread (the control thread: :meth:`open` there)."""

    def __init__(self):
        self.gc = GcClock()
        self._fd = -1
        self._last = None

    def open(self) -> "StallProbe":
        """Start on the calling thread (its schedstat and rusage are the ones read)."""
        try:
            self._fd = os.open(f"/proc/self/task/{threading.get_native_id()}/schedstat", os.O_RDONLY)
        except (OSError, AttributeError):
            self._fd = -1
        self.gc.install()
        return self

    def close(self) -> None:
        self.gc.remove()
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def read(self) -> tuple:
        """The thread's counters now (cumulative), in the order of FIELDS."""
        run, wait = time.thread_time(), math.nan  # (schedstat's run time lags by up to a scheduler tick)
        if self._fd >= 0:
            try:
                wait = int(os.pread(self._fd, 128, 0).split()[1]) * 1e-9
            except (OSError, IndexError, ValueError):
                wait = math.nan
        try:
            ru = resource.getrusage(resource.RUSAGE_THREAD)
            invol, vol, faults = int(ru.ru_nivcsw), int(ru.ru_nvcsw), int(ru.ru_minflt + ru.ru_majflt)
        except (AttributeError, OSError):
            invol = vol = faults = 0
        return (run, wait, invol, vol, faults, self.gc.total_s, self.gc.full)

    @staticmethod
    def delta(a: tuple, b: tuple) -> tuple:
        """``b - a`` field by field (one step's share)."""
        return tuple(y - x for x, y in zip(a, b))

