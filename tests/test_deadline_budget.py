"""A real-time step within its deadline: the MPC's QP stopped by a time budget (its iterate used
only when it checks out, never a cold fallback), a step with no time left holds at once, the
first step's costs paid before the run's clock starts, a flip of the friction directions solved
by Newton instead of from scratch (MPC linearisation, reversal branches, the filter's model), a
burst of camera frames spread over the steps, and the monitor's budget."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tdscr_ctrl.mpc import MPC, MPCSettings, PersistentOSQP, QPAnswer, Linearizer
from tdscr_ctrl.signals import CameraSample, EncoderState

RATE_HZ = 250.0


def _mpc(model, **kw) -> MPC:
    return MPC(model, MPCSettings(compile=False, **kw), control_rate_hz=RATE_HZ)


def _inputs(model, mpc, u, dirs, offset=(0.5, 0.3, 2.0)):
    o = model.tip_pose(u[:2], dirs)
    y = np.array([o["x_mm"], o["y_mm"] + u[3], o["phi_deg"]])
    N = mpc.settings.horizon
    return dict(y_est=y, u_meas=u, dirs=dirs, u_prev=u, ref_y=np.tile(y + np.array(offset), (N, 1)),
                ref_u=np.tile(u, (N, 1)))


U = np.array([0.8, -0.4, 0.0, 30.0])


# ---- the QP's time budget ------------------------------------------------------------------
def test_a_qp_stopped_by_its_time_limit_gives_its_iterate_and_keeps_it_as_warm_start(paper_model):
    mpc = _mpc(paper_model)
    inp = _inputs(paper_model, mpc, U, [1, -1])
    mpc.step(**inp)  # (builds the QP)
    qp = mpc.last_qp
    P, A = qp.P_dense, qp.A_dense
    solver = PersistentOSQP(mpc.structure, dataclasses.replace(mpc.settings, eps_abs=1e-12, eps_rel=1e-12,
                                                               max_iter=10**6))
    ans = solver.solve(qp, P, A, time_limit_s=1e-6)  # a cold start to 1e-12 in 1 us: cut
    assert ans.x is None and ans.iterate is not None and ans.status == "cut by its time limit"
    assert np.isfinite(ans.iterate).all() and solver._x_prev is not None  # the next call goes on from it
    free = solver.solve(qp, P, A)  # no limit again: OSQP's own default (none) restored
    assert free.status == "solved" and free.iterate is None


def test_without_a_budget_or_with_a_loose_one_the_commands_are_the_same(paper_model):
    """The time limit changes no iterate that it does not stop: simulated time (no budget) and a
    budget the QP never meets give the same commands, bit for bit."""
    a, b = _mpc(paper_model), _mpc(paper_model)
    inp = _inputs(paper_model, a, U, [1, -1])
    for _ in range(4):
        ra, rb = a.step(**inp), b.step(**inp, budget_s=10.0)
        assert ra.status == rb.status == "solved"
        np.testing.assert_array_equal(ra.u, rb.u)
        inp = {**inp, "u_prev": ra.u}
    assert b.counts["cut"] == 0


def _cut(x):
    return lambda qp, P, A, time_limit_s=None: QPAnswer(None, "cut by its time limit", 40, 1e-3, "osqp",
                                                        iterate=None if x is None else np.array(x))


def test_a_cut_qp_is_answered_by_its_iterate_when_it_checks_out_and_never_by_the_fallback(paper_model):
    ref = _mpc(paper_model)
    inp = _inputs(paper_model, ref, U, [1, -1])
    good = ref.step(**inp)
    x_good = ref.osqp._x_prev.copy()
    mpc = _mpc(paper_model)
    mpc.osqp.solve = _cut(x_good)
    r = mpc.step(**inp, budget_s=10.0)
    assert r.status == "solved" and mpc.counts["cut"] == 1 and mpc.counts["fallback"] == 0
    np.testing.assert_allclose(r.u, good.u, atol=1e-3)  # (the iterate as solved; good's is put on its active bounds)
    # an iterate outside its constraints: a hold (the last command), no fallback, the warm start kept
    mpc.osqp._x_prev = np.ones(3)  # (a marker: a hold of the budget must not forget it)
    mpc.osqp.solve = _cut(x_good + 5.0)
    r = mpc.step(**inp, budget_s=10.0)
    assert r.status.startswith("hold:QP cut by its time limit: answer outside")
    np.testing.assert_array_equal(r.u, inp["u_prev"])
    assert mpc.counts["fallback"] == 0 and mpc.osqp._x_prev is not None
    assert mpc.hold_reasons == {"QP cut by its time limit": 1}
    # the same failure without a budget (simulated time) falls back to qpsolvers, as before
    sim = _mpc(paper_model)
    sim.osqp.solve = lambda qp, P, A: QPAnswer(None, "maximum iterations reached", 1000, 1e-3, "osqp")
    assert sim.step(**inp).status == "solved" and sim.counts["fallback"] == 1


def test_a_step_with_no_time_left_holds_at_once(paper_model):
    mpc = _mpc(paper_model)
    inp = _inputs(paper_model, mpc, U, [1, -1])
    mpc.step(**inp)
    warm = mpc.osqp._x_prev
    r = mpc.step(**inp, budget_s=0.0)
    assert r.status == "hold:deadline: no time left for the MPC" and r.iterations == 0
    np.testing.assert_array_equal(r.u, inp["u_prev"])
    assert mpc.osqp._x_prev is warm  # (the next step goes on from where it stood)
    assert mpc.step(**inp, budget_s=1.0).status == "solved"
    # a step begins only with the time its work before the QP took at most over the recent budgeted steps
    need = max(mpc._pre_qp_s)
    assert need > 0
    r = mpc.step(**inp, budget_s=0.5 * need)
    assert r.status == "hold:deadline: no time left for the MPC" and r.step_time_s < need
    assert mpc.step(**inp, budget_s=need + 1.0).status == "solved"
    # a slow step does not hold the MPC for good: a held step ages the memory (PRE_QP_MEMORY of them)
    from tdscr_ctrl.mpc import PRE_QP_MEMORY

    mpc._pre_qp_s.append(5.0)  # (as if the work before a QP had once taken 5 s)
    status = [mpc.step(**inp, budget_s=1.0).status for _ in range(PRE_QP_MEMORY + 1)]
    assert status[:PRE_QP_MEMORY] == ["hold:deadline: no time left for the MPC"] * PRE_QP_MEMORY
    assert status[-1] == "solved"


def test_a_step_whose_work_before_the_qp_used_the_budget_holds_before_building_it(paper_model):
    import time

    mpc = _mpc(paper_model)
    inp = _inputs(paper_model, mpc, U, [1, -1])
    mpc.step(**inp)
    warm = mpc.osqp._x_prev
    built = []
    lin0, build0 = mpc.linearise, mpc.build_qp

    def slow_linearise(*a, **k):  # (a linearisation that overran on a slow machine)
        time.sleep(0.02)
        return lin0(*a, **k)

    def counted_build(*a, **k):
        built.append(1)
        return build0(*a, **k)

    mpc.linearise, mpc.build_qp = slow_linearise, counted_build
    r = mpc.step(**inp, budget_s=0.01)
    assert r.status == "hold:deadline: the work before the QP used the budget" and r.budget_hold
    assert not built and r.iterations == 0  # (neither the QP built nor solved: it would only be later)
    np.testing.assert_array_equal(r.u, inp["u_prev"])
    assert mpc.osqp._x_prev is warm  # (the warm start kept, as for every hold of the budget)
    assert max(mpc._pre_qp_s) >= 0.02  # (remembered: the next step begins only with that much time)
    mpc.linearise = lin0
    assert mpc.step(**inp, budget_s=0.01).status == "hold:deadline: no time left for the MPC"
    assert mpc.step(**inp, budget_s=1.0).status == "solved" and built
    # without a budget a slow linearisation is only slow
    mpc.linearise = slow_linearise
    assert mpc.step(**inp).status == "solved"


def test_warm_up_pays_the_first_step_costs_and_leaves_the_counters(paper_model):
    mpc = _mpc(paper_model)
    inp = _inputs(paper_model, mpc, U, [1, -1], offset=(0.0, 0.0, 0.0))
    before = dict(mpc.counts)
    mpc.warm_up(to_world=lambda pose: np.array([pose[0], pose[1] + U[3], pose[2]]), u_meas=U, dirs=[1, -1],
                u_prev=U, ref_y=inp["ref_y"], ref_u=inp["ref_u"])
    assert mpc.counts == before and mpc.hold_reasons == {}
    assert mpc.osqp.setups == 1 and mpc.lin.full_calls == 1
    r = mpc.step(**inp)
    assert r.status == "solved" and mpc.counts["steps"] == 1
    assert mpc.osqp.setups == 1 and mpc.osqp.warm_starts == 1  # set up and warm before the first step
    assert mpc.lin.full_calls == 1  # the first step solved nothing from scratch
    # a reading the model cannot place warms nothing
    assert _mpc(paper_model).warm_up(to_world=lambda p: p, u_meas=[np.nan] * 4, dirs=[1, 1], u_prev=U,
                                     ref_y=inp["ref_y"], ref_u=inp["ref_u"]) is None


# ---- a flip of the friction directions: Newton, not a solve from scratch --------------------
def test_a_flipped_linearisation_is_newtons_and_equals_the_one_from_scratch(paper_model):
    p = paper_model.p_nominal
    lz = Linearizer(paper_model, compile=False)
    q = np.array([-2.2, 3.259])
    lz(q, [1, 1], p)
    got = lz(q + [0.001, 0.0], [1, -1], p)  # the friction of tendon 2 flips
    assert lz.full_calls == 1 and lz.flip_calls == 1
    fresh = Linearizer(paper_model, compile=False)(q + [0.001, 0.0], [1, -1], p)
    np.testing.assert_allclose(got.pose, fresh.pose, atol=1e-9)
    np.testing.assert_allclose(got.J, fresh.J, atol=1e-7)
    np.testing.assert_allclose(got.tension_N, fresh.tension_N, atol=1e-9)
    # a reversal branch (a sibling) first met starts from its parent's tau, not from scratch
    branch = lz.pose_sibling()
    at = branch(q + [0.001, 0.0], [-1, -1], p)
    assert branch.full_calls == 0 and branch.flip_calls == 1
    o = paper_model.tip_pose(q + [0.001, 0.0], [-1, -1])
    np.testing.assert_allclose(at.pose, [o["x_mm"], o["y_mm"], o["phi_deg"]], atol=1e-9)


def test_the_filter_model_after_a_flip_is_newtons_not_a_cold_solve(paper_model):
    from tdscr_ctrl.estimation.model_pose import PoseSolver

    p = paper_model.p_nominal
    ps = PoseSolver(paper_model, p, tol_m=1e-9, compile=False)
    q = np.array([-2.13340837, 3.259]) * 1e-3
    warm = ps.solve(q, np.array([1.0, 1.0]), None)
    assert ps.cold_solves == 1
    q2 = np.array([-2.19984779, 3.259]) * 1e-3
    sol = ps.solve(q2, np.array([1.0, -1.0]), warm)  # (the paper path's reversal of tendon 2)
    assert ps.cold_solves == 1
    o = paper_model.tip_pose(q2 * 1e3, [1, -1])
    np.testing.assert_allclose(sol.pose, [o["x_mm"], o["y_mm"], o["phi_deg"]], atol=1e-6)


# ---- a burst of camera frames --------------------------------------------------------------
def test_a_burst_of_camera_frames_is_applied_one_per_step_and_ends_the_same(paper_model, paper_desc):
    from tdscr_ctrl.estimation import TipEstimator, filter_settings_for
    from tdscr_ctrl.sensor_spec import SensorSpec

    rate = 200.0
    base = dataclasses.replace(filter_settings_for(paper_desc, SensorSpec(), control_rate_hz=rate),
                               reversal_play_max_mm=())
    t = np.arange(120) / rate
    q = np.round(np.c_[1.5 * np.sin(2 * np.pi * 0.5 * t), 1.0 * np.sin(2 * np.pi * 0.7 * t)] / 1e-3) * 1e-3
    o = paper_model.tip_pose(q, np.where(np.gradient(q, axis=0) < 0, -1.0, 1.0))
    truth = np.c_[o["x_mm"], o["y_mm"], o["phi_deg"]] + [0.3, -0.2, 1.0]
    frames = {k: CameraSample(float(t[k]), float(t[k]) + 0.05, *truth[k]) for k in range(0, 100, 7)}
    burst = {70: [frames[k] for k in (49, 56, 63)]}  # three frames held back, arriving together
    stream = {k + 10: [f] for k, f in frames.items() if k not in (49, 56, 63)} | burst

    def run(cap):
        est = TipEstimator(paper_model, dataclasses.replace(base, camera_per_step=cap))
        return [est.step(EncoderState(float(t[k]), tuple(q[k])), stream.get(k, [])) for k in range(len(t))]

    capped, whole = run(1), run(0)
    assert [e.camera_used for e in whole[70:73]] == [3, 0, 0]
    assert [e.camera_used for e in capped[70:73]] == [1, 1, 1]
    np.testing.assert_allclose(capped[-1].pose, whole[-1].pose, atol=1e-9)
    np.testing.assert_allclose(capped[-1].std, whole[-1].std, atol=1e-9)


# ---- camera frames after the send, the first reading before the clock -----------------------
def _reversing_run(model, desc, after_send, prepare=True, cap=0):
    """q1 up then back (a reversal in an unknown play: the filter's flip hypotheses at the frames),
    camera every 7 steps, 10 steps late; the estimates and the counts of each step."""
    from tdscr_ctrl.estimation import TipEstimator, filter_settings_for
    from tdscr_ctrl.sensor_spec import SensorSpec

    rate = 200.0
    st = dataclasses.replace(filter_settings_for(desc, SensorSpec(), control_rate_hz=rate),
                             camera_after_send=after_send, camera_per_step=cap)
    t = np.arange(300) / rate
    q1 = np.where(t < 0.7, 1.0 + 2.0 * t, 2.4 - 1.5 * (t - 0.7))
    q = np.round(np.c_[q1, 0.8 * np.sin(2 * np.pi * 0.6 * t)] / 1e-3) * 1e-3
    o = model.tip_pose(q, np.where(np.gradient(q, axis=0) < 0, -1.0, 1.0))
    truth = np.c_[o["x_mm"], o["y_mm"], o["phi_deg"]] + [0.3, -0.2, 1.0]
    rng = np.random.default_rng(4)
    stream = {k + 10: [CameraSample(float(t[k]), float(t[k]) + 0.05, *(truth[k] + rng.normal(0, [0.05, 0.05, 0.3])))]
              for k in range(0, 290, 7)}
    est, got = TipEstimator(model, st), []
    for k in range(len(t)):
        e = est.step(EncoderState(float(t[k]), tuple(q[k])), stream.get(k, []))
        got.append((e.pose.copy(), e.std.copy(), e.camera_used, e.camera_rejected, e.ok))
        if prepare:
            est.prepare()
    return got, stream, est


def test_camera_frames_after_the_send_give_the_same_estimates_and_a_frame_one_step_later(paper_model, paper_desc):
    """``FilterSettings.camera_after_send`` (a real-time rig's default): a step's frames are applied in
    ``prepare`` (after the send), so the filter makes the same computations in the same order: every
    step without a frame has the same estimate as without the setting, a frame's step has the estimate
    before it, the next step reports it; and without ``prepare`` calls the next step applies it first,
    bit for bit the same (a replay that never calls prepare)."""
    now, stream, est_now = _reversing_run(paper_model, paper_desc, after_send=False)
    late, _, est_late = _reversing_run(paper_model, paper_desc, after_send=True)
    unprepared, _, _ = _reversing_run(paper_model, paper_desc, after_send=True, prepare=False)
    assert est_now.reversals and est_now.counts.camera_used > 30  # (the hypotheses were scored)
    frame_steps = sorted(stream)
    for k, (a, b) in enumerate(zip(now, late)):
        if k not in stream:
            np.testing.assert_allclose(b[0], a[0], rtol=0, atol=1e-9)
            np.testing.assert_allclose(b[1], a[1], rtol=0, atol=1e-9)
    moved = [k for k in frame_steps if k + 1 < len(now) and now[k][2] == 1]
    assert moved and all(late[k][2] == 0 and late[k + 1][2] == 1 for k in moved)
    assert any(np.abs(late[k][0] - now[k][0]).max() > 1e-6 for k in moved)  # (the frame's step: before it)
    assert est_late.counts.camera_used == est_now.counts.camera_used
    assert [(r.how, r.t_made_s) for r in est_late.reversals] == [(r.how, r.t_made_s) for r in est_now.reversals]
    for b, c in zip(late, unprepared):
        np.testing.assert_array_equal(c[0], b[0])
        np.testing.assert_array_equal(c[1], b[1])
        assert c[2:] == b[2:]


def test_the_filter_warm_up_solves_the_first_reading_before_the_clock_and_changes_nothing(paper_model, paper_desc):
    """``TipEstimator.warm_up`` (a real-time loop, before its clock): the first step at the resting
    reading calls no ``model.fk`` (the ~2 ms solve from scratch was made before), with bit for bit the
    estimates and counts of an estimator that was not warmed up; another first reading is solved as before."""
    import types

    from tdscr_ctrl.estimation import TipEstimator, filter_settings_for
    from tdscr_ctrl.sensor_spec import SensorSpec

    st = filter_settings_for(paper_desc, SensorSpec(), control_rate_hz=250.0)
    reads = [EncoderState(k / 250.0, (1.2 + 0.002 * k, -0.7)) for k in range(20)]
    cold, warm = TipEstimator(paper_model, st), TipEstimator(paper_model, st)
    warm.warm_up(reads[0])
    assert warm._solver.cold_solves == 0 and not warm._hist  # (no count, no history)

    def no_fk(*a, **k):
        raise AssertionError("model.fk called in the first step")

    real = warm._solver.model
    warm._solver.model = types.SimpleNamespace(fk=no_fk)
    first = warm.step(reads[0], [])
    warm._solver.model = real
    got = [first] + [warm.step(r, []) for r in reads[1:]]
    ref = [cold.step(r, []) for r in reads]
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.std, b.std)
    assert warm.counts == cold.counts and warm.counts.fk_fallbacks == 1
    other = TipEstimator(paper_model, st)
    other.warm_up(EncoderState(0.0, (0.5, 0.5)))
    np.testing.assert_array_equal(other.step(reads[0], []).pose, ref[0].pose)  # (solved from scratch: the same)


# ---- the monitor's budget and the rig's keys -------------------------------------------------
def test_the_monitor_gives_the_time_to_the_deadline_less_the_reserve():
    from tdscr_ctrl.rig.monitor import StepMonitor

    clock = {"t": 0.0}
    mon = StepMonitor(0.004, lambda: clock["t"], realtime=True, mpc_reserve_s=0.0005)
    mon.begin(0, 0.0, 0.0)
    clock["t"] = 0.0015
    assert mon.budget_s() == pytest.approx(0.004 - 0.0005 - 0.0015)
    assert StepMonitor(0.004, lambda: 0.0, realtime=True).budget_s() is None  # no reserve: no budget
    sim = StepMonitor(0.004, lambda: 0.0, mpc_reserve_s=0.0005)
    sim.begin(0, 0.0, 0.0)
    assert sim.budget_s() is None  # simulated time: no budget


def test_the_rig_file_sets_the_budget_and_the_frames_per_step():
    from tdscr_ctrl.errors import DescriptionError
    from tdscr_ctrl.rig import parse_rig

    base = {"driver": "tdscr_ctrl.rig.simulated:open_simulated", "realtime": True}
    d = parse_rig(base, "rigs/x.toml").deadline
    assert (d.budget_mpc, d.mpc_reserve_ms, d.camera_per_step, d.camera_after_send) == (True, 0.8, 1, True)
    d = parse_rig({**base, "deadline": {"budget_mpc": False, "mpc_reserve_ms": 1.0, "camera_per_step": 0,
                                        "camera_after_send": False}}, "rigs/x.toml").deadline
    assert (d.budget_mpc, d.mpc_reserve_ms, d.camera_per_step, d.camera_after_send) == (False, 1.0, 0, False)
    assert parse_rig(base, "rigs/x.toml").deadline.camera_idle_fraction == 0.5
    for bad in ({"mpc_reserve_ms": -1.0}, {"camera_per_step": 1.5}, {"budget_mpc": 1}, {"camera_after_send": "yes"},
                {"camera_idle_fraction": 1.5}):
        with pytest.raises(DescriptionError, match="deadline"):
            parse_rig({**base, "deadline": bad}, "rigs/x.toml")


def test_the_frames_per_step_cap_keeps_ahead_of_the_camera():
    from tdscr_ctrl.loop import frames_per_step_cap

    assert frames_per_step_cap(1, 30.0, 250.0) == 1  # 0.12 frames a period: one a step drains a burst
    assert frames_per_step_cap(1, 30.0, 20.0) == 2  # 1.5 frames a period: at least two a step
    assert frames_per_step_cap(3, 30.0, 30.0) == 3
