"""``tdscr follow TASK``: closed-loop following of a task on a simulated plant (MPC + filter), recorded."""

from __future__ import annotations

import time

import numpy as np

from ..errors import InputError

DESCRIPTION = (
    "Follow a task (planners/*.toml: a path, rings, aortic-arch targets) in closed loop on a simulated "
    "plant: plan (or read a planned trajectory), then every control step linearise the model at the "
    "estimate, solve the MPC's QP (one persistent OSQP problem), send the first move through the safety "
    "layer, sense encoders and camera, update the Kalman filter, and record. Prints the paper's metrics "
    "measured on the simulation's TRUE tip (the controller sees only encoders and camera), solver "
    "statistics and the recording's path."
)


def add_arguments(p) -> None:
    from ._options import (add_logs, add_model, add_no_compile, add_plant, add_plot, add_quiet, add_rate_hz, add_seed,
                           add_variant)

    p.add_argument("task", metavar="TASK", help="task file, e.g. planners/paper_path.toml")
    add_plant(p)
    p.add_argument("--rig", metavar="RIG.toml",
                   help="run on a rig (rigs/*.toml: a driver plug-in, e.g. rigs/hil_socket.toml) instead of --plant")
    add_model(p, help_="the controller's catheter description")
    p.add_argument("--ins-stroke", type=float, metavar="MM",
                   help="insertion stroke of the controller's description, [0, MM] instead of the file's "
                        "(the filed 150 mm is ASSUMED; the rings need more) [mm]")
    add_variant(p, what="the controller's model")
    p.add_argument("--trajectory", metavar="FILE.csv", help="a trajectory written by 'tdscr plan' (default: plan now)")
    add_rate_hz(p)
    add_seed(p)
    p.add_argument("--qp", choices=("osqp", "qpsolvers"), default="osqp",
                   help="QP backend: one persistent OSQP problem, or qpsolvers (a new problem every step)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after this much simulated time [s]")
    add_logs(p)
    add_no_compile(p)
    add_plot(p, "the run (path tasks: the true tip in the corridor)")
    add_quiet(p)


def say(msg: str) -> None:
    print(msg, flush=True)


def with_ins_stroke(desc, stroke_mm):
    """The description with its insertion stroke replaced by [0, stroke_mm] (None: unchanged), said aloud."""
    if stroke_mm is None:
        return desc
    from dataclasses import replace

    from ..errors import InputError

    if not stroke_mm > 0:
        raise InputError(f"--ins-stroke must be > 0 mm, got {stroke_mm}")
    print(f"note: insertion stroke set to [0, {stroke_mm:g}] mm (file: {list(desc.limits.ins_mm)} mm)", flush=True)
    return replace(desc, limits=replace(desc.limits, ins_mm=(0.0, float(stroke_mm))))


def run(args) -> int:
    from ..description import load_description
    from ..loop import FollowConfig, follow, mpc_settings_for
    from ..model import build_model
    from ..tasks import load_task
    from ..trajopt import plan_task, read_trajectory

    from ._options import model_path, plant_path

    if not args.rate_hz > 0:
        raise InputError(f"--rate-hz must be > 0, got {args.rate_hz}")
    args.model, args.plant = model_path(args), plant_path(args)
    task = load_task(args.task)
    desc = with_ins_stroke(load_description(args.model), args.ins_stroke)
    t0 = time.perf_counter()
    model = build_model(desc, args.variant)
    say(f"tdscr follow {args.task}: task {task.name!r} ({type(task).__name__}); controller model {desc.name} "
        f"({args.variant}); plant {args.plant}")
    if args.trajectory:
        traj = read_trajectory(args.trajectory)
        say(f"trajectory {args.trajectory}: {len(traj.t_s)} rows, {traj.duration_s:.1f} s")
    else:
        say("planning (tdscr plan does this offline and writes the trajectory) ...")
        plan = plan_task(task, model, progress=say)
        traj = plan.trajectory
        say(f"plan: {plan.status} in {plan.solve_time_s:.2f} s; {traj.duration_s:.1f} s of motion")
        for n in plan.notes:
            say(f"  note: {n}")
    scorer = task_scorer(task)
    config = FollowConfig(plant_path=args.plant, control_rate_hz=args.rate_hz, seed=args.seed, logs_dir=args.logs,
                          mpc=mpc_settings_for(task, backend=args.qp, compile=not args.no_compile), duration_s=args.duration)
    say(f"closed loop at {args.rate_hz:g} Hz for {traj.duration_s if args.duration is None else args.duration:.1f} s "
        f"of simulated time ...")
    res = follow(task, traj, model, config, score=scorer.step, static=scorer.static(), progress=say,
                 rig=getattr(args, "rig", None))
    wall = res.run.wall_s
    sim = float(res.run.t_s[-1]) if len(res.run.t_s) else 0.0
    say("")
    say(f"== results ({task.name}, plant {res.plant_name}, seed {config.seed if config.seed is not None else 'file'}) ==")
    say("scored on the simulation's TRUE tip pose (plant truth); the controller saw only encoders + camera")
    for line in scorer.report(res.run):
        say(line)
    for line in res.solver_lines():
        say(line)
    for line in res.safety.lines():
        say(line)
    c = res.estimator_counts
    say(f"filter: {c.camera_used} camera samples used, {c.camera_rejected} rejected, {c.camera_dropouts} dropouts, "
        f"{c.reacquisitions} re-acquisitions, {c.not_ok} steps not usable")
    say(f"wall time {wall:.1f} s for {sim:.1f} s simulated ({sim / wall if wall > 0 else float('nan'):.2f} x real time); "
        f"total {time.perf_counter() - t0:.1f} s")
    timing = res.run.timing
    if timing is not None and getattr(args, "rig", None):  # rig runs: deadlines, stage times, alarms
        for line in timing.lines():
            say(line)
    say(f"recording: {res.recording}")
    if args.plot and hasattr(scorer, "plot"):
        say(f"plot: {scorer.plot(res.run, args.plot)}")
    if timing is not None and timing.stop:
        from ..rig.faults import exit_code

        code = exit_code(timing.stop_kind)
        say(f"tdscr follow: device fault ended the run: {timing.stop} (exit code {code}: {timing.stop_kind})")
        return code
    if res.run.stopped:  # SIGINT / SIGTERM: the loop held the catheter and closed the recording
        from ..stopping import exit_code_for

        say(f"tdscr follow: stopped by {res.run.stopped} at t = {float(res.run.t_s[-1]):.2f} s; the recording is closed")
        return exit_code_for(res.run.stopped)
    return 0


