"""The command-line interface of ``tdscr workspace``: its help text and arguments (the job:
:mod:`tdscr_ctrl.commands.workspace`)."""

from __future__ import annotations

from .._options import add_model, add_no_compile, add_out_dir, add_quiet, add_variant, number

DESCRIPTION = (
    "Workspace and dexterity of a two-segment catheter (paper Fig. 6): for each radial offset, the range of tip "
    "orientations reachable with rotation allowed and each segment within its bending limit; dexterity = range "
    "/ 360 deg. Writes DIR/workspace_<model>_<variant>.png and .csv and prints our figures next to the paper's."
)


def add_arguments(p) -> None:
    add_model(p, default=None, positional_alias=True)
    add_out_dir(p, "folder for the PNG and the CSV", required=True, old_out=True)
    add_variant(p)
    p.add_argument("--heading-step", type=number("heading_step_deg"), default=0.5, metavar="DEG",
                   help="heading resolution, divides 360 [deg] (default: %(default)s)")
    p.add_argument("--samples", type=number("samples", whole=True), default=61, metavar="N",
                   help="samples per heading line [samples] (default: %(default)s)")
    p.add_argument("--offset-step", type=number("offset_step_mm"), default=1.0, metavar="MM",
                   help="offset bin width [mm] (default: %(default)s)")
    add_no_compile(p)
    add_quiet(p)
