"""``tdscr simulate --plant PLANT --excite N --out DATA.csv``: measured data from a simulated plant.

Drives the plant through the safety layer with a quasi-static excitation of N poses
(both tendons, both directions, reversals, the full admissible range), writes the
encoder and camera data in the CONVENTIONS format, records the run (rerun), and prints
what happened: rows, camera dropouts/outliers, safety-layer activity, times.
"""

from __future__ import annotations

import sys
from dataclasses import asdict, replace
from pathlib import Path

from ..data import write_measured
from ..description import description_to_toml, load_description
from ..errors import InputError
from ..plant import ExcitationSettings, load_plant, run_excitation
from ..plant.unmodelled import key_of
from ..recording.sink import RunRecorder
from ..sensor_spec import sensor_spec_to_tables
from ._options import (SUPPRESS, add_logs, add_model, add_out, add_plant, add_quiet, add_rate_hz, add_seed, number,
                       plant_path)

DESCRIPTION = (
    "Drive a simulated plant (models/plants/*.toml) through a quasi-static excitation of N poses "
    "through the safety layer and write the measured data (encoders + camera, CONVENTIONS format). "
    "The run is recorded to logs/<UTC>_simulate_<plant>.rrd."
)


def add_arguments(p) -> None:
    add_plant(p, positional_alias=True)
    p.add_argument("--excite", metavar="N", type=number("poses", whole=True), required=True, help="number of excitation poses [poses]")
    add_out(p, "DATA.csv", "measured-data CSV to write", required=True)
    add_seed(p)
    add_rate_hz(p, default=200.0)
    p.add_argument("--sample", choices=("settled", "frames"), default="settled",
                   help="one row per settled pose (default) or one row per camera frame")
    p.add_argument("--speed-mm-s", type=number("speed_mm_s"), default=None, metavar="MM_S",
                   help="tendon setpoint speed between poses [mm/s] (default: 2)")
    add_model(p, default=None, help_="description whose limits the safety layer enforces "
                                     "(default: the plant's nominal one)")
    p.add_argument("--description", dest="model", help=SUPPRESS)
    p.add_argument("--no-tension", action="store_true", help="leave out the T1_N, T2_N columns")
    add_logs(p)
    add_quiet(p)


def run(args) -> int:
    if args.excite < 1:
        raise InputError(f"--excite must be at least 1 pose, got {args.excite}")
    out = Path(args.out)
    if not out.parent.exists():
        raise InputError(f"--out: the directory {out.parent} does not exist")

    args.plant = plant_path(args)
    plant = load_plant(args.plant, seed=args.seed, control_rate_hz=args.rate_hz)
    desc = load_description(args.model) if args.model else plant.nominal
    settings = ExcitationSettings(sample=args.sample, with_tension=not args.no_tension)
    if args.speed_mm_s is not None:
        settings = replace(settings, speed_mm_s=args.speed_mm_s)

    print(f"simulate: plant {plant.name} ({args.plant}), truth effects: "
          f"{', '.join(e.key() for e in plant.truth.effects) or 'none'}"
          + "".join(f", unmodelled {key_of(u)}" for u in plant.config.unmodelled) + f"; safety limits of {desc.name}")
    with RunRecorder(f"simulate_{plant.name}", logs_dir=args.logs) as rec:
        rec.log_static(desc, plant=_plant_facts(plant, args), task={
            "kind": "excitation", "poses": args.excite, "sample": args.sample,
            "speed_mm_s": settings.speed_mm_s, "rate_hz": args.rate_hz, "out": str(out),
        })
        result = run_excitation(
            plant, args.excite, settings=settings, description=desc, progress=not args.quiet, recorder=rec
        )
    write_measured(out, result.data)
    d = result.data
    valid = int(sum(1 for v in d.x_mm if v == v))
    print(f"simulate: wrote {out}: {len(d)} rows ({valid} with a camera pose, {len(d) - valid} dropouts), "
          f"seed {result.seed}")
    print(f"  camera: {result.frames} frames, {result.dropouts} dropouts, {result.outliers} outliers")
    print(f"  run: {result.steps} control steps at {args.rate_hz:g} Hz = {result.duration_s:.2f} s simulated "
          f"in {result.wall_s:.2f} s wall")
    if result.settle_timeouts:
        print(f"  {result.settle_timeouts} poses did not settle within {settings.max_settle_s} s")
    for line in result.safety.lines():
        print("  " + line)
    print(f"  recording: {rec.path}")
    return 0


def _plant_facts(plant, args) -> dict:
    return {
        "name": plant.name, "file": str(args.plant), "seed": plant.seed, "variant": plant.config.variant,
        "control_rate_hz": plant.control_rate_hz, "truth_toml": description_to_toml(plant.truth),
        "servo": asdict(plant.config.servo),
        **sensor_spec_to_tables(plant.sensors),
    }
