"""The command-line interface of ``tdscr predict``: its help text and arguments (the job:
:mod:`tdscr_ctrl.commands.predict`)."""

from __future__ import annotations

from .._options import add_model, add_out, add_variant

DESCRIPTION = (
    "Predict the tip poses (x_mm, y_mm, phi_deg, what the description's camera reports) of any "
    "description on any measured-data file, one row per input row, motion directions from the row "
    "order; prints the errors against the file's camera poses when it has them."
)


def add_arguments(p) -> None:
    add_model(p, default=None, help_="a description, e.g. DIR/model.toml from tdscr calibrate",
              positional_alias=True)  # the old 'tdscr predict MODEL DATA' (before DATA: argparse fills it first)
    p.add_argument("data", metavar="DATA", help="measured data: DATA.csv (CONVENTIONS format) or RUN.rrd")
    add_out(p, "PRED.csv", "predictions to write", required=True)
    add_variant(p)
    p.add_argument("--rows", choices=("auto", "settled", "stream"), default="auto",
                   help="how the rows were sampled: one per settled pose, or a stream of frames (default: detect;"
                        " matters only for a drift effect, see docs/calibration.md)")
