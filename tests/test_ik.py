"""Inverse kinematics: every solver meets every reachable grid pose, they agree, limits hold, bad input is refused.

Independent check throughout: a result's q and directions are put back through the
model's displacement-control FK (``tip_pose``, which inverts q -> tau by itself), not
through the tendon-angle chain the solvers iterate on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tdscr_ctrl.conventions import initial_direction, pose3d_from_planar
from tdscr_ctrl.errors import InputError
from tdscr_ctrl.ik import FastIK, FastSettings, PaperSettings, solve_ik, solve_ik_3d
from tdscr_ctrl.ik.fast import fast_ik
from tdscr_ctrl.ik.guess import pcc_guess_function
from tdscr_ctrl.ik.settings import POSE_METRIC_MM_PER_DEG
from tdscr_ctrl.model import build_model
from tdscr_ctrl.tasks import load_task

ROOT = Path(__file__).resolve().parents[1]


SOLVERS = ("fast", "paper", "ipopt")
TOL = {"fast": (1e-6, 1e-6), "paper": (0.1, 0.5), "ipopt": (1e-6, 1e-6)}


@pytest.fixture(scope="module")
def grid():
    return load_task(ROOT / "planners" / "pose_grid.toml").as_array()


@pytest.fixture(scope="module")
def grid_results(paper_model, grid):
    return {s: [solve_ik(paper_model, x, phi, solver=s) for x, phi in grid] for s in SOLVERS}


def _fk(model, r):
    return model.tip_pose(r.q_mm, r.dirs)


def _within_limits(desc, r):
    qb = desc.q_bend_limit_mm()
    lo, hi = desc.limits.q_mm
    assert np.all(np.abs(r.q_mm) <= qb * (1 + 1e-9)), r.q_mm
    assert np.all((r.q_mm >= lo) & (r.q_mm <= hi)), r.q_mm
    assert np.all(np.abs(r.total_angle_deg) <= desc.bending_limit_deg * (1 + 1e-9))
    assert np.all(np.abs(r.tension_N) <= np.asarray(desc.limits.tension_N))


def test_every_solver_reaches_every_reachable_grid_pose(paper_model, paper_desc, grid, grid_results):
    fast, ipopt = grid_results["fast"], grid_results["ipopt"]
    n_reach = 0
    for i, (x, phi) in enumerate(grid):
        reach = {s: grid_results[s][i].reachable for s in SOLVERS}
        # reachability is a property of the target, not of the solver
        assert len(set(reach.values())) == 1, (x, phi, {s: grid_results[s][i].status for s in SOLVERS})
        for s in SOLVERS:
            r = grid_results[s][i]
            _within_limits(paper_desc, r)
            fk = _fk(paper_model, r)
            assert fk["x_mm"] == pytest.approx(r.x_mm, abs=1e-7)  # the reported pose is what q gives
            assert fk["phi_deg"] == pytest.approx(r.phi_deg, abs=1e-7)
            if r.reachable:
                pt, at = TOL[s]
                assert abs(fk["x_mm"] - x) <= pt and abs(fk["phi_deg"] - phi) <= at, (s, x, phi)
                np.testing.assert_array_equal(r.dirs, initial_direction(r.q_mm))
            else:
                assert r.status != "converged" and (r.pos_error_mm > pt or r.ang_error_deg > at)
        n_reach += reach["fast"]
    assert n_reach >= 18  # the grid is the paper's experiment: (nearly) all of it is reachable
    # agreement: all start from the least-bent PCC root, so they land on the same branch
    for i in range(len(grid)):
        if fast[i].reachable:
            np.testing.assert_allclose(fast[i].q_mm, ipopt[i].q_mm, atol=1e-5)
            # the paper's stop at 0.1 mm / 0.5 deg leaves q within ~ 0.5 deg * D0 of the exact one
            np.testing.assert_allclose(grid_results["paper"][i].q_mm, fast[i].q_mm, atol=0.03)


def test_unreachable_grid_pose_is_the_same_closest_pose_for_fast_and_ipopt(grid, grid_results):
    for i, (x, phi) in enumerate(grid):
        f, o = grid_results["fast"][i], grid_results["ipopt"][i]
        if not f.reachable:
            np.testing.assert_allclose(f.achieved, o.achieved, atol=1e-3)
            assert f.pos_error_mm == pytest.approx(o.pos_error_mm, abs=1e-3)


def test_several_solutions_same_pose(paper_model):
    """(57 mm, 120 deg) is met by a C-like and a more curled S-like shape: both are found, both exact."""
    x, phi = 57.0, 120.0
    cold = solve_ik(paper_model, x, phi)
    # start on the other branch: theta_I = 140 deg
    th = np.radians([140.0, phi - 140.0]) * paper_model.desc.D0_mm
    tau_other = np.asarray(paper_model.fk(th * 1e-3, initial_direction(th), paper_model.p_nominal)[2]).ravel()
    other = solve_ik(paper_model, x, phi, warm=tau_other)
    ip = solve_ik(paper_model, x, phi, solver="ipopt")
    assert cold.reachable and other.reachable and ip.reachable
    assert np.max(np.abs(cold.q_mm - other.q_mm)) > 0.3  # two different shapes
    np.testing.assert_allclose(cold.q_mm, ip.q_mm, atol=1e-5)  # same start, same branch
    for r in (cold, other):
        fk = _fk(paper_model, r)
        assert fk["x_mm"] == pytest.approx(x, abs=1e-6) and fk["phi_deg"] == pytest.approx(phi, abs=1e-6)
    assert np.sum(cold.total_angle_deg**2) < np.sum(other.total_angle_deg**2)  # cold start: least bending


@pytest.mark.parametrize("solver", SOLVERS)
def test_mode_II_holds_the_proximal_tendon_and_meets_the_heading(paper_model, solver):
    r = solve_ik(paper_model, 20.0, 60.0, solver=solver, mode="II", q_held_mm=1.0)
    ref = solve_ik(paper_model, 20.0, 60.0, solver="ipopt", mode="II", q_held_mm=1.0)
    assert r.reachable and r.mode == "II"
    assert r.q_mm[0] == pytest.approx(1.0, abs=1e-6)
    fk = _fk(paper_model, r)
    assert abs(fk["phi_deg"] - 60.0) <= TOL[solver][1]
    assert r.pos_error_mm == pytest.approx(abs(fk["x_mm"] - 20.0), abs=1e-6)  # lateral miss reported
    assert r.pos_error_mm > 1.0  # with q1 held, x = 20 mm is not where the heading puts the tip
    assert r.q_mm[1] == pytest.approx(ref.q_mm[1], abs=0.03 if solver == "paper" else 1e-6)


def test_mode_II_heading_beyond_the_distal_limit_is_flagged(paper_model, paper_desc):
    r = solve_ik(paper_model, 0.0, 200.0, mode="II", q_held_mm=0.5)
    assert not r.reachable
    assert r.q_mm[0] == pytest.approx(0.5, abs=1e-6)
    assert r.q_mm[1] == pytest.approx(paper_desc.q_bend_limit_mm(), rel=1e-8)  # distal at its bending limit
    assert r.ang_error_deg > 10


@pytest.mark.parametrize("solver", SOLVERS)
def test_unreachable_targets_return_closest_pose_flagged(paper_model, paper_desc, solver):
    far = solve_ik(paper_model, 80.0, 0.0, solver=solver)  # beyond the reach of a 72.6 mm catheter
    bent = solve_ik(paper_model, 0.0, 320.0, solver=solver)  # heading beyond 2 x 150 deg
    for r in (far, bent):
        assert not r.reachable and r.status != "converged"
        _within_limits(paper_desc, r)
        assert r.pos_error_mm == pytest.approx(abs(r.x_mm - r.target[0]), abs=1e-12)
    assert far.pos_error_mm > 10.0
    if solver != "paper":  # the paper's Newton has no notion of a closest pose (documented)
        assert bent.phi_deg == pytest.approx(300.0, abs=1e-6)  # both segments at the bending limit
        np.testing.assert_allclose(np.abs(bent.total_angle_deg), 150.0, rtol=1e-8)


def test_closest_pose_is_locally_closest(paper_model, paper_desc):
    """No feasible perturbation of the fast solver's closest pose gets nearer to the target (the metric)."""
    r = solve_ik(paper_model, 80.0, 0.0, settings=FastSettings(max_iterations=40))
    ref = solve_ik(paper_model, 80.0, 0.0, solver="ipopt")
    np.testing.assert_allclose(r.q_mm, ref.q_mm, atol=1e-3)

    def cost(q):
        fk = paper_model.tip_pose(q, r.dirs)
        return (fk["x_mm"] - 80.0) ** 2 + (POSE_METRIC_MM_PER_DEG * fk["phi_deg"]) ** 2

    c0 = cost(r.q_mm)
    qb = paper_desc.q_bend_limit_mm()
    for dq in ([0.01, 0], [-0.01, 0], [0, 0.01], [0, -0.01], [0.01, 0.01], [-0.01, -0.01]):
        q = r.q_mm + np.array(dq)
        if np.all(np.abs(q) <= qb):
            assert cost(q) >= c0 - 1e-6


