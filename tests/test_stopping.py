"""SIGINT / SIGTERM (and OSQP's 'interrupted') stop the loop within one control period, the recording closed and verifiable."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
RATE_HZ = 250.0
RERUN = Path(sys.executable).parent / "rerun"


def _verify(rrd) -> subprocess.CompletedProcess:
    return subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)


def _ramp(model):
    from tdscr_ctrl.trajopt import make_trajectory, model_reference

    t = np.linspace(0.0, 1.2, 25)
    a = np.clip(t / 1.2, 0.0, 1.0)
    u = np.stack([0.5 * a, 0.3 * a, 0.0 * a, 10.0 + a], axis=1)
    return make_trajectory("ramp", t, u, model_reference(model, u, np.ones((len(t), 2))), np.full(len(t), np.nan),
                           ["follow"] * len(t))


class _SignalAt:
    """A camera that sends this process ``signum`` once the plant's clock passes ``t_s``."""

    def __init__(self, inner, signum, t_s):
        self.inner, self.signum, self.t_s, self.sent_at = inner, signum, t_s, None

    def __getattr__(self, name):  # take(), ... of the plant's camera
        return getattr(self.inner, name)

    def poll(self, t_s):
        if self.sent_at is None and t_s >= self.t_s:
            self.sent_at = t_s
            os.kill(os.getpid(), self.signum)
        return self.inner.poll(t_s)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_loop_within_one_period_and_closes_the_recording(paper_model, tmp_path, signum):
    from tdscr_ctrl.loop import FollowConfig, follow, mpc_settings_for
    from tdscr_ctrl.plant import load_plant
    from tdscr_ctrl.recording.read import read_run
    from tdscr_ctrl.stopping import exit_code_for

    plant = load_plant(ROOT / "models" / "plants" / "default.toml", seed=2, control_rate_hz=RATE_HZ)
    cam = _SignalAt(plant.camera, signum, 0.3)
    plant.camera = cam
    task = type("Ramp", (), {"name": "ramp"})()
    before = signal.getsignal(signum)
    res = follow(task, _ramp(paper_model), paper_model,
                 FollowConfig(control_rate_hz=RATE_HZ, logs_dir=str(tmp_path), shape_every=0,
                              mpc=mpc_settings_for(task, compile=False)), plant=plant)
    name = signal.Signals(signum).name
    assert res.run.stopped == name and exit_code_for(name) == 128 + signum
    steps_after = np.sum(np.asarray(res.run.t_s) + 1.0 / RATE_HZ > cam.sent_at - 1e-9)
    assert steps_after <= 1  # the step that saw it was the last one
    assert signal.getsignal(signum) is before  # the handlers are put back
    assert any(a.startswith(f"stop: {name}") for _, a in res.run.alarms)
    v = _verify(res.recording)
    assert v.returncode == 0, v.stderr
    rec = read_run(res.recording)
    assert rec.end is not None and rec.end["status"] == f"interrupted: {name}"
    assert len(rec.step) == len(res.run.t_s)


def test_osqp_interrupted_is_a_stop(paper_model, tmp_path):
    from tdscr_ctrl.loop import LoopSettings, PlantTruth, run_loop
    from tdscr_ctrl.mpc import INTERRUPTED, MPC, MPCSettings, QPAnswer
    from tdscr_ctrl.actuator import SafeActuator
    from tdscr_ctrl.estimation import TipEstimator, filter_settings_for
    from tdscr_ctrl.plant import load_plant
    from tdscr_ctrl.stopping import StopRequest

    plant = load_plant(ROOT / "models" / "plants" / "default.toml", seed=2, control_rate_hz=RATE_HZ)
    safe = SafeActuator(plant.actuator, paper_model.desc, model=paper_model)
    est = TipEstimator(paper_model, filter_settings_for(paper_model.desc, plant.sensors, control_rate_hz=RATE_HZ))
    mpc = MPC(paper_model, MPCSettings(compile=False), control_rate_hz=RATE_HZ)
    real, calls = mpc.solve, []

    def solve(qp, P, A):
        calls.append(1)
        return QPAnswer(None, INTERRUPTED, 1, 0.0, "osqp") if len(calls) == 40 else real(qp, P, A)

    mpc.solve = solve
    stop = StopRequest()
    run = run_loop(actuator=safe, camera=plant.camera, estimator=est, mpc=mpc, trajectory=_ramp(paper_model),
                   settings=LoopSettings(control_rate_hz=RATE_HZ), truth=PlantTruth(plant), stop=stop)
    assert run.stopped == "SIGINT" and run.status[-1] == "stop:interrupted" and mpc.counts["fallback"] == 0
    assert np.array_equal(run.u_sent[-1], run.u_sent[-2])  # it held


@pytest.mark.slow
@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)] * 2)
def test_tdscr_follow_exits_130_143_with_a_verifiable_recording(tmp_path, signum, code):
    task = tmp_path / "short.toml"
    task.write_text('kind = "path"\nname = "short"\ncorridor_width_mm = 3.0\nspeed_mm_s = 6.0\n'
                    '[start]\nx_mm = 5.0\nz_mm = 75.0\n'
                    '[[segment]]\ntype = "line"\nlength_mm = 30.0\nheading_deg = 20.0\n')
    logs = tmp_path / "logs"
    p = subprocess.Popen([sys.executable, "-m", "tdscr_ctrl.cli", "follow", str(task), "--logs", str(logs),
                          "--model", str(ROOT / "models" / "paper_prototype.toml"),
                          "--plant", str(ROOT / "models" / "plants" / "default.toml")],
                         cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t_end = time.time() + 500
    while not list(logs.glob("*.rrd")) and time.time() < t_end and p.poll() is None:
        time.sleep(0.05)
    time.sleep(1.0)  # into the loop
    p.send_signal(signum)
    out, err = p.communicate(timeout=300)
    assert p.returncode == code, err[-2000:]
    assert "Traceback" not in err
    (rrd,) = logs.glob("*.rrd")
    v = _verify(rrd)
    assert v.returncode == 0, v.stderr
