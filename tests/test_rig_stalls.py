"""What stalls a real-time step (rig/stalls.py, monitor.stall_summary) and where the loop runs
(rig/priority.pin, a rig file's control_cpus / helper_cpus, the device's --cpus): no timing assertions."""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from tdscr_ctrl.errors import DescriptionError
from tdscr_ctrl.rig.config import DeadlineSettings, load_rig, parse_rig
from tdscr_ctrl.rig.monitor import LONG_STEP_S, StepMonitor, stall_summary
from tdscr_ctrl.rig.priority import pin, unpin
from tdscr_ctrl.rig.stalls import FIELDS, StallProbe

ROOT = Path(__file__).resolve().parents[1]
linux = pytest.mark.skipif(not Path("/proc/self/task").exists() or not hasattr(os, "sched_setaffinity"),
                           reason="Linux counters")


def _field(row, name):
    return row[FIELDS.index(name)]


def test_the_probe_counts_the_collector_and_the_threads_sleeps():
    p = StallProbe().open()
    try:
        a = p.read()
        junk = [[i] for i in range(20000)]
        for j in junk:
            j.append(j)  # cycles: only the collector frees them
        del junk
        gc.collect()
        threading.Event().wait(0.01)  # a voluntary switch
        b = p.read()
    finally:
        p.close()
    d = p.delta(a, b)
    assert len(d) == len(FIELDS)
    assert _field(d, "gc_s") > 0 and _field(d, "gc_full") >= 1  # gc.collect() is a full collection
    assert _field(d, "cpu_s") > 0
    if Path("/proc/self/task").exists():
        assert _field(d, "vol") >= 1 and _field(d, "desched_s") >= 0
    assert p.gc._cb not in gc.callbacks  # closed: the callback is gone


def test_stall_summary_names_what_a_long_step_mostly_was():
    period = 0.004
    whole = np.array([0.002, 0.060, 0.030, 0.020, 0.003])
    rows = np.zeros((5, len(FIELDS)))
    rows[:, FIELDS.index("cpu_s")] = [0.002, 0.005, 0.029, 0.002, 0.003]
    rows[1, FIELDS.index("desched_s")] = 0.052  # runnable, not running: throttled
    rows[3, FIELDS.index("gc_s")] = 0.015  # the collector
    rows[3, FIELDS.index("gc_full")] = 1
    s = stall_summary(rows, whole, start_late_s=[0.0, 1e-4, 0.05, 2e-4, 3e-4],
                      lateness_s=[-1e-3, 0.05, 0.02, -1e-3, -2e-3])
    assert s["long"] == int(np.sum(whole > LONG_STEP_S)) == 3
    assert (s["long_desched"], s["long_cpu"], s["long_stolen"], s["long_gc"]) == (1, 1, 1, 1)  # step 3: gc + lost
    assert s["long_blocked"] == 0  # (no voluntary switch in step 3: not a wait for the lock)
    rows[3, FIELDS.index("vol")] = 2  # with voluntary switches the lost time is a wait (the lock, I/O)
    s2 = stall_summary(rows, whole)
    assert (s2["long_blocked"], s2["long_stolen"]) == (1, 0) and np.all(np.isnan(s2["wake_s"]))  # (no lateness)
    assert s["gc_full"] == 1 and s["desched_s"][2] == pytest.approx(0.052)
    # woke: the steps after an on-time one (1 and 4), not step 2 (after a late step)
    assert s["wake_s"][2] == pytest.approx(3e-4) and s["wake_s"][0] == pytest.approx(2e-4)
    assert period  # (the summary does not need the period)


def _probed_run(clock, steps: int):
    """A real-time StepMonitor with a probe, ``steps`` steps of a 4 ms period on ``clock``: its summary."""
    mon = StepMonitor(0.004, clock, realtime=True, probe=StallProbe().open())
    try:
        for k in range(steps):
            mon.begin(k, 0.0, k * 0.004)
            for s in ("read", "estimate", "mpc", "safety", "send", "record"):
                mon.mark(s)
            mon.end()
    finally:
        mon.probe.close()
    return mon.summary()


