"""Tasks and trajectory optimisation: path geometry, corridor, parsers, the planners, trajectory files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tdscr_ctrl.errors import DataError, DescriptionError
from tdscr_ctrl.tasks import load_task
from tdscr_ctrl.tasks.path import parse as parse_path
from tdscr_ctrl.tasks.path import points_in_polygon, score_path
from tdscr_ctrl.trajopt import (REVERSAL_MIN_MOVE_MM, TrajoptSettings, corner_time_law, direction_plan, min_jerk,
                                path_time_law,
                                place_reversals, plan_path, plan_task, read_trajectory, reversal_jumps,
                                write_trajectory)

ROOT = Path(__file__).resolve().parents[1]


def _path(segments, width=3.0, speed=8.0, start=(0.0, 80.0)):
    return parse_path({"kind": "path", "name": "t", "corridor_width_mm": width, "speed_mm_s": speed,
                       "start": {"x_mm": start[0], "z_mm": start[1]}, "segment": segments}, "<test>")


@pytest.fixture(scope="module")
def paper_path():
    return load_task(ROOT / "planners" / "paper_path.toml")


def test_paper_path_is_the_papers(paper_path):
    kinds = [(e.kind, round(e.length_mm, 6)) for e in paper_path.elements]
    assert kinds[:3] == [("line", 40.0), ("line", 35.0), ("line", 35.0)]
    arc = paper_path.elements[3]
    assert arc.kind == "arc" and abs(1.0 / arc.curvature_per_mm) == pytest.approx(53.0)
    assert arc.length_mm == pytest.approx(53.0 * math.radians(135.0))
    assert paper_path.length_mm == pytest.approx(235.0, abs=0.2)
    assert paper_path.corridor_width_mm == 3.0
    # continuous centre line: each element starts where the previous one ended
    for a, b in zip(paper_path.elements[:-1], paper_path.elements[1:]):
        x, z, _ = a.point(a.length_mm)
        assert (float(x), float(z)) == pytest.approx((b.x0_mm, b.z0_mm), abs=1e-9)


def test_arc_distance_is_exact():
    t = _path([{"type": "arc", "radius_mm": 50.0, "turn_deg": 90.0, "start_heading_deg": 0.0}], start=(0.0, 0.0))
    # the arc turns clockwise from heading 0 about the centre (50, 0)
    c = np.array([50.0, 0.0])
    pts = np.array([c + 47.0 * np.array([-np.cos(a), np.sin(a)]) for a in np.linspace(0.1, 1.4, 7)])
    d, s = t.nearest(pts)
    np.testing.assert_allclose(d, 3.0, atol=1e-12)
    np.testing.assert_allclose(s, 50.0 * np.linspace(0.1, 1.4, 7), atol=1e-9)
    x, z, h = t.point_at(np.array([0.0, t.length_mm]))
    np.testing.assert_allclose([x[1], z[1], h[1]], [50.0, 50.0, 90.0], atol=1e-9)


def test_ray_casting_agrees_with_the_distance(paper_path):
    rng = np.random.default_rng(2)
    c = paper_path.centre_line(1.0)
    pts = c[rng.integers(0, len(c), 3000), :2] + rng.normal(0.0, 1.5, (3000, 2))
    d, s = paper_path.nearest(pts)
    inside = paper_path.inside_corridor(pts)
    away = (s > 3.0) & (s < paper_path.length_mm - 3.0)  # the square end caps differ from the distance test
    corner = np.zeros(len(pts), dtype=bool)
    for s_c, _ in paper_path.corners():  # mitred corners reach a little further than 1.5 mm
        corner |= np.abs(s - s_c) < 3.0
    sel = away & ~corner & (np.abs(d - 1.5) > 1e-6)
    np.testing.assert_array_equal(inside[sel], d[sel] < 1.5)
    assert points_in_polygon(np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([[0, 0], [2, 0], [2, 2], [0, 2.0]]) - 0.5
                             ).tolist() == [True, True]


def test_score_path_counts_outside_samples(paper_path):
    c = paper_path.centre_line(1.0)
    c = c[np.concatenate([[True], np.linalg.norm(np.diff(c[:, :2], axis=0), axis=1) > 1e-9])]  # element joints
    n = (c[1:-1, :2] - c[:-2, :2])
    n = np.column_stack([-n[:, 1], n[:, 0]]) / np.linalg.norm(n, axis=1)[:, None]
    pts = c[1:-1, :2] + 0.4 * n
    pts[10] = c[11, :2] + 2.5 * n[10]  # one sample 1 mm beyond the edge
    sc = score_path(paper_path, pts, c[1:-1, 2], 0.0)
    assert sc.outside_samples == 1
    assert sc.outside_max_mm == pytest.approx(1.0, abs=1e-6)
    assert sc.centre_max_mm == pytest.approx(2.5, abs=1e-6)
    assert sc.inside_pct == pytest.approx(100.0 * (len(pts) - 1) / len(pts))


@pytest.mark.parametrize("bad, key", [
    ({"corridor_width_mm": -1.0}, "corridor_width_mm"),
    ({"segment": []}, "segment"),
    ({"segment": [{"type": "spline"}]}, "segment[1].type"),
    ({"segment": [{"type": "line", "length_mm": "40", "heading_deg": 0.0}]}, "segment[1].length_mm"),
    ({"extra": 1}, "extra"),
])
def test_path_file_errors_name_the_key(bad, key):
    data = {"kind": "path", "name": "t", "corridor_width_mm": 3.0, "speed_mm_s": 8.0,
            "start": {"x_mm": 0.0, "z_mm": 80.0}, "segment": [{"type": "line", "length_mm": 40.0, "heading_deg": 0.0}]}
    data.update(bad)
    with pytest.raises(DescriptionError) as e:
        parse_path(data, "<test>")
    assert e.value.key == key


def test_rings_and_arch_files_parse():
    rings = load_task(ROOT / "planners" / "rings.toml")
    assert len(rings.rings) == 4
    assert [r.tilt_deg for r in rings.rings] == [0.0, 50.0, 30.0, 50.0]
    assert np.diff([r.centre_mm[2] for r in rings.rings]) == pytest.approx([65.0] * 3)
    for r in rings.rings:
        assert np.linalg.norm(r.axis) == pytest.approx(1.0) and 2 * r.inner_radius_mm == 8.0
        assert math.degrees(math.acos(r.axis[2])) == pytest.approx(r.tilt_deg)
    arch = load_task(ROOT / "planners" / "aortic_arch.toml")
    assert [(b.name, b.angle_to_arch_deg) for b in arch.branches] == [("LSA", 40.0), ("LCCA", 45.0), ("BCT", 60.0)]


def test_time_law_and_min_jerk():
    t, s = path_time_law(100.0, 10.0, 0.5, 0.05)
    assert s[0] == 0.0 and s[-1] == pytest.approx(100.0)
    v = np.diff(s) / np.diff(t)
    assert v.max() <= 10.0 + 1e-9 and np.all(np.diff(s) >= -1e-12)
    m = min_jerk(np.zeros(2), np.ones(2), 20)
    assert m[0].tolist() == [0, 0] and m[-1].tolist() == [1, 1] and np.all(np.diff(m[:, 0]) >= 0)


def test_corner_time_law_slows_down_at_corners():
    t0, s0 = path_time_law(100.0, 10.0, 0.5, 0.05)
    t, s = corner_time_law(100.0, 10.0, 0.5, 0.05, [(40.0, 90.0), (70.0, -45.0)], 0.5, 5.0)
    assert s[0] == 0.0 and s[-1] == pytest.approx(100.0) and np.all(np.diff(s) >= -1e-12)
    v = np.diff(s) / np.diff(t)
    sm = 0.5 * (s[1:] + s[:-1])
    at = lambda c: v[np.argmin(np.abs(sm - c))]  # noqa: E731
    assert at(40.0) == pytest.approx(5.0, rel=0.05)  # half speed at the 90 deg corner
    assert at(70.0) == pytest.approx(7.5, rel=0.05)  # a quarter less at the 45 deg one
    assert at(20.0) == pytest.approx(10.0, rel=0.01) and v.max() <= 10.0 + 1e-6
    assert t[-1] > t0[-1]  # slower in all
    t2, s2 = corner_time_law(100.0, 10.0, 0.5, 0.05, [], 0.5, 5.0)  # no corner: the plain law
    np.testing.assert_allclose(t2, t0)
    np.testing.assert_allclose(s2, s0)


def test_corner_time_law_keeps_the_plain_ramps_on_a_short_path():
    # 2 mm at 10 mm/s is too short for two 0.5 s ramps: both laws shorten them alike
    t0, _ = path_time_law(2.0, 10.0, 0.5, 0.001)
    t, s = corner_time_law(2.0, 10.0, 0.5, 0.001, [(1.0, 1e-9)], 1e-9, 0.5)  # a corner that slows nothing
    assert s[-1] == pytest.approx(2.0)
    assert t[-1] == pytest.approx(t0[-1], rel=0.01)


def test_direction_plan_merges_short_runs():
    d = np.array([[1, -1]] * 10 + [[-1, -1]] * 2 + [[1, -1]] * 10 + [[1, 1]] * 20)
    s = np.arange(len(d), dtype=float)
    out = direction_plan(d, s, 5.0)
    assert np.all(out[:22, 0] == 1)  # the 2-knot flip of q1 is gone
    assert np.all(out[22:, 1] == 1)  # the 20-knot run of q2 stays


def test_place_reversals_picks_the_smallest_jump_across_the_path(paper_model):
    # q1 pulled up, then released from knot 6; the tip's jump at a reversal depends on where it happens
    K = 25
    u = np.zeros((K, 4))
    u[:, 0] = np.concatenate([np.linspace(0.5, 2.0, 12), np.linspace(1.95, 1.4, K - 12)])
    u[:, 1] = np.linspace(-1.0, -2.5, K)
    dirs = np.tile([1, -1], (K, 1))
    dirs[6:, 0] = -1
    s = np.arange(K, dtype=float)
    rng = np.random.default_rng(3)
    a = rng.uniform(-np.pi, np.pi, K)  # arbitrary path tangents: the choice must follow them
    tangent = np.column_stack([np.sin(a), np.cos(a)])
    out, moved = place_reversals(paper_model, u, dirs, s, tangent, window_mm=100.0)
    k = int(np.flatnonzero(out[1:, 0] != out[:-1, 0])[0]) + 1
    assert np.all(out[:k, 0] == 1) and np.all(out[k:, 0] == -1) and np.all(out[:, 1] == -1)
    # brute force: the jump of a reversal at every knot, across the path
    d_new = dirs.copy()
    d_new[:, 0] = -1
    jump = -reversal_jumps(paper_model, u, d_new, 0)
    across = np.abs(jump[:, 0] * tangent[:, 1] - jump[:, 1] * tangent[:, 0])
    assert k == int(np.argmin(across[1:])) + 1
    assert moved == [(1, 6.0, float(k), pytest.approx(across[k]))]
    assert np.hypot(*jump[k]) > 10 * across[k]  # a real jump, along the path there
    # a reversal whose every jump crosses the path by more than drop_mm is not made
    out2, moved2 = place_reversals(paper_model, u, dirs, s, tangent, window_mm=100.0, drop_mm=0.5 * across.min())
    assert np.all(out2[:, 0] == 1) and np.isnan(moved2[0][2])


def _check_limits(traj, desc, st, follow_only=True):
    sel = np.array([p == "follow" for p in traj.phase]) if follow_only else np.ones(len(traj.t_s), bool)
    u, t = traj.u[sel], traj.t_s[sel]
    dt = np.diff(t)[:, None]
    lim = desc.limits
    rates = np.array([lim.q_rate_mm_s, lim.q_rate_mm_s, lim.rot_rate_deg_s, lim.ins_rate_mm_s]) * st.rate_fraction
    assert np.all(np.abs(np.diff(u, axis=0)) <= rates * dt + 1e-6)
    qb = desc.q_bend_limit_mm() * st.limit_margin
    assert np.all(np.abs(u[:, :2]) <= qb + 1e-6)
    assert np.all(u[:, 3] >= lim.ins_mm[0]) and np.all(u[:, 3] <= lim.ins_mm[1])
    # each tendon moves only in its planned direction
    du = np.diff(u[:, :2], axis=0)
    assert np.all(traj.dirs[sel][1:] * du >= -1e-6)


def test_plan_short_path_converges_within_limits(paper_model, paper_desc):
    task = _path([{"type": "line", "length_mm": 15.0, "heading_deg": 20.0},
                  {"type": "arc", "radius_mm": 40.0, "turn_deg": -30.0}], start=(5.0, 75.0))
    st = TrajoptSettings()
    res = plan_path(task, paper_model, st)
    assert res.status == "converged"
    assert res.max_centre_distance_mm < 0.05
    _check_limits(res.trajectory, paper_desc, st)
    phases = set(res.trajectory.phase)
    assert phases == {"approach", "settle", "follow", "hold"}


@pytest.mark.slow  # planning stays covered by test_plan_short_path_converges_within_limits
def test_plan_paper_path(paper_model, paper_desc, paper_path, tmp_path):
    st = TrajoptSettings()
    res = plan_path(paper_path, paper_model, st)
    assert res.status == "converged"
    assert res.ik_unreachable == 0
    assert res.max_centre_distance_mm < 0.25  # the plan (model's own tip): reversal placed, contouring
    _check_limits(res.trajectory, paper_desc, st)
    # a reversal the plan makes really moves the tendon back (the friction flips only then)
    tr = res.trajectory
    fol = np.flatnonzero([p == "follow" for p in tr.phase])
    d, du = tr.dirs[fol], np.diff(tr.u[fol, :2], axis=0)
    rev = np.argwhere(d[1:] != d[:-1])
    assert len(rev) >= 1
    for k, j in rev:
        assert d[k + 1, j] * du[k, j] >= REVERSAL_MIN_MOVE_MM - 1e-6
    assert any("reverses at s" in n for n in res.notes)
    out = write_trajectory(res.trajectory, tmp_path / "plan.csv")
    back = read_trajectory(out)
    np.testing.assert_allclose(back.u, res.trajectory.u, atol=1e-8)
    np.testing.assert_allclose(back.ref, res.trajectory.ref, atol=1e-8)
    np.testing.assert_array_equal(back.dirs, res.trajectory.dirs)
    assert back.phase == res.trajectory.phase


def test_plan_arch_targets_by_3d_ik(paper_model):
    arch = load_task(ROOT / "planners" / "aortic_arch.toml")
    res = plan_task(arch, paper_model)
    assert res.ik_unreachable == 0 and res.max_position_error_mm < 1e-3
    rots = {int(round(r)) for r in res.trajectory.u[:, 2]}
    assert len(rots) > 3  # the branches need different rotations


def test_rings_beyond_the_insertion_stroke_are_reported(paper_model):
    from dataclasses import replace

    from tdscr_ctrl.model import build_model

    rings = load_task(ROOT / "planners" / "rings.toml")
    assert plan_task(rings, paper_model).ik_unreachable == 0  # the filed 300 mm stroke reaches all four
    short = paper_model.desc
    short = replace(short, limits=replace(short.limits, ins_mm=(0.0, 150.0)))
    res = plan_task(rings, build_model(short))
    assert res.ik_unreachable > 0 and any("beyond the model's reach" in n for n in res.notes)


def test_bad_trajectory_files(tmp_path):
    p = tmp_path / "x.csv"
    p.write_text("t_s,q1_mm\n0,1\n")
    with pytest.raises(DataError):
        read_trajectory(p)
    with pytest.raises(DataError):
        read_trajectory(tmp_path / "missing.csv")


def test_exact_linearisation_is_the_mpc_linearizers_at_every_knot(paper_model):
    """The planner's exact linearisation (through Linearizer.evaluate) equals the MPC's
    Linearizer solved from scratch at each knot (pose, dpose/dq, tensions)."""
    from tdscr_ctrl.mpc import Linearizer
    from tdscr_ctrl.trajopt.qp import ExactLinearisation

    u = np.array([[0.5, 0.3, 0.0, 10.0], [1.2, -0.4, 0.0, 12.0], [-0.8, 0.9, 0.0, 14.0]])
    dirs = np.array([[1, 1], [1, -1], [-1, 1]])
    p = paper_model.p_nominal
    ex = ExactLinearisation(paper_model)(u, dirs, p)
    for k in range(len(u)):
        lin = Linearizer(paper_model, compile=False)  # a fresh one: a full solve at this reading
        ref = lin(u[k, :2], dirs[k], p)
        np.testing.assert_allclose(ex["pose"][k], ref.pose, atol=1e-7)
        np.testing.assert_allclose(ex["J"][k], ref.J, rtol=1e-4)  # (both at the solved tau, to its tolerance)
        np.testing.assert_allclose(ex["T"][k], ref.tension_N, rtol=1e-6)


def test_the_planner_does_not_import_the_estimator():
    """tdscr plan's start-up: importing trajopt (and the plot) must not pull in the estimator and
    through it filterpy and scipy.stats (about a second of every cold plan)."""
    import subprocess
    import sys

    code = ("import sys, tdscr_ctrl.trajopt, tdscr_ctrl.tasks; "
            "print(','.join(m for m in ('tdscr_ctrl.estimation', 'filterpy', 'scipy.stats', 'matplotlib.pyplot') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""


def test_point_at_a_vector_is_each_points_own(paper_path):
    """The centre-line points of a vector of arc lengths (within one element, across elements,
    unsorted, beyond the ends) are those of each arc length alone."""
    L = paper_path.length_mm
    starts = [e.s0_mm for e in paper_path.elements]
    for s in (np.linspace(10.0, 12.0, 8), np.linspace(0.0, L, 37), np.array([L + 5.0, -3.0, starts[2] + 0.1, 1.0]),
              np.array([starts[1]]), np.array([])):
        x, z, h = paper_path.point_at(s)
        assert x.shape == s.shape
        for i, si in enumerate(s):
            xi, zi, hi = paper_path.point_at(np.array([si]))
            assert (x[i], z[i], h[i]) == (xi[0], zi[0], hi[0])
        if s.size:
            e = paper_path.elements[-1]
            assert paper_path.point_at(np.array([L + 5.0]))[0][0] == e.point(np.array([e.length_mm]))[0][0]
