"""The public face: the few calls a user needs, each a thin layer over the library.

``import tdscr_ctrl as td`` gives them (loaded on first use, see the package docstring)::

    model = td.load_model()                                  # models/paper_prototype.toml, improved
    ik = td.solve_ik(model, x_mm=20.0, phi_deg=30.0)         # UnreachableError(.closest) if out of reach
    plan = td.plan(model, [ik])                              # or a task file, a loaded task, (x, phi) pairs
    res = td.closed_loop(model, plan, record=False)          # MPC + filter on the default simulated plant
    print(res.pose_position_error_mm, res.pose_heading_error_deg)

The project's own files resolve against the package (:mod:`tdscr_ctrl.paths`), not the
current directory: ``td.load_model("models/paper_prototype.toml")`` and
``td.plan(model, "pose_grid")`` work from anywhere. Outputs (recordings, calibration
folders) go where they are told, relative to the current directory.
Units are mm and degrees at every argument and result (CONVENTIONS).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .calibration import CalibrationResult, CalibrationSettings, read_data, write_model, write_report
from .calibration import calibrate as _calibrate
from .actuator import SafeActuator
from .calibration.predict import predict_rows
from .conventions import initial_direction, pose3d_from_planar
from .data import MeasuredData, write_measured
from .description import Description, load_description
from .errors import InputError, UnreachableError
from .ik import IK3DResult, IKResult, solve_ik_3d, solve_ik_any_directions
from .ik import solve_ik as _solve_ik
from .loop import FollowConfig, FollowResult, LoopRun, follow, mpc_settings_for
from .model import CatheterModel, build_model
from .open_loop_run import open_loop as _open_loop
from .paths import DEFAULT_MODEL, DEFAULT_PLANT, MODELS_DIR, PLANNERS_DIR, PLANTS_DIR, project_file
from .plant import ExcitationSettings, SimulatedPlant, simulate_excitation
from .plant import load_plant as _load_plant
from .recording.inspect import export_csv
from .recording.plot import plot_run
from .recording.read import RunData
from .recording.read import read_run as _read_run
from .sensor_spec import load_sensor_spec
from .scoring import SCORED_KINDS, dwell_errors, run_dwell_spans, task_scorer
from .tasks import load_task
from .tasks.path import PathTask
from .tasks.pose_set import PoseSet
from .trajopt import PlanResult, PoseTarget, Trajectory, TrajoptSettings, dwell_spans, plan_poses, plan_task

VARIANTS = ("improved", "simplified", "pcc")
DEFAULT_RATE_HZ = 250.0  #: the control rate of ``tdscr follow``


# ---- model and plant --------------------------------------------------------------------------
def load_model(path: str | Path | Description = DEFAULT_MODEL, variant: str = "improved") -> CatheterModel:
    """The catheter model of a description: a file (``models/<name>.toml``, a calibrated
    ``DIR/model.toml``; a bare name such as ``"paper_prototype"`` is looked up in ``models/``)
    or a :class:`~tdscr_ctrl.description.Description`. ``variant``: the tension propagation,
    ``improved`` (the paper's eq. 8-12), ``simplified`` or ``pcc``."""
    if variant not in VARIANTS:
        raise InputError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
    desc = path if isinstance(path, Description) else load_description(project_file(path, MODELS_DIR))
    return build_model(desc, variant)


def load_plant(path: str | Path = DEFAULT_PLANT, seed: int | None = None, *,
               control_rate_hz: float = DEFAULT_RATE_HZ) -> SimulatedPlant:
    """A simulated plant (``models/plants/<name>.toml``; a bare name is looked up there), straight,
    at t = 0. ``seed`` replaces the file's sensor-noise seed; ``control_rate_hz`` is the rate it
    will be driven at (its integration step)."""
    return _load_plant(project_file(path, PLANTS_DIR), seed=seed, control_rate_hz=control_rate_hz)


@dataclass(frozen=True)
class FKResult:
    """Tip pose of the model under displacement control: ``x_mm, y_mm, phi_deg`` (base frame),
    entry tensions ``T_N`` (…, 2), segment bending angles ``total_angle_deg`` (…, 2); one row
    per input row (scalars and (2,) arrays for a single input)."""

    x_mm: np.ndarray | float
    y_mm: np.ndarray | float
    phi_deg: np.ndarray | float
    T_N: np.ndarray
    total_angle_deg: np.ndarray
    dirs: np.ndarray


def fk(model: CatheterModel, q1_mm, q2_mm, dirs=None, *, p=None) -> FKResult:
    """Forward kinematics at tendon displacements ``q1_mm``, ``q2_mm`` (scalars or (N,) arrays).

    ``dirs`` (2,) or (N, 2): tendon motion directions (+1 pulled, -1 released); default the
    straight catheter's, sign(q) (CONVENTIONS 8). ``p``: model parameters (default nominal)."""
    q = np.column_stack([np.atleast_1d(np.asarray(q1_mm, dtype=float)), np.atleast_1d(np.asarray(q2_mm, dtype=float))])
    if not np.all(np.isfinite(q)):
        raise InputError(f"fk: tendon displacements must be finite, got {q.tolist()}")
    lo, hi = model.desc.limits.q_mm
    if np.any((q < lo) | (q > hi)):
        bad = q[(q < lo) | (q > hi)][0]
        raise InputError(f"fk: q = {bad:.6g} mm is outside the stroke [{lo:g}, {hi:g}] mm of {model.desc.name}")
    d = initial_direction(q) if dirs is None else np.broadcast_to(np.asarray(dirs), q.shape)
    if not np.all(np.isin(d, (-1, 1))):
        raise InputError(f"fk: dirs must be +1 (pulled) or -1 (released), got {np.asarray(dirs).tolist()}")
    out = model.tip_pose(q, d, p)
    single = np.ndim(q1_mm) == 0 and np.ndim(q2_mm) == 0
    pick = (lambda a: float(a[0]) if a.ndim == 1 else a[0]) if single else (lambda a: a)
    return FKResult(pick(out["x_mm"]), pick(out["y_mm"]), pick(out["phi_deg"]), pick(out["T_N"]),
                    pick(out["total_angle_deg"]), d[0].astype(int) if single else d.astype(int))


# ---- inverse kinematics -----------------------------------------------------------------------
def solve_ik(model: CatheterModel, x_mm: float | None = None, phi_deg: float | None = None, *,
             y_mm: float | None = None, position_mm=None, direction=None, dirs="any", mode: str = "I",
             q_held_mm: float | None = None, solver: str = "fast", rot_hint_deg: float | None = None,
             allow_unreachable: bool = False) -> IKResult | IK3DResult:
    """Inputs that put the tip at a target; raises :class:`UnreachableError` (its ``closest``:
    the closest pose within the limits, a full result) when the target cannot be met, unless
    ``allow_unreachable`` (then that result is returned, ``reachable=False``).

    - In-plane, ``x_mm`` (lateral offset) and ``phi_deg`` (heading): the tendons q1, q2
      (:class:`~tdscr_ctrl.ik.IKResult`). ``dirs``: the tendon motion directions the solution
      may assume: ``"any"`` (default: the straight catheter's, and where that is out of reach
      the others too: a tendon then goes past its q and comes back, which :func:`plan` builds),
      ``None`` (the straight catheter's, sign(q)) or (d1, d2). ``mode="II"`` holds the
      proximal tendon at ``q_held_mm``.
    - In-plane with the axial position, ``x_mm``, ``y_mm``, ``phi_deg``: the insertion makes
      up y (3-D form at rot = 0): an :class:`~tdscr_ctrl.ik.IK3DResult`.
    - 3-D, ``position_mm`` (3,) and ``direction`` (3,): q1, q2, rot, ins (IK3DResult).
    """
    planar = x_mm is not None or phi_deg is not None
    spatial = position_mm is not None or direction is not None
    if planar == spatial:
        raise InputError("solve_ik: give x_mm and phi_deg (and optionally y_mm), or position_mm and direction")
    if planar and (x_mm is None or phi_deg is None):
        raise InputError("solve_ik: an in-plane target needs both x_mm and phi_deg")
    if spatial and (position_mm is None or direction is None):
        raise InputError("solve_ik: a 3-D target needs both position_mm (3,) and direction (3,)")
    if planar:
        for name, v in (("x_mm", x_mm), ("phi_deg", phi_deg), ("y_mm", y_mm)):
            if v is not None and not (isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v)):
                raise InputError(f"solve_ik: {name} must be a finite number, got {v!r}")
    if y_mm is not None:
        position_mm, direction = pose3d_from_planar(float(x_mm), float(y_mm), float(phi_deg), 0.0, 0.0)
        rot_hint_deg = 0.0 if rot_hint_deg is None else rot_hint_deg
    if position_mm is not None:
        if mode != "I" or (dirs not in ("any", None)):
            raise InputError("solve_ik: 3-D targets are solved in mode I with directions from sign(q)")
        res = solve_ik_3d(model, position_mm, direction, solver=solver, rot_hint_deg=rot_hint_deg)
        what = f"position {np.round(np.asarray(position_mm, float), 4).tolist()} mm, direction " \
               f"{np.round(np.asarray(direction, float), 4).tolist()}"
    else:
        if isinstance(dirs, str) and dirs == "any":
            res = solve_ik_any_directions(model, float(x_mm), float(phi_deg), solver=solver, mode=mode,
                                          q_held_mm=q_held_mm)
        else:
            res = _solve_ik(model, float(x_mm), float(phi_deg), solver=solver, mode=mode, dirs=dirs,
                            q_held_mm=q_held_mm)
        what = f"x = {x_mm:g} mm, phi = {phi_deg:g} deg"
    if not res.reachable and not allow_unreachable:
        raise UnreachableError(
            f"{what} is out of reach of {model.desc.name} ({model.variant}): the closest pose within the limits "
            f"misses it by {res.pos_error_mm:.3f} mm / {res.ang_error_deg:.3f} deg (UnreachableError.closest; "
            "allow_unreachable=True returns it)", closest=res)
    return res


