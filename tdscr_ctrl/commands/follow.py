"""``tdscr follow TASK``: closed-loop following of a task on a simulated plant (MPC + filter), recorded."""

from __future__ import annotations

import json
import math
import sys
import time

from ..api import closed_loop
from ..description import load_description
from ..errors import InputError
from ..loop import mpc_settings_for
from ..model import build_model
from ..plant.config import load_plant_config
from ..recording.plot import plot_run
from ..recording.read import read_run
from ..rig.config import load_rig, load_sensors
from ..rig.faults import exit_code
from ..rig.plugin import load_factory
from ..scoring import task_scorer
from ..stopping import exit_code_for
from ..tasks import load_task
from ..trajopt import plan_task, read_trajectory
from ..verdict import alarms_of, task_report
from ._options import model_path, plant_path, with_ins_stroke
from ._progress import Progress


def check_plant_or_rig(args) -> None:
    """Read the plant file (or the rig file with ``--rig``): a bad one is refused before anything runs."""
    if getattr(args, "rig", None):
        rig = load_rig(args.rig)
        load_factory(rig.driver, rig.path)  # its driver can be imported
    else:
        load_plant_config(args.plant)


def run(args) -> int:
    say = Progress("follow", args.quiet)  # set-up and progress lines: stderr (results: stdout)
    if not args.rate_hz > 0:
        raise InputError(f"--rate-hz must be > 0, got {args.rate_hz}")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise InputError(f"--duration must be a finite number of seconds > 0, got {args.duration}")
    if args.seed is not None and args.seed < 0:
        raise InputError(f"--seed must be a whole number >= 0, got {args.seed}")
    args.model, args.plant = model_path(args), plant_path(args)
    task = load_task(args.task)
    desc = with_ins_stroke(load_description(args.model), args.ins_stroke)
    check_plant_or_rig(args)  # every input file is checked before the planning's seconds are spent
    believed = None
    if args.sensors:
        believed = load_sensors(args.sensors)
    t0 = time.perf_counter()
    model = build_model(desc, args.variant)
    say(f"tdscr follow {args.task}: task {task.name!r} ({type(task).__name__}); controller model {desc.name} "
        f"({args.variant}); plant {args.plant}" + (f"; believed sensors {args.sensors}" if args.sensors else ""))
    if args.trajectory:
        traj = read_trajectory(args.trajectory)
        say(f"trajectory {args.trajectory}: {len(traj.t_s)} rows, {traj.duration_s:.1f} s")
    else:
        say("planning (tdscr plan does this offline and writes the trajectory) ...")
        with say.working("planning the task (IK warm start, then Ipopt)"):
            plan = plan_task(task, model, progress=say)
        traj = plan.trajectory
        say(f"plan: {plan.status} in {plan.solve_time_s:.2f} s; {traj.duration_s:.1f} s of motion")
        for n in plan.notes:
            say(f"  note: {n}")
    scorer = task_scorer(task)
    say(f"closed loop at {args.rate_hz:g} Hz for {traj.duration_s if args.duration is None else args.duration:.1f} s "
        f"of simulated time ...")
    reports = []

    def finish(res):
        """The task report of the finished run (printed below and written into the recording)."""

        rep = task_report(task, scorer, res.run, lines=_result_lines(task, scorer, res, args.seed, t0, args),
                          alarms=alarms_of(res.run))
        reports.append(rep)
        return rep.to_dict()

    with say.working("the closed loop"):  # the library's closed loop (td.closed_loop): the CLI only prints
        res = closed_loop(model, traj, plant=args.plant, task=task, duration_s=args.duration, logs=args.logs,
                          seed=args.seed, control_rate_hz=args.rate_hz, progress=say, rig=getattr(args, "rig", None),
                          mpc=mpc_settings_for(task, backend=args.qp, compile=not args.no_compile),
                          sensors=believed, finish=finish).follow
    report = reports[0]
    if args.json:

        print(json.dumps({**report.to_dict(), "recording": res.recording}, indent=1))
    else:
        print("", flush=True)
        for line in report.lines + report.alarm_lines():
            print(line)
        print(f"recording: {res.recording}")
    if args.plot:
        print(f"plot: {_plot(scorer, res, args.plot)}", file=sys.stderr if args.json else sys.stdout)
    timing = res.run.timing
    if not args.json:
        print(report.verdict.line(), flush=True)
    if timing is not None and timing.stop:

        code = exit_code(timing.stop_kind)
        print(f"tdscr follow: device fault ended the run: {timing.stop} (exit code {code}: {timing.stop_kind})",
              file=sys.stderr)
        return code
    if res.run.stopped:  # SIGINT / SIGTERM: the loop held the catheter and closed the recording

        print(f"tdscr follow: stopped by {res.run.stopped} at t = {float(res.run.t_s[-1]):.2f} s; "
              f"the recording is closed", file=sys.stderr)
        return exit_code_for(res.run.stopped)
    return 1 if args.strict and not report.verdict.ok else 0


def _result_lines(task, scorer, res, seed, t0: float, args) -> list[str]:
    """The results block ``tdscr follow`` prints (and the recording keeps): task scores, solver, safety, filter."""
    wall = res.run.wall_s
    sim = float(res.run.t_s[-1]) if len(res.run.t_s) else 0.0
    lines = [f"== results ({task.name}, plant {res.plant_name}, seed {seed if seed is not None else 'file'}) ==",
             "scored on the simulation's TRUE tip pose (plant truth); the controller saw only encoders + camera"]
    lines += scorer.report(res.run)
    lines += res.solver_lines()
    lines += res.safety.lines()
    c = res.estimator_counts
    lines.append(f"filter: {c.camera_used} camera samples used, {c.camera_rejected} rejected, {c.camera_dropouts} "
                 f"dropouts, {c.reacquisitions} re-acquisitions, {c.not_ok} steps not usable")
    lines.append(f"wall time {wall:.1f} s for {sim:.1f} s simulated "
                 f"({sim / wall if wall > 0 else float('nan'):.2f} x real time); total {time.perf_counter() - t0:.1f} s")
    timing = res.run.timing
    if timing is not None and getattr(args, "rig", None):  # rig runs: deadlines and stage times
        in_alarms = False  # its alarm block is the report's (TaskReport.alarm_lines), printed once
        for ln in timing.lines():
            in_alarms = ln.startswith("alarms:") or (in_alarms and ln.startswith(("  step ", "  ... ")))
            if not in_alarms:
                lines.append(ln)
    return lines


def _plot(scorer, res, out_png: str) -> str:
    """Path runs: the true tip in the corridor (the scorer's plot); rings and arch: the recorded run over time."""
    if hasattr(scorer, "plot"):
        return str(scorer.plot(res.run, out_png))
    if not res.recording:
        return "not drawn: the run was not recorded, and rings / aortic-arch runs are drawn from their recording"

    return f"{plot_run(read_run(res.recording), out_png)} (tip pose, errors and solver time over the run)"
