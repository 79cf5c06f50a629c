"""The command-line interface of ``tdscr calibrate``: its help text and arguments (the job:
:mod:`tdscr_ctrl.commands.calibrate`)."""

from __future__ import annotations

from .._options import add_model, add_out_dir, add_quiet, add_variant

DESCRIPTION = (
    "Calibrate a description on measured data: fit its identifiable parameters (friction; stiffness "
    "with tension readings), hold out blocks of time, test every effect of the library (backlash, "
    "compliance, coupling, camera misalignment, tip load, drift) against the held-out residuals, add "
    "what the evidence supports, report left-over structure as 'unexplained', and write the calibrated "
    "description (DIR/model.toml) with a before/after report (DIR/report.json, DIR/report.md, plots)."
)


def add_arguments(p) -> None:
    p.add_argument("data", metavar="DATA", help="measured data: DATA.csv (CONVENTIONS format) or RUN.rrd")
    add_model(p, default=None, help_="the description to calibrate")
    add_out_dir(p, "output folder for model.toml, report.json, report.md and figures", required=True, old_out=True)
    add_variant(p)
    p.add_argument("--rows", choices=("auto", "settled", "stream"), default="auto",
                   help="how the rows were sampled (default: detect; matters only for drift, see docs/calibration.md)")
    p.add_argument("--no-tension", action="store_true", help="ignore T1_N, T2_N columns even if present")
    p.add_argument("--sensors", metavar="FILE", default=None,
                   help="sensor, plant or rig file whose camera table gives the camera noise (the noise floor): [camera] "
                        "of a sensor or plant file; a rig's [sensors.camera], else its simulated plant's")
    add_quiet(p)