# ---- planning ----------------------------------------------------------------------------------
def plan(model: CatheterModel, task_or_targets, *, settle_s: float = 2.0, settings: TrajoptSettings | None = None,
         progress: Callable[[str], None] | None = None) -> PlanResult:
    """A trajectory for the model to follow, as a :class:`~tdscr_ctrl.trajopt.PlanResult`
    (``.trajectory``, ``.status``, ``.notes``; ``.task`` the task planned).

    ``task_or_targets``: a task file (``planners/<name>.toml``; a bare name is looked up
    there), a loaded task (:func:`tdscr_ctrl.tasks.load_task`), or pose targets: a list of IK
    results (:func:`solve_ik`), :class:`~tdscr_ctrl.trajopt.PoseTarget` or (x_mm, phi_deg)
    pairs (solved by the IK, any directions). Pose targets and pose sets are visited from rest,
    each held ``settle_s``; paths are optimised (CasADi Opti + Ipopt), rings and arch targets
    joined by 3-D IK waypoints."""
    st = settings or TrajoptSettings()
    if isinstance(task_or_targets, (str, Path)):
        task_or_targets = load_task(project_file(task_or_targets, PLANNERS_DIR))
    if isinstance(task_or_targets, (IKResult, IK3DResult, PoseTarget)):
        task_or_targets = [task_or_targets]
    if isinstance(task_or_targets, PoseSet):
        res = task_or_targets.plan(model, st, progress=progress, settle_s=settle_s)
        task = task_or_targets
    elif isinstance(task_or_targets, Sequence) or isinstance(task_or_targets, np.ndarray):
        items = list(task_or_targets)
        if items and all(_is_pair(v) for v in items):
            task = PoseSet("targets", "", tuple((float(x), float(phi)) for x, phi in items), source="td.plan")
            res = task.plan(model, st, progress=progress, settle_s=settle_s)
        else:
            targets, results = [], []
            for i, v in enumerate(items):
                if isinstance(v, PoseTarget):
                    targets.append(v)
                elif isinstance(v, (IKResult, IK3DResult)):
                    targets.append(PoseTarget.of(v))
                    results.append(v)
                else:
                    raise InputError(f"plan: target {i + 1} is a {type(v).__name__}; give IK results, PoseTargets "
                                     "or (x_mm, phi_deg) pairs")
            res = plan_poses(model, targets, st, settle_s=settle_s, name="targets", ik_results=results,
                             source="td.plan")
            in_plane = all(not np.any(t.u[2:]) for t in targets)  # no rotation or insertion: (x, phi) poses
            task = PoseSet("targets", "", tuple((float(t.ref[0]), float(t.ref[2])) for t in targets),
                           source="td.plan") if in_plane else None
    elif hasattr(task_or_targets, "plan") or isinstance(task_or_targets, PathTask):
        task = task_or_targets
        res = plan_task(task, model, st, progress=progress)
    else:
        raise InputError(f"plan: cannot plan a {type(task_or_targets).__name__}; give a task file, a task or targets")
    return replace(res, task=task)