def test_limits_respected_on_random_targets(paper_model, paper_desc):
    rng = np.random.default_rng(7)
    ik = fast_ik(paper_model)
    for x, phi in zip(rng.uniform(-90, 90, 40), rng.uniform(-330, 330, 40)):
        r = ik.solve(x, phi)
        _within_limits(paper_desc, r)
        fk = _fk(paper_model, r)
        assert fk["x_mm"] == pytest.approx(r.x_mm, abs=1e-7)
        if r.reachable:
            assert abs(fk["x_mm"] - x) <= 1e-6 and abs(fk["phi_deg"] - phi) <= 1e-6
    # the paper's method, clipped to the same box, too
    for x, phi in [(70.0, 0.0), (-30.0, 250.0)]:
        _within_limits(paper_desc, solve_ik(paper_model, x, phi, solver="paper"))


def test_given_directions_are_used(paper_model):
    r = solve_ik(paper_model, 10.0, 20.0, dirs=[-1, -1])  # released tendons with q > 0: valid history
    assert r.reachable and list(r.dirs) == [-1, -1] and np.all(r.q_mm > 0)
    fk = paper_model.tip_pose(r.q_mm, [-1, -1])
    assert fk["x_mm"] == pytest.approx(10.0, abs=1e-6)
    pulled = solve_ik(paper_model, 10.0, 20.0)
    assert list(pulled.dirs) == [1, 1] and abs(pulled.q_mm[1] - r.q_mm[1]) > 1e-3  # friction: other q


