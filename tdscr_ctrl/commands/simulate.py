"""``tdscr simulate --plant PLANT --excite N --out DATA.csv``: measured data from a simulated plant.

Drives the plant through the safety layer with a quasi-static excitation of N poses
(both tendons, both directions, reversals, the full admissible range), writes the
encoder and camera data in the CONVENTIONS format, records the run (rerun), and prints
what happened: rows, camera dropouts/outliers, safety-layer activity, times.
"""

from __future__ import annotations

from dataclasses import asdict, replace
from pathlib import Path

from ..data import write_measured
from ..description import description_to_toml, load_description
from ..errors import InputError
from ..plant import ExcitationSettings, load_plant, run_excitation
from ..plant.unmodelled import key_of
from ..recording.sink import RunRecorder
from ..sensor_spec import sensor_spec_to_tables
from ._options import plant_path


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
