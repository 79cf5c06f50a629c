"""The recording writer process of a real-time run (rig/writer_process.py): every step is built
with the run's own sampler and scorer (closures, inherited through the fork), nothing is lost
on a normal close, and a control process killed outright leaves a closed, verifiable file."""

from __future__ import annotations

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

#: makes ``pending(k)``: a loop.PendingStep of step k (the same in this process and in the killed one)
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


def test_a_killed_control_process_leaves_a_closed_verifiable_recording(tmp_path):
    """SIGKILL of the control process: the writer sees its pipe end, writes what came and closes the file."""
    from tdscr_ctrl.recording.read import read_run

    script = STEPS + textwrap.dedent(f'''
        import os, signal
        from tdscr_ctrl.rig.writer_process import ProcessRecorder

        def sample(t):
            return np.zeros((np.size(t), 3)), None

        rec = ProcessRecorder("killed", {str(tmp_path)!r}, batch_steps=5)
        rec.start(sample, None)
        print(rec.path, flush=True)
        for k in range(40):
            rec.log_pending(pending(k), sample, None)
        rec.log_pending(pending(40), sample, None)  # in the unsent batch: lost with the process
        os.kill(os.getpid(), signal.SIGKILL)
    ''')
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == -9, out.stderr
    path = Path(out.stdout.split()[0])
    end = time.monotonic() + 60.0
    run = read_run(path)
    while run.end is None and time.monotonic() < end:  # the writer (orphaned) finishes by itself
        time.sleep(0.2)
        run = read_run(path)
    assert run.status.startswith("interrupted: the control process ended"), run.status
    assert list(run.step) == list(range(40))
    v = subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert v.returncode == 0, v.stderr
