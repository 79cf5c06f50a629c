"""The command-line interface of ``tdscr poses``: its help text and arguments (the job:
:mod:`tdscr_ctrl.commands.poses`)."""

from __future__ import annotations

from .._options import add_json, add_logs, add_model, add_no_compile, add_plant, add_quiet, add_rate_hz, add_seed, add_strict, number

DESCRIPTION = (
    "The paper's pose control experiment (sec. V-B, Table I) on a simulated plant: for every pose of "
    "the grid, open loop with each model variant (pcc, simplified, improved: that model's IK solution "
    "sent to the plant from the straight catheter, no feedback), and closed loop (MPC + Kalman filter, "
    "improved model). The catheter is fixed axially (ins = 0), as in the paper, so a pose is a lateral "
    "offset x and a heading phi. Errors are those of the TRUE simulated tip, averaged over the last "
    "part of each dwell; printed next to the paper's measurements. Every run is recorded."
)


def add_arguments(p) -> None:
    p.add_argument("task", nargs="?", metavar="TASK", default="planners/pose_grid.toml",
                   help="pose set (default: %(default)s)")
    add_plant(p)
    add_model(p, help_="catheter description of the models")
    add_rate_hz(p)
    add_seed(p)
    p.add_argument("--settle", type=number("dwell_s"), default=2.0, metavar="S", help="dwell at each pose [s] (default: %(default)s)")
    p.add_argument("--average", type=number("dwell_s"), default=0.5, metavar="S",
                   help="the tip is averaged over the last this much of each dwell [s] (default: %(default)s)")
    add_logs(p)
    p.add_argument("--only", choices=("open", "closed"), help="run only the open- or the closed-loop part")
    add_no_compile(p)
    add_json(p, "each run's task report (per-pose errors, targets, verdict)")
    add_strict(p)
    add_quiet(p)
