"""``tdscr plan TASK``: offline trajectory optimisation of a task; writes a trajectory file and a plot."""

from __future__ import annotations

import math
import time
from pathlib import Path

from ..description import load_description
from ..model import build_model
from ..tasks import load_task
from ..trajopt import TrajoptSettings, plan_task, plot_plan, write_trajectory
from ._options import model_path, with_ins_stroke
from ._progress import Progress


def run(args) -> int:
    say = Progress("plan", args.quiet)  # progress: stderr (results: stdout)
    task = load_task(args.task)
    model = build_model(with_ins_stroke(load_description(model_path(args)), args.ins_stroke), args.variant)
    st = TrajoptSettings(knot_dt_s=args.knot_dt)
    say(f"tdscr plan {args.task}: {task.name!r} on {model.desc.name} ({args.variant})")
    with say.working("planning (IK warm start, then Ipopt rounds)"):
        res = plan_task(task, model, st, progress=say)
    out = Path(args.out) if args.out else Path("logs") / f"{task.name}_trajectory.csv"
    write_trajectory(res.trajectory, out)
    planned_cpu_s, planned_wall_s = time.process_time(), say.elapsed_s()  # (from the process's start)
    png = None
    if not args.no_plot:
        t0 = time.process_time()
        png = plot_plan(res, task, out.with_suffix(".png"), model)
        plot_cpu_s = time.process_time() - t0
    tr = res.trajectory
    print(f"status: {res.status} after {res.rounds} rounds, {res.ipopt_iterations} Ipopt iterations")
    print(f"time: {res.solve_time_s:.2f} s in all (IK warm start {res.ik_time_s:.2f} s, optimisation {res.opt_time_s:.2f} s)")
    print(f"command: trajectory written {planned_cpu_s:.2f} s CPU after the process started (imports, model, plan, "
          f"file; {planned_wall_s:.2f} s wall after the imports)" + ("" if png is None else f", then the plot {plot_cpu_s:.2f} s CPU"))
    centre = (f", to the centre line {res.max_centre_distance_mm:.3f} mm" if math.isfinite(res.max_centre_distance_mm)
              else ", to a centre line n/a (the task has no path)")
    rms = (f"RMS {res.rms_heading_error_deg:.2f} deg" if math.isfinite(res.rms_heading_error_deg)
           else "RMS n/a (waypoint plans have no heading along a path: max over the targets only)")
    print(f"plan (the model's own tip along it): max distance to the reference {res.max_position_error_mm:.3f} mm"
          f"{centre}; heading error max {res.max_heading_error_deg:.2f} deg, {rms}")
    for n in res.notes:
        print(f"note: {n}")
    print(f"trajectory: {out} ({len(tr.t_s)} rows, {tr.duration_s:.1f} s)")
    if png is not None:
        print(f"plot: {png}")
    return 0
