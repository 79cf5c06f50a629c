"""The closed loop's accuracy over camera seeds: the paper path on every plant, per controller description.

``python -m tdscr_ctrl.bench.loop_seeds --seeds 1-20 --out docs/results/loop_seeds.md``
(``make loop-seeds``) follows ``planners/paper_path.toml`` in closed loop on each plant
(default: every ``models/plants/*.toml`` at the top level, plus the undeclared effects of
``models/plants/unmodelled/transmission_error.toml`` and
``sheath_hysteresis_coupling.toml``) with each controller description (default: the
nominal ``models/paper_prototype.toml`` and, when it exists, the calibrated
``logs/calibration/model.toml`` of ``make demo-calibrated``), for every seed (the plant's
noise seed: camera noise, dropouts, outliers), and writes per plant and description the
distribution over the seeds of the follow phase's peak distance to the centre line and of
the % of samples inside the corridor (median and worst), scored on the plant's truth.

The trajectory is planned once per description and reused for every plant and seed (a
planned trajectory file per description is kept under ``--plans`` and reused when its
description and task have not changed). Progress goes to stderr; the table to stdout and
``--out``; ``--json`` writes every run's figures.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..description import load_description
from ..errors import InputError
from ..loop import FollowConfig, follow, mpc_settings_for
from ..model import build_model
from ..recording.replay import parse_override
from ..scoring import task_scorer
from ..tasks import load_task
from ..trajopt import plan_task, read_trajectory
from ..trajopt.trajectory import write_trajectory

ROOT = Path(__file__).resolve().parents[2]
TASK = ROOT / "planners" / "paper_path.toml"
UNDECLARED = ("unmodelled/transmission_error.toml", "unmodelled/sheath_hysteresis_coupling.toml")


@dataclass(frozen=True)
class SeedRun:
    """One closed-loop run: its plant, description, seed and the follow phase's scores (truth)."""

    plant: str
    description: str
    seed: int
    inside_pct: float
    peak_mm: float  # the largest distance to the centre line
    mae_mm: float
    holds: int  # control steps the MPC held
    alarms: int
    cpu_s: float
    alarm_texts: tuple[str, ...] = ()


def parse_seeds(text: str) -> list[int]:
    """``"1-20"``, ``"1,4,9"``, ``"3"`` -> seeds (whole numbers >= 0)."""
    out: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                a, b = (int(v) for v in part.split("-", 1))
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise InputError(f"--seeds must look like 1-20 or 1,4,9, got {text!r}") from None
    if not out or min(out) < 0:
        raise InputError(f"--seeds must name whole numbers >= 0, got {text!r}")
    return out


def default_plants() -> list[Path]:
    top = sorted((ROOT / "models" / "plants").glob("*.toml"))
    return top + [ROOT / "models" / "plants" / u for u in UNDECLARED]


def default_models() -> list[Path]:
    out = [ROOT / "models" / "paper_prototype.toml"]
    cal = ROOT / "logs" / "calibration" / "model.toml"
    return out + ([cal] if cal.exists() else [])


def planned(model, desc_path: Path, task, plans_dir: Path, say):
    """The paper path planned for ``model``: read from ``plans_dir`` when planned before for the
    same description and task files (their contents' hash is in the name), else planned and written."""
    key = hashlib.sha256(desc_path.read_bytes() + TASK.read_bytes()).hexdigest()[:12]
    path = plans_dir / f"{desc_path.stem}_{key}.csv"
    if path.exists():
        say(f"plan: reusing {path}")
        return read_trajectory(path)
    t0 = time.process_time()
    plan = plan_task(task, model)
    plans_dir.mkdir(parents=True, exist_ok=True)
    write_trajectory(plan.trajectory, path)
    say(f"plan: {plan.status} in {time.process_time() - t0:.1f} s CPU -> {path}")
    return plan.trajectory


