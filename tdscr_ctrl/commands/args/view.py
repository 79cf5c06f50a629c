"""The command-line interface of ``tdscr view``: its help text and arguments (the job:
:mod:`tdscr_ctrl.commands.view`)."""

from __future__ import annotations


DESCRIPTION = (
    "Open a recorded run in the rerun viewer (the rerun-sdk's own executable, started detached with "
    "rerun's analytics off). A viewer that exits with a failure within its first seconds is an error "
    "with its message (exit status 2). Without a display ($DISPLAY / $WAYLAND_DISPLAY unset) it opens nothing, "
    "prints how to view the file elsewhere and exits with status 2."
)


def add_arguments(p) -> None:
    p.add_argument("run", metavar="RUN.rrd", help="the recording (logs/<UTC time>_<task>.rrd)")
