"""The command-line interface of ``tdscr plan``: its help text and arguments (the job:
:mod:`tdscr_ctrl.commands.plan`)."""

from __future__ import annotations

from .._options import add_ins_stroke, add_model, add_out, add_quiet, add_variant, number

DESCRIPTION = (
    "Plan a task offline (planners/*.toml): for a path, IK along it as the warm start, then CasADi "
    "Opti + Ipopt over the actuator trajectories (q1, q2, rot, ins) with the model linearised at the "
    "plan and refreshed until the true model agrees: tip on the path, heading along the tangent "
    "(soft), position, rate, acceleration, tension and bending limits, tendon directions kept. For "
    "rings and aortic-arch targets, 3-D IK waypoints joined in actuator space. Writes the trajectory "
    "(CSV, for 'tdscr follow --trajectory') and a PNG."
)


def add_arguments(p) -> None:
    p.add_argument("task", metavar="TASK", help="task file, e.g. planners/paper_path.toml")
    add_model(p)
    add_ins_stroke(p)
    add_variant(p)
    add_out(p, "FILE.csv", "trajectory file (default: logs/<task>_trajectory.csv; the plot beside it, .png)")
    p.add_argument("--knot-dt", type=number("knot_dt_s"), default=0.1, metavar="S",
                   help="time between knots [s] (default: %(default)s)")
    p.add_argument("--no-plot", action="store_true", help="write the trajectory only, no PNG")
    add_quiet(p)
