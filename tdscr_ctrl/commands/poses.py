"""``tdscr poses``: the paper's Table I in simulation — open loop per model variant, and closed loop."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

DESCRIPTION = (
    "The paper's pose control experiment (sec. V-B, Table I) on a simulated plant: for every pose of "
    "the grid, open loop with each model variant (pcc, simplified, improved: that model's IK solution "
    "sent to the plant from the straight catheter, no feedback), and closed loop (MPC + Kalman filter, "
    "improved model). The catheter is fixed axially (ins = 0), as in the paper, so a pose is a lateral "
    "offset x and a heading phi. Errors are those of the TRUE simulated tip, averaged over the last "
    "part of each dwell; printed next to the paper's measurements. Every run is recorded."
)



def add_arguments(p) -> None:
    from ._options import add_logs, add_model, add_no_compile, add_plant, add_quiet, add_rate_hz, add_seed

    p.add_argument("task", nargs="?", metavar="TASK", default="planners/pose_grid.toml",
                   help="pose set (default: %(default)s)")
    add_plant(p)
    add_model(p, help_="catheter description of the models")
    add_rate_hz(p)
    add_seed(p)
    p.add_argument("--settle", type=float, default=2.0, metavar="S", help="dwell at each pose [s] (default: %(default)s)")
    p.add_argument("--average", type=float, default=0.5, metavar="S",
                   help="the tip is averaged over the last this much of each dwell [s] (default: %(default)s)")
    add_logs(p)
    p.add_argument("--only", choices=("open", "closed"), help="run only the open- or the closed-loop part")
    add_no_compile(p)
    add_quiet(p)



def _fixed_axially(desc):
    """The catheter fixed axially (paper V-B): the insertion stroke is [0, 0]."""
    return replace(desc, limits=replace(desc.limits, ins_mm=(0.0, 0.0)))


def pose_trajectory(model, targets, settle_s: float, st):
    """One trajectory over all poses: from rest to each IK solution, dwell, back to rest. A target
    is (u (4,), reference (3,), tendon directions (2,)); a solution whose directions are not those
    of the straight catheter is reached by going past it and back (:func:`trajopt.approach_via`).
    Returns the trajectory and the (start, end) time of each dwell."""
    from ..conventions import directions_from_sequence
    from ..trajopt import approach_via, make_trajectory, min_jerk, model_reference, move_duration_s, rates_of

    rest = np.zeros(4)
    rows_u, rows_ref, rows_t, phases, segs, dwells = [], [], [], [], [], []
    t = 0.0
    rates = rates_of(model)
    dt = st.knot_dt_s
    for i, (u_t, ref_t, dirs_t) in enumerate(targets):
        via = approach_via(model, rest, u_t, dirs_t, st.limit_margin)
        legs = [(rest, u_t, "move")] if via is None else [(rest, via, "move past"), (via, u_t, "move back")]
        for a, b, label in legs + [(u_t, u_t, "dwell"), (u_t, rest, "back")]:
            if label == "dwell":
                n = max(1, int(round(settle_s / dt)))
                dwells.append((t, t + n * dt))
                u = np.repeat(u_t[None, :], n, 0)
                ref = np.repeat(ref_t[None, :], n, 0)
                T = n * dt
            else:
                T = move_duration_s(b - a, rates, st.approach_rate_fraction)
                n = max(2, int(math.ceil(T / dt)))
                u = min_jerk(a, b, n)[:-1]
                d = directions_from_sequence(np.vstack([a[None, :2], u[:, :2]]), deadband_mm=1e-9)[1:]
                if label == "move back":  # a tendon that does not move here keeps the direction it came with
                    d = np.where(np.abs(b[:2] - a[:2]) > 0, d, np.asarray(dirs_t, dtype=int))
                ref = model_reference(model, u, d)
            rows_u.append(u)
            rows_ref.append(ref)
            rows_t.append(t + np.arange(len(u)) * (T / len(u)))
            phases += [f"pose{i + 1} {label}"] * len(u)
            segs += [i] * len(u)
            t += T
    rows_u.append(rest[None, :])
    rows_ref.append(model_reference(model, rest[None, :], np.ones((1, 2), dtype=int)))
    rows_t.append(np.array([t]))
    phases.append("rest")
    segs.append(-1)
    return make_trajectory("pose_grid", np.concatenate(rows_t), np.vstack(rows_u), np.vstack(rows_ref),
                           np.full(len(phases), np.nan), phases, segs), dwells


def run(args) -> int:
    from ..actuator import SafeActuator
    from ..description import load_description
    from ..ik import solve_ik_any_directions
    from ..loop import FollowConfig, follow
    from ..model import build_model
    from ..mpc import MPCSettings
    from ..plant import load_plant
    from ..tasks import load_task
    from ..tasks.pose_set import PoseSet
    from ..errors import InputError
    from ..trajopt import TrajoptSettings

    from ._options import model_path, plant_path

    args.model, args.plant = model_path(args), plant_path(args)
    task = load_task(args.task)
    if not isinstance(task, PoseSet):
        raise InputError(f"{args.task}: tdscr poses takes a pose_set task, this one is {type(task).__name__}")
    desc = _fixed_axially(load_description(args.model))
    st = TrajoptSettings()
    poses = task.as_array()
    t_all = time.perf_counter()
    print(f"tdscr poses {args.task}: {len(poses)} poses; plant {args.plant}; catheter fixed axially (ins = 0)",
          flush=True)
    improved = build_model(desc, "improved")
    ik_improved = [solve_ik_any_directions(improved, float(x), float(phi)) for x, phi in poses]  # closed loop, reach
    rows = {}

    def score(run, dwells, targets):
        """Mean true tip over the end of each dwell vs its target: lateral |dx| and |dphi|."""
        t = np.asarray(run.t_s)
        tw = np.asarray(run.truth_world)
        ex, ep = [], []
        for (a, b), (x_t, phi_t) in zip(dwells, targets):
            m = (t >= b - args.average) & (t < b)
            if not m.any():
                continue
            pose = tw[m].mean(axis=0)
            ex.append(abs(pose[0] - x_t))
            ep.append(abs((pose[2] - phi_t + 180.0) % 360.0 - 180.0))
        return np.array(ex), np.array(ep)

    if args.only != "closed":
        for variant in ("pcc", "simplified", "improved"):
            model = build_model(desc, variant)
            targets = []
            for x, phi in poses:
                r = solve_ik_any_directions(model, float(x), float(phi))
                targets.append((np.array([r.q_mm[0], r.q_mm[1], 0.0, 0.0]), np.array([r.x_mm, r.y_mm, r.phi_deg]),
                                r.dirs))
            traj, dwells = pose_trajectory(model, targets, args.settle, st)
            plant = load_plant(args.plant, seed=args.seed, control_rate_hz=args.rate_hz)
            safe = SafeActuator(plant.actuator, desc, model=improved)
            run = open_loop(safe, plant, traj, args.rate_hz, f"pose_grid_open_{variant}", args.logs, desc)
            ex, ep = score(run, dwells, poses)
            rows[f"open loop, {variant}"] = (ex, ep, run.recording)
            print(f"  open loop {variant:<10}: position MAE {ex.mean():.3f} mm, orientation MAE {ep.mean():.3f} deg "
                  f"({run.recording})", flush=True)
    if args.only != "open":
        targets = []
        for (x, phi), r in zip(poses, ik_improved):
            targets.append((np.array([r.q_mm[0], r.q_mm[1], 0.0, 0.0]), np.array([float(x), r.y_mm, float(phi)]),
                            r.dirs))
        traj, dwells = pose_trajectory(improved, targets, args.settle, st)
        mpc = MPCSettings(weight_axial=0.0, weight_heading=0.1, compile=not args.no_compile)
        # axially fixed: x and phi are the pose
        cfg = FollowConfig(plant_path=args.plant, control_rate_hz=args.rate_hz, seed=args.seed, logs_dir=args.logs,
                           mpc=mpc, feedforward_reversals=True)  # an approach past a pose and back, as planned
        res = follow(task, traj, improved, cfg, static={"task": {"kind": "pose_set", "name": task.name,
                                                                 "source": task.source}})
        ex, ep = score(res.run, dwells, poses)
        rows["closed loop (MPC + filter), improved"] = (ex, ep, res.recording)
        print(f"  closed loop          : position MAE {ex.mean():.3f} mm, orientation MAE {ep.mean():.3f} deg "
              f"({res.recording})", flush=True)
        for line in res.solver_lines()[:2]:
            print("   " + line)
    print("")
    print("Table I in simulation (TRUE simulated tip; position = lateral |x - x_target| with the axial position free, "
          "as the paper's grid; mean over the last "
          f"{args.average:g} s of a {args.settle:g} s dwell per pose)")
    print(f"  {'':<40} {'pos MAE mm':>10} {'max':>7} {'ori MAE deg':>12} {'max':>7}   paper (prototype)")
    for name, (ex, ep, _) in rows.items():
        key = name.split(", ")[-1]
        paper = desc.accuracy.get(key) if name.startswith("open") else None  # [accuracy.<variant>]: paper Table I
        ptxt = f"{paper[0]:.2f} mm / {paper[1]:.2f} deg" if paper else "target: < 0.2 mm / < 0.5 deg"
        print(f"  {name:<40} {ex.mean():>10.3f} {ex.max():>7.3f} {ep.mean():>12.3f} {ep.max():>7.3f}   {ptxt}")
    reach = np.array([r.reachable for r in ik_improved])
    if not reach.all():
        bad = ", ".join(f"(x = {x:g} mm, phi = {ph:g} deg)" for x, ph in poses[~reach])
        print(f"  beyond the model's reach (bending/tendon limits): {bad}; on the {int(reach.sum())} reachable poses:")
        for name, (ex, ep, _) in rows.items():
            print(f"  {name:<40} {ex[reach].mean():>10.3f} {ex[reach].max():>7.3f} "
                  f"{ep[reach].mean():>12.3f} {ep[reach].max():>7.3f}")
    for name, (ex, ep, _) in rows.items():
        k = int(np.argmax(ep / max(ep.mean(), 1e-9) + ex / max(ex.mean(), 1e-9)))
        print(f"  worst pose of {name}: x = {poses[k, 0]:g} mm, phi = {poses[k, 1]:g} deg "
              f"({ex[k]:.3f} mm, {ep[k]:.2f} deg)")
    print(f"total {time.perf_counter() - t_all:.1f} s")
    return 0


def open_loop(safe, plant, traj, rate_hz: float, name: str, logs_dir: str, desc):
    """Send the trajectory's inputs through the safety layer, no feedback; record encoders, camera and truth."""
    from ..loop import LoopRun, world_from_base
    from ..recording.sink import RunRecorder
    from ..signals import Setpoint, StepRecord

    dt = 1.0 / rate_hz
    n = int(math.floor(traj.duration_s / dt)) + 1
    run = LoopRun()
    wall = time.perf_counter()
    with RunRecorder(name, logs_dir) as rec:
        rec.log_static(desc, task={"kind": "pose_set", "open_loop": True, "name": name},
                       plant={"name": plant.name, "seed": plant.seed})
        t0 = plant.t_s
        for k in range(n):
            t = k * dt
            _, u = traj.sample([t])
            enc = safe.read()
            samples = plant.camera.poll(t0 + t)
            safe.send(Setpoint.from_array(u[0]))
            rep = safe.last_report
            tb = plant.truth_pose()
            drive = plant.drive_positions()
            run.t_s.append(t)
            run.truth_world.append(world_from_base(tb, drive[3]))
            run.truth_rot_ins.append((drive[2], drive[3]))
            rec.log_step(StepRecord(step=k, t_s=t, encoder=enc, sent=rep.sent, requested=rep.requested,
                                    safety_clipped=rep.clipped, safety_refused=rep.refused, camera=tuple(samples),
                                    truth=tb, tension_N=plant.truth_tension_N()))
            safe.wait_until(t0 + t + dt)
        run.recording = str(rec.path)
    run.wall_s = time.perf_counter() - wall
    return run.freeze()
