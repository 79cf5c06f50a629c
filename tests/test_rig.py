"""Rig files and driver plug-ins: validation, loading, and the simulated plant as one driver."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tdscr_ctrl.errors import DescriptionError, InputError

ROOT = Path(__file__).resolve().parents[1]
PLANT = ROOT / "models" / "plants" / "default.toml"
SEED = 3


def write(tmp_path, text: str) -> Path:
    p = tmp_path / "rig.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, key", [
    ('name = "x"\n', "driver"),
    ('driver = "no colon"\n', "driver"),
    ('driver = "a.b:c"\nrealtime = "yes"\n', "realtime"),
    ('driver = "a.b:c"\nbogus = 1\n', "bogus"),
    ('driver = "a.b:c"\n[safety]\nwatchdog_timeout_s = -1\n', "safety"),
    ('driver = "a.b:c"\n[safety]\nwatchdog = 1\n', "safety.watchdog"),
    ('driver = "a.b:c"\n[deadline]\nmiss_streak_hold = 0\n', "deadline.miss_streak_hold"),
    ('driver = "a.b:c"\n[sensors.camera]\nrate_hz = 0\n', "sensors.camera.rate_hz"),
    ('driver = "a.b:c"\n[sensors]\nlidar = {}\n', "sensors.lidar"),
])
def test_bad_rig_files_are_one_line_errors(tmp_path, text, key):
    from tdscr_ctrl.rig import load_rig

    with pytest.raises(DescriptionError) as e:
        load_rig(write(tmp_path, text))
    msg = str(e.value)
    assert "\n" not in msg and key in msg and "rig.toml" in msg


def test_every_shipped_rig_file_loads():
    from tdscr_ctrl.rig import load_rig

    files = sorted((ROOT / "rigs").glob("*.toml"))
    assert files
    for f in files:
        cfg = load_rig(f)
        assert ":" in cfg.driver and cfg.name


def test_factory_that_cannot_be_loaded(tmp_path, paper_desc):
    from tdscr_ctrl.rig import open_rig

    with pytest.raises(DescriptionError, match="cannot import module 'no_such_pkg"):
        open_rig(write(tmp_path, 'driver = "no_such_pkg.drv:open"\n'), control_rate_hz=100.0, description=paper_desc)
    with pytest.raises(DescriptionError, match="no callable 'nope'"):
        open_rig(write(tmp_path, 'driver = "tdscr_ctrl.rig.simulated:nope"\n'), control_rate_hz=100.0,
                 description=paper_desc)
    bad = write(tmp_path, f'driver = "tdscr_ctrl.rig.simulated:open_simulated"\n[settings]\nplant = "{PLANT}"\nclock = "x"\n')
    with pytest.raises(DescriptionError, match="settings.clock"):
        open_rig(bad, control_rate_hz=100.0, description=paper_desc)


def test_factory_returning_something_else(tmp_path, paper_desc, monkeypatch):
    import types
    import sys

    from tdscr_ctrl.rig import open_rig

    mod = types.ModuleType("tdscr_test_fake_driver")
    mod.open_bad = lambda settings, context: object()
    monkeypatch.setitem(sys.modules, mod.__name__, mod)
    with pytest.raises(InputError, match="not a RigDriver"):
        open_rig(write(tmp_path, 'driver = "tdscr_test_fake_driver:open_bad"\n'), control_rate_hz=100.0,
                 description=paper_desc)


def short_path():
    from tdscr_ctrl.tasks.path import parse

    return parse({"kind": "path", "name": "short_path", "corridor_width_mm": 3.0, "speed_mm_s": 6.0,
                  "start": {"x_mm": 5.0, "z_mm": 75.0},
                  "segment": [{"type": "line", "length_mm": 8.0, "heading_deg": 20.0}]}, "<short_path>")


@pytest.fixture(scope="module")
def short_plan(paper_model):
    from tdscr_ctrl.trajopt import TrajoptSettings, plan_path

    task = short_path()
    return task, plan_path(task, paper_model, TrajoptSettings(settle_s=0.5, hold_s=0.2)).trajectory


def run_follow(model, task, traj, logs, rig=None, rate_hz=100.0, duration_s=None):
    from tdscr_ctrl.loop import FollowConfig, follow, mpc_settings_for
    from tdscr_ctrl.scoring import task_scorer

    sc = task_scorer(task)
    cfg = FollowConfig(plant_path=str(PLANT), control_rate_hz=rate_hz, seed=SEED, logs_dir=str(logs),
                       mpc=mpc_settings_for(task, compile=False), duration_s=duration_s)
    return follow(task, traj, model, cfg, score=sc.step, static=sc.static(), rig=rig)


def test_simulated_rig_is_the_plain_simulation(paper_model, short_plan, tmp_path):
    """The simulated plant through the plug-in seam (rigs/simulated.toml) runs exactly as without it."""
    task, traj = short_plan
    plain = run_follow(paper_model, task, traj, tmp_path / "a", duration_s=1.5)
    rig = run_follow(paper_model, task, traj, tmp_path / "b", rig=ROOT / "rigs" / "simulated.toml", duration_s=1.5)
    assert len(plain.run.t_s) == len(rig.run.t_s) >= 151  # (the supervisor may slow the reference: more steps)
    np.testing.assert_array_equal(plain.run.u_sent, rig.run.u_sent)
    np.testing.assert_array_equal(plain.run.truth_world, rig.run.truth_world)
    t = rig.run.timing
    assert not t.realtime and t.misses == 0 and t.steps == len(rig.run.t_s)
    assert all(np.isfinite(t.stage_s[s][0]) for s in ("read", "estimate", "mpc", "safety", "send", "record"))


def test_the_recording_writer_never_blocks_and_counts_what_it_drops():
    """A recorder that stalls: the control thread's log_step returns at once; what does not fit
    the bounded queue is dropped and counted; close() writes the rest, in order."""
    import threading

    from tdscr_ctrl.rig.writer import ThreadedRecorder

    taken, release, got = threading.Event(), threading.Event(), []

    class StalledRecorder:
        def log_step(self, rec):
            taken.set()
            release.wait(10.0)
            got.append(rec)

    w = ThreadedRecorder(StalledRecorder(), max_queue_steps=2)
    w.log_step(0)
    assert taken.wait(10.0)  # the writer holds step 0 and stalls
    for k in range(1, 5):
        w.log_step(k)  # 1 and 2 fit the queue, 3 and 4 do not
    assert w.dropped == 2
    release.set()
    w.close()
    assert got == [0, 1, 2] and w.written == 3


def _gated_writer(**kw):
    """A ThreadedRecorder behind an enabled, closed idle gate (the loop computes), writing into a list."""
    from tdscr_ctrl.rig.idle import IdleGate
    from tdscr_ctrl.rig.writer import ThreadedRecorder

    got = []

    class Recorder:
        def log_step(self, rec):
            got.append(rec)

    gate = IdleGate()
    gate.enabled = True
    gate.working()
    return got, gate, ThreadedRecorder(Recorder(), gate=gate, **kw)


def test_the_writer_keeps_up_with_a_loop_that_never_sleeps():
    """A loop that never sleeps (the gate stays closed, no starvation timeout within the test):
    once a quarter of the queue is waiting the writer writes without the gate, so nothing is
    dropped; below that backlog it leaves the steps for the loop's sleep; close() writes the rest, in order."""
    import time

    got, gate, w = _gated_writer(max_queue_steps=400, starve_s=300.0)  # the loop computes, and never sleeps
    n = 1000
    for k in range(n):
        w.log_step(k)
        time.sleep(2e-4)
    time.sleep(0.2)
    assert w.dropped == 0 and w.ungated > 0
    assert 0 < n - w.written <= w.backlog_steps  # the backlog's steps wait for the loop's sleep
    w.close()
    assert got == list(range(n)) and w.written == n


def test_the_writer_builds_and_writes_only_while_the_loop_sleeps():
    """With an idle gate the writer leaves queued steps alone while the loop computes and builds
    them (log_pending, the loop's path: the step built with its sampler and scorer) and writes them
    once it sleeps; close() drains without the gate."""
    import time

    class Pending:  # (loop.PendingStep's interface: built on the writer thread)
        def build(self, sample, score):
            return f"built {sample(0)} {score(0, None)}"

    got, gate, w = _gated_writer(starve_s=30.0)  # the loop computes
    w.log_pending(Pending(), lambda t: "ref", lambda t, tw: "score")
    time.sleep(0.2)
    assert got == []  # not while the loop computes
    gate.sleeping(10.0)  # the loop sleeps
    end = time.monotonic() + 10.0
    while not got and time.monotonic() < end:
        time.sleep(0.01)
    assert got == ["built ref score"]
    gate.working()
    w.log_step("step 1")
    w.close()  # drains
    assert got == ["built ref score", "step 1"] and w.written == 2 and w.dropped == 0
