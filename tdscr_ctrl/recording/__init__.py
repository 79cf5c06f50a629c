"""Recorded runs: a rerun sink for the closed loop, reading back, inspection, replay, viewer.

Data flow::

    loop --StepRecord--> sink.RunRecorder --encode (Arrow record batches)--> logs/<UTC>_<task>.rrd
    .rrd --rerun.chunk.RrdReader--> read.read_run -> RunData --> inspect.summarize / export_csv
                                                           \\--> replay.replay_run (estimator) -> new .rrd
    .rrd --> viewer.open_viewer (the rerun viewer, analytics off)

``schema`` holds the entity paths and timelines (one source of truth for writer and
reader). Only ``sink`` (the recorder's lifecycle) and ``encode`` (its batch encoding and
writers) write with rerun; ``read`` reads through rerun's own API.

Rerun analytics: the project never writes them. rerun 0.41's Python SDK does not start
its analytics pipeline when it only writes and reads files (tests/test_recording.py
checks that no rerun analytics file appears in a fresh HOME); the ``rerun`` viewer
executable does, so ``viewer`` runs it with an analytics-disabled configuration.
``RERUN_ANALYTICS=false`` is set here before rerun is imported, as the project's rule
says, although rerun 0.41 itself reads no such variable; ``FORCE_RERUN_ANALYTICS`` (the
one variable rerun does read, to force analytics on) is removed.
"""

from __future__ import annotations

import os

os.environ["RERUN_ANALYTICS"] = "false"
os.environ.pop("FORCE_RERUN_ANALYTICS", None)
