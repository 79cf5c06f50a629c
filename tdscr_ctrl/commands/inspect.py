"""``tdscr inspect RUN.rrd``: the run's summary; ``--csv`` exports its measured data."""

from __future__ import annotations

DESCRIPTION = (
    "Read a recorded run back through rerun's own API and print its summary: tracking error "
    "(MAE, max, p95 of the tip and heading errors), time inside the corridor, estimation error "
    "against the simulated truth, solver timings and statuses, camera samples, dropouts and "
    "rejected outliers, safety clips and refusals. --csv writes the run's encoder and camera "
    "data as measured data (shared CONVENTIONS format), ready for `tdscr calibrate`."
)


def add_arguments(p) -> None:
    p.add_argument("run", metavar="RUN.rrd", help="the recording (logs/<UTC time>_<task>.rrd)")
    p.add_argument("--csv", metavar="OUT.csv", help="write the measured data (CONVENTIONS format) here")
    p.add_argument("--plot", metavar="OUT.png", help="also draw tip pose, errors and solver time over the run")


def run(args) -> int:
    from ..recording.inspect import export_csv, summarize
    from ..recording.read import measured_data, read_run

    rec = read_run(args.run)
    print(summarize(rec).format())
    if args.csv:
        data = measured_data(rec)
        out = export_csv(rec, args.csv)
        print(f"wrote {len(data)} camera samples as measured data to {out}"
              + "".join(f"\n  ({n})" for n in data.notes))
    if args.plot:
        from ..recording.plot import plot_run

        print(f"wrote {plot_run(rec, args.plot)}")
    return 0
