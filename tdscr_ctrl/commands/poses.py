"""``tdscr poses``: the paper's Table I in simulation — open loop per model variant, and closed loop."""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from .. import api as td
from ..description import load_description
from ..errors import InputError
from ..plant.config import load_plant_config
from ..scoring import dwell_errors
from ..tasks import load_task
from ..tasks.pose_set import PoseSet, fixed_axially
from ..trajopt import dwell_spans
from ..verdict import alarms_of, phases_of, pose_report, task_targets
from ._options import model_path, plant_path
from ._progress import Progress


def run(args) -> int:
    say = Progress("poses", args.quiet)  # progress: stderr (results: stdout)
    if args.average > args.settle:
        raise InputError(f"--average {args.average:g} s must not exceed --settle {args.settle:g} s (it averages the "
                         "end of each dwell)")
    args.model, args.plant = model_path(args), plant_path(args)
    task = load_task(args.task)
    if not isinstance(task, PoseSet):
        raise InputError(f"{args.task}: tdscr poses takes a pose_set task, this one is {type(task).__name__}")
    desc = fixed_axially(load_description(args.model))
    load_plant_config(args.plant)  # a bad plant file is refused before the IK and the runs
    poses = task.as_array()
    t_all = time.perf_counter()
    out = (lambda m: print(m, file=sys.stderr, flush=True)) if args.json else (lambda m: print(m, flush=True))
    out(f"tdscr poses {args.task}: {len(poses)} poses; plant {args.plant}; catheter fixed axially (ins = 0)")
    improved = td.load_model(desc, "improved")
    with say.working(f"IK of the {len(poses)} poses (improved model, any tendon directions)"):
        reach = np.array([td.solve_ik(improved, x_mm=float(x), phi_deg=float(phi), allow_unreachable=True).reachable
                          for x, phi in poses])
        plan_improved = td.plan(improved, task, settle_s=args.settle)  # its IK again, the moves and dwells
    rows = {}
    reports = {}
    legs = (["pcc", "simplified", "improved"] if args.only != "closed" else []) + \
        (["closed loop"] if args.only != "open" else [])
    where = f"dwell ends (mean over the last {args.average:g} s of each {args.settle:g} s dwell)"
    leg_wall: list[float] = []

    def leg(i: int, name: str):
        """Progress of the job: this run of all, with an ETA from the runs done so far."""
        eta = f"; about {np.mean(leg_wall) * (len(legs) - i):.0f} s left" if leg_wall else ""
        say(f"run {i + 1} of {len(legs)}: {name}{eta}")
        return say.working(name, eta_s=float(np.mean(leg_wall)) if leg_wall else None)

    def report_of(name, run, ex, ep, *, targets: bool, alarms=()):
        lines = [f"{name}: position MAE {ex.mean():.3f} mm (max {ex.max():.3f}), orientation MAE {ep.mean():.3f} deg "
                 f"(max {ep.max():.3f}) over {ex.size} poses, {where}"]
        lines += [f"  pose {i} (x = {x:g} mm, phi = {phi:g} deg): {a:.3f} mm, {b:.3f} deg"
                  for i, ((x, phi), a, b) in enumerate(zip(poses, ex, ep), start=1)]
        r = pose_report(task, name, ex, ep, poses, phase=where, lines=lines, targets=targets,
                        phases=phases_of(run.phase, run.t_s) if len(run.phase) else (), alarms=alarms)
        reports[name] = r
        return r.to_dict()

    def score(run, plan):  # the mean true tip over the end of each planned dwell vs the pose asked for
        return dwell_errors(run.t_s, run.truth_world, dwell_spans(plan.trajectory), poses, args.average)

    if args.only != "closed":
        for variant in ("pcc", "simplified", "improved"):  # each variant's IK, sent without feedback
            name = f"open loop, {variant}"
            t_leg = time.perf_counter()
            with leg(len(leg_wall), f"{name} (model, IK of the poses, the run)"):
                plan = plan_improved if variant == "improved" else td.plan(td.load_model(desc, variant), task,
                                                                           settle_s=args.settle)
                run = td.open_loop(improved, plan, plant=args.plant, seed=args.seed, control_rate_hz=args.rate_hz,
                                   name=f"pose_grid_open_{variant}", logs=args.logs,
                                   finish=lambda r, n=name, p=plan: report_of(n, r, *score(r, p), targets=False))
            leg_wall.append(time.perf_counter() - t_leg)
            ex, ep = score(run, plan)
            rows[name] = (ex, ep, run.recording)
            out(f"  open loop {variant:<10}: position MAE {ex.mean():.3f} mm, orientation MAE {ep.mean():.3f} deg "
                f"({run.recording})")
    if args.only != "open":
        plan = plan_improved
        name = "closed loop (MPC + filter), improved"
        with leg(len(leg_wall), f"{name} ({plan.trajectory.duration_s:.0f} s simulated)"):
            # axially fixed, a pose is x and phi; the plan's approach past a pose and back is followed as planned
            res = td.closed_loop(improved, plan, plant=args.plant, task=task, logs=args.logs, seed=args.seed,
                                 control_rate_hz=args.rate_hz, compile=not args.no_compile, progress=say,
                                 feedforward_reversals=True,
                                 finish=lambda r: report_of(name, r.run, *score(r.run, plan), targets=True,
                                                            alarms=alarms_of(r.run))).follow
        ex, ep = score(res.run, plan)
        rows[name] = (ex, ep, res.recording)
        out(f"  closed loop          : position MAE {ex.mean():.3f} mm, orientation MAE {ep.mean():.3f} deg "
            f"({res.recording})")
        for line in res.solver_lines()[:2]:
            out("   " + line)
    out("")
    out("Table I in simulation (TRUE simulated tip; position = lateral |x - x_target| with the axial position free, "
        "as the paper's grid; mean over the last "
        f"{args.average:g} s of a {args.settle:g} s dwell per pose)")
    out(f"  {'':<40} {'pos MAE mm':>10} {'max':>7} {'ori MAE deg':>12} {'max':>7}   paper (prototype)")
    for name, (ex, ep, _) in rows.items():
        key = name.split(", ")[-1]
        paper = desc.accuracy.get(key) if name.startswith("open") else None  # [accuracy.<variant>]: paper Table I
        ptxt = f"{paper[0]:.2f} mm / {paper[1]:.2f} deg" if paper else "target: " + ", ".join(
            f"{k} {v}" for k, v in task_targets("pose_set", task.source).items())
        out(f"  {name:<40} {ex.mean():>10.3f} {ex.max():>7.3f} {ep.mean():>12.3f} {ep.max():>7.3f}   {ptxt}")
    if not reach.all():
        bad = ", ".join(f"(x = {x:g} mm, phi = {ph:g} deg)" for x, ph in poses[~reach])
        out(f"  beyond the model's reach (bending/tendon limits): {bad}; on the {int(reach.sum())} reachable poses:")
        for name, (ex, ep, _) in rows.items():
            out(f"  {name:<40} {ex[reach].mean():>10.3f} {ex[reach].max():>7.3f} "
                f"{ep[reach].mean():>12.3f} {ep[reach].max():>7.3f}")
    for name, (ex, ep, _) in rows.items():
        k = int(np.argmax(ep / max(ep.mean(), 1e-9) + ex / max(ex.mean(), 1e-9)))
        out(f"  worst pose of {name}: x = {poses[k, 0]:g} mm, phi = {poses[k, 1]:g} deg "
            f"({ex[k]:.3f} mm, {ep[k]:.2f} deg)")
    out(f"total {time.perf_counter() - t_all:.1f} s")
    closed = reports.get("closed loop (MPC + filter), improved")
    if args.json:

        print(json.dumps({n: {**r.to_dict(), "recording": rows[n][2]} for n, r in reports.items()}, indent=1))
    elif closed is not None:
        print(closed.verdict.line())  # the closed loop's targets (the open-loop rows are the paper's comparison)
    else:
        print("targets: none checked (open loop only: the paper's comparison; the targets are the closed loop's)")
    return 1 if args.strict and closed is not None and not closed.verdict.ok else 0
