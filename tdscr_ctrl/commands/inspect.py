"""``tdscr inspect RUN.rrd``: the run's summary; ``--csv`` exports its measured data."""

from __future__ import annotations

import json
import sys

from ..recording.inspect import export_csv, summarize
from ..recording.plot import plot_run
from ..recording.read import measured_data, read_run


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