def test_a_probed_monitor_summarises_its_steps():
    clock = iter(np.arange(0, 10, 0.001)).__next__
    t = _probed_run(clock, 5)
    assert set(t.stalls) >= {"cpu_s", "desched_s", "blocked_s", "wake_s", "gc_s", "long"}
    assert any("runnable but not running" in line for line in t.lines())
    assert StepMonitor(0.004, clock).summary().stalls == {}  # no probe: nothing said


def test_rig_files_name_the_cpus_of_the_loop_and_the_writer():
    cfg = parse_rig({"driver": "a.b:c", "deadline": {"control_cpus": [1], "helper_cpus": [0, 2]}}, "r.toml")
    assert cfg.deadline.control_cpus == (1,) and cfg.deadline.helper_cpus == (0, 2)
    assert parse_rig({"driver": "a.b:c"}, "r.toml").deadline.control_cpus == ()
    hil = load_rig(ROOT / "rigs" / "hil_socket.toml").deadline
    assert hil.control_cpus and hil.helper_cpus and not set(hil.control_cpus) & set(hil.helper_cpus)
    for bad in (1, [-1], ["0"], [True], [0, 0], [5000]):
        with pytest.raises(DescriptionError, match=r"deadline\.control_cpus"):
            parse_rig({"driver": "a.b:c", "deadline": {"control_cpus": bad}}, "r.toml")
    with pytest.raises(DescriptionError, match="helper_cpus"):
        DeadlineSettings(helper_cpus=("x",))


@linux
def test_pin_moves_every_thread_and_unpin_puts_them_back():
    have = os.sched_getaffinity(0)
    one = {min(have)}
    ev = threading.Event()
    th = threading.Thread(target=ev.wait, daemon=True)
    th.start()
    try:
        saved, why = pin(one)
        assert why == ""
        tids = [int(t) for t in os.listdir("/proc/self/task")]
        assert all(os.sched_getaffinity(t) == one for t in tids)
        unpin(saved)
        assert all(os.sched_getaffinity(t) == have for t in tids)
    finally:
        ev.set()
        th.join()
    saved, why = pin({max(have) + 64})  # a CPU this process may not use: refused, nothing changed
    assert saved == {} and "not available" in why and os.sched_getaffinity(0) == have
    assert pin(()) == ({}, "")


def test_the_device_refuses_a_bad_cpu_list_in_one_line():
    out = subprocess.run([sys.executable, "-m", "tdscr_ctrl.rig.device", "--cpus", "zero", "--max-s", "1"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "--cpus" in out.stderr and "Traceback" not in out.stderr




def test_the_hil_page_says_what_stalled_the_steps_and_the_cpu_time():
    from tdscr_ctrl.rig.measure import HilRun, page

    summary = _probed_run(iter(np.arange(0, 10, 0.003)).__next__, 4)  # every reading 3 ms on: each step late
    cpu = {"wall_s": 2.0, "control_s": 1.5, "writer_s": 0.25, "device_s": 0.5, "machine_busy_s": 3.5,
           "machine_s": 4.0, "machine_stolen_s": 0.125}
    run = HilRun(250.0, summary, 100.0, 0.3, 1.0, "up before", "up after", "", True, cpu)
    text = page([run], 1.0, "python -m tdscr_ctrl.rig.measure --rates 250")
    assert f"| deadline misses | {run.timing.misses} of 4 |" in text and run.timing.misses > 0
    assert "runnable but not running" in text and "NOT MET (deadline misses" in text
    assert "control process 1.5, writer 0.2, device 0.5, the machine busy 3.5 of 4.0 (stolen by the hypervisor 0.1)" in text


def test_the_hil_page_gives_each_repeated_run_and_their_distribution():
    from dataclasses import replace

    from tdscr_ctrl.rig.measure import HilRun, page

    summary = _probed_run(iter(np.arange(0, 10, 0.003)).__next__, 4)
    a = HilRun(250.0, summary, 100.0, 0.3, 1.0, "up", "up", "", True, None)
    b = replace(a, peak_mm=0.6)
    text = page([a, b], 1.0, "python -m tdscr_ctrl.rig.measure --rates 250 --repeat 2")
    assert "| | 250 Hz (1/2) | 250 Hz (2/2) | target |" in text
    n = summary.misses
    assert (f"- 250 Hz, 2 runs: deadline misses {n}, {n} (median {n:g}, max {n}); peak 0.300, 0.600 mm "
            "(median 0.450, max 0.600); every target met in 0 of 2") in text
