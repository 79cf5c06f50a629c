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
from ._options import add_model, add_out_dir, add_quiet, add_variant
from ._progress import Progress

DESCRIPTION = (
    "Calibrate a description on measured data: fit its identifiable parameters (friction; stiffness "
    "with tension readings), hold out blocks of time, test every effect of the library (backlash, "
    "compliance, coupling, camera misalignment, tip load, drift) against the held-out residuals, add "
    "what the evidence supports, report left-over structure as 'unexplained', and write the calibrated "
    "description (DIR/model.toml) with a before/after report (DIR/report.json, DIR/report.md, plots)."
)


def add_arguments(p) -> None:
    p.add_argument("data", metavar="DATA", help="measured data: DATA.csv (CONVENTIONS format) or RUN.rrd")
    add_model(p, default=None, help_="the description to calibrate")
    add_out_dir(p, "output folder for model.toml, report.json, report.md and figures", required=True, old_out=True)
    add_variant(p)
    p.add_argument("--rows", choices=("auto", "settled", "stream"), default="auto",
                   help="how the rows were sampled (default: detect; matters only for drift, see docs/calibration.md)")
    p.add_argument("--no-tension", action="store_true", help="ignore T1_N, T2_N columns even if present")
    p.add_argument("--sensors", metavar="FILE", default=None,
                   help="sensor, plant or rig file whose camera table gives the camera noise (the noise floor): [camera] "
                        "of a sensor or plant file; a rig's [sensors.camera], else its simulated plant's")
    add_quiet(p)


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