def test_warm_start_tracks_in_few_iterations(paper_model):
    ik = fast_ik(paper_model)
    prev = ik.solve(20.0, 0.0)
    for k in range(1, 20):
        r = ik.solve(20.0 + 0.05 * k, 0.2 * k, warm=prev)
        assert r.reachable and r.iterations <= 2
        prev = r
    # warm start from the last tau also works as a plain array
    assert ik.solve(21.0, 4.0, warm=prev.tau).reachable


def test_compiled_and_vm_loops_agree(paper_model):
    vm = FastIK(paper_model, FastSettings(compile=False))
    assert vm.backend == "casadi"
    c = fast_ik(paper_model)
    for x, phi in [(30.0, 45.0), (80.0, 0.0), (5.0, -60.0)]:
        a, b = vm.solve(x, phi), c.solve(x, phi)
        np.testing.assert_allclose(a.q_mm, b.q_mm, atol=1e-12)
        assert a.status == b.status and a.iterations == b.iterations


def test_3d_round_trip(paper_model):
    q = np.array([1.3, -0.7])
    fk = paper_model.tip_pose(q, initial_direction(q))
    for rot, ins in [(40.0, 20.0), (-120.0, 5.0), (170.0, 60.0)]:
        pos, d = pose3d_from_planar(fk["x_mm"], fk["y_mm"], fk["phi_deg"], rot, ins)
        r = solve_ik_3d(paper_model, pos, d, rot_hint_deg=rot)
        assert r.reachable and r.status == "converged"
        assert r.pos_error_mm < 1e-6 and r.ang_error_deg < 1e-6 and abs(r.out_of_plane_deg) < 1e-9
        np.testing.assert_allclose(r.achieved_position_mm, pos, atol=1e-6)
        np.testing.assert_allclose(r.achieved_direction, d, atol=1e-8)
        # the solution goes back through the same convention
        p2, d2 = pose3d_from_planar(r.planar.x_mm, r.planar.y_mm, r.planar.phi_deg, r.rot_deg, r.ins_mm)
        np.testing.assert_allclose(p2, pos, atol=1e-6)
        np.testing.assert_allclose(r.q_mm, q, atol=1e-5)  # same shape, found on the hinted rotation
        assert abs((r.rot_deg - rot + 180) % 360 - 180) < 1e-9


