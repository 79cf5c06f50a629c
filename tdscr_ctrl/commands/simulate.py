"""``tdscr simulate PLANT --excite N --out DATA.csv``: measured data from a simulated plant.

Drives the plant through the safety layer with a quasi-static excitation of N poses
(both tendons, both directions, reversals, the full admissible range), writes the
encoder and camera data in the CONVENTIONS format, records the run (rerun), and prints
what happened: rows, camera dropouts/outliers, safety-layer activity, times.
"""

from __future__ import annotations

import sys
from pathlib import Path

DESCRIPTION = (
    "Drive a simulated plant (models/plants/*.toml) through a quasi-static excitation of N poses "
    "through the safety layer and write the measured data (encoders + camera, CONVENTIONS format). "
    "The run is recorded to logs/<UTC>_simulate_<plant>.rrd."
)


def add_arguments(p) -> None:
    p.add_argument("plant", metavar="PLANT", help="plant file, e.g. models/plants/default.toml")
    p.add_argument("--excite", metavar="N", type=int, required=True, help="number of excitation poses")
    p.add_argument("--out", metavar="DATA.csv", required=True, help="measured-data CSV to write")
    p.add_argument("--seed", metavar="S", type=int, default=None, help="seed of the sensor noise (default: the file's)")
    p.add_argument("--rate-hz", type=float, default=200.0, help="control (setpoint and encoder) rate, default 200 Hz")
    p.add_argument("--sample", choices=("settled", "frames"), default="settled",
                   help="one row per settled pose (default) or one row per camera frame")
    p.add_argument("--speed-mm-s", type=float, default=None, help="tendon setpoint speed between poses (default 2)")
    p.add_argument("--description", metavar="DESC.toml", default=None,
                   help="description whose limits the safety layer enforces (default: the plant's nominal one)")
    p.add_argument("--no-tension", action="store_true", help="leave out the T1_N, T2_N columns")
    p.add_argument("--logs-dir", default="logs", help="where the run's recording goes (default logs/)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    from dataclasses import replace

    from ..data import write_measured
    from ..description import load_description
    from ..errors import InputError
    from ..plant import ExcitationSettings, load_plant, run_excitation
    from ..plant.unmodelled import key_of

    if args.excite < 1:
        raise InputError(f"--excite must be at least 1 pose, got {args.excite}")
    out = Path(args.out)
    if not out.parent.exists():
        raise InputError(f"--out: the directory {out.parent} does not exist")
    plant = load_plant(args.plant, seed=args.seed, control_rate_hz=args.rate_hz)
    desc = load_description(args.description) if args.description else plant.nominal
    settings = ExcitationSettings(sample=args.sample, with_tension=not args.no_tension)
    if args.speed_mm_s is not None:
        settings = replace(settings, speed_mm_s=args.speed_mm_s)

    recorder_cls = _recorder_class()
    print(f"simulate: plant {plant.name} ({args.plant}), truth effects: "
          f"{', '.join(e.key() for e in plant.truth.effects) or 'none'}"
          + "".join(f", unmodelled {key_of(u)}" for u in plant.config.unmodelled) + f"; safety limits of {desc.name}")
    if recorder_cls is None:
        print("simulate: recording NOT written: tdscr_ctrl.recording.sink is not available in this installation",
              file=sys.stderr)
        result = run_excitation(plant, args.excite, settings=settings, description=desc, progress=not args.quiet)
        rec_path = None
    else:
        with recorder_cls(f"simulate_{plant.name}", logs_dir=args.logs_dir) as rec:
            rec.log_static(desc, plant=_plant_facts(plant, args), task={
                "kind": "excitation", "poses": args.excite, "sample": args.sample,
                "speed_mm_s": settings.speed_mm_s, "rate_hz": args.rate_hz, "out": str(out),
            })
            result = run_excitation(
                plant, args.excite, settings=settings, description=desc, progress=not args.quiet, recorder=rec
            )
            rec_path = rec.path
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
    if rec_path is not None:
        print(f"  recording: {rec_path}")
    return 0


def _plant_facts(plant, args) -> dict:
    from dataclasses import asdict

    from ..description import description_to_toml
    from ..sensor_spec import sensor_spec_to_tables

    return {
        "name": plant.name, "file": str(args.plant), "seed": plant.seed, "variant": plant.config.variant,
        "control_rate_hz": plant.control_rate_hz, "truth_toml": description_to_toml(plant.truth),
        "servo": asdict(plant.config.servo),
        **sensor_spec_to_tables(plant.sensors),
    }


def _recorder_class():
    try:
        from ..recording.sink import RunRecorder
    except ImportError:
        return None
    return RunRecorder