def _is_pair(v) -> bool:
    return (isinstance(v, (tuple, list, np.ndarray)) and len(v) == 2
            and all(isinstance(c, (int, float, np.floating, np.integer)) for c in v))


# ---- the closed loop ---------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class LoopResult:
    """A closed-loop run, scored on the simulation's TRUE tip (the controller saw encoders + camera).

    ``recording``: the .rrd written ("" with ``record=False``). ``final_position_error_mm`` /
    ``final_heading_error_deg``: true tip vs the reference at the last step (world plane,
    position over x and z). Pose plans: per dwell, the mean true tip over its last
    ``average_s`` vs the target (``pose_position_error_mm``: lateral |dx|, as the paper's
    Table I; ``pose_heading_error_deg``). Path tasks: ``path_score`` (tasks.path.PathScore).
    ``follow``: the run's full record (step arrays in ``follow.run``, solver, safety and
    filter statistics)."""

    follow: FollowResult
    steps: int
    simulated_s: float
    wall_s: float
    solved_steps: int
    holds: dict
    mpc_step_median_ms: float
    mpc_step_p95_ms: float
    final_position_error_mm: float
    final_heading_error_deg: float
    pose_position_error_mm: np.ndarray
    pose_heading_error_deg: np.ndarray
    path_score: object | None
    report_lines: tuple[str, ...]

    @property
    def run(self) -> LoopRun:
        return self.follow.run

    @property
    def recording(self) -> str:
        return self.follow.recording

    def lines(self) -> list[str]:
        """What ``tdscr follow`` prints after a run: scores, solver, safety, filter, time, recording."""
        f = self.follow
        c = f.estimator_counts
        out = list(self.report_lines) + f.solver_lines() + f.safety.lines()
        out.append(f"filter: {c.camera_used} camera samples used, {c.camera_rejected} rejected, "
                   f"{c.camera_dropouts} dropouts, {c.reacquisitions} re-acquisitions, {c.not_ok} steps not usable")
        rt = self.simulated_s / self.wall_s if self.wall_s > 0 else float("nan")
        out.append(f"wall time {self.wall_s:.1f} s for {self.simulated_s:.1f} s simulated ({rt:.2f} x real time)")
        out.append(f"recording: {self.recording or 'none (record=False)'}")
        return out


