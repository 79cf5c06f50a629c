"""Real-time scheduling of a real-time run (rig/priority.py): every thread of the control process
under SCHED_FIFO for the run and back afterwards; a rig file's priority is checked."""

from __future__ import annotations

import os
import threading

import pytest

from tdscr_ctrl.errors import DescriptionError
from tdscr_ctrl.rig import parse_rig
from tdscr_ctrl.rig.priority import policy_name, raise_priority, restore


def test_every_thread_runs_under_sched_fifo_for_the_run_and_goes_back_after_it():
    release = threading.Event()
    helper = threading.Thread(target=release.wait, daemon=True)  # (a driver's receiver thread)
    helper.start()
    before = policy_name(0), policy_name(helper.native_id)
    saved, why = raise_priority(7)
    try:
        if why:  # no permission here: the run goes on at normal priority and says why
            assert not saved and "normal priority" in why and policy_name(0) == before[0]
            return
        assert policy_name(0) == policy_name(helper.native_id) == "SCHED_FIFO 7"
        pid = os.fork()  # a process forked during the run (the recording writer) starts at normal priority
        if pid == 0:
            os._exit(0 if policy_name(0) == "SCHED_OTHER 0" else 1)
        assert os.waitpid(pid, 0)[1] == 0
    finally:
        restore(saved)
        release.set()
    assert (policy_name(0), policy_name(helper.native_id)) == before


def test_priority_zero_changes_nothing():
    assert raise_priority(0) == ({}, "")


@pytest.mark.parametrize("bad", [-1, 100, 2.5, True])
def test_a_rig_files_priority_must_be_0_to_99(bad):
    with pytest.raises(DescriptionError, match="realtime_priority"):
        parse_rig({"driver": "a.b:c", "realtime": True, "deadline": {"realtime_priority": bad}})
