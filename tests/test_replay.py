"""Replay: the recorded sensor streams through the real estimator reproduce the recorded
estimates bit for bit; other settings change them; the new recording is a full run.

The "live" run is made here: encoder readings on the 1 um grid along a sinusoid (both
tendons, both directions), camera frames = model pose + an injected model error + seeded
noise, 30 Hz with 50 ms latency, dropouts, outliers and two samples arriving in one step,
fed to ``TipEstimator`` step by step as the loop does and recorded with RunRecorder.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tdscr_ctrl.conventions import directions_from_sequence
from tdscr_ctrl.errors import DataError, InputError
from tdscr_ctrl.estimation import TipEstimator, filter_settings_for
from tdscr_ctrl.sensor_spec import SensorSpec
from tdscr_ctrl.signals import CameraSample, EncoderState, Setpoint, StepRecord

RATE = 100.0


def _live_run(model, desc, settings, tmp_path, n=240, seed=2):
    from tdscr_ctrl.recording.sink import RunRecorder

    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    q = np.c_[2.0 * np.sin(2 * np.pi * 0.4 * t), 1.5 * np.sin(2 * np.pi * 0.7 * t + 0.7)]
    q = np.round(q / 1e-3) * 1e-3
    d = directions_from_sequence(q, settings.direction_deadband_mm)
    out = model.tip_pose(q, d)
    truth = np.c_[out["x_mm"], out["y_mm"], out["phi_deg"]] + np.array([0.4, -0.3, 1.0])  # model error
    arrivals: dict[int, list] = {}
    latency = 5  # steps (50 ms)
    for i, k in enumerate(range(0, n - latency, 3)):  # ~33 Hz
        valid = i % 17 != 5
        z = truth[k] + rng.normal(0, [0.1, 0.1, 0.5])
        if i % 23 == 11:
            z = truth[k] + np.array([6.0, -6.0, 20.0])  # outlier
        s = CameraSample(float(t[k]), float(t[k + latency]), *(z if valid else (math.nan,) * 3), valid=valid)
        arrivals.setdefault(k + latency if i != 8 else k + latency + 3, []).append(s)  # frame 8 late: 2 in a step
    est = TipEstimator(model, settings)
    seen = 0
    with RunRecorder("replay_demo", tmp_path, flush_steps=40) as rec:
        rec.log_static(desc, filter_settings=settings.to_dict(), task={"kind": "test"})
        for k in range(n):
            enc = EncoderState(float(t[k]), (float(q[k, 0]), float(q[k, 1])))
            cams = tuple(arrivals.get(k, ()))
            e = est.step(enc, cams)
            rej = est.rejected_t_taken_s[seen:]
            seen = len(est.rejected_t_taken_s)
            rec.log_step(StepRecord(step=k, t_s=float(t[k]), encoder=enc, sent=Setpoint(enc.q_mm), camera=cams,
                                    estimate=e, truth=truth[k], camera_rejected_t_taken_s=rej))
    return rec.path, est


@pytest.fixture(scope="module")
def recorded(paper_model, paper_desc, tmp_path_factory):
    settings = filter_settings_for(paper_desc, SensorSpec(), control_rate_hz=RATE)
    path, est = _live_run(paper_model, paper_desc, settings, tmp_path_factory.mktemp("replay"))
    return path, est, settings


def test_replay_with_the_recorded_settings_is_bit_for_bit(recorded, tmp_path):
    from tdscr_ctrl.recording.read import read_run
    from tdscr_ctrl.recording.replay import replay_run

    path, live, _ = recorded
    run = read_run(path)
    assert live.counts.camera_rejected > 0 and live.counts.camera_dropouts > 0  # the streams exercise the filter
    res = replay_run(run, out=tmp_path / "again.rrd")
    assert res.compared == len(run) == 240
    assert res.identical, res.max_abs_diff
    assert all(np.all(v == 0) for v in res.max_abs_diff.values())
    # the new recording: same streams, the replayed estimates, and where it came from
    new = read_run(res.out)
    assert len(new) == len(run) and new.extra["replay_of"] == str(path) and new.filter_settings == run.filter_settings
    for name in ("encoder", "encoder_t_s", "camera_pose", "camera_t_taken_s", "estimate_pose", "estimate_bias",
                 "estimate_std", "truth"):
        assert np.array_equal(getattr(new, name), getattr(run, name), equal_nan=True), name
    assert np.array_equal(new.camera_rejected_flag, run.camera_rejected_flag)
    assert new.camera_rejected_flag.sum() == live.counts.camera_rejected


def test_replay_with_other_settings_changes_the_estimates(recorded, tmp_path):
    from tdscr_ctrl.recording.replay import replay_run

    path, _, settings = recorded
    wider = [3 * s for s in settings.camera_sigma]
    res = replay_run(path, overrides={"camera_sigma": wider}, write=False)
    assert not res.identical and res.max_abs_diff["pose"].max() > 1e-3
    assert res.settings["camera_sigma"] == wider and res.overrides == {"camera_sigma": wider}
    with pytest.raises(InputError, match="unknown filter setting"):
        replay_run(path, overrides={"no_such_setting": 1}, write=False)


def test_replay_command(recorded, tmp_path, capsys):
    from tdscr_ctrl.cli import main
    from tdscr_ctrl.recording.read import read_run
    from tdscr_ctrl.recording.replay import parse_override

    path, _, _ = recorded
    out = tmp_path / "cli.rrd"
    assert main(["replay", str(path), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "identical to the recording (bit for bit)" in text and str(out) in text
    assert len(read_run(out)) == 240
    assert main(["replay", str(path), "--out", str(out)]) == 2  # exists: nothing overwritten
    assert main(["replay", str(path), "--no-write", "--set", "gate_probability=0.9"]) == 0
    assert "differ from the recording" in capsys.readouterr().out
    assert parse_override("camera_sigma=[0.2, 0.2, 1.0]") == ("camera_sigma", [0.2, 0.2, 1.0])
    assert parse_override("variant=pcc") == ("variant", "pcc")
    with pytest.raises(InputError):
        parse_override("gate_probability")


def test_replay_needs_filter_settings(paper_desc, tmp_path):
    from tdscr_ctrl.recording.replay import replay_run
    from tdscr_ctrl.recording.sink import RunRecorder

    with RunRecorder("nofilter", tmp_path) as rec:
        rec.log_static(paper_desc)
        rec.log_step(StepRecord(step=0, t_s=0.0, encoder=EncoderState(0.0, (0.0, 0.0)), sent=Setpoint((0.0, 0.0))))
    with pytest.raises(DataError, match="no filter settings"):
        replay_run(rec.path, write=False)
