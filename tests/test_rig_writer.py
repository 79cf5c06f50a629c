"""The recording writer process of a real-time run (rig/writer_process.py): every step is built
with the run's own sampler and scorer (closures, inherited through the fork), nothing is lost
on a normal close, and a control process killed outright leaves a closed, verifiable file."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from tdscr_ctrl.rig.writer_process import fork_available

ROOT = Path(__file__).resolve().parents[1]
RERUN = Path(sys.executable).parent / "rerun"

pytestmark = pytest.mark.skipif(not fork_available(), reason="the writer process needs fork")

#: makes ``pending(k)``: a loop.PendingStep of step k
STEPS = textwrap.dedent('''
    import numpy as np
    from tdscr_ctrl.loop import PendingStep
    from tdscr_ctrl.signals import EncoderState, Estimate, Setpoint, SolverStats, StepRecord

    def pending(k):
        t = 0.004 * k
        rec = StepRecord(step=k, t_s=t, encoder=EncoderState(t, (0.1 * k, -0.1), 0.0, 10.0),
                         sent=Setpoint((0.1 * k, -0.1), 0.0, 10.0),
                         estimate=Estimate(t, np.array([k, 1.0, 2.0]), np.ones(3), np.zeros(3), np.zeros(2)),
                         truth=np.array([0.5 * k, 1.0, 0.0]), solver=SolverStats("solved", 3, 1e-3, 5e-4))
        return PendingStep(rec, t_ref_s=t - 0.001, truth_world=np.array([0.5 * k, 11.0, 0.0]), ins_mm=10.0)
''')


def _pending(k):
    ns: dict = {}
    exec(STEPS, ns)
    return ns["pending"](k)


def test_the_writer_process_builds_each_step_with_the_runs_sampler_and_scorer(tmp_path):
    from tdscr_ctrl.recording.read import read_run
    from tdscr_ctrl.rig.writer_process import ProcessRecorder

    offset = 3.0  # a closure's cell: not picklable, the fork hands it over

    def sample(t):
        t = np.atleast_1d(t)
        return np.column_stack([t + offset, 10.0 + 2 * t, 0 * t]), None

    def score(t, tw):
        return float(tw[0] + offset), 0.25, bool(tw[0] < 5.0)

    rec = ProcessRecorder("writer-test", tmp_path, batch_steps=4)
    rec.start(sample, score)
    n = 30  # (not a multiple of the batch: flush sends the rest)
    for k in range(n):
        rec.log_pending(_pending(k), sample, score)
    rec.flush()
    assert rec.sent == n and rec.dropped == 0
    rec.close()
    assert rec.written == n and Path(rec.path).exists()
    run = read_run(rec.path)
    assert run.status == "completed" and list(run.step) == list(range(n))
    t_ref = 0.004 * np.arange(n) - 0.001
    np.testing.assert_allclose(run.reference[:, 0], t_ref + offset)  # the sampler, in the writer
    np.testing.assert_allclose(run.reference[:, 1], 2 * t_ref)  # base frame: minus the insertion
    np.testing.assert_allclose(run.tip_error_mm, 0.5 * np.arange(n) + offset)  # the scorer, in the writer
    with pytest.raises(Exception, match="closed"):
        rec.start(sample, score)


def test_another_scorer_than_the_writers_is_refused(tmp_path):
    from tdscr_ctrl.errors import DataError
    from tdscr_ctrl.rig.writer_process import ProcessRecorder

    def sample(t):
        return np.zeros((np.size(t), 3)), None

    rec = ProcessRecorder("writer-test", tmp_path)
    rec.start(sample, None)
    with pytest.raises(DataError, match="another sampler or scorer"):
        rec.log_pending(_pending(0), sample, lambda t, tw: (0.0, 0.0, True))
    rec.close()


def test_deferred_batches_go_in_the_loops_sleep_when_they_fit_and_inside_a_step_only_when_too_long(tmp_path):
    """defer_to_idle: no hand-off inside a step before idle_batch_steps; idle(sleep_s) hands the batch
    over only when its estimated cost fits in the sleep; every step still reaches the recording."""
    from tdscr_ctrl.recording.read import read_run
    from tdscr_ctrl.rig.writer_process import IDLE_MARGIN_S, ProcessRecorder

    def sample(t):
        return np.zeros((np.size(t), 3)), None

    rec = ProcessRecorder("deferred", tmp_path, batch_steps=2, idle_batch_steps=10)
    rec.start(sample, None)
    rec.defer_to_idle()
    for k in range(5):
        rec.log_pending(_pending(k), sample, None)
    assert rec.sent == 0  # (without deferral batch_steps=2 would have sent 4)
    rec.idle(IDLE_MARGIN_S)  # a sleep that leaves no room for the hand-off
    rec.idle(-0.001)  # a late loop does not sleep
    assert rec.sent == 0
    rec.idle(1.0)
    assert rec.sent == 5 and rec.handoff_summary()["in_sleep"] == 1
    for k in range(5, 8):
        rec.log_pending(_pending(k), sample, None)
    rec.idle(IDLE_MARGIN_S + 2.5 * rec._cost_per_step_s)  # room for two of the three (the cost as estimated)
    assert rec.sent == 7
    for k in range(8, 17):  # the loop never sleeps: the step that makes 10 waiting pays the hand-off
        rec.log_pending(_pending(k), sample, None)
    assert rec.sent == 17
    h = rec.handoff_summary()
    assert (h["in_sleep"], h["in_step"]) == (2, 1) and h["wall_s"][2] > 0
    rec.log_pending(_pending(17), sample, None)
    rec.flush()
    rec.close()
    assert rec.written == 18 and list(read_run(rec.path).step) == list(range(18))


def test_a_killed_control_process_leaves_a_closed_verifiable_recording(tmp_path):
    """SIGKILL of the control process: the writer sees its pipe end, writes what came and closes the file.
    The control process is a fork of this one (no new interpreter to start): it starts the writer,
    hands it 40 steps in batches of 5 and a 41st that stays unsent, and kills itself."""
    from tdscr_ctrl.recording.read import read_run
    from tdscr_ctrl.rig.writer_process import ProcessRecorder

    def sample(t):
        return np.zeros((np.size(t), 3)), None

    steps = [_pending(k) for k in range(41)]  # (made before the fork: the child only logs and dies)
    pid = os.fork()
    if pid == 0:  # the control process
        try:
            rec = ProcessRecorder("killed", tmp_path, batch_steps=5)
            rec.start(sample, None)
            for p in steps:  # the 41st stays in the unsent batch: lost with the process
                rec.log_pending(p, sample, None)
            os.kill(os.getpid(), signal.SIGKILL)
        finally:
            os._exit(3)  # (never back into pytest)
    _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, status
    end = time.monotonic() + 60.0
    paths = list(tmp_path.glob("*.rrd"))
    while not paths and time.monotonic() < end:
        time.sleep(0.05)
        paths = list(tmp_path.glob("*.rrd"))
    assert len(paths) == 1, paths
    path = paths[0]
    run = read_run(path)
    while run.end is None and time.monotonic() < end:  # the writer (orphaned) finishes by itself
        time.sleep(0.05)
        run = read_run(path)
    assert run.status.startswith("interrupted: the control process ended"), run.status
    assert list(run.step) == list(range(40))
    v = subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert v.returncode == 0, v.stderr


def test_a_batch_scorer_scores_the_writers_batches_as_step_does(tmp_path):
    """A score that is the ``step`` of a scorer with ``step_many`` (scoring.PathScorer) is scored a
    batch at a time in the writer: the same records as step by step."""
    from tdscr_ctrl.loop import PendingStep
    from tdscr_ctrl.recording.read import read_run
    from tdscr_ctrl.rig.writer_process import ProcessRecorder, _batch_scorer

    class Scorer:
        def __init__(self):
            self.many_calls = 0

        def step(self, t, tw):
            return float(tw[0] * 2), float(tw[2] - 1.0), bool(tw[0] < 3.0)

        def step_many(self, t, tw):
            self.many_calls += 1
            return [self.step(a, b) for a, b in zip(t, tw)]

    def sample(t):
        t = np.atleast_1d(t)
        return np.column_stack([t, 10.0 + t, 0 * t]), None

    sc = Scorer()
    assert _batch_scorer(sc.step) == sc.step_many and _batch_scorer(lambda t, tw: None) is None
    steps = [_pending(k) for k in range(10)]
    one = [p.build(sample, sc.step) for p in steps]
    many = PendingStep.build_many(steps, sample, sc.step_many)
    for a, b in zip(one, many):
        assert (a.tip_error_mm, a.heading_error_deg, a.inside_corridor) == (b.tip_error_mm, b.heading_error_deg,
                                                                             b.inside_corridor)
        np.testing.assert_array_equal(a.reference, b.reference)
    rec = ProcessRecorder("batch", tmp_path, batch_steps=5)
    rec.start(sample, sc.step)
    for p in steps:
        rec.log_pending(p, sample, sc.step)
    rec.close()
    run = read_run(rec.path)
    np.testing.assert_allclose(run.tip_error_mm, [a.tip_error_mm for a in one])


def test_the_path_scorers_batch_is_its_step(paper_model):
    from tdscr_ctrl.scoring import PathScorer
    from tdscr_ctrl.tasks import load_task

    sc = PathScorer(load_task(ROOT / "planners" / "paper_path.toml"))
    rng = np.random.default_rng(4)
    c = sc.task.centre_line(1.0)
    tw = np.column_stack([c[::7, 0] + rng.normal(0, 1.0, len(c[::7])), c[::7, 1] + rng.normal(0, 1.0, len(c[::7])),
                          rng.normal(0, 20, len(c[::7]))])
    tw[3] = np.nan  # no truth: nothing scored
    got = sc.step_many(np.zeros(len(tw)), tw)
    want = [sc.step(0.0, w) for w in tw]
    assert got[3] == want[3] == (None, None, None)
    assert [g[2] for g in got] == [w[2] for w in want] and any(g[2] for g in got) and not all(g[2] for g in got
                                                                                            if g[2] is not None)
    ok = [i for i in range(len(tw)) if i != 3]
    np.testing.assert_allclose([got[i][:2] for i in ok], [want[i][:2] for i in ok], rtol=0, atol=1e-12)