def closed_loop(model: CatheterModel, trajectory: Trajectory | PlanResult, plant=None, *, task=None,
                record: bool = True, duration_s: float | None = None, logs: str | Path = "logs",
                seed: int | None = None, control_rate_hz: float | None = None, mpc=None, average_s: float = 0.5,
                progress: Callable[[str], None] | None = None, rig: str | Path | None = None,
                compile: bool = True, finish: Callable[[FollowResult], dict | None] | None = None,
                feedforward_reversals: bool | None = None, sensors=None) -> LoopResult:
    """Follow ``trajectory`` (a Trajectory, or a :func:`plan` result) in closed loop: MPC on
    ``model``, Kalman filter on encoders + camera, safety layer, on ``plant`` (None: the default
    simulated plant; a plant file; or a :func:`load_plant` plant, whose rate is then the loop's).

    ``task``: the task the trajectory serves (default: the plan's), for its reference, MPC
    weights and scoring. ``record``: write ``logs/<UTC>_<task>.rrd``. ``duration_s``: stop
    early (simulated s). ``mpc``: :class:`~tdscr_ctrl.mpc.MPCSettings` (default per task kind).
    ``compile``: the MPC's linearisation as compiled C (once per model structure, cached; a
    new description, e.g. a calibrated one, compiles again) or, False, in the CasADi VM.
    ``seed`` replaces the plant file's seed (plant files only). ``rig``: a rig file (rigs/*.toml,
    docs/hardware.md) whose driver runs instead of ``plant`` (e.g. rigs/hil_socket.toml).
    ``finish(follow_result) -> dict``: called when the loop has ended; its task report is
    written into the recording (``/run/report``, as ``tdscr follow`` does) before it closes.
    ``feedforward_reversals``: while the plan reverses a tendon, send the plan's inputs instead
    of the QP's (``loop.through_planned_reversal``; a pose's approach past it and back, as
    planned); None: on for a pose set (as ``tdscr poses``), off otherwise. ``sensors``: what the
    filter and the supervisor believe about the sensors, a :class:`~tdscr_ctrl.sensor_spec.SensorSpec`
    or a sensor / plant file (its ``[encoders]``/``[camera]`` tables); None: the plant's or the
    rig's own (the plant draws its data from its own tables either way)."""
    if isinstance(trajectory, PlanResult):
        task = trajectory.task if task is None else task
        trajectory = trajectory.trajectory
    if not isinstance(trajectory, Trajectory):
        raise InputError(f"closed_loop: give a Trajectory or a plan result, got {type(trajectory).__name__}")
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise InputError(f"closed_loop: duration_s must be > 0 s, got {duration_s!r}")
    plant, plant_path, rate = _plant_at_rate("closed_loop", plant, seed, control_rate_hz, load=rig is None)
    scorer = task_scorer(task) if isinstance(task, SCORED_KINDS) else None
    static = scorer.static() if scorer else ({"task": {"kind": "pose_set", "name": task.name, "source": task.source}}
                                             if isinstance(task, PoseSet) else None)
    if feedforward_reversals is None:
        feedforward_reversals = isinstance(task, PoseSet)
    if isinstance(sensors, (str, Path)):
        sensors = load_sensor_spec(project_file(sensors, PLANTS_DIR))
    config = FollowConfig(plant_path=plant_path, control_rate_hz=rate, seed=seed, logs_dir=str(logs),
                          mpc=mpc or mpc_settings_for(task, compile=compile), duration_s=duration_s, record=record,
                          shape_every=10 if record else 0, feedforward_reversals=bool(feedforward_reversals),
                          sensors=sensors)
    res = follow(task, trajectory, model, config, score=scorer.step if scorer else None, static=static,
                 progress=progress, plant=plant, rig=rig, finish=finish)
    return _result(res, trajectory, task, scorer, average_s)


