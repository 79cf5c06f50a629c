"""Progress of long jobs: a heartbeat on stderr while work of unknown length runs, none with --quiet."""

from __future__ import annotations

import io
import time

from tdscr_ctrl.commands._progress import Progress


def test_heartbeat_says_what_runs_at_least_every_few_seconds():
    out = io.StringIO()
    say = Progress("job", every_s=0.2, stream=out)
    say("starting")
    with say.working("the fit", eta_s=10.0):
        time.sleep(1.0)
    lines = out.getvalue().splitlines()
    beats = [ln for ln in lines if "still working: the fit" in ln]
    assert lines[0].startswith("[job ") and lines[0].endswith("] starting")
    assert 2 <= len(beats) <= 6 and all("s left" in b for b in beats)
    n = len(out.getvalue())
    time.sleep(0.5)
    assert len(out.getvalue()) == n  # the heartbeat ends with the block


def test_quiet_says_nothing():
    out = io.StringIO()
    say = Progress("job", quiet=True, every_s=0.1, stream=out)
    say("starting")
    with say.working("the fit"):
        time.sleep(0.4)
    bar = say.bar(10, "poses", "pose")
    bar.update(10)
    bar.close()
    assert out.getvalue() == ""