def test_3d_out_of_plane_part_is_reported(paper_model):
    q = np.array([1.0, 0.5])
    fk = paper_model.tip_pose(q, [1, 1])
    pos, d = pose3d_from_planar(fk["x_mm"], fk["y_mm"], fk["phi_deg"], 30.0, 10.0)
    tilt = np.radians(12.0)
    n = np.array([-np.sin(np.radians(30.0)), np.cos(np.radians(30.0)), 0.0])  # normal of the plane
    d2 = np.cos(tilt) * d + np.sin(tilt) * n
    r = solve_ik_3d(paper_model, pos, d2)
    assert r.out_of_plane_deg == pytest.approx(12.0, abs=1e-9)
    assert r.pos_error_mm < 1e-6  # the position is still met


def test_3d_insertion_outside_its_stroke_is_flagged(paper_model):
    r = solve_ik_3d(paper_model, [10.0, 10.0, 60.0], [0.0, 1.0, 1.0])  # would need ins < 0
    assert not r.reachable and r.status.startswith("insertion_limit")
    assert r.ins_mm == pytest.approx(0.0) and r.pos_error_mm > 1.0


def test_pcc_guess_is_eq19_of_the_pcc_model(paper_desc):
    """The guess solves eq. (19) exactly: the model's PCC variant at q = D0 theta hits the target x."""
    pcc = build_model(paper_desc, "pcc")
    f = pcc_guess_function()
    for x, phi in [(20.0, 45.0), (30.0, -45.0), (0.0, 90.0)]:
        theta, found = f(x, phi, np.radians(150.0), 36.3, 36.3)
        theta = np.asarray(theta).ravel()
        assert int(found) == 1
        q = theta * paper_desc.D0_mm
        out = pcc.tip_pose(q, initial_direction(q))
        assert out["x_mm"] == pytest.approx(x, abs=1e-9) and out["phi_deg"] == pytest.approx(phi, abs=1e-9)


@pytest.mark.parametrize("solver", SOLVERS)
def test_bad_targets_raise_input_error(paper_model, solver):
    for x, phi in [(np.nan, 0.0), (10.0, np.inf), ("a", 0.0)]:
        with pytest.raises(InputError):
            solve_ik(paper_model, x, phi, solver=solver)
    with pytest.raises(InputError, match="q_held"):
        solve_ik(paper_model, 10.0, 0.0, solver=solver, mode="II")
    with pytest.raises(InputError, match="outside its limits"):
        solve_ik(paper_model, 10.0, 0.0, solver=solver, mode="II", q_held_mm=5.0)
    with pytest.raises(InputError, match="dirs"):
        solve_ik(paper_model, 10.0, 0.0, solver=solver, dirs=[1, 0])
    with pytest.raises(InputError):
        solve_ik_3d(paper_model, [np.nan, 0, 50], [0, 0, 1], solver=solver)


def test_settings_are_checked(paper_model):
    with pytest.raises(InputError, match="PaperSettings"):
        solve_ik(paper_model, 10.0, 0.0, solver="paper", settings=FastSettings())
    with pytest.raises(InputError):
        PaperSettings(pos_tol_mm=-1.0)
    with pytest.raises(InputError):
        solve_ik(paper_model, 10.0, 0.0, solver="newton")
    with pytest.raises(InputError, match="mode"):
        solve_ik(paper_model, 10.0, 0.0, mode="III")


def test_pose_grid_task_and_bad_pose_sets(tmp_path):
    from tdscr_ctrl.errors import DescriptionError

    g = load_task(ROOT / "planners" / "pose_grid.toml")
    assert len(g) == 20 and g.poses[0] == (0.0, -45.0) and g.poses[-1] == (40.0, 90.0)
    assert {x for x, _ in g.poses} == {0.0, 10.0, 20.0, 30.0, 40.0}
    assert {p for _, p in g.poses} == {-45.0, 0.0, 45.0, 90.0}
    for text, key in [
        ('kind = "pose_set"\nname = "a"\n', "grid"),
        ('kind = "pose_set"\nname = "a"\n[grid]\nx_mm = [1.0]\n', "grid.phi_deg"),
        ('kind = "pose_set"\nname = "a"\n[grid]\nx_mm = [1.0]\nphi_deg = ["x"]\n', "grid.phi_deg"),
        ('kind = "pose_set"\nname = "a"\n[[pose]]\nx_mm = 1.0\nphi_deg = 2.0\nrot_deg = 3.0\n', "pose[1].rot_deg"),
        ('kind = "pose_set"\nname = "a"\nextra = 1\n', "extra"),
    ]:
        p = tmp_path / "t.toml"
        p.write_text(text)
        with pytest.raises(DescriptionError, match=key.replace("[", r"\[").replace("]", r"\]")) as e:
            load_task(p)
        assert str(p) in str(e.value)


