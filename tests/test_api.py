"""The public face (``import tdscr_ctrl as td``): each call on a small case, and its errors.

Checks are against independent computations where there is one (the IK solution put back
through the forward kinematics, the plan's dwell at the IK inputs, a recording read back
against the run that wrote it), and run from a working directory that is not the
repository (the project's own files must resolve against the package).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import tdscr_ctrl as td
from tdscr_ctrl.trajopt import dwell_spans

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture()
def elsewhere(tmp_path, monkeypatch):
    """Run the test from an empty directory that is not the repository."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.fixture(scope="module")
def model():
    return td.load_model()


def test_import_is_cheap_and_the_api_loads_on_first_use():
    assert callable(td.solve_ik) and 'tdscr_ctrl.api' in sys.modules  # here: loaded by the first use
    code = ("import sys, tdscr_ctrl as td;"
            "heavy = [m for m in ('casadi', 'rerun', 'tdscr_ctrl.api') if m in sys.modules];"
            "assert not heavy, heavy; assert issubclass(td.UnreachableError, td.TdscrError);"
            "print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd="/")
    assert out.returncode == 0, out.stderr
    with pytest.raises(AttributeError):
        td.no_such_name  # noqa: B018


def test_load_model_resolves_project_files_from_any_directory(elsewhere, model):
    assert not (elsewhere / "models").exists()
    a = td.load_model("models/paper_prototype.toml")
    b = td.load_model("paper_prototype", variant="pcc")
    assert a.desc == model.desc and b.desc == model.desc and b.variant == "pcc"
    assert td.load_model(model.desc).desc == model.desc
    with pytest.raises(td.InputError, match="variant"):
        td.load_model(variant="exact")
    with pytest.raises(td.DescriptionError, match="no_such_model"):
        td.load_model("no_such_model.toml")


def test_fk_matches_the_model_and_refuses_bad_input(model):
    one = td.fk(model, 0.4, -0.2)
    ref = model.tip_pose(np.array([0.4, -0.2]), np.array([1, -1]))  # straight-catheter directions: sign(q)
    assert isinstance(one.x_mm, float) and one.T_N.shape == (2,)
    np.testing.assert_allclose([one.x_mm, one.y_mm, one.phi_deg], [ref["x_mm"], ref["y_mm"], ref["phi_deg"]])
    np.testing.assert_array_equal(one.dirs, [1, -1])
    many = td.fk(model, [0.0, 0.4], [0.0, 0.3], dirs=(-1, -1))
    assert many.x_mm.shape == (2,) and many.x_mm[0] == pytest.approx(0.0, abs=1e-9)
    assert many.x_mm[1] != pytest.approx(one.x_mm)  # other q, other directions: another pose
    with pytest.raises(td.InputError, match="finite"):
        td.fk(model, float("nan"), 0.0)
    with pytest.raises(td.InputError, match="outside the stroke"):
        td.fk(model, 1e308, 0.0)
    with pytest.raises(td.InputError, match=r"q = 49 mm is outside the stroke \[-3.8, 3.8\]"):
        td.fk(model, 0.0, 49.0)
    with pytest.raises(td.InputError, match="dirs"):
        td.fk(model, 0.1, 0.1, dirs=(2, 1))


def test_solve_ik_in_plane_is_put_back_by_the_forward_kinematics(model):
    r = td.solve_ik(model, x_mm=20.0, phi_deg=30.0)
    back = td.fk(model, r.q_mm[0], r.q_mm[1], dirs=r.dirs)
    assert r.reachable
    assert back.x_mm == pytest.approx(20.0, abs=1e-4) and back.phi_deg == pytest.approx(30.0, abs=1e-3)


def test_solve_ik_with_the_axial_position_and_in_3d(model):
    r = td.solve_ik(model, x_mm=15.0, y_mm=75.0, phi_deg=20.0)  # y beyond the free tip's: the insertion makes it up
    assert r.reachable and r.ins_mm > 0
    np.testing.assert_allclose(r.achieved_position_mm[[0, 2]], [15.0, 75.0], atol=1e-3)
    turned = (0.0, np.sin(np.radians(20.0)), np.cos(np.radians(20.0)))  # the same target turned 90 deg about Z
    r3 = td.solve_ik(model, position_mm=(0.0, 15.0, 75.0), direction=turned)
    assert r3.reachable
    np.testing.assert_allclose(r3.q_mm, r.q_mm, atol=1e-6)  # the bending plane turns, the tendons do not change
    np.testing.assert_allclose(r3.achieved_position_mm, [0.0, 15.0, 75.0], atol=1e-3)


def test_an_unreachable_target_raises_with_the_closest_pose(model):
    with pytest.raises(td.UnreachableError) as e:
        td.solve_ik(model, x_mm=80.0, phi_deg=10.0)  # beyond the 72.6 mm catheter
    closest = e.value.closest
    assert closest is not None and not closest.reachable and closest.pos_error_mm > 1.0
    assert "80" in str(e.value) and "closest" in str(e.value)
    same = td.solve_ik(model, x_mm=80.0, phi_deg=10.0, allow_unreachable=True)
    np.testing.assert_allclose(same.q_mm, closest.q_mm)


@pytest.mark.parametrize("kwargs, match", [
    (dict(x_mm=10.0), "both"),
    (dict(), "give"),
    (dict(x_mm=float("inf"), phi_deg=0.0), "finite"),
    (dict(x_mm=1.0, phi_deg=1.0, position_mm=(0, 0, 70), direction=(0, 0, 1)), "give"),
    (dict(position_mm=(0, 0, 70)), "both"),
    (dict(x_mm=1.0, y_mm=70.0, phi_deg=1.0, dirs=(1, 1)), "3-D"),
])
def test_solve_ik_refuses_bad_targets(model, kwargs, match):
    with pytest.raises(td.InputError, match=match):
        td.solve_ik(model, **kwargs)


def test_plan_of_ik_targets_dwells_at_their_inputs(model):
    from tdscr_ctrl.trajopt import Trajectory, dwell_spans

    a, b = td.solve_ik(model, x_mm=20.0, phi_deg=30.0), td.solve_ik(model, x_mm=-10.0, phi_deg=-20.0)
    p = td.plan(model, [a, b], settle_s=1.0)
    tr = p.trajectory
    assert isinstance(tr, Trajectory) and p.task is not None and len(p.task) == 2
    spans = dwell_spans(tr)
    assert len(spans) == 2 and all(e - s == pytest.approx(1.0) for s, e in spans)
    for (s, e), r in zip(spans, (a, b)):
        ref, u = tr.sample([0.5 * (s + e)])
        np.testing.assert_allclose(u[0, :2], r.q_mm, atol=1e-12)
        np.testing.assert_allclose(ref[0, [0, 2]], [r.x_mm, r.phi_deg], atol=1e-9)
        np.testing.assert_array_equal(tr.dirs_at([0.5 * (s + e)])[0], r.dirs)
    assert tr.u[0].tolist() == [0.0] * 4 and tr.u[-1].tolist() == [0.0] * 4  # from rest, back to rest
    pairs = td.plan(model, [(20.0, 30.0)], settle_s=1.0)
    np.testing.assert_allclose(pairs.trajectory.sample([0.5 * sum(dwell_spans(pairs.trajectory)[0])])[1][0, :2],
                               a.q_mm, atol=1e-9)


def test_plan_of_a_task_file_by_name_from_any_directory(elsewhere, model):
    p = td.plan(model, "pose_grid", settle_s=0.5)
    assert p.task.name and len(p.task) == 20
    assert p.trajectory.meta["unreachable_targets"] == p.ik_unreachable


def test_plan_refuses_what_it_cannot_plan(model):
    with pytest.raises(td.InputError, match="target 1"):
        td.plan(model, ["not a target"])
    with pytest.raises(td.InputError, match="cannot plan"):
        td.plan(model, 42)
    with pytest.raises(td.DescriptionError):
        td.plan(model, "no_such_task")


def test_trajectory_from_rows_needs_no_positional_arrays():
    from tdscr_ctrl.trajopt import Trajectory

    t = np.array([0.0, 1.0, 2.0])
    u = np.array([[0, 0, 0, 0], [0.3, 0.2, 0, 0], [0.1, 0.2, 0, 0]], dtype=float)
    tr = Trajectory.from_rows("hand", t_s=t, u=u, ref=np.zeros((3, 3)), phase=["a", "b", "c"])
    np.testing.assert_array_equal(tr.dirs, [[1, 1], [1, 1], [-1, 1]])  # q1 released in the last row (rule 8)
    assert np.all(np.isnan(tr.s_mm)) and tr.segment.tolist() == [-1, -1, -1]


def test_closed_loop_records_a_run_that_reads_back(elsewhere, model):
    p = td.plan(model, [td.solve_ik(model, x_mm=15.0, phi_deg=20.0)], settle_s=1.0)
    res = td.closed_loop(model, p, plant=td.load_plant(seed=3), duration_s=1.2, logs="runs")
    assert res.steps >= int(1.2 * 250) + 1 and res.simulated_s >= 1.2 - 1e-9  # (a supervisor may slow the reference)
    assert p.trajectory.duration_s > 1.5 and res.run.phase[-1] != "rest"  # stopped before the plan's end
    assert Path(res.recording).resolve().parent == (elsewhere / "runs").resolve()
    assert res.solved_steps > 0.9 * res.steps and np.isfinite(res.mpc_step_median_ms)
    assert any(line.startswith("MPC:") for line in res.lines())
    run = td.read_run(res.recording)
    assert len(run) == res.steps
    np.testing.assert_allclose(run.truth[:, 0], res.run.truth_world[:, 0])  # same true tip (x) as the loop saw
    png, csv = td.plot_run(run, elsewhere / "run.png"), td.export_csv(run, elsewhere / "run.csv")
    assert Path(png).stat().st_size > 0
    data = td.read_data(csv)  # the export is measured data: the recorded encoders, row for row
    assert len(data) > 0 and np.all(np.isin(np.round(data.q_mm[:, 0], 9), np.round(run.encoder[:, 0], 9)))


def test_closed_loop_without_recording_writes_nothing_and_scores_the_dwell(elsewhere, model):
    p = td.plan(model, [(15.0, 20.0)], settle_s=1.5)
    res = td.closed_loop(model, p, record=False, seed=1, logs="runs")
    assert res.recording == "" and not (elsewhere / "runs").exists()
    assert res.pose_position_error_mm.shape == (1,) and res.pose_heading_error_deg.shape == (1,)
    assert res.pose_position_error_mm[0] < 0.5 and res.pose_heading_error_deg[0] < 2.0
    assert any(line.startswith("poses: 1 of 1") for line in res.lines())


def test_closed_loop_follows_a_pose_plan_through_its_reversals_by_default(model):
    """(40 mm, -45 deg) is reached with q2 pulled, past its IK input and back (the plan's approach):
    a pose plan is followed on the plan's inputs through that reversal unless told otherwise."""
    p = td.plan(model, [(40.0, -45.0)], settle_s=0.5)
    assert any(ph.endswith("move back") for ph in p.trajectory.phase)
    runs = {ff: td.closed_loop(model, p, record=False, seed=1, control_rate_hz=50.0, feedforward_reversals=ff,
                               duration_s=3.4)  # past the reversal at 3.26 s, before the dwell
            for ff in (None, False)}
    assert runs[None].follow.mpc_counts.get("feedforward", 0) > 0
    assert runs[False].follow.mpc_counts.get("feedforward", 0) == 0
    assert runs[None].steps == runs[False].steps


def test_open_loop_sends_the_plan_without_feedback(elsewhere, model):
    p = td.plan(model, [(15.0, 20.0)], settle_s=1.0)
    run = td.open_loop(model, p, record=False, seed=1, control_rate_hz=100.0, logs="runs")
    assert run.recording == "" and not (elsewhere / "runs").exists()
    tr = p.trajectory
    assert len(run.t_s) == int(np.floor(tr.duration_s * 100.0 + 1e-9)) + 1
    assert list(run.phase) == [tr.phase_at(t) for t in run.t_s]
    (a, b), = dwell_spans(tr)
    end = (run.t_s >= b - 0.3) & (run.t_s < b)
    x_end = run.truth_world[end, 0].mean()  # the true tip at the dwell's end: near the pose, not at it (no feedback)
    assert 0.0 < abs(x_end - 15.0) < 3.0
    rec = td.open_loop(model, p, plant=td.load_plant(seed=1, control_rate_hz=100.0), logs="runs", name="ol")
    assert Path(rec.recording).name.endswith("_ol.rrd") and len(td.read_run(rec.recording)) == len(rec.t_s)
    np.testing.assert_allclose(rec.truth_world, run.truth_world)  # same seed, same plant: the same run
    with pytest.raises(td.InputError, match="Trajectory"):
        td.open_loop(model, "trajectory.csv")


@pytest.mark.parametrize("kwargs, match", [
    (dict(duration_s=-1.0), "duration_s"),
    (dict(control_rate_hz=0.0), "control_rate_hz"),
])
def test_closed_loop_refuses_bad_options(model, kwargs, match):
    p = td.plan(model, [(15.0, 20.0)], settle_s=0.5)
    with pytest.raises(td.InputError, match=match):
        td.closed_loop(model, p, record=False, **kwargs)
    with pytest.raises(td.InputError, match="Trajectory"):
        td.closed_loop(model, "trajectory.csv")
    with pytest.raises(td.InputError, match="seed"):
        td.closed_loop(model, p, plant=td.load_plant(), seed=2)


def test_predict_matches_the_library_and_refuses_bad_input(model):
    from tdscr_ctrl.calibration.predict import predict_rows
    from tdscr_ctrl.data import MeasuredData

    q = np.array([[0.0, 0.0], [0.4, 0.1], [0.2, 0.3], [-0.2, 0.3]])
    data = MeasuredData(np.arange(4.0), q, np.zeros(4), np.zeros(4), np.zeros(4))
    pred = td.predict(model, data)
    lib, _ = predict_rows(model.desc, data, "improved")
    np.testing.assert_allclose(pred.pose(), lib.pose())
    assert len(pred) == 4 and not np.allclose(pred.x_mm, 0.0)
    with pytest.raises(td.InputError, match="sampling"):
        td.predict(model, data, sampling="sometimes")
    with pytest.raises(td.InputError, match="measured data"):
        td.predict(model, 3.0)
    with pytest.raises(td.DataError):
        td.predict(model, "no_such_data.csv")


def test_read_run_and_simulate_refuse_bad_input(elsewhere):
    (elsewhere / "bad.rrd").write_bytes(b"\x00\x01not a recording")
    with pytest.raises(td.DataError):
        td.read_run(elsewhere / "bad.rrd")
    with pytest.raises(td.InputError, match="n_poses"):
        td.simulate(n_poses=0)
