"""The command-line interface of ``tdscr simulate``: its help text and arguments (the job:
:mod:`tdscr_ctrl.commands.simulate`)."""

from __future__ import annotations

from .._options import SUPPRESS, add_logs, add_model, add_out, add_plant, add_quiet, add_rate_hz, add_seed, number

DESCRIPTION = (
    "Drive a simulated plant (models/plants/*.toml) through a quasi-static excitation of N poses "
    "through the safety layer and write the measured data (encoders + camera, CONVENTIONS format). "
    "The run is recorded to logs/<UTC>_simulate_<plant>.rrd."
)


def add_arguments(p) -> None:
    add_plant(p, positional_alias=True)
    p.add_argument("--excite", metavar="N", type=number("poses", whole=True), required=True, help="number of excitation poses [poses]")
    add_out(p, "DATA.csv", "measured-data CSV to write", required=True)
    add_seed(p)
    add_rate_hz(p, default=200.0)
    p.add_argument("--sample", choices=("settled", "frames"), default="settled",
                   help="one row per settled pose (default) or one row per camera frame")
    p.add_argument("--speed-mm-s", type=number("speed_mm_s"), default=None, metavar="MM_S",
                   help="tendon setpoint speed between poses [mm/s] (default: 2)")
    add_model(p, default=None, help_="description whose limits the safety layer enforces "
                                     "(default: the plant's nominal one)")
    p.add_argument("--description", dest="model", help=SUPPRESS)
    p.add_argument("--no-tension", action="store_true", help="leave out the T1_N, T2_N columns")
    add_logs(p)
    add_quiet(p)
