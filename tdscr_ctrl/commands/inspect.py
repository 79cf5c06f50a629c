"""``tdscr inspect RUN.rrd``: the run's summary; ``--csv`` exports its measured data."""

from __future__ import annotations

import json
import sys

from ..recording.inspect import export_csv, summarize
from ..recording.plot import plot_run
from ..recording.read import measured_data, read_run
from ._options import add_json, add_out, add_plot, add_strict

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


def run(args) -> int:
    rec = read_run(args.run)
    summary = summarize(rec)
    say = (lambda m: print(m, file=sys.stderr)) if args.json else print  # noqa: E731  (stdout: the JSON alone)
    if args.json:
        print(json.dumps(summary.to_dict(), indent=1))
    else:
        print(summary.format())
    if args.out:
        data = measured_data(rec)
        out = export_csv(rec, args.out)
        say(f"wrote {len(data)} camera samples as measured data to {out}" + "".join(f"\n  ({n})" for n in data.notes))
    if args.plot:

        say(f"wrote {plot_run(rec, args.plot)}")
    if args.out or args.plot:
        say(summary.verdict_line())
    return 1 if args.strict and summary.report is not None and not summary.report.verdict.ok else 0