def _plant_at_rate(who: str, plant, seed: int | None, control_rate_hz: float | None, *, load: bool = True):
    """(the plant, its file or name, the control rate) of a plant argument: a loaded plant (its
    rate is the loop's), a plant file or None (the default plant), loaded at the rate."""
    if isinstance(plant, SimulatedPlant):
        if seed is not None:
            raise InputError(f"{who}: seed is for a plant file; a loaded plant has its seed (load_plant(seed=))")
        rate = plant.control_rate_hz if control_rate_hz is None else float(control_rate_hz)
        if abs(rate - plant.control_rate_hz) > 1e-9:
            raise InputError(f"{who}: the plant was loaded for {plant.control_rate_hz:g} Hz, not {rate:g} Hz")
        return plant, getattr(plant, "name", "plant"), rate
    rate = DEFAULT_RATE_HZ if control_rate_hz is None else float(control_rate_hz)
    if not (math.isfinite(rate) and rate > 0):
        raise InputError(f"{who}: control_rate_hz must be > 0, got {rate!r}")
    plant_path = str(project_file(DEFAULT_PLANT if plant is None else plant, PLANTS_DIR))
    return (_load_plant(plant_path, seed=seed, control_rate_hz=rate) if load else None), plant_path, rate


def open_loop(model: CatheterModel, trajectory: Trajectory | PlanResult, plant=None, *, name: str | None = None,
              record: bool = True, logs: str | Path = "logs", seed: int | None = None,
              control_rate_hz: float | None = None, finish: Callable[[LoopRun], dict | None] | None = None) -> LoopRun:
    """Send ``trajectory``'s inputs (a Trajectory or a :func:`plan` result) to ``plant`` (as in
    :func:`closed_loop`) through the safety layer, without feedback: the paper's open-loop rows
    of Table I (``tdscr poses``). ``model``: the safety layer's (its description's limits; the
    trajectory may come from another variant's IK). The run (:class:`~tdscr_ctrl.loop.LoopRun`)
    holds ``t_s``, ``phase``, ``truth_world`` (the true tip, world plane) and ``truth_rot_ins``;
    ``record`` writes ``logs/<UTC>_<name>.rrd`` (``name``: the trajectory's by default), and
    ``finish(run) -> dict`` (a task report) into it."""
    if isinstance(trajectory, PlanResult):
        trajectory = trajectory.trajectory
    if not isinstance(trajectory, Trajectory):
        raise InputError(f"open_loop: give a Trajectory or a plan result, got {type(trajectory).__name__}")
    plant, _, rate = _plant_at_rate("open_loop", plant, seed, control_rate_hz)
    safe = SafeActuator(plant.actuator, model.desc, model=model)
    return _open_loop(safe, plant, trajectory, rate, name or trajectory.name, str(logs), model.desc, finish=finish,
                      record=record)


