"""Exit codes of ``tdscr follow --rig`` when a device fault ended the run (one per kind)."""

from __future__ import annotations

#: fault kind -> process exit code (2 is the CLI's for a bad input, 130 Ctrl-C)
EXIT_CODES = {
    "connection": 20,  # the connection to the device was lost and did not come back
    "device_error": 21,  # the device reported an error and did not clear it
    "heartbeat": 22,  # the device's heartbeat went stale (it stopped answering)
    "clock": 23,  # device and host clocks disagree
}
OTHER_FAULT_EXIT_CODE = 29


def exit_code(kind: str) -> int:
    """The exit code that names fault ``kind``."""
    return EXIT_CODES.get(kind, OTHER_FAULT_EXIT_CODE)