# ---- directions other than the straight catheter's ------------------------------------------
def test_a_pose_out_of_reach_from_the_straight_catheter_is_reached_with_the_other_friction(paper_model, paper_desc):
    """(40 mm, -45 deg) needs the distal segment beyond 150 deg when its tendon arrives released
    (from the straight catheter); arriving pulled (past the target and back) it bends more per
    mm of tendon, and the pose is reached within the limits."""
    from tdscr_ctrl.ik import solve_ik_any_directions

    first = solve_ik(paper_model, 40.0, -45.0)
    assert not first.reachable and list(first.dirs) == list(initial_direction(first.q_mm))
    r = solve_ik_any_directions(paper_model, 40.0, -45.0)
    assert r.reachable and r.pos_error_mm < 1e-4 and r.ang_error_deg < 1e-4
    assert list(r.dirs) != list(initial_direction(r.q_mm))  # q2 < 0 reached pulled
    assert np.all(np.abs(r.total_angle_deg) <= paper_desc.bending_limit_deg + 1e-9)
    out = paper_model.tip_pose(r.q_mm, r.dirs)  # the model agrees at those directions
    assert out["x_mm"] == pytest.approx(40.0, abs=1e-4) and out["phi_deg"] == pytest.approx(-45.0, abs=1e-4)
    # a pose in reach from the straight catheter: the same solution as solve_ik
    a, b = solve_ik_any_directions(paper_model, 20.0, 45.0), solve_ik(paper_model, 20.0, 45.0)
    np.testing.assert_array_equal(a.q_mm, b.q_mm)
    np.testing.assert_array_equal(a.dirs, b.dirs)
    # out of reach with every direction: the closest pose of all, flagged
    far, far0 = solve_ik_any_directions(paper_model, 70.0, -90.0), solve_ik(paper_model, 70.0, -90.0)

    def cost(res):
        return res.pos_error_mm + POSE_METRIC_MM_PER_DEG * res.ang_error_deg

    assert not far.reachable and cost(far) <= cost(far0)


def test_approach_via_goes_past_and_back_within_the_limits(paper_model, paper_desc):
    from tdscr_ctrl.conventions import directions_from_sequence
    from tdscr_ctrl.ik import solve_ik_any_directions
    from tdscr_ctrl.trajopt import approach_via

    rest = np.zeros(4)
    r = solve_ik_any_directions(paper_model, 40.0, -45.0)
    u_t = np.array([r.q_mm[0], r.q_mm[1], 0.0, 0.0])
    via = approach_via(paper_model, rest, u_t, r.dirs, 0.95)
    assert via is not None and via[0] == u_t[0] and via[1] < u_t[1]  # q2 goes further out, q1 straight there
    seq = np.linspace(rest[:2], via[:2], 50)
    seq = np.vstack([seq, np.linspace(via[:2], u_t[:2], 50)[1:]])
    assert list(directions_from_sequence(seq, 1e-9)[-1]) == list(r.dirs)  # it arrives as the solution needs
    out = paper_model.tip_pose(via[:2], (1, -1))  # the point past it is reached released: inside the margin
    assert np.all(np.abs(out["total_angle_deg"]) <= 0.95 * paper_desc.bending_limit_deg + 1e-9)
    # directions the straight move gives (a tendon that does not move keeps its own): no detour
    assert approach_via(paper_model, rest, np.array([1.0, -1.0, 0, 0]), (1, -1), 0.95) is None
    assert approach_via(paper_model, rest, rest, (1, 1), 0.95) is None
    # no room: a target at the bending limit (released) that must arrive pulled, from beyond it
    lim = solve_ik(paper_model, 40.0, -45.0)  # q2 exactly at its 150 deg limit, released
    with pytest.raises(InputError, match="no room"):
        approach_via(paper_model, rest, np.array([lim.q_mm[0], lim.q_mm[1], 0.0, 0.0]), (1, 1), 1.0)