def task_scorer(task):
    """The scorer of a task kind: per-step record fields, static data, and the final report lines."""
    from ..tasks.path import PathTask

    if isinstance(task, PathTask):
        return PathScorer(task)
    from ..tasks.aortic_arch import ArchTask
    from ..tasks.rings import RingsTask

    if isinstance(task, RingsTask):
        from ..tasks.rings import RingsScorer

        return RingsScorer(task)
    if isinstance(task, ArchTask):
        from ..tasks.aortic_arch import ArchScorer

        return ArchScorer(task)
    raise InputError(f"tdscr follow does not follow tasks of kind {getattr(task, 'kind', type(task).__name__)!r}")


class PathScorer:
    """Scores a path run: per step (distance to the centre line, heading error, inside) and over the follow phase."""

    def __init__(self, task):
        from ..trajopt import TrajoptSettings

        self.task = task
        self.blend_mm = TrajoptSettings().corner_blend_mm
        self._poly = task.corridor_polygon()

    def step(self, t_s: float, truth_world: np.ndarray):
        from ..tasks.path import points_in_polygon

        xz = truth_world[None, :2]
        if not np.all(np.isfinite(xz)):
            return None, None, None
        d, s = self.task.nearest(xz)
        h = float(self.task.heading_reference(s, self.blend_mm)[0])
        he = float((truth_world[2] - h + 180.0) % 360.0 - 180.0)
        return float(d[0]), he, bool(points_in_polygon(xz, self._poly)[0])

    def static(self) -> dict:
        c = self.task.centre_line(1.0)
        return {"task": {"kind": "path", "name": self.task.name, "source": self.task.source,
                         "length_mm": self.task.length_mm, "corridor_width_mm": self.task.corridor_width_mm,
                         "speed_mm_s": self.task.speed_mm_s, "layout": self.task.layout},
                "reference_path_mm": c, "corridor_mm": self.task.half_width_mm}

    def report(self, run) -> list[str]:
        from ..tasks.path import score_path

        fol = np.array([p == "follow" for p in run.phase])
        if not fol.any():
            return ["no step of the follow phase ran (the run was cut short?)"]
        tw = np.asarray(run.truth_world)[fol]
        sc = score_path(self.task, tw[:, :2], tw[:, 2], self.blend_mm)
        lines = [f"follow phase: {fol.sum()} control steps, {float(np.asarray(run.t_s)[fol][-1] - np.asarray(run.t_s)[fol][0]):.1f} s"]
        lines += sc.lines()
        lines.append("paper (operator, Fig. 10): 78.2 % inside, outside MAE 1.15 mm, max 2.96 mm; "
                     "target here: 100 % inside, max distance from the centre line < 0.5 mm")
        return lines

    def plot(self, run, out_png):
        """The true tip in the corridor, and its distance to the centre line / heading error along the path."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fol = np.array([p == "follow" for p in run.phase])
        tw = np.asarray(run.truth_world)
        d, s = self.task.nearest(tw[fol, :2])
        href = self.task.heading_reference(s, self.blend_mm)
        fig, ax = plt.subplots(1, 2, figsize=(14, 5.5))
        poly = self.task.corridor_polygon()
        ax[0].fill(poly[:, 0], poly[:, 1], color="0.85", label=f"corridor {self.task.corridor_width_mm:g} mm")
        c = self.task.centre_line()
        ax[0].plot(c[:, 0], c[:, 1], "k-", lw=0.6, label="centre line")
        ax[0].plot(tw[fol, 0], tw[fol, 1], "r-", lw=0.8, label="true tip (follow phase)")
        ax[0].set_aspect("equal")
        ax[0].set_xlabel("x (mm)")
        ax[0].set_ylabel("z = y + ins (mm)")
        ax[0].legend(fontsize=8)
        ax[0].set_title(f"{self.task.name}: closed loop on the simulated plant")
        ax[1].plot(s, d, "r-", lw=0.8, label="distance to the centre line (mm)")
        ax[1].axhline(self.task.half_width_mm, color="k", ls="--", lw=0.8, label="corridor edge")
        ax[1].axhline(0.5, color="tab:green", ls=":", lw=0.8, label="0.5 mm")
        ax2 = ax[1].twinx()
        ax2.plot(s, (tw[fol, 2] - href + 180.0) % 360.0 - 180.0, color="tab:blue", lw=0.6, alpha=0.7)
        ax2.set_ylabel("heading error (deg)", color="tab:blue")
        ax[1].set_xlabel("arc length s (mm)")
        ax[1].set_ylabel("mm")
        ax[1].legend(fontsize=8, loc="upper left")
        fig.tight_layout()
        fig.savefig(out_png, dpi=110)
        plt.close(fig)
        return out_png
