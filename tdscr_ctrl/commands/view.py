"""``tdscr view RUN.rrd``: open a recording in the rerun viewer (analytics off), or say how."""

from __future__ import annotations

from ..recording.viewer import check_recording, has_display, how_to_view, open_viewer

DESCRIPTION = (
    "Open a recorded run in the rerun viewer (the rerun-sdk's own executable, started detached with "
    "rerun's analytics off). A viewer that exits with a failure within its first seconds is an error "
    "with its message (exit status 2). Without a display ($DISPLAY / $WAYLAND_DISPLAY unset) it opens nothing, "
    "prints how to view the file elsewhere and exits with status 2."
)


def add_arguments(p) -> None:
    p.add_argument("run", metavar="RUN.rrd", help="the recording (logs/<UTC time>_<task>.rrd)")


def run(args) -> int:
    path = check_recording(args.run)
    if not has_display():
        print(how_to_view(path))
        return 2
    proc = open_viewer(path)
    print(f"opened {path} in the rerun viewer (pid {proc.pid})")
    return 0
