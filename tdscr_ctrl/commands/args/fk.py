"""The command-line interface of ``tdscr fk``: its help text and arguments (the job:
:mod:`tdscr_ctrl.commands.fk`)."""

from __future__ import annotations

from .._options import add_model, add_out, add_variant

DESCRIPTION = (
    "Forward kinematics of a catheter description on a CSV of tendon displacements and motion directions "
    "(columns q1_mm, q2_mm, dir1, dir2). Writes the rows with x_mm, y_mm, phi_deg, T1_N, T2_N added."
)


def add_arguments(p) -> None:
    add_model(p, default=None, positional_alias=True)
    p.add_argument("--in", dest="inp", metavar="FILE.csv", required=True,
                   help="input CSV with columns q1_mm, q2_mm, dir1, dir2 (other columns are kept)")
    add_out(p, "OUT.csv", "output CSV: the input rows with x_mm, y_mm, phi_deg, T1_N, T2_N", required=True)
    add_variant(p)
