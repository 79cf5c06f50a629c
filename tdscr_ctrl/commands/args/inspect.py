"""The command-line interface of ``tdscr inspect``: its help text and arguments (the job:
:mod:`tdscr_ctrl.commands.inspect`)."""

from __future__ import annotations

from .._options import add_json, add_out, add_plot, add_strict

DESCRIPTION = (
    "Read a recorded run back through rerun's own API and print the task report its command wrote "
    "into it (the task's scores per phase, each target met or not, the verdict), then its summary "
    "over all steps and per phase: tracking error "
    "(MAE, max, p95 of the tip and heading errors), time inside the corridor, estimation error "
    "against the simulated truth, solver timings and statuses, camera samples, dropouts and "
    "rejected outliers, safety clips and refusals. --out writes the run's encoder and camera "
    "data as measured data (shared CONVENTIONS format), ready for `tdscr calibrate`."
)


def add_arguments(p) -> None:
    p.add_argument("run", metavar="RUN.rrd", help="the recording (logs/<UTC time>_<task>.rrd)")
    add_out(p, "OUT.csv", "write the run's measured data (CONVENTIONS format) to OUT.csv", aliases=("--csv",))
    add_plot(p, "tip pose, errors and solver time over the run")
    add_json(p, "the task report, the verdict and the summary")
    add_strict(p)