def _result(res: FollowResult, traj: Trajectory, task, scorer, average_s: float) -> LoopResult:
    r = res.run
    t = np.asarray(r.t_s, dtype=float)
    tw, ref = np.asarray(r.truth_world, dtype=float), np.asarray(r.ref_world, dtype=float)
    solved = np.array([s == "solved" for s in r.status], dtype=bool)
    st = np.asarray(r.step_time_s, dtype=float)[solved] * 1e3
    last = (tw[-1] - ref[-1]) if len(t) else np.full(3, np.nan)
    spans = dwell_spans(traj)
    if spans:  # each dwell's target: the plan's reference there; scored over the run's own dwell steps
        targets = [(float(traj.ref[traj.index_at(a), 0]), float(traj.ref[traj.index_at(a), 2])) for a, _ in spans]
        ex, ep = dwell_errors(t, tw, run_dwell_spans(t, r.phase), targets, average_s)
    else:
        ex, ep = np.array([]), np.array([])
    path_score = scorer.score(r) if hasattr(scorer, "score") else None
    if scorer:
        lines = tuple(scorer.report(r))
    elif ex.size:
        lines = (f"poses: {ex.size} of {len(spans)} dwells scored: lateral position MAE {ex.mean():.3f} mm "
                 f"(max {ex.max():.3f}), heading MAE {ep.mean():.3f} deg (max {ep.max():.3f}) over the last "
                 f"{average_s:g} s of each",)
    else:
        lines = ()
    return LoopResult(res, len(t), float(t[-1]) if len(t) else 0.0, float(r.wall_s), int(solved.sum()), dict(r.holds),
                      float(np.median(st)) if st.size else float("nan"),
                      float(np.percentile(st, 95)) if st.size else float("nan"),
                      float(np.hypot(last[0], last[1])), float(abs((last[2] + 180.0) % 360.0 - 180.0)), ex, ep,
                      path_score, lines)


