"""The replay of a run's stage times through the loop's schedule (rig/attribution.py)."""

from __future__ import annotations

import numpy as np

from tdscr_ctrl.rig.attribution import attribution, replay


def test_a_long_step_misses_and_the_one_it_delays_misses_too():
    # period 1: step 1 takes 1.5 (its own miss); step 2 begins 0.5 late, sends at 3.3 > 3 (a miss it carries);
    # step 3 begins 0.3 late and sends at 3.8, in time
    assert replay([0.5, 1.5, 0.8, 0.5], [0.0] * 4, 1.0) == (2, 1)
    # what a step does after its send delays the next one: 0.4 after step 1 makes step 2 late
    assert replay([0.5, 0.9, 0.8], [0.0, 0.4, 0.0], 1.0) == (1, 1)
    assert replay([0.5, 0.9, 0.8], [0.0, 0.0, 0.0], 1.0) == (0, 0)


def test_a_step_begun_a_period_late_re_bases_the_schedule():
    # step 0 takes 3.5 periods: missed; step 1 begins 2.5 periods late, is due then and meets its deadline
    assert replay([3.5, 0.5, 0.5], [0.0] * 3, 1.0) == (1, 0)
    # without the re-base step 1 would miss (due 1, deadline 2, sent at 4): the schedule moved
    assert replay([3.5, 0.9, 0.9, 0.9], [0.0] * 4, 1.0) == (1, 0)


def test_the_controller_and_the_rest_are_taken_out_in_turn():
    P = 0.004
    ms = 1e-3
    # stages: read, estimate, mpc, safety, send, record; step 1's filter + MPC alone take 4.5 ms (a period
    # and more); step 3's 3.2 ms are too long only with 1 ms of the rest beside them
    st = np.full((6, 6), 0.1 * ms)
    st[:, 1], st[:, 2] = 0.5 * ms, 1.0 * ms
    st[1, 1], st[1, 2] = 1.5 * ms, 3.0 * ms
    st[3, 1], st[3, 2] = 1.2 * ms, 2.0 * ms
    st[3, 0] = 0.8 * ms
    a = attribution(st, P)
    assert a["controller_over_period"] == 1 and a["own_work_over_period"] == 2
    assert a["replayed"] == (2, 0)  # steps 1 and 3
    assert a["controller_only"] == (1, 0)
    assert a["without_controller"] == (0, 0)
    assert attribution(np.zeros((0, 6)), P)["replayed"] == (0, 0)


def test_a_real_time_summary_and_the_hil_page_say_whose_time_the_misses_are():
    import time

    from tdscr_ctrl.rig.measure import HilRun, page
    from tdscr_ctrl.rig.monitor import StepMonitor

    clock = iter(np.arange(0, 10, 0.005)).__next__  # every clock reading 5 ms on: each step misses
    mon = StepMonitor(0.004, clock, realtime=True)
    for k in range(4):
        mon.begin(k, 0.0, k * 0.004)
        for s in ("read", "estimate", "mpc", "safety", "send", "record"):
            if s == "mpc":
                time.sleep(0.005)  # the controller's computation: more than a period of the wall clock
            mon.mark(s)
        mon.end()
        time.sleep(0.002)  # work between the steps (MPC.prepare), before the loop waits
        mon.waiting()
    t = mon.summary()
    assert t.attribution["between_steps_s"][0] >= 0.002
    assert t.misses == 4
    assert t.attribution["controller_over_period"] == 4 and t.attribution["controller_only"][0] == 4
    assert t.attribution["without_controller"] == (0, 0)
    assert any(line.startswith("misses replayed from the stage times: ") for line in t.lines())
    assert StepMonitor(0.004, clock).summary().attribution == {}  # simulated time: nothing to attribute
    text = page([HilRun(250.0, t, 100.0, 0.3, 1.0, "up", "up", "", True, None)], 1.0, "measure")
    assert "| misses replayed from the stage times: as measured / only the controller's computation" in text
    assert "| 4 / 4 / 0 |" in text and "| steps whose controller computation alone took a period or more | 4 | 0 |" in text