def run_one(task, traj, model, plant_path: Path, seed: int, desc_name: str, rate_hz: float, mpc=None) -> SeedRun:
    scorer = task_scorer(task)
    cfg = FollowConfig(plant_path=str(plant_path), control_rate_hz=rate_hz, seed=seed, record=False, mpc=mpc)
    c0 = time.process_time()
    res = follow(task, traj, model, cfg, score=scorer.step)
    sc = scorer.score(res.run)
    holds = sum(res.run.holds.values())
    return SeedRun(plant_path.stem, desc_name, seed, float(sc.inside_pct), float(sc.centre_max_mm),
                   float(sc.centre_mae_mm), int(holds), len(res.run.alarms), time.process_time() - c0,
                   tuple(str(a) for _, a in res.run.alarms))


def _built(mpath: Path):
    """The controller model of the description file ``mpath`` (improved variant)."""
    return build_model(load_description(mpath), "improved")


def _run_job(job) -> SeedRun:
    """One run in a worker process (``--jobs``): the description built and its plan read there."""
    task_path, mpath, ppath, seed, name, rate_hz, mpc, plans = job
    task = load_task(task_path)
    model = _built(mpath)
    traj = planned(model, mpath, task, plans, lambda _m: None)
    return run_one(task, traj, model, ppath, seed, name, rate_hz, mpc)


def parse_overrides(items: list[str]) -> dict:
    """``["jump_share=0", "horizon=10"]`` -> MPCSettings overrides (TOML values, as ``tdscr replay --set``)."""
    return dict(parse_override(item) for item in items)


