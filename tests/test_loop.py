"""The closed loop on the simulated plant: convergence, a seeded golden path run, safe holds.

Golden metrics of the short path run live in tests/data/golden_loop_short_path.json;
regenerate them (after a deliberate change of the controller, the plant or the planner) with

    .venv/bin/python tests/test_loop.py --regenerate

and say in the commit why they moved.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "data" / "golden_loop_short_path.json"
PLANT = ROOT / "models" / "plants" / "default.toml"
RATE_HZ = 250.0
SEED = 3


def short_path():
    from tdscr_ctrl.tasks.path import parse

    return parse({"kind": "path", "name": "short_path", "corridor_width_mm": 3.0, "speed_mm_s": 6.0,
                  "start": {"x_mm": 5.0, "z_mm": 75.0},
                  "segment": [{"type": "line", "length_mm": 12.0, "heading_deg": 20.0},
                              {"type": "arc", "radius_mm": 40.0, "turn_deg": -25.0}]}, "<short_path>")


def _setup(model, plant=None, **mpc_kw):
    from tdscr_ctrl.actuator import SafeActuator
    from tdscr_ctrl.estimation import TipEstimator, filter_settings_for
    from tdscr_ctrl.mpc import MPC, MPCSettings
    from tdscr_ctrl.plant import load_plant

    plant = plant or load_plant(PLANT, seed=SEED, control_rate_hz=RATE_HZ)
    safe = SafeActuator(plant.actuator, model.desc, model=model)
    est = TipEstimator(model, filter_settings_for(model.desc, plant.sensors, control_rate_hz=RATE_HZ))
    mpc = MPC(model, MPCSettings(compile=False, **mpc_kw), control_rate_hz=RATE_HZ)
    return plant, safe, est, mpc


def run_short_path(model, logs_dir) -> dict:
    """The seeded short path run behind the golden metrics (also the regenerate command's)."""
    from tdscr_ctrl.scoring import PathScorer
    from tdscr_ctrl.loop import FollowConfig, follow, mpc_settings_for
    from tdscr_ctrl.tasks.path import score_path
    from tdscr_ctrl.trajopt import TrajoptSettings, plan_path

    task = short_path()
    plan = plan_path(task, model, TrajoptSettings(settle_s=1.0, hold_s=0.2))
    sc = PathScorer(task)
    res = follow(task, plan.trajectory, model,
                 FollowConfig(plant_path=str(PLANT), control_rate_hz=RATE_HZ, seed=SEED, logs_dir=str(logs_dir),
                              mpc=mpc_settings_for(task, compile=False)),
                 score=sc.step, static=sc.static())
    fol = np.array([p == "follow" for p in res.run.phase])
    tw = res.run.truth_world[fol]
    s = score_path(task, tw[:, :2], tw[:, 2], sc.blend_mm)
    return {"inside_pct": s.inside_pct, "centre_mae_mm": s.centre_mae_mm, "centre_max_mm": s.centre_max_mm,
            "heading_mae_deg": s.heading_mae_deg, "follow_steps": int(fol.sum()),
            "holds": int(sum(st != "solved" for st in res.run.status)),
            "camera_used": int(res.estimator_counts.camera_used), "recording": res.recording}


def test_short_path_matches_golden_metrics(paper_model, tmp_path):
    from tdscr_ctrl.recording.read import read_run

    golden = json.loads(GOLDEN.read_text())
    got = run_short_path(paper_model, tmp_path)
    assert got["follow_steps"] == golden["follow_steps"]
    assert got["holds"] == golden["holds"] == 0
    assert got["inside_pct"] == pytest.approx(golden["inside_pct"], abs=0.5)
    assert got["centre_mae_mm"] == pytest.approx(golden["centre_mae_mm"], rel=0.25, abs=0.01)
    assert got["centre_max_mm"] == pytest.approx(golden["centre_max_mm"], rel=0.25, abs=0.02)
    assert got["heading_mae_deg"] == pytest.approx(golden["heading_mae_deg"], rel=0.25, abs=0.2)
    assert abs(got["camera_used"] - golden["camera_used"]) <= 3
    # and it is a good run in absolute terms, not just the same as before
    assert got["inside_pct"] == 100.0 and got["centre_max_mm"] < 0.5
    run = read_run(got["recording"])  # every run is recorded, completely
    assert run.end is not None and run.end["status"] == "completed"
    assert len(run.step) > got["follow_steps"] and run.has_truth.all() and run.has_solver.all()
    assert run.corridor_mm == pytest.approx(1.5)


def _step_trajectory(model, u_target, hold_s=2.5):
    from tdscr_ctrl.trajopt import make_trajectory, model_reference

    rest = np.zeros(4)
    u = np.array([rest, rest, u_target, u_target])
    t = np.array([0.0, 0.2, 0.2 + 1e-3, 0.2 + hold_s])
    ref = model_reference(model, u, np.where(u[:, :2] < 0, -1, 1))
    return make_trajectory("step", t, u, ref, np.full(4, np.nan), ["rest", "rest", "step", "step"])


def test_step_target_converges_with_error_decreasing(paper_model):
    from tdscr_ctrl.loop import LoopSettings, PlantTruth, run_loop

    plant, safe, est, mpc = _setup(paper_model)
    u_t = np.array([0.8, 0.6, 0.0, 12.0])
    traj = _step_trajectory(paper_model, u_t)
    target = traj.ref[-1]
    run = run_loop(actuator=safe, camera=plant.camera, estimator=est, mpc=mpc, trajectory=traj,
                   settings=LoopSettings(control_rate_hz=RATE_HZ), truth=PlantTruth(plant))
    t, tw = run.t_s, run.truth_world
    err = np.hypot(tw[:, 0] - target[0], tw[:, 1] - target[1])
    at = lambda s: float(np.mean(err[(t >= s - 0.1) & (t < s)]))  # noqa: E731
    assert at(0.5) > at(0.8) > at(1.0)
    # the error that is left: the tendons keep their direction (a reversal would make the model's
    # friction move the tip by more), so an overshoot is corrected only by the other inputs
    assert at(2.7) < 0.3
    assert abs(float(np.mean(tw[t > 2.4, 2])) - target[2]) < 1.0
    ew = run.est_world  # the filter agrees with the truth (the controller sees only the filter)
    assert np.max(np.abs(np.mean(tw[t > 2.0, :2] - ew[t > 2.0, :2], axis=0))) < 0.1
    assert all(s == "solved" for s in run.status)


class _FailingQP:
    """Wraps the persistent OSQP solver: fails (as an infeasible QP) on the steps in ``bad``."""

    def __init__(self, inner, bad):
        self.inner, self.bad, self.k = inner, set(bad), -1

    def __call__(self, qp, P, A):
        from tdscr_ctrl.mpc import QPAnswer

        self.k += 1
        if self.k in self.bad:
            return QPAnswer(None, "primal infeasible (injected)", 0, 0.0, "osqp")
        return self.inner(qp, P, A)


def test_safe_hold_on_injected_solver_failure(paper_model):
    from tdscr_ctrl.loop import LoopSettings, PlantTruth, run_loop

    plant, safe, est, mpc = _setup(paper_model, fallback=False)
    mpc.osqp.solve = _FailingQP(mpc.osqp.solve, range(60, 90))
    traj = _step_trajectory(paper_model, np.array([0.8, 0.6, 0.0, 12.0]), hold_s=0.8)
    run = run_loop(actuator=safe, camera=plant.camera, estimator=est, mpc=mpc, trajectory=traj,
                   settings=LoopSettings(control_rate_hz=RATE_HZ), truth=PlantTruth(plant))
    status = np.array(run.status)
    held = np.flatnonzero(status != "solved")
    assert held.tolist() == list(range(60, 90))
    assert all(s == "hold:QP primal infeasible (injected)" for s in status[held])
    # a hold repeats the last command: nothing moves while the solver fails, and the loop goes on
    for k in held:
        np.testing.assert_array_equal(run.u_sent[k], run.u_sent[k - 1])
    assert status[95] == "solved" and np.any(run.u_sent[-1] != run.u_sent[89])
    assert not any(run.refused)


def test_safe_hold_on_nan_measurements(paper_model, tmp_path):
    from tdscr_ctrl.loop import LoopSettings, PlantTruth, run_loop
    from tdscr_ctrl.recording.sink import RunRecorder
    from tdscr_ctrl.signals import EncoderState

    plant, safe, est, mpc = _setup(paper_model)
    read = safe.read
    k = {"n": 0}

    def nan_read():
        e = read()
        k["n"] += 1
        if 50 <= k["n"] < 70:  # the encoders give NaN for 20 reads
            return EncoderState(e.t_s, (float("nan"), e.q_mm[1]), e.rot_deg, e.ins_mm)
        return e

    safe.read = nan_read
    traj = _step_trajectory(paper_model, np.array([0.8, 0.6, 0.0, 12.0]), hold_s=0.8)
    with RunRecorder("nan_test", tmp_path) as rec:
        run = run_loop(actuator=safe, camera=plant.camera, estimator=est, mpc=mpc, trajectory=traj,
                       settings=LoopSettings(control_rate_hz=RATE_HZ), truth=PlantTruth(plant), recorder=rec)
    status = np.array(run.status)
    bad = np.flatnonzero(~np.asarray(run.est_ok))
    assert len(bad) >= 19
    assert all(status[i].startswith("hold:") for i in bad)
    assert np.all(np.isfinite(np.asarray(run.u_sent)))
    for i in bad:
        np.testing.assert_array_equal(run.u_sent[i], run.u_sent[i - 1])
    assert status[-1] == "solved"
    assert rec.steps_logged == len(run.t_s)


if __name__ == "__main__":
    if "--regenerate" not in sys.argv:
        sys.exit("usage: python tests/test_loop.py --regenerate   (rewrites " + str(GOLDEN) + ")")
    import tempfile

    from tdscr_ctrl.description import load_description
    from tdscr_ctrl.model import build_model

    m = build_model(load_description(ROOT / "models" / "paper_prototype.toml"), "improved")
    with tempfile.TemporaryDirectory() as d:
        g = run_short_path(m, d)
    g.pop("recording")
    g["regenerated_with"] = "python tests/test_loop.py --regenerate"
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    GOLDEN.write_text(json.dumps(g, indent=2) + "\n")
    print(f"wrote {GOLDEN}: {g}")


def test_path_reference_lies_on_the_path_between_knots():
    from tdscr_ctrl.loop import path_reference
    from tdscr_ctrl.tasks.path import parse
    from tdscr_ctrl.trajopt import make_trajectory

    task = parse({"kind": "path", "name": "corner", "corridor_width_mm": 3.0, "speed_mm_s": 8.0,
                  "start": {"x_mm": 0.0, "z_mm": 80.0},
                  "segment": [{"type": "line", "length_mm": 10.0, "heading_deg": 0.0},
                              {"type": "line", "length_mm": 10.0, "heading_deg": 75.0}]}, "<corner>")
    s = np.arange(0.0, 20.0 + 1e-9, 0.8)
    x, z, h = task.point_at(s)
    t = s / 8.0
    traj = make_trajectory("corner", t, np.zeros((len(t), 4)), np.column_stack([x, z, h]), s, ["follow"] * len(t))
    tq = 0.5 * (t[1:] + t[:-1])  # between the knots
    chord, _ = traj.sample(tq)
    exact, u = path_reference(task, traj)(tq)
    d_chord, _ = task.nearest(chord[:, :2])
    d_exact, _ = task.nearest(exact[:, :2])
    assert d_chord.max() > 0.1  # the chord across the corner knot cuts it
    assert d_exact.max() < 1e-9
    np.testing.assert_array_equal(exact[:, 2], chord[:, 2])  # the heading reference is the trajectory's
    np.testing.assert_array_equal(u, traj.sample(tq)[1])


@pytest.mark.slow
def test_the_loop_follows_the_plan_through_a_planned_reversal(paper_model, tmp_path):
    """Pose (40 mm, -45 deg) of the grid, reached with the distal tendon arriving pulled (past the
    target and back, ``approach_via``) on the default plant: with the plan's inputs through the
    reversal the closed loop ends on the pose; the QP alone, whose linear model does not see the
    friction flip, chases the reference's jump with the proximal tendon and ends far off it in
    position or heading (~2 mm and ~10 deg before the reversal jump feed-forward, 5.4 mm and
    4.4 deg with it: either way not the pose). (test_api runs the same plan in make test.)"""
    from tdscr_ctrl.tasks.pose_set import fixed_axially
    from tdscr_ctrl.trajopt import pose_trajectory
    from tdscr_ctrl.ik import solve_ik_any_directions
    from tdscr_ctrl.loop import FollowConfig, follow
    from tdscr_ctrl.model import build_model
    from tdscr_ctrl.mpc import MPCSettings
    from tdscr_ctrl.tasks import load_task
    from tdscr_ctrl.trajopt import TrajoptSettings

    model = build_model(fixed_axially(paper_model.desc))
    r = solve_ik_any_directions(model, 40.0, -45.0)
    traj, dwells = pose_trajectory(model, [(np.array([*r.q_mm, 0.0, 0.0]), np.array([40.0, r.y_mm, -45.0]), r.dirs)],
                                   2.0, TrajoptSettings())
    task = load_task(str(ROOT / "planners" / "pose_grid.toml"))
    errs = {}
    for ff in (True, False):
        res = follow(task, traj, model, FollowConfig(plant_path=str(ROOT / "models/plants/default.toml"),
                                                     logs_dir=str(tmp_path), duration_s=dwells[0][1],
                                                     mpc=MPCSettings(weight_axial=0.0, weight_heading=0.1),
                                                     feedforward_reversals=ff))
        t, tw = np.asarray(res.run.t_s), np.asarray(res.run.truth_world)
        end = tw[t >= dwells[0][1] - 0.5].mean(axis=0)
        errs[ff] = (abs(end[0] - 40.0), abs(end[2] + 45.0))
        assert (res.mpc_counts.get("feedforward", 0) > 0) == ff
    assert errs[True][0] < 0.4 and errs[True][1] < 1.0
    assert errs[False][0] > 1.0 or errs[False][1] > 5.0
