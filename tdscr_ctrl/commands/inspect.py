"""``tdscr inspect RUN.rrd``: the run's summary; ``--csv`` exports its measured data."""

from __future__ import annotations

DESCRIPTION = (
    "Read a recorded run back through rerun's own API and print its summary: tracking error "
    "(MAE, max, p95 of the tip and heading errors), time inside the corridor, estimation error "
    "against the simulated truth, solver timings and statuses, camera samples, dropouts and "
    "rejected outliers, safety clips and refusals. --out writes the run's encoder and camera "
    "data as measured data (shared CONVENTIONS format), ready for `tdscr calibrate`."
)


def add_arguments(p) -> None:
    from ._options import add_json, add_out, add_plot

    p.add_argument("run", metavar="RUN.rrd", help="the recording (logs/<UTC time>_<task>.rrd)")
    add_out(p, "OUT.csv", "write the run's measured data (CONVENTIONS format) to OUT.csv", aliases=("--csv",))
    add_plot(p, "tip pose, errors and solver time over the run")
    add_json(p, "the task report, the verdict and the summary")


def run(args) -> int:
    from ..recording.inspect import export_csv, summarize
    from ..recording.read import measured_data, read_run

    rec = read_run(args.run)
    print(summarize(rec).format())
    if args.out:
        data = measured_data(rec)
        out = export_csv(rec, args.out)
        print(f"wrote {len(data)} camera samples as measured data to {out}"
              + "".join(f"\n  ({n})" for n in data.notes))
    if args.plot:
        from ..recording.plot import plot_run

        print(f"wrote {plot_run(rec, args.plot)}")
    return 0