# ---- measured data, calibration, prediction, recordings -------------------------------------------
def simulate(plant=None, n_poses: int = 80, *, seed: int | None = None, sample: str = "settled") -> MeasuredData:
    """Measured data (encoders + camera, CONVENTIONS format) of a simulated plant (None: the
    default; a file; or a plant) driven through a quasi-static excitation of ``n_poses`` poses:
    one row per settled pose (``sample="settled"``) or per camera frame (``"frames"``)."""
    if not (isinstance(n_poses, int) and n_poses >= 1):
        raise InputError(f"simulate: n_poses must be a whole number >= 1, got {n_poses!r}")
    if not isinstance(plant, SimulatedPlant):
        plant = str(project_file(DEFAULT_PLANT if plant is None else plant, PLANTS_DIR))
    return simulate_excitation(plant, n_poses, seed=seed, settings=ExcitationSettings(sample=sample))


def _data(data) -> tuple[MeasuredData, str]:
    if isinstance(data, MeasuredData):
        return data, data.source or "<in-memory data>"
    if isinstance(data, (str, Path)):
        return read_data(data), str(data)
    raise InputError(f"give measured data (MeasuredData) or a DATA.csv / RUN.rrd path, got {type(data).__name__}")


def _description(model) -> tuple[Description, str, str | None]:
    """(description, its source, the model's variant or None) of a model, description or file."""
    if isinstance(model, CatheterModel):
        return model.desc, model.desc.source or model.desc.name, model.variant
    if isinstance(model, Description):
        return model, model.source or model.name, None
    if isinstance(model, (str, Path)):
        path = project_file(model, MODELS_DIR)
        return load_description(path), str(path), None
    raise InputError(f"give a model, a description or a models/*.toml path, got {type(model).__name__}")


def calibrate(data, model, out: str | Path | None = None, *, settings: CalibrationSettings | None = None,
              progress: Callable[[str], None] | None = None) -> CalibrationResult:
    """Calibrate a description on measured data (``tdscr calibrate``): fit its identifiable
    parameters, hold out blocks of time, test the effect library, refit. ``data``: MeasuredData
    or a DATA.csv / RUN.rrd path; ``model``: a model (its variant is used), a description or a
    file. ``out``: a folder to write model.toml, report.json, report.md and figures into.
    The calibrated description is ``result.description`` (``load_model(result.description)``)."""
    d, data_src = _data(data)
    desc, model_src, variant = _description(model)
    st = settings or CalibrationSettings(variant=variant or "improved")
    res = _calibrate(d, desc, st, progress=progress)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_model(res, out / "model.toml", data_src, model_src)
        write_report(res, out, data_src, model_src)
    return res


def predict(model, data, *, sampling: str | None = None) -> MeasuredData:
    """What the model's camera would report on each row of ``data`` (``tdscr predict``): the data
    with x_mm, y_mm, phi_deg replaced, directions from the row order, every effect of the
    description applied. ``sampling``: ``"settled"`` / ``"stream"`` rows (None: detect)."""
    d, _ = _data(data)
    desc, _, variant = _description(model)
    if sampling not in (None, "settled", "stream"):
        raise InputError(f"predict: sampling must be 'settled', 'stream' or None, got {sampling!r}")
    pred, _ = predict_rows(desc, d, variant or "improved", sampling)
    return pred


def read_run(path: str | Path) -> RunData:
    """A recorded run (``logs/*.rrd``) as arrays: :class:`~tdscr_ctrl.recording.read.RunData`
    (``plot_run(run, "run.png")``, ``export_csv(run, "run.csv")``)."""
    return _read_run(path)


__all__ = [
    "FKResult", "LoopResult", "calibrate", "closed_loop", "export_csv", "fk", "load_model", "load_plant", "open_loop",
    "plan", "plot_run", "predict", "read_data", "read_run", "simulate", "solve_ik", "write_measured",
]