def table(runs: list[SeedRun], command: str) -> str:
    """The markdown table: per plant and description, the distribution over the seeds run."""
    lines = ["# The paper path over camera seeds", "",
             f"Produced by `{command}` ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}). The follow phase",
             "of planners/paper_path.toml, scored on the plant's true tip; per plant and controller",
             "description, over the seeds run: the peak distance to the centre line and the % of",
             "samples inside the 3 mm corridor (median and worst). Target (issue 13): 100 % inside,",
             "peak < 0.5 mm on every plant and seed.", "",
             "| plant | description | seeds | peak median (mm) | peak max (mm) | inside median (%) | inside min (%) | runs with holds |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    keys = sorted({(r.plant, r.description) for r in runs}, key=lambda k: (k[0], k[1]))
    for plant, desc in keys:
        rs = [r for r in runs if r.plant == plant and r.description == desc]
        pk = np.array([r.peak_mm for r in rs])
        ins = np.array([r.inside_pct for r in rs])
        seeds = _ranges(sorted(r.seed for r in rs))
        lines.append(f"| {plant} | {desc} | {seeds} | {np.median(pk):.3f} | {pk.max():.3f} | {np.median(ins):.2f} | "
                     f"{ins.min():.2f} | {sum(r.holds > 0 for r in rs)} |")
    allpk = np.array([r.peak_mm for r in runs])
    met = sum((r.peak_mm < 0.5) and (r.inside_pct >= 100.0) for r in runs)
    lines += ["", f"{met} of {len(runs)} runs meet both targets; the worst peak {allpk.max():.3f} mm "
                  f"({max(runs, key=lambda r: r.peak_mm).plant}, seed {max(runs, key=lambda r: r.peak_mm).seed})."]
    return "\n".join(lines) + "\n"


def _ranges(seeds: list[int]) -> str:
    out, start, prev = [], None, None
    for s in seeds + [None]:
        if start is None:
            start = prev = s
        elif s is not None and s == prev + 1:
            prev = s
        else:
            out.append(f"{start}" if start == prev else f"{start}-{prev}")
            start = prev = s
    return ",".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m tdscr_ctrl.bench.loop_seeds",
        description="Follow the paper path in closed loop on each plant, with each controller description, "
                    "for each camera seed; print and write the distribution of the peak distance to the centre "
                    "line and of the % inside the corridor (median, worst) per plant and description.")
    ap.add_argument("--seeds", default="1-20", help="plant seeds to run, e.g. 1-20 or 1,4,9 (default 1-20)")
    ap.add_argument("--plants", nargs="+", metavar="PLANT.toml",
                    help="plant files (default: models/plants/*.toml and two with undeclared effects: "
                         + ", ".join(UNDECLARED) + ")")
    ap.add_argument("--models", nargs="+", metavar="DESC.toml",
                    help="controller descriptions (default: models/paper_prototype.toml and "
                         "logs/calibration/model.toml when make demo-calibrated has written it)")
    ap.add_argument("--rate-hz", type=float, default=250.0, help="control rate [Hz] (default 250, as tdscr follow)")
    ap.add_argument("--plans", default=str(ROOT / "logs" / "loop_seeds"), metavar="DIR",
                    help="where planned trajectories are kept and reused (default logs/loop_seeds)")
    ap.add_argument("--out", metavar="FILE.md", help="also write the table to FILE.md (e.g. docs/results/loop_seeds.md)")
    ap.add_argument("--json", metavar="FILE.json", help="write every run's figures to FILE.json")
    ap.add_argument("--mpc", nargs="+", default=[], metavar="KEY=VALUE",
                    help="MPC settings over the task's (tdscr_ctrl.mpc.MPCSettings fields), e.g. jump_share=0")
    ap.add_argument("--label", help="name of the controller in the table (default: nominal / calibrated / "
                                    "the description's file name, with the --mpc settings)")
    ap.add_argument("--jobs", type=int, default=1, help="runs in parallel processes (default 1)")
    args = ap.parse_args(argv)

    try:
        seeds = parse_seeds(args.seeds)
        plants = [Path(p) for p in args.plants] if args.plants else default_plants()
        models = [Path(m) for m in args.models] if args.models else default_models()
        for f in plants + models:
            if not f.is_file():
                raise InputError(f"no such file: {f}")
        if not args.rate_hz > 0:
            raise InputError(f"--rate-hz must be > 0, got {args.rate_hz}")
        if args.jobs < 1:
            raise InputError(f"--jobs must be >= 1, got {args.jobs}")
        overrides = parse_overrides(args.mpc)

        try:
            mpc = mpc_settings_for(load_task(TASK), **overrides) if overrides else None
        except TypeError as exc:
            raise InputError(f"--mpc: {exc}") from None
    except InputError as exc:
        print(f"loop_seeds: {exc}", file=sys.stderr)
        return 2

    def say(msg: str) -> None:
        print(f"[loop-seeds] {msg}", file=sys.stderr, flush=True)

    task = load_task(TASK)
    command = ("python -m tdscr_ctrl.bench.loop_seeds " + " ".join(argv if argv is not None else sys.argv[1:])).strip()
    runs: list[SeedRun] = []
    n_total, k = len(models) * len(plants) * len(seeds), 0
    for mpath in models:
        model = _built(mpath)
        name = "nominal" if mpath.resolve() == (ROOT / "models" / "paper_prototype.toml").resolve() else mpath.stem
        name = "calibrated" if mpath.resolve() == (ROOT / "logs" / "calibration" / "model.toml").resolve() else name
        if args.label:
            name = args.label
        elif overrides:
            name += " (" + ", ".join(f"{k_}={v}" for k_, v in overrides.items()) + ")"
        traj = planned(model, mpath, task, Path(args.plans), say)
        jobs = [(ppath, seed) for ppath in plants for seed in seeds]
        pool = None
        if args.jobs > 1:
            pool = ProcessPoolExecutor(args.jobs)
            done = pool.map(_run_job, [(TASK, mpath, ppath, seed, name, args.rate_hz, mpc, Path(args.plans))
                                       for ppath, seed in jobs])
        else:
            done = (run_one(task, traj, model, ppath, seed, name, args.rate_hz, mpc) for ppath, seed in jobs)
        for (ppath, seed), r in zip(jobs, done):
            k += 1
            runs.append(r)
            say(f"{k}/{n_total} {name} on {ppath.stem} seed {seed}: peak {r.peak_mm:.3f} mm, "
                f"inside {r.inside_pct:.2f} %, holds {r.holds} ({r.cpu_s:.0f} s CPU)")
            if args.json:  # written as it goes: a long run cut short keeps what it measured
                Path(args.json).write_text(json.dumps([asdict(x) for x in runs], indent=1) + "\n")
            if args.out:
                Path(args.out).write_text(table(runs, command))
        if pool is not None:
            pool.shutdown()
    text = table(runs, command)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
