"""The command-line interface of ``tdscr ik``: its help text and arguments (the job:
:mod:`tdscr_ctrl.commands.ik`)."""

from __future__ import annotations

from .._options import add_model, add_out, add_variant, number

DESCRIPTION = (
    "Inverse kinematics: tendon displacements for an in-plane tip target (x, phi), for every pose of a "
    "task file, or for a 3-D tip position and approach direction (then also rotation and insertion). "
    "Prints solver, q, achieved pose, errors, time and whether the target is reachable."
)

SOLVER_CHOICES = ("fast", "paper", "ipopt", "all")


def add_arguments(p) -> None:
    add_model(p, default=None, positional_alias=True)
    g = p.add_argument_group("target (one of)")
    g.add_argument("--x", type=number("x_mm"), metavar="MM", help="lateral tip offset x, with --phi [mm]")
    g.add_argument("--phi", type=number("phi_deg"), metavar="DEG", help="tip heading phi, with --x [deg]")
    g.add_argument("--task", metavar="FILE.toml", help="a pose_set task, e.g. planners/pose_grid.toml")
    g.add_argument("--position", type=number("position_mm"), nargs=3, metavar=("X", "Y", "Z"), help="3-D tip position [mm]")
    g.add_argument("--direction", type=number("direction"), nargs=3, metavar=("DX", "DY", "DZ"),
                   help="3-D approach direction (any length) [dimensionless]")
    p.add_argument("--solver", choices=SOLVER_CHOICES, default="fast",
                   help="IK solver (default: %(default)s; all = each in turn)")
    p.add_argument("--mode", choices=("I", "II"), default="I", help="I: both segments; II: distal only (default: I)")
    p.add_argument("--q-held", type=number("q_mm"), metavar="MM", help="mode II: held proximal tendon displacement [mm]")
    p.add_argument("--dirs", type=int, nargs=2, choices=(-1, 1), metavar=("D1", "D2"),
                   help="fixed tendon motion directions, +1 pulled / -1 released [dimensionless]")
    p.add_argument("--any-dirs", action="store_true",
                   help="where a target is out of reach from the straight catheter, try the other tendon directions "
                        "(a tendon arriving pulled bends its segment more: it goes past its q and comes back)")
    p.add_argument("--warm", action="store_true", help="task: warm-start each pose from the previous solution")
    add_variant(p)
    p.add_argument("--rot-hint", type=number("rot_deg"), metavar="DEG", help="3-D: preferred rotation between equal solutions [deg]")
    add_out(p, "OUT.csv", "also write the table as CSV", aliases=("--csv",))
