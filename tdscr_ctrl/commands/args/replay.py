"""The command-line interface of ``tdscr replay``: its help text and arguments (the job:
:mod:`tdscr_ctrl.commands.replay`)."""

from __future__ import annotations


DESCRIPTION = (
    "Feed a recording's raw sensor streams (encoder readings and camera samples, per step, in the "
    "order the loop used them) back through the estimator, rebuilt from the recorded description "
    "and filter settings, and write a new recording with the new estimates. With unchanged settings "
    "the estimates come out bit for bit as recorded (exit status 1 if they do not); --set changes "
    "filter settings by name, e.g. --set gate_probability=0.999 --set 'camera_sigma=[0.2, 0.2, 1.0]'."
)


def add_arguments(p) -> None:
    p.add_argument("run", metavar="RUN.rrd", help="the recording to replay")
    p.add_argument("--out", metavar="NEW.rrd", help="the new recording (default: <UTC time>_<task>_replay.rrd "
                   "beside RUN.rrd); it must not exist")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                   help="override one filter setting (TOML value); repeatable")
    p.add_argument("--no-write", action="store_true", help="only compare, write no recording")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
