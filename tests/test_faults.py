"""Fault injection ([[fault]] in plant files): parsing, each wrapper, and the closed loop's answer to each fault."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tdscr_ctrl.errors import DescriptionError
from tdscr_ctrl.plant.faults import FAULT_KEYS, Fault, parse_faults

ROOT = Path(__file__).resolve().parents[1]
FAULT_PLANTS = sorted((ROOT / "models" / "plants" / "faults").glob("*.toml"))
RATE_HZ = 250.0


def _plant(name_or_faults, seed=3):
    """The default plant with these faults (a tuple of Fault) or a file of models/plants/faults."""
    from tdscr_ctrl.plant import SimulatedPlant, load_plant_config

    if isinstance(name_or_faults, str):
        cfg = load_plant_config(ROOT / "models" / "plants" / "faults" / name_or_faults)
    else:
        cfg = replace(load_plant_config(ROOT / "models" / "plants" / "default.toml"), faults=tuple(name_or_faults))
    return SimulatedPlant(cfg, seed=seed, control_rate_hz=RATE_HZ)


def test_every_fault_plant_loads_with_one_fault_of_a_known_kind():
    from tdscr_ctrl.plant import load_plant_config

    assert len(FAULT_PLANTS) >= 5
    kinds = set()
    default = load_plant_config(ROOT / "models" / "plants" / "default.toml")
    for f in FAULT_PLANTS:
        cfg = load_plant_config(f)
        assert len(cfg.faults) == 1, f
        kinds.add(cfg.faults[0].kind)
        assert cfg.truth.effects == replace(default.truth, name=cfg.truth.name, source=cfg.truth.source).effects
        assert cfg.sensors == default.sensors  # the base plant's, not defaults
    assert kinds == set(FAULT_KEYS)  # one plant file per kind at least


@pytest.mark.parametrize("table, key", [
    ({"kind": "meteor"}, "fault[1].kind"),
    ({"kind": "camera_loss", "start_s": -1.0}, "fault[1].start_s"),
    ({"kind": "camera_loss", "duration_s": 0.0}, "fault[1].duration_s"),
    ({"kind": "camera_loss", "size_mm": 1.0}, "fault[1].size_mm"),
    ({"kind": "encoder_glitch"}, "fault[1].probability"),
    ({"kind": "encoder_glitch", "probability": 1.5}, "fault[1].probability"),
    ({"kind": "solver", "mode": "slow"}, "fault[1].mode"),
    ({"kind": "camera_time_offset", "offset_s": math.inf}, "fault[1].offset_s"),
])
def test_bad_fault_tables_name_the_key(table, key):
    with pytest.raises(DescriptionError) as e:
        parse_faults([table], "p.toml")
    assert e.value.key == key


def test_camera_loss_and_time_offset():
    plant = _plant((Fault("camera_loss", 0.5, 0.4), Fault("camera_time_offset", 1.0, math.inf, {"offset_s": 0.1})))
    got = []
    for k in range(1, 400):  # 1.6 s
        plant.advance(k / RATE_HZ)
        got += plant.camera.poll(k / RATE_HZ)
    taken_true = np.array([t for t, _, _ in plant.frame_truth])
    stamps = np.array([s.t_taken_s for s in got])
    arrival = np.array([s.t_arrival_s for s in got])
    lost = (taken_true >= 0.5) & (taken_true < 0.9)
    assert plant.camera.lost == lost.sum() > 10
    late = stamps - (arrival - plant.sensors.camera.latency_s)
    np.testing.assert_allclose(late[arrival - 0.05 >= 1.0 + 1e-9], 0.1, atol=1e-9)  # stamped 100 ms late
    np.testing.assert_allclose(late[arrival - 0.05 < 1.0 - 1e-9], 0.0, atol=1e-9)
    assert not np.any((stamps >= 0.5) & (stamps < 0.9))


def test_encoder_glitches_and_clock_faults():
    plant = _plant((Fault("encoder_glitch", 0.0, math.inf, {"probability": 0.2, "size_mm": 3.6}),
                    Fault("actuator_clock", 0.2, 0.1, {"mode": "nan", "back_s": 0.5}),
                    Fault("actuator_clock", 0.4, 0.1, {"mode": "backwards", "back_s": 0.5})))
    reads, clocks = [], []
    for k in range(1, 200):
        plant.actuator.wait_until(k / RATE_HZ)
        reads.append(plant.actuator.read().as_array())
        clocks.append(plant.actuator.now())
    off = np.abs(np.array(reads)[:, :2]).max(axis=1) > 1.0  # the drives are at rest at 0
    assert 0.1 < off.mean() < 0.3 and plant.actuator.glitches == off.sum()
    t = np.arange(1, 200) / RATE_HZ
    c = np.array(clocks)
    assert np.all(np.isnan(c[(t >= 0.2) & (t < 0.3 - 1e-9)]))
    np.testing.assert_allclose(c[(t >= 0.4 + 1e-9) & (t < 0.5 - 1e-9)], t[(t >= 0.4 + 1e-9) & (t < 0.5 - 1e-9)] - 0.5)
    np.testing.assert_allclose(c[t < 0.2 - 1e-9], t[t < 0.2 - 1e-9])


# ---- the closed loop against each fault -----------------------------------------------------
def _ramp_trajectory(model, duration_s=1.6):
    """Rest, then a slow ramp of both tendons and the insertion (no planning: fast)."""
    from tdscr_ctrl.trajopt import make_trajectory, model_reference

    t = np.linspace(0.0, duration_s, 41)
    a = np.clip((t - 0.2) / (duration_s - 0.2), 0.0, 1.0)
    u = np.stack([0.8 * a, 0.5 * a, 0.0 * a, 10.0 + 2.0 * a], axis=1)
    ref = model_reference(model, u, np.ones((len(t), 2)))
    return make_trajectory("ramp", t, u, ref, np.full(len(t), np.nan), ["follow"] * len(t))


def _follow(model, plant, tmp_path):
    from tdscr_ctrl.loop import FollowConfig, follow, mpc_settings_for

    task = type("Ramp", (), {"name": "ramp"})()
    traj = _ramp_trajectory(model)
    res = follow(task, traj, model, FollowConfig(control_rate_hz=RATE_HZ, logs_dir=str(tmp_path), shape_every=0,
                                                 mpc=mpc_settings_for(task, compile=False)), plant=plant)
    return traj, res


def _violations(res, desc, model):
    from tdscr_ctrl.conventions import directions_from_sequence

    u = np.asarray(res.run.u_sent)
    lim = desc.limits
    bad = int(np.sum(np.any(u[:, :2] < lim.q_mm[0] - 1e-9, axis=1) | np.any(u[:, :2] > lim.q_mm[1] + 1e-9, axis=1)))
    step = np.abs(np.diff(u, axis=0))
    rate = np.array([lim.q_rate_mm_s, lim.q_rate_mm_s, lim.rot_rate_deg_s, lim.ins_rate_mm_s])
    bad += int(np.sum(np.any(step > rate * min(0.1, 2.0 / RATE_HZ) + 1e-9, axis=1)))  # per-step rate (<= 2 periods)
    out = model.tip_pose(u[:, :2], directions_from_sequence(u[:, :2], deadband_mm=1e-9))
    bad += int(np.sum(np.any(np.abs(out["T_N"]) > np.array(lim.tension_N) * (1 + 1e-6), axis=1)))
    return bad


@pytest.mark.slow
@pytest.mark.parametrize("mode, reason", [("wild", "hold:answer outside the"), ("nan", "hold:answer non-finite"),
                                          ("fail", "hold:QP fault: solver failed")])
def test_a_solver_answering_wrong_is_a_named_hold(paper_model, tmp_path, mode, reason):
    """The prior loop took a 'solved' wild answer (clipped to the rate box: 28 mm off in 1 s) and
    recorded a NaN answer as 'holds: 0'."""
    plant = _plant((Fault("solver", 0.6, 0.4, {"mode": mode}),))
    traj, res = _follow(paper_model, plant, tmp_path)
    st = np.array(res.run.status)
    t = np.asarray(res.run.t_s)
    win = (t >= 0.6 - 0.01) & (t < 1.0 - 0.01)
    assert np.mean([s.startswith(reason) for s in st[win]]) > 0.9
    assert sum(n for k, n in res.run.holds.items() if k.startswith(reason)) >= 0.9 * win.sum()
    assert any(reason.split(":", 1)[1] in a for _, a in res.run.alarms)
    tw = np.asarray(res.run.truth_world)
    i0 = int(np.argmax(win))
    moved = np.hypot(*(tw[win, :2] - tw[i0, :2]).T)
    assert moved.max() < 1.0  # the tip held where it was (the servos' lag settling), it did not wander off
    half = moved[len(moved) // 2:]
    assert half.max() - half.min() < 0.05  # and it stood still
    ref = np.asarray(res.run.ref_world)
    assert np.hypot(*(tw[-1, :2] - ref[-1, :2])) < 0.5  # and caught up after the fault
    assert _violations(res, paper_model.desc, paper_model) == 0


@pytest.mark.slow
def test_glitching_encoders_and_a_broken_clock_never_breach_a_limit(paper_model, tmp_path):
    """The prior layer: 699 rate and 1,709 tension breaches in 9,953 setpoints with 20 % glitching reads."""
    plant = _plant((Fault("encoder_glitch", 0.0, math.inf, {"probability": 0.2, "size_mm": 3.6}),
                    Fault("actuator_clock", 0.8, 0.1, {"mode": "nan", "back_s": 0.5}),
                    Fault("actuator_clock", 1.0, 0.1, {"mode": "backwards", "back_s": 0.5})))
    traj, res = _follow(paper_model, plant, tmp_path)
    assert plant.actuator.glitches > 50
    assert _violations(res, paper_model.desc, paper_model) == 0
    refused = [r.split(":")[0] for r in res.run.refused if r]
    assert refused.count("encoders") >= 0.8 * plant.actuator.glitches and "clock" in refused
    assert res.safety.by_refusal.get("clock", 0) >= 40  # ~0.2 s of the clock's faults, refused and held
    tw, ref = np.asarray(res.run.truth_world), np.asarray(res.run.ref_world)
    assert np.hypot(*(tw[-1, :2] - ref[-1, :2])) < 0.5  # and the run still got where it was going


@pytest.mark.slow
def test_camera_loss_slows_then_holds_the_reference_and_resumes(paper_model, tmp_path):
    """The prior loop followed on the model alone through a camera loss (1 s: 1.95 mm peak, no alarm)."""
    plant = _plant((Fault("camera_loss", 0.5, 0.8),))
    traj, res = _follow(paper_model, plant, tmp_path)
    texts = [a for _, a in res.run.alarms]
    assert any(a.startswith("camera lost") for a in texts) and any(a.startswith("camera back") for a in texts)
    assert any(a.startswith(("slowing", "holding")) for a in texts) and any(a.startswith("resuming") for a in texts)
    t = np.asarray(res.run.t_s)
    assert t[-1] > traj.duration_s + 0.05  # the reference was slowed: the run took longer than its plan
    tw, ref = np.asarray(res.run.truth_world), np.asarray(res.run.ref_world)
    assert np.hypot(*(tw[-1, :2] - ref[-1, :2])) < 0.5


@pytest.mark.slow
@pytest.mark.parametrize("offset_s", [0.1, -0.1])
def test_a_wrong_camera_time_base_is_flagged_not_followed(paper_model, tmp_path, offset_s):
    plant = _plant((Fault("camera_time_offset", 0.0, math.inf, {"offset_s": offset_s}),))
    traj, res = _follow(paper_model, plant, tmp_path)
    assert any(a.startswith("camera time base") for _, a in res.run.alarms)
    tw, ref = np.asarray(res.run.truth_world), np.asarray(res.run.ref_world)
    assert np.hypot(*(tw[-1, :2] - ref[-1, :2])) < 0.5


def test_a_forward_jumping_clock_is_refused_and_held(paper_model):
    """A drive clock that jumps ahead of the loop's schedule (by more than 10 periods and max_step_s)
    refuses the setpoints with a named reason (the prior layer capped it at max_step_s and moved on)."""
    from tdscr_ctrl.actuator import SafeActuator
    from tdscr_ctrl.signals import Setpoint

    plant = _plant((Fault("actuator_clock", 0.2, 0.1, {"mode": "forward", "forward_s": 0.5, "back_s": 0.5}),))
    safe = SafeActuator(plant.actuator, paper_model.desc, model=paper_model)
    refused = {}
    for k in range(1, 120):
        t = k / RATE_HZ
        safe.wait_until(t)
        safe.read()
        safe.send(Setpoint.from_array(np.array([0.001 * k, 0.0, 0.0, 10.0])))
        refused[t] = safe.last_report.refused
    win = [t for t in refused if 0.2 + 1e-9 < t < 0.3 - 1e-9]
    assert all(refused[t].startswith("clock:") and "jumped" in refused[t] for t in win)
    assert not any(refused[t] for t in refused if t < 0.2 - 1e-9 or t > 0.3 + 2 / RATE_HZ)


def test_a_failing_solver_holds_with_a_named_reason(paper_model):
    """mode 'fail' fails the qpsolvers fallback too: the step holds, named (before, the fallback answered)."""
    from tdscr_ctrl.mpc import MPC, MPCSettings
    from tdscr_ctrl.plant.faults import attach_solver_faults

    plant = _plant((Fault("solver", 0.0, math.inf, {"mode": "fail"}),))
    mpc = MPC(paper_model, MPCSettings(compile=False), control_rate_hz=RATE_HZ)
    attach_solver_faults(mpc, plant)
    u = np.array([0.5, 0.5, 0.0, 10.0])
    o = paper_model.tip_pose(u[:2], [1, 1])
    y = np.array([o["x_mm"], o["y_mm"] + u[3], o["phi_deg"]])
    N = mpc.settings.horizon
    r = mpc.step(y_est=y, u_meas=u, dirs=[1, 1], u_prev=u, ref_y=np.tile(y + 0.1, (N, 1)), ref_u=np.tile(u, (N, 1)))
    assert r.held and r.status == "hold:QP fault: solver failed; fallback fault: solver failed"
    np.testing.assert_array_equal(r.u, u)
    assert mpc.counts["fallback"] == 1


def test_a_reacquisition_jump_of_the_filter_bound_does_not_hold_while_the_camera_sees_the_tip():
    """A healthy demo run held ~1 s when the filter re-acquired (its 2-sigma bound 0.1 -> 3.3 mm);
    with the camera fresh the jump is judged on the bound before it; with the camera stale, as it is."""
    from tdscr_ctrl.signals import Estimate
    from tdscr_ctrl.supervisor import Supervisor, SupervisorSettings

    def est(std, used):
        return Estimate(0.0, np.zeros(3), np.array([std, std, 1.0]), np.zeros(3), np.zeros(6), camera_used=used)

    sup = Supervisor(SupervisorSettings(margin_mm=1.5))
    dt = 1 / RATE_HZ
    speeds = []
    for k in range(200):
        jumped = 100 <= k < 130  # the re-acquisition's wide restart, shrinking as the camera comes in
        speeds.append(sup.step(k * dt, est(1.65 if jumped else 0.05, 1 if k % 8 == 0 else 0), [0.0, 0.0], 0.1, dt))
    assert min(speeds) == 1.0
    assert any("re-acquired" in a for a in sup.take_alarms())
    stale = Supervisor(SupervisorSettings(margin_mm=1.5))  # the camera silent since k = 50: the jump counts
    out = [stale.step(k * dt, est(1.65 if k >= 150 else 0.05, 1 if k < 50 and k % 8 == 0 else 0), [0.0, 0.0], 0.1, dt)
           for k in range(200)]
    assert out[-1] == 0.0


def test_a_time_base_the_encoders_disagree_with_is_an_alarm_repeated_while_it_lasts():
    """The estimator's check of the camera's stamps against the encoders' motion (TimeBaseState) reaches
    the supervisor: a wrong time base is an alarm naming the offset, again after ALARM_EVERY_S, none when right."""
    from tdscr_ctrl.estimation.timebase import TimeBaseState
    from tdscr_ctrl.supervisor import ALARM_EVERY_S, Supervisor, SupervisorSettings

    sup = Supervisor(SupervisorSettings(camera_latency_s=0.05))
    sup.check_time_base(0.0, TimeBaseState(offset_s=0.004, informed=True, wrong=False))
    sup.check_time_base(0.1, None)
    assert sup.take_alarms() == []
    wrong = TimeBaseState(offset_s=-0.1, informed=True, wrong=True)
    for t in np.arange(0.0, 2 * ALARM_EVERY_S + 0.05, 0.5):
        sup.check_time_base(float(t), wrong)
    alarms = sup.take_alarms()
    assert len(alarms) == 3 and all("camera time base" in a and "-100 ms" in a for a in alarms), alarms
