"""The MPC: its linearisation against finite differences, the QP it builds, warm starts, holds, convergence."""

from __future__ import annotations

import numpy as np
import pytest

from tdscr_ctrl.mpc import NU, MPC, Linearizer, MPCSettings, QPAnswer

RATE_HZ = 250.0


@pytest.fixture(scope="module")
def paper_path_task():
    from pathlib import Path

    from tdscr_ctrl.tasks import load_task

    return load_task(Path(__file__).resolve().parents[1] / "planners" / "paper_path.toml")


@pytest.fixture(scope="module")
def lin(paper_model):
    return Linearizer(paper_model, compile=False)


def _mpc(model, **kw) -> MPC:
    return MPC(model, MPCSettings(compile=False, **kw), control_rate_hz=RATE_HZ)


def _world(model, u, dirs):
    o = model.tip_pose(u[:2], dirs)
    return np.array([o["x_mm"], o["y_mm"] + u[3], o["phi_deg"]])


def test_linearisation_matches_finite_differences(paper_model, lin):
    p = paper_model.p_nominal
    for q, d in (([1.0, -0.5], [1, -1]), ([-2.0, 2.8], [-1, 1]), ([0.3, 1.9], [1, 1])):
        q = np.array(q)
        L = lin(q, d, p)
        o = paper_model.tip_pose(q, d)
        np.testing.assert_allclose(L.pose, [o["x_mm"], o["y_mm"], o["phi_deg"]], atol=1e-9)
        np.testing.assert_allclose(L.tension_N, o["T_N"], atol=1e-12)
        h = 1e-5
        for j in range(2):
            e = np.zeros(2)
            e[j] = h
            a, b = paper_model.tip_pose(q + e, d), paper_model.tip_pose(q - e, d)
            fd = np.array([a["x_mm"] - b["x_mm"], a["y_mm"] - b["y_mm"], a["phi_deg"] - b["phi_deg"]]) / (2 * h)
            np.testing.assert_allclose(L.J[:, j], fd, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(L.dT_dq[:, j], (a["T_N"] - b["T_N"]) / (2 * h), rtol=1e-5, atol=1e-7)
            np.testing.assert_allclose(L.dbend_dq[:, j], (a["total_angle_deg"] - b["total_angle_deg"]) / (2 * h),
                                       rtol=1e-5, atol=1e-5)


def test_linearisation_newton_step_tracks_a_moving_reading(paper_model):
    lz = Linearizer(paper_model, compile=False)
    d = [1, 1]
    q = np.array([1.0, 1.0])
    lz(q, d, paper_model.p_nominal)
    calls = lz.full_calls
    L = lz(q + 0.004, d, paper_model.p_nominal)  # one control step of motion: no full solve
    assert lz.full_calls == calls
    o = paper_model.tip_pose(q + 0.004, d)
    assert abs(L.pose[0] - o["x_mm"]) < 1e-3 and abs(L.pose[2] - o["phi_deg"]) < 1e-9
    lz(q + 1.0, d, paper_model.p_nominal)  # a jump: solved from scratch
    assert lz.full_calls == calls + 1


def _inputs(model, mpc, u, dirs, offset=(0.5, 0.3, 2.0)):
    y = _world(model, u, dirs)
    N = mpc.settings.horizon
    return dict(y_est=y, u_meas=u, dirs=dirs, u_prev=u, ref_y=np.tile(y + np.array(offset), (N, 1)),
                ref_u=np.tile(u, (N, 1)))


def test_qp_dimensions_limits_and_fixed_pattern(paper_model, paper_desc):
    mpc = _mpc(paper_model)
    N = mpc.settings.horizon
    u = np.array([1.0, 0.5, 0.0, 20.0])
    r = mpc.step(**_inputs(paper_model, mpc, u, [1, 1]), ref_dirs=np.tile([1, -1], (N, 1)))
    assert r.status == "solved"
    qp = mpc.last_qp
    assert qp.P.shape == (NU * N, NU * N) and qp.A.shape == (12 * N, NU * N)
    kinds = np.array(qp.row_kind)
    assert [int(np.sum(kinds == k)) for k in ("bound", "rate", "tension", "bend")] == [NU * N, NU * N, 2 * N, 2 * N]
    # P: upper triangular, its symmetric completion positive definite
    Pd = qp.P.toarray()
    assert np.allclose(np.tril(Pd, -1), 0.0)
    assert np.linalg.eigvalsh(Pd + np.triu(Pd, 1).T).min() > 0
    # bounds: the description's limits with the margin
    lim, m = paper_desc.limits, mpc.settings.limit_margin
    qb = min(lim.q_mm[1], paper_desc.q_bend_limit_mm()) * m
    bl, bh = qp.l[kinds == "bound"].reshape(N, NU), qp.u[kinds == "bound"].reshape(N, NU)
    np.testing.assert_allclose(bh[:, :2], qb)
    np.testing.assert_allclose(bl[:, :2], -qb)
    assert np.all(bl[:, 3] > lim.ins_mm[0]) and np.all(bh[:, 3] < lim.ins_mm[1])
    # rates: the first move within rate x one control period, one-sided for the kept directions
    rl, rh = qp.l[kinds == "rate"].reshape(N, NU), qp.u[kinds == "rate"].reshape(N, NU)
    step = lim.q_rate_mm_s * m / RATE_HZ
    assert rl[0, 0] == pytest.approx(u[0]) and rh[0, 0] == pytest.approx(u[0] + step)  # q1 kept pulling
    assert rl[0, 1] == pytest.approx(u[1] - step) and rh[0, 1] == pytest.approx(u[1])  # q2 kept releasing
    assert rh[1, 3] == pytest.approx(lim.ins_rate_mm_s * m * mpc.settings.step_s)
    # tension rows: |T| within the limit in the linearisation
    assert np.all(qp.u[kinds == "tension"] > 0) and np.all(qp.l[kinds == "tension"] < 0)
    # the command is inside the first step's box
    assert abs(r.u[0] - u[0]) <= step + 1e-12 and r.u[0] >= u[0] - 1e-12 and r.u[1] <= u[1] + 1e-12
    # the pattern is the same at another state (the persistent problem is only updated)
    pat = (qp.P.indptr.copy(), qp.P.indices.copy(), qp.A.indptr.copy(), qp.A.indices.copy())
    u2 = np.array([-1.5, 2.0, 10.0, 60.0])
    mpc.step(**_inputs(paper_model, mpc, u2, [-1, 1]))
    qp2 = mpc.last_qp
    for a, b in zip(pat, (qp2.P.indptr, qp2.P.indices, qp2.A.indptr, qp2.A.indices)):
        np.testing.assert_array_equal(a, b)


def test_contouring_weights_split_along_and_across_the_reference_heading(paper_model):
    plain = _mpc(paper_model)
    mpc = _mpc(paper_model, weight_tangential=0.05)
    N = mpc.settings.horizon
    ref = np.zeros((N, 3))
    ref[:, 2] = np.linspace(-120.0, 60.0, N)
    assert all(np.array_equal(a, b) for a, b in zip(plain.tracking_weights(ref), plain._Wy))
    for i, W in enumerate(mpc.tracking_weights(ref)):
        f = mpc.settings.terminal_factor if i == N - 1 else 1.0
        a = np.radians(ref[i, 2])
        t, n = np.array([np.sin(a), np.cos(a), 0.0]), np.array([np.cos(a), -np.sin(a), 0.0])
        assert t @ W @ t == pytest.approx(0.05 * f) and n @ W @ n == pytest.approx(1.0 * f)
        assert t @ W @ n == pytest.approx(0.0, abs=1e-12)
        assert W[2, 2] == pytest.approx(mpc.settings.weight_heading * f)
    # in the QP: against a pull towards the planned inputs, the controller closes an error across
    # the path much more than the same error along it; without contouring, both alike
    u = np.array([1.0, 0.5, 0.0, 20.0])
    y = _world(paper_model, u, [1, 1])
    h = np.radians(y[2])
    moved = {}
    for wt in (None, 0.05):
        for name, e in (("along", np.array([np.sin(h), np.cos(h), 0.0])), ("across", np.array([np.cos(h), -np.sin(h), 0.0]))):
            m = _mpc(paper_model, weight_tangential=wt, weight_feedforward=(0.5, 1.0, 0.5))
            r = m.step(y_est=y, u_meas=u, dirs=[1, 1], u_prev=u, ref_y=np.tile(y + 0.5 * e, (N, 1)),
                       ref_u=np.tile(u, (N, 1)))
            assert r.status == "solved"
            moved[wt, name] = float((r.predicted[-1] - y) @ e)
    assert moved[None, "along"] == pytest.approx(moved[None, "across"], rel=0.3)
    assert 0 < moved[0.05, "along"] < 0.5 * moved[0.05, "across"]
    assert moved[0.05, "across"] == pytest.approx(moved[None, "across"], rel=0.3)


def test_path_tasks_are_followed_with_the_planned_trade_off(paper_path_task):
    from tdscr_ctrl.loop import mpc_settings_for
    from tdscr_ctrl.tasks import load_task
    from tdscr_ctrl.trajopt import TrajoptSettings

    st = mpc_settings_for(paper_path_task, compile=False)
    assert st.weight_tangential == TrajoptSettings().weight_tangential
    assert st.weight_heading == TrajoptSettings().weight_heading and st.compile is False
    rings = load_task(paper_path_task.source.replace("paper_path", "rings"))
    assert mpc_settings_for(rings) == MPCSettings()


def test_persistent_osqp_is_set_up_once_and_warm_started(paper_model):
    mpc = _mpc(paper_model)
    u = np.array([0.8, -0.4, 0.0, 30.0])
    inp = _inputs(paper_model, mpc, u, [1, -1], offset=(0.05, 0.02, 0.1))
    its = [mpc.step(**inp).iterations for _ in range(6)]
    assert mpc.osqp.setups == 1
    assert mpc.osqp.warm_starts == 5
    assert its[-1] <= its[0]  # the same problem again, warm-started: no more work than cold


def test_qpsolvers_backend_agrees_with_persistent_osqp(paper_model):
    a, b = _mpc(paper_model), _mpc(paper_model, backend="qpsolvers")
    u = np.array([0.5, 1.0, 0.0, 40.0])
    inp = _inputs(paper_model, a, u, [1, 1], offset=(0.02, -0.03, 0.2))
    ra, rb = a.step(**inp), b.step(**inp)
    assert ra.status == rb.status == "solved"
    assert rb.backend.startswith("qpsolvers")
    np.testing.assert_allclose(ra.u, rb.u, atol=1e-4)


def test_holds_on_bad_input_and_solver_failure(paper_model):
    mpc = _mpc(paper_model, fallback=False)
    u = np.array([0.5, 0.5, 0.0, 10.0])
    inp = _inputs(paper_model, mpc, u, [1, 1])
    for key, bad in (("y_est", np.array([np.nan, 0.0, 0.0])), ("u_meas", np.array([0.5, np.inf, 0, 10.0]))):
        r = mpc.step(**{**inp, key: bad})
        assert r.held and r.status.startswith("hold:non-finite")
        np.testing.assert_array_equal(r.u, u)
    fail = QPAnswer(None, "primal infeasible", 7, 0.0, "osqp")
    mpc.osqp.solve = lambda qp, P, A: fail  # an infeasible / failed QP
    r = mpc.step(**inp)
    assert r.status == "hold:QP primal infeasible"
    np.testing.assert_array_equal(r.u, u)
    # with the fallback, qpsolvers answers instead
    mpc2 = _mpc(paper_model)
    mpc2.osqp.solve = lambda qp, P, A: fail
    r2 = mpc2.step(**inp)
    assert r2.status == "solved" and "qpsolvers" in r2.backend and mpc2.counts["fallback"] == 1


def test_commands_stay_within_limits(paper_model, paper_desc):
    mpc = _mpc(paper_model)
    rng = np.random.default_rng(4)
    lo, hi = mpc.limits.lo, mpc.limits.hi
    for _ in range(15):
        u = np.array([*rng.uniform(-3.4, 3.4, 2), 0.0, rng.uniform(5, 140)])
        d = rng.choice([-1, 1], 2)
        inp = _inputs(paper_model, mpc, u, d, offset=rng.normal(0, [20, 20, 60]))  # far, even unreachable targets
        r = mpc.step(**inp)
        assert np.all(np.isfinite(r.u))
        assert np.all(r.u >= np.minimum(lo, u) - 1e-9) and np.all(r.u <= np.maximum(hi, u) + 1e-9)
        assert np.all(np.abs(r.u - u) <= mpc.limits.rate / RATE_HZ + 1e-9)


def test_converges_on_the_model_itself(paper_model):
    """The plant is the controller's model plus a constant offset (directions as from the straight
    catheter, a static map): the tip must converge to the target, its error falling."""
    mpc = _mpc(paper_model, keep_directions=False)
    N = mpc.settings.horizon
    u = np.array([0.5, 0.5, 0.0, 20.0])
    bias = np.array([0.3, -0.2, 1.0])
    target = _world(paper_model, np.array([0.9, 0.2, 0.0, 21.0]), [1, -1]) + bias
    errs = []
    for k in range(int(1.5 * RATE_HZ)):
        d = np.where(u[:2] < 0, -1, 1)
        y = _world(paper_model, u, d) + bias
        errs.append(np.hypot(*(y[:2] - target[:2])))
        r = mpc.step(y_est=y, u_meas=u, dirs=d, u_prev=u, ref_y=np.tile(target, (N, 1)), ref_u=np.tile(u, (N, 1)))
        assert r.status == "solved"
        u = r.u
    errs = np.array(errs)
    assert errs[-1] < 1e-3
    assert errs[len(errs) // 4] < 0.5 * errs[0]


def test_every_solved_answer_is_checked(paper_model):
    """A solver that says "solved" and answers NaN, or wildly (outside its own box), or worse
    than holding, gives a named hold (the prior MPC used a wild answer clipped to the rate box)."""
    mpc = _mpc(paper_model, fallback=False)
    u = np.array([0.5, 0.5, 0.0, 10.0])
    inp = _inputs(paper_model, mpc, u, [1, 1], offset=(0.05, 0.02, 0.1))
    good = mpc.step(**inp)
    assert good.status == "solved"
    n = mpc.structure.n
    real = mpc.osqp.solve
    cases = {
        "hold:answer non-finite": np.full(n, np.nan),
        "hold:answer outside the": np.tile(u + np.array([30.0, -30.0, 0.0, 0.0]), mpc.settings.horizon),
        "hold:answer outside the rate constraints": np.tile(u + np.array([0.3, 0.0, 0.0, 0.0]), mpc.settings.horizon),
    }
    for want, x in cases.items():
        mpc.osqp.solve = lambda qp, P, A, x=x: QPAnswer(x, "solved", 3, 0.0, "osqp")
        r = mpc.step(**inp)
        assert r.status.startswith(want) and r.held
        np.testing.assert_array_equal(r.u, u)
    # feasible but away from the target: the tip is predicted further off than if it held
    away = np.tile(u, mpc.settings.horizon)
    mpc.osqp.solve = real
    far = _inputs(paper_model, mpc, u, [1, 1])  # a target 0.6 mm away: moving away costs clearly more
    ref = mpc.step(**far)
    step = ref.u - u
    away_x = np.concatenate([u - step * (i + 1) for i in range(mpc.settings.horizon)])
    mpc.osqp.solve = lambda qp, P, A: QPAnswer(away_x, "solved", 3, 0.0, "osqp")
    assert mpc.step(**far).status == "hold:answer worse than holding"
    mpc.osqp.solve = lambda qp, P, A: QPAnswer(away, "solved", 3, 0.0, "osqp")  # holding itself: allowed
    assert mpc.step(**far).status == "solved"
    assert mpc.hold_reasons["answer non-finite"] == 1


def test_an_interrupted_qp_is_a_stop_not_a_fallback(paper_model):
    from tdscr_ctrl.mpc import INTERRUPTED

    mpc = _mpc(paper_model)
    u = np.array([0.5, 0.5, 0.0, 10.0])
    inp = _inputs(paper_model, mpc, u, [1, 1])
    mpc.osqp.solve = lambda qp, P, A: QPAnswer(None, INTERRUPTED, 2, 0.0, "osqp")
    r = mpc.step(**inp)
    assert r.status == "stop:interrupted" and mpc.counts["fallback"] == 0


def test_a_standing_linearisation_is_reused_only_within_its_error_bound(paper_model):
    """Between linearisations the MPC keeps the Jacobians; the prediction error that costs
    (|J(q) - J(q_lin)| x the horizon's travel) stays within relin_error_mm (kappa is measured
    between linearisations, so allow it 50 % more), and the values are carried to the reading."""
    mpc = _mpc(paper_model)
    fresh = Linearizer(paper_model, compile=False)
    d = np.array([1.0, -1.0])
    q0 = np.array([0.8, 1.2])
    mpc.relin.planned(np.full((mpc.settings.horizon, 2), 0.05))  # the horizon's travel (mm)
    worst = 0.0
    for k in range(120):
        q = q0 + k * np.array([4e-4, -2e-4])  # 0.1 mm/s at 250 Hz
        lin = mpc.linearise(q, d)
        ref = fresh(q, d, paper_model.p_nominal)
        err = float(np.max(np.sum(np.abs(lin.J[:2] - ref.J[:2]), axis=1))) * mpc.relin.travel_mm
        worst = max(worst, err)
        np.testing.assert_allclose(lin.tension_N, ref.tension_N, atol=1e-3)  # carried to first order
    assert worst <= 1.5 * mpc.settings.relin_error_mm
    assert 3 <= mpc.counts["linearisations"] <= 60  # reused, but linearised again as the bound demands
    every = _mpc(paper_model, relin_error_mm=0.0)
    for k in range(5):
        every.linearise(q0 + k * 4e-4, d)
    assert every.counts["linearisations"] == 5
    # a change of direction always linearises again
    n = mpc.counts["linearisations"]
    mpc.linearise(q, -d)
    assert mpc.counts["linearisations"] == n + 1


def test_tracking_error_is_the_across_part_of_the_contouring_weights(paper_model):
    """One path frame (mpc.path_axes) for the weights and the blind guard's error: an error along the
    reference heading is progress (error 0, tangential weight), across it the corridor (full weight)."""
    from tdscr_ctrl.mpc import path_axes

    mpc = _mpc(paper_model, weight_tangential=0.05)
    N = mpc.settings.horizon
    rng = np.random.default_rng(3)
    for heading in rng.uniform(-400.0, 400.0, 25):
        t, n = path_axes(heading)
        assert t @ n == pytest.approx(0.0, abs=1e-15) and t @ t == pytest.approx(1.0) and n @ n == pytest.approx(1.0)
        ref = np.zeros((N, 3))
        ref[:, 2] = heading
        W = mpc.tracking_weights(ref)[0][:2, :2]
        for along, across in ((0.0, 0.3), (0.7, 0.0), (-0.2, 0.45)):
            e = along * t + across * n
            y, r0 = np.array([e[0] + 5.0, e[1] - 2.0, 0.0]), np.array([5.0, -2.0, heading])
            assert mpc.tracking_error_mm(y, r0) == pytest.approx(abs(across), abs=1e-12)
            assert e @ W @ e == pytest.approx(1.0 * across**2 + 0.05 * along**2, abs=1e-12)
    ts, ns = path_axes(np.array([0.0, 90.0]))  # the vector form, row by row
    np.testing.assert_allclose(ts, [[0.0, 1.0], [1.0, 0.0]], atol=1e-15)
    np.testing.assert_allclose(ns, [[1.0, 0.0], [0.0, -1.0]], atol=1e-15)


def test_counters_are_declared_and_the_fast_inverse_is_numpys(paper_model):
    from tdscr_ctrl.mpc import _inverse

    mpc = _mpc(paper_model)
    assert {k: mpc.counts[k] for k in ("steps", "solved", "hold", "fallback", "linearisations", "P_builds",
                                       "unpinned", "feedforward", "cut")} == dict.fromkeys(mpc.counts, 0)
    rng = np.random.default_rng(4)
    for M in rng.normal(size=(200, 2, 2)):  # the same numbers as np.linalg.inv (the MPC must not change)
        assert np.array_equal(_inverse(M), np.linalg.inv(M))
    assert _inverse(np.array([[1.0, 2.0], [2.0, 4.0]])) is None and _inverse(np.zeros((2, 2))) is None


def test_at_reading_is_two_calls_without_the_first_linearisation(paper_model):
    """Linearizer.at_reading (the MPC's re-linearisation) gives what a call and, where its Jacobians
    are not at the reading, a second call give: the same numbers, the same carried tau."""
    p, tol = paper_model.p_nominal, 1e-4
    a, b = Linearizer(paper_model, compile=False), Linearizer(paper_model, compile=False)
    q, d = np.array([0.4, 1.2]), np.array([1.0, 1.0])
    seconds = 0
    for k in range(12):
        q = q + np.array([0.02, -0.01]) * (1 + k % 3)
        ref = a(q, d, p)
        if float(np.max(np.abs(q - ref.q_jac_mm))) > tol:
            ref = a(q, d, p)
            seconds += 1
        got = b.at_reading(q, d, p, tol)
        for f in ("pose", "J", "tension_N", "dT_dq", "bend_deg", "dbend_dq", "tau", "q_jac_mm"):
            assert np.array_equal(getattr(got, f), getattr(ref, f)), f
        assert np.array_equal(a._tau, b._tau)
    assert seconds > 0  # the second evaluation was exercised


def test_evaluations_made_ahead_change_no_number(paper_model):
    """Linearizer.prepare (the model at the carried tau, evaluated between steps) gives bitwise what
    evaluating in the call gives, on re-linearisations (at_reading) and plain calls, through direction
    changes and a jump past the Newton start; a pose-only sibling gives a Linearisation's pose and tau."""
    p, tol = paper_model.p_nominal, 1e-4
    a, b = Linearizer(paper_model, compile=False), Linearizer(paper_model, compile=False)
    full, pose_only = a.sibling(), b.pose_sibling()
    rng = np.random.default_rng(7)
    q, d = np.array([0.4, 1.2]), np.array([1.0, 1.0])
    for k in range(24):
        q = q + rng.normal(0.0, 0.01, 2) + (0.2 if k == 15 else 0.0)
        if k in (8, 19):
            d = np.array([-d[0], d[1]])
        b.prepare(p)
        pose_only.prepare(p)
        if k % 3 == 2:
            b.prepare(p)  # (twice: evaluated once)
        ref, got = (a.at_reading(q, d, p, tol), b.at_reading(q, d, p, tol)) if k % 2 else (a(q, d, p), b(q, d, p))
        for f in ("pose", "J", "tension_N", "dT_dq", "bend_deg", "dbend_dq", "tau", "q_jac_mm"):
            assert np.array_equal(getattr(got, f), getattr(ref, f)), (k, f)
        want, have = full(q, d, p), pose_only(q, d, p)
        assert np.array_equal(have.pose, want.pose) and np.array_equal(have.tau, want.tau), k
    assert b.prepared >= 15 and pose_only.prepared >= 15  # the evaluations made ahead were used
    assert b.full_calls == a.full_calls >= 2  # (the jump and the first call solved from scratch)


def test_mpc_prepared_between_steps_commands_the_same(paper_model):
    """MPC.prepare between steps (the loop calls it after sending) changes no command: along a moving
    reading with a planned reversal pending (the branches' poses) and re-linearisations, an MPC
    prepared after every step commands and predicts bitwise what one never prepared does."""
    settings = MPCSettings(compile=False, horizon=8)
    a, b = MPC(paper_model, settings, control_rate_hz=RATE_HZ), MPC(paper_model, settings, control_rate_hz=RATE_HZ)
    N = settings.horizon
    s0 = np.array([1.0, -1.0])
    R = np.tile(s0, (N, 1))
    R[3:, 0] = -1.0  # tendon 1 reverses within the horizon, the model has not flipped
    u = np.array([1.5, -1.0, 0.0, 100.0])
    u_prev = {"a": u.copy(), "b": u.copy()}
    for k in range(30):
        u = u + np.array([0.004, -0.002, 0.0, 0.01])
        y = _world(paper_model, u, s0)
        kw = dict(y_est=y, u_meas=u, dirs=s0, ref_y=np.tile(y + np.array([0.05, 0.02, 0.1]), (N, 1)),
                  ref_u=np.tile(u, (N, 1)), ref_dirs=R, model_dirs=s0 if k < 24 else R[-1])
        ra = a.step(u_prev=u_prev["a"], **kw)
        rb = b.step(u_prev=u_prev["b"], **kw)
        b.prepare()
        assert ra.status == rb.status == "solved", k
        assert np.array_equal(ra.u, rb.u) and np.array_equal(ra.predicted, rb.predicted), k
        u_prev = {"a": ra.u, "b": rb.u}
    assert a.counts["linearisations"] == b.counts["linearisations"] >= 2
    assert b.lin.prepared >= 1 and sum(t.prepared for t in b._branches) >= 20


def test_fast_bookkeeping_is_numpys(paper_model):
    """The policy's kappa (floats) is numpy's row-sum norm of the Jacobians' change, and the step
    bounds kept for the same rate limits and planned directions are those computed afresh."""
    from dataclasses import replace

    from tdscr_ctrl.mpc import RelinearisePolicy

    mpc = _mpc(paper_model)
    rng = np.random.default_rng(11)
    pol = RelinearisePolicy(mpc.settings, np.array([1.0, 1.0]))
    lin = mpc.lin(np.array([0.5, 0.5]), [1, 1], paper_model.p_nominal)
    q, d = np.array([0.5, 0.5]), np.array([1.0, 1.0])
    pol.linearised(q, d, lin)
    for _ in range(40):
        J = rng.normal(0.0, 3.0, (3, 2))
        q2 = q + rng.uniform(1e-3, 0.02, 2)
        expect = float(np.abs(J[:2] - pol.base.J[:2]).sum(axis=1).max()) / float(np.max(np.abs(q2 - q)))
        pol.linearised(q2, d, replace(lin, J=J))
        assert pol.kappas[-1] == expect
        q = q2
    N = mpc.settings.horizon
    for k in range(12):
        dirs = rng.choice([-1, 1], size=(N, 2)) if k % 3 else np.tile([1, -1], (N, 1))
        mpc.all_step_bounds(dirs)
        got = mpc.all_step_bounds(dirs)  # (kept from the call before)
        mpc._bounds = None
        want = mpc.all_step_bounds(dirs)  # (afresh)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
        assert (want[0][:, :2][dirs > 0] == 0.0).all() and (want[1][:, :2][dirs < 0] == 0.0).all()


def test_qp_matrices_are_the_plain_construction(paper_model):
    """build_qp's P and A (flat puts, P's upper part by a mask) and the values handed to OSQP (flat
    takes) are bitwise those of the plain fancy-indexed construction, on random readings and headings."""
    mpc = _mpc(paper_model, weight_tangential=0.05)
    st, N, n = mpc.structure, mpc.settings.horizon, mpc.structure.n
    rng = np.random.default_rng(5)
    for _ in range(8):
        q, d = rng.uniform(-1.5, 1.5, 2), rng.choice([-1.0, 1.0], 2)
        lin = mpc.lin(q, d, paper_model.p_nominal)
        u = np.array([q[0], q[1], 0.0, 20.0])
        y = _world(paper_model, u, d)
        ref = np.tile(y + np.array([0.3, -0.2, 0.0]), (N, 1))
        ref[:, 2] += rng.normal(0.0, 40.0, N)
        qp, P, A = mpc.build_qp(lin, y, u, u, ref, np.tile(u, (N, 1)), np.tile(d, (N, 1)))
        h = ref[:, 2]
        ref_u = ref.copy()
        ref_u[:, 2] = y[2] + ((h - y[2] + 180.0) % 360.0 - 180.0)
        G = mpc._G(lin)
        Pf = mpc._P_const.copy()
        Pf[st.diag_rows, st.diag_cols] += np.matmul(np.matmul(G.T[None, :, :], mpc.tracking_weights(ref_u)), G).ravel()
        want_P = 2.0 * Pf
        want_P[np.tril_indices(n, -1)] = 0.0
        want_A = st.A_base.copy()
        want_A[st.model_rows, st.model_cols] = np.broadcast_to(np.stack([lin.dT_dq, lin.dbend_dq])[:, None],
                                                               (2, N, 2, 2)).ravel()
        assert np.array_equal(P, want_P) and np.array_equal(A, want_A)
        assert np.array_equal(st.values(P, "P"), P[st.P_rows, st.P_cols])
        assert np.array_equal(st.values(A, "A"), A[st.A_rows, st.A_cols])
        assert np.array_equal(qp.P.toarray(), want_P)


def test_a_tendon_held_at_its_one_sided_bound_does_not_creep(paper_model):
    """keep_directions: both tendons may only move on (ref_dirs +1) but the target lies behind them: the
    best is to stand. ADMM ends within its tolerance of that bound, inside it too, so without putting the
    first move on the bound its duals say is active the command creeps the allowed way every step."""
    mpc = _mpc(paper_model)
    N = mpc.settings.horizon
    u = np.array([0.32, 1.99, 0.0, 0.0])
    target = _world(paper_model, np.array([0.30, 1.96, 0.0, 0.0]), [1, 1])
    start = u.copy()
    for _ in range(300):
        y = _world(paper_model, u, [1, 1])
        r = mpc.step(y_est=y, u_meas=u, dirs=[1, 1], u_prev=u, ref_y=np.tile(target, (N, 1)),
                     ref_u=np.tile(start, (N, 1)), ref_dirs=np.ones((N, 2)))
        assert r.status == "solved"
        u = r.u
    np.testing.assert_array_equal(u[:2], start[:2])
