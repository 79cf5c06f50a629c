"""Real-time scheduling of a real-time run: the control process ahead of everything else on the machine.

A rig's ``[deadline] realtime_priority = N`` (1..99; 0, the default: as every process)
puts every thread of the control process under Linux's ``SCHED_FIFO`` at priority N for
the run (rig/session.py): a runnable control thread then preempts every normal process,
so the load of the machine no longer makes the loop late, only its own computing does.
Every thread, not only the loop's: a driver's receiver thread holds the interpreter lock
in turns with the loop, and left at normal priority it could be preempted while holding
it (the loop would wait for it: priority inversion). Processes forked during the run (the
recording writer, rig/writer_process.py) start at normal priority (``SCHED_RESET_ON_FORK``).
The loop sleeps every period, and Linux keeps 5 % of every second for normal processes
(``sched_rt_runtime_us``), so a runaway loop cannot lock the machine up.

Without the permission (not root, no ``CAP_SYS_NICE``, another system) the run goes on at
normal priority and says why (:func:`raise_priority` returns the reason; the session
raises it as an alarm). :func:`restore` puts back what each thread had.

*CPU affinity* (``[deadline] control_cpus`` / ``helper_cpus``, :func:`pin`): Linux throttles
real-time tasks per CPU once they used ``sched_rt_runtime_us`` (950 ms) of a second there,
for the rest of that second (50 ms: measured as the control thread's ~50 ms stalls, runnable
but not running, rig/stalls.py). The control process uses 60-70 % of a core at 250 Hz; with the
device and the writer, also real-time, landing on the same core now and then, that core's
budget ran out. Pinned (the control process on one core, the writer and the device on the
other) no core's real-time share reaches the budget unless the loop's own computing fills
the second (seen once in a 20 s run at 250 Hz: 90 % of the core in the second before), and
the loop keeps its caches. The
driver's receiver thread stays with the loop: on the same core the interpreter lock passes
between them at once (put on the other core, the loop waited up to 14 ms for the lock while
the receiver was stalled there, and camera frames came ~50 ms late). :func:`pin` sets every
thread of this process (threads started later inherit it); :func:`unpin` restores.
"""

from __future__ import annotations

import os


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]  # (no /proc: this thread only)


def raise_priority(priority: int) -> tuple[dict, str]:
    """Every thread of this process to SCHED_FIFO at ``priority``: (what to restore, "" or why not)."""
    if not priority:
        return {}, ""
    if not hasattr(os, "SCHED_FIFO"):
        return {}, "real-time scheduling: not available on this system; the loop runs at normal priority"
    saved: dict = {}
    policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
    try:
        for tid in _threads():
            saved[tid] = (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority)
            os.sched_setscheduler(tid, policy, os.sched_param(int(priority)))
    except (OSError, ProcessLookupError) as exc:
        restore(saved)
        return {}, (f"real-time scheduling: SCHED_FIFO {priority} refused ({exc.strerror or exc}); "
                    "the loop runs at normal priority")
    return saved, ""


def restore(saved: dict) -> None:
    """Give every thread back the policy it had (threads started since: normal scheduling)."""
    if not saved:
        return
    for tid in _threads():
        policy, prio = saved.get(tid, (os.SCHED_OTHER, 0))
        try:
            os.sched_setscheduler(tid, policy & ~getattr(os, "SCHED_RESET_ON_FORK", 0), os.sched_param(prio))
        except (OSError, ProcessLookupError):
            pass


def pin(cpus) -> tuple[dict, str]:
    """Every thread of this process to the CPUs ``cpus`` (empty: unchanged): (what to restore, "" or why not)."""
    cpus = {int(c) for c in cpus or ()}
    if not cpus:
        return {}, ""
    if not hasattr(os, "sched_setaffinity"):
        return {}, "CPU affinity: not available on this system; the loop runs on every CPU"
    have = os.sched_getaffinity(0)
    if not cpus <= have:
        return {}, (f"CPU affinity: CPU(s) {sorted(cpus - have)} not available (this process may use "
                    f"{sorted(have)}); the loop runs on every CPU it may use")
    saved: dict = {}
    try:
        for tid in _threads():
            saved[tid] = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, cpus)
    except (OSError, ProcessLookupError) as exc:
        unpin(saved)
        return {}, f"CPU affinity: CPUs {sorted(cpus)} refused ({exc.strerror or exc}); the loop runs on every CPU"
    return saved, ""


def unpin(saved: dict) -> None:
    """Give the threads :func:`pin` moved back the CPUs they had."""
    for tid, cpus in (saved or {}).items():
        try:
            os.sched_setaffinity(tid, cpus)
        except (OSError, ProcessLookupError):
            pass


def policy_name(tid: int = 0) -> str:
    """The scheduling policy of a thread, e.g. "SCHED_FIFO 50" (for reports and tests)."""
    p = os.sched_getscheduler(tid) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    name = {getattr(os, k): k for k in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
            if hasattr(os, k)}.get(p, str(p))
    return f"{name} {os.sched_getparam(tid).sched_priority}"

