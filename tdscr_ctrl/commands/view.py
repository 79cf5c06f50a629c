"""``tdscr view RUN.rrd``: open a recording in the rerun viewer (analytics off), or say how."""

from __future__ import annotations

from ..recording.viewer import check_recording, has_display, how_to_view, open_viewer


def run(args) -> int:
    path = check_recording(args.run)
    if not has_display():
        print(how_to_view(path))
        return 2
    proc = open_viewer(path)
    print(f"opened {path} in the rerun viewer (pid {proc.pid})")
    return 0
