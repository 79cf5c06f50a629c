"""``tdscr calibrate DATA.csv|RUN.rrd --model MODEL.toml --out-dir DIR``: fit, diagnose, extend, report.

Writes DIR/model.toml (the calibrated description, with a provenance header naming the
data), DIR/report.json (schema in docs/calibration.md), DIR/report.md and its PNG figures.
Progress goes to stderr, the summary to stdout.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..calibration import CalibrationSettings, calibrate, read_data, write_model, write_report
from ..description import load_description
from ..outputs import staged_dir
from ..rig.config import load_sensors
from . import _options
from ._progress import Progress


def run(args) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    args.model = _options.model_path(args)
    desc = load_description(args.model)
    data = read_data(args.data, desc)
    out = Path(_options.out_dir(args))

    say = Progress("calibrate", args.quiet)  # progress on stderr, a heartbeat while a fit runs

    sensors = None
    if args.sensors:
        sensors = load_sensors(args.sensors)
    settings = CalibrationSettings(variant=args.variant, use_tension=not args.no_tension,
                                   sampling=None if args.rows == "auto" else args.rows,
                                   sensors=sensors, sensors_source=str(args.sensors or ""))
    with say.working("calibration (fits, held-out blocks, effect search)"):
        res = calibrate(data, desc, settings, progress=say)
    say("writing model.toml, report.json, report.md and figures ...")
    with staged_dir(out) as tmp:  # nothing appears in DIR unless every file was written
        write_model(res, tmp / "model.toml", args.data, args.model)
        write_report(res, tmp, args.data, args.model, final_dir=out)
    model_path = out / "model.toml"
    b, a = res.before, res.after
    print(f"calibrated {desc.name} on {args.data}: {res.data_info['rows_used']} rows used,"
          f" {res.data_info['rows_skipped_nan']} skipped (NaN), rows read as {res.data_info['sampling']}")
    found = [e for e in res.effects if e.name != "unexplained"]
    if found:
        for e in found:
            where = f" segment {e.segment}" if e.segment is not None else ""
            ps = ", ".join(f"{k}={v:.4g}±{e.uncertainty.get(k, float('nan')):.2g}" for k, v in e.params.items())
            print(f"  effect {e.name}{where}: {ps}")
    else:
        print("  no effect of the library is supported by the data")
    for e in res.effects:
        if e.name == "unexplained":
            kept = e.extra.get("residual_map", {}).get("kept")
            print(f"  unexplained structure: {e.extra.get('kind')} in {', '.join(e.extra.get('inputs', []))}"
                  f" (held-out RMS {e.params['pos_rms_mm']:.3g} mm / {e.params['ang_rms_deg']:.3g} deg)"
                  + ("; modelled by the data-driven residual_map" if kept else ""))
    for k, v in res.nominal["params"].items():
        note = " (filed, not identified)" if k in res.nominal["fixed"] else f" ± {res.nominal['uncertainty'].get(k, 0):.2g}"
        print(f"  {k} = {v:.5g}{note}")
    print(f"  held-out position MAE {b.pos_mae_mm:.4f} -> {a.pos_mae_mm:.4f} mm, max {b.pos_max_mm:.4f} -> {a.pos_max_mm:.4f} mm")
    print(f"  held-out heading MAE {b.ang_mae_deg:.4f} -> {a.ang_mae_deg:.4f} deg, max {b.ang_max_deg:.4f} -> {a.ang_max_deg:.4f} deg")
    if res.residual_vs_noise.get("text"):
        print(f"  {res.residual_vs_noise['text']}")
    print(f"  wrote {model_path}, {out / 'report.json'}, {out / 'report.md'} ({res.seconds:.1f} s)")
    return 0
