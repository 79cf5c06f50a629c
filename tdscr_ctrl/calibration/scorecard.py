"""Scorecard of the calibration: mixed cases built from plant files, calibrated, scored.

``python -m tdscr_ctrl.calibration.scorecard [--seeds N] [--poses N] [--only CASE ...] [--out FILE]``
``python -m tdscr_ctrl.calibration.scorecard --from-json PART.json ... [--compare BEFORE.json ...] --out FILE``

Each case is a simulated plant (``plant/``: the catheter of ``models/paper_prototype.toml``
with its friction a little off, a noisy camera with dropouts and wild points) carrying
effects of the calibration library, effects only the plant knows (``plant/unmodelled.py``),
or both, at sizes drawn per seed from wide ranges (the pipeline is not told them, nor that
they exist). For every case and noise seed: settled poses of the excitation, ``calibrate``
with the plant's sensor description as the noise floor, and the score:

- **named**: the library effects found equal the plant's (a case may list an effect that is
  the library's projection of an unmodelled one, e.g. the camera scale of a lens distortion,
  as *tolerated*: reported, not counted wrong; a backlash standing for a smooth sheath
  hysteresis counts only when its shape test, ``hysteresis_shape.py``, does not call it a
  play, and a plant's own backlash must not be called smooth);
- **unexplained**: present exactly when the plant has an unmodelled effect, with the
  expected input (and kind);
- **x floor**: the held-out residual's robust 1-sigma per axis over the camera's described
  noise (``residual_vs_noise.pos_ratio``; 1.0 is pure noise);
- **map**: the held-out position MAE of the physics alone and with the residual map.

The table gives every seed's result and, per case, how many seeds were right and in how many
runs ``unexplained`` appeared: a distribution, never the best seed. ``--compare`` adds the
same cases and seeds as saved from another commit (their ``--runs-json``), before -> after.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..description import load_description
from ..paths import project_file
from ..plant import SimulatedPlant, simulate_excitation
from ..plant.config import parse_plant
from .pipeline import CalibrationSettings, calibrate

#: camera of every case: a good bench camera (1-sigma), a few dropouts and wild points
CAMERA = dict(rate_hz=30.0, latency_s=0.0, noise_xy_mm=0.05, noise_phi_deg=0.25, dropout_prob=0.02,
              outlier_prob=0.01, outlier_scale=30.0)
SERVO = dict(time_constant_s=0.02, q_rate_mm_s=10.0, rot_rate_deg_s=180.0, ins_rate_mm_s=40.0)
ENCODERS = dict(resolution_mm=0.001, resolution_deg=0.01)


@dataclass(frozen=True)
class Expected:
    """What a right calibration of a case reports."""

    library: frozenset  # (name, segment) of the library effects in the plant
    unexplained: tuple[str, ...] | None = None  # inputs the left-over structure lives in (None: none left)
    kind: str | None = None  # its kind (None: any)
    tolerated: frozenset = frozenset()  # library effects that are the projection of an unmodelled one
    note: str = ""
    stand_in: frozenset = frozenset()  # a backlash that may stand for a smooth hysteresis when its shape test
    #                                    does not call it a play (then no unexplained is needed)


@dataclass(frozen=True)
class Case:
    name: str
    build: Callable[[np.random.Generator], tuple[list, list, dict]]  # rng -> (effects, unmodelled, overrides)
    expected: Expected


def _u(rng, lo, hi):
    return float(rng.uniform(lo, hi))


def _sign(rng):
    return float(rng.choice((-1.0, 1.0)))


def _friction(rng) -> dict:
    """The plant's friction a little off the filed values (0.2, 0.352)."""
    return {"mu": [round(0.2 * _u(rng, 0.9, 1.2), 4), round(0.352 * _u(rng, 0.9, 1.1), 4)]}


def _backlash(rng, seg):
    return dict(name="backlash", segment=seg, width_mm=round(_u(rng, 0.05, 0.2), 4))


def _compliance(rng, seg):
    return dict(name="compliance", segment=seg, mm_per_N=round(_u(rng, 0.15, 0.6), 4))


def _coupling(rng):
    return dict(name="coupling", mm_per_N=round(_sign(rng) * _u(rng, 0.2, 0.6), 4))


def _camera(rng):
    return dict(name="camera_misalignment", rotation_deg=round(_sign(rng) * _u(rng, 1.0, 4.0), 3),
                scale=round(1.0 + _sign(rng) * _u(rng, 0.01, 0.03), 4), offset_x_mm=round(_u(rng, -1, 1), 3),
                offset_y_mm=round(_u(rng, -1, 1), 3))


def _drift(rng, seg):
    return dict(name="drift", segment=seg, rate_mm_per_s=round(_sign(rng) * _u(rng, 0.002, 0.006), 5))


def _tip_load(rng):
    return dict(name="tip_load", fx_N=round(_sign(rng) * _u(rng, 0.001, 0.0025), 5), fy_N=0.0)


def _transmission(rng, seg=1):
    return dict(name="transmission_error", segment=seg, amplitude_mm=round(_u(rng, 0.01, 0.025), 4),
                period_mm=round(_u(rng, 0.8, 1.5), 3), phase_deg=round(_u(rng, 0, 360), 1))


def _sheath(rng, seg=2):
    return dict(name="sheath_hysteresis", segment=seg, lag_mm=round(_u(rng, 0.02, 0.05), 4),
                length_mm=round(_u(rng, 0.1, 0.3), 3))


def _lens(rng):
    return dict(name="lens_distortion", k1=round(-_u(rng, 0.0015, 0.003), 5), radius_mm=40.0,
                center_x_mm=round(_u(rng, -5, 5), 2), center_y_mm=round(50 + _u(rng, -5, 5), 2))


def _only(*effects):
    return lambda rng: ([f(rng) for f in effects], [], _friction(rng))


def _with(unmodelled, *effects):
    return lambda rng: ([f(rng) for f in effects], [unmodelled(rng)], _friction(rng))


def _stiffness_off(rng):
    fr = _friction(rng)
    fr["EI_Nm2"] = [11.793e-6 * _u(rng, 0.8, 1.25), 5.347e-6 * _u(rng, 0.8, 1.25)]
    return [_tip_load(rng)], [], fr


CAM = ("camera_misalignment", None)
DAHL = frozenset({("backlash", 2)})
LENS_NOTE = "a radial distortion about an off-centre point is, to first order, a camera scale and offset"

CASES: tuple[Case, ...] = (
    Case("clean", _only(), Expected(frozenset())),
    Case("backlash_2", _only(lambda r: _backlash(r, 2)), Expected(frozenset({("backlash", 2)}))),
    Case("compliance_1", _only(lambda r: _compliance(r, 1)), Expected(frozenset({("compliance", 1)}))),
    Case("coupling", _only(_coupling), Expected(frozenset({("coupling", None)}))),
    Case("camera", _only(_camera), Expected(frozenset({CAM}))),
    Case("drift_1", _only(lambda r: _drift(r, 1)), Expected(frozenset({("drift", 1)}))),
    Case("tip_load, EI off", _stiffness_off, Expected(frozenset({("tip_load", None)}))),
    Case("backlash_1 + compliance_2", _only(lambda r: _backlash(r, 1), lambda r: _compliance(r, 2)),
         Expected(frozenset({("backlash", 1), ("compliance", 2)}))),
    Case("transmission error 1", _with(_transmission), Expected(frozenset(), ("q1_mm",), "periodic")),
    Case("transmission error 1 + backlash_1 + compliance_2",
         _with(_transmission, lambda r: _backlash(r, 1), lambda r: _compliance(r, 2)),
         Expected(frozenset({("backlash", 1), ("compliance", 2)}), ("q1_mm",), "periodic")),
    Case("sheath hysteresis 2", _with(_sheath), Expected(frozenset(), ("q2_mm",), "hysteretic", stand_in=DAHL)),
    Case("sheath hysteresis 2 + coupling", _with(_sheath, _coupling),
         Expected(frozenset({("coupling", None)}), ("q2_mm",), "hysteretic", stand_in=DAHL)),
    Case("lens distortion", _with(_lens),
         Expected(frozenset(), ("x_mm", "y_mm"), None, frozenset({CAM}), LENS_NOTE)),
    Case("lens distortion + camera", _with(_lens, _camera),
         Expected(frozenset({CAM}), ("x_mm", "y_mm"), None, note=LENS_NOTE)),
)


@dataclass(frozen=True)
class Run:
    """One case at one seed, calibrated and scored."""

    case: str
    seed: int
    truth: dict  # what the plant has (effects, unmodelled), as drawn
    found: tuple  # (name, segment) of the library effects found
    unexplained: dict | None  # {inputs, kind, size_mm, period?} or None
    named_right: bool
    unexplained_right: bool
    pos_ratio: float  # held-out robust 1-sigma over the floor
    floor_mm: float
    mae_before_mm: float  # as given
    mae_physics_mm: float  # calibrated physics only
    mae_after_mm: float  # calibrated (with the map when kept)
    map_kept: bool
    map_on: str
    shapes: dict = field(default_factory=dict)  # backlash key -> play | smooth | undecided (hysteresis_shape.py)
    notes: tuple = field(default_factory=tuple)
    seconds: float = 0.0
    poses: int = 0  #: settled poses simulated (0: not recorded)

    @property
    def right(self) -> bool:
        return self.named_right and self.unexplained_right


def plant_config(case: Case, seed: int):
    """The case's plant at ``seed`` (its sizes drawn from the seed), and what was drawn."""
    rng = np.random.default_rng(10_000 + seed)
    effects, unmodelled, overrides = case.build(rng)
    data = {"name": case.name.replace(" ", "_"), "truth": "paper_prototype.toml", "variant": "improved",
            "seed": int(seed), "overrides": overrides, "effect": effects, "unmodelled": unmodelled,
            "servo": SERVO, "encoders": ENCODERS, "camera": CAMERA}
    cfg = parse_plant(data, project_file("models/paper_prototype.toml").parent / "scorecard_plant.toml")
    return cfg, {"effects": effects, "unmodelled": unmodelled, "overrides": overrides}


def run_case(case: Case, seed: int, n_poses: int = 150, progress: Callable[[str], None] | None = None) -> Run:
    """Simulate, calibrate and score one case at one seed."""
    t0 = time.perf_counter()
    cfg, truth = plant_config(case, seed)
    plant = SimulatedPlant(cfg, seed=seed, control_rate_hz=100.0)
    data = simulate_excitation(plant, n_poses, seed=seed)
    desc = load_description(project_file("models/paper_prototype.toml"))
    res = calibrate(data, desc, CalibrationSettings(sensors=cfg.sensors, sensors_source="the case's plant"), progress)
    ex = case.expected
    found = tuple(sorted(((e.name, e.segment) for e in res.effects if e.name != "unexplained"),
                         key=lambda k: (k[0], k[1] or 0)))
    un = next((e for e in res.effects if e.name == "unexplained"), None)
    un_d = None
    if un is not None:
        un_d = {k: un.extra[k] for k in ("inputs", "kind", "size_mm") if k in un.extra}
        if "period" in un.extra:
            un_d["period"] = un.extra["period"]
    shapes = {f"{e.name}_{e.segment}": e.extra["shape"]["shape"] for e in res.effects if "shape" in e.extra}
    # a stand-in backlash counts when its shape test does not call it a play; a plant's own backlash
    # must not be called smooth
    standing = {k for k in set(found) & ex.stand_in if shapes.get(f"{k[0]}_{k[1]}") != "play"}
    named_right = (set(found) - ex.tolerated - standing == set(ex.library) - ex.tolerated
                   and not any(shapes.get(f"{k[0]}_{k[1]}") == "smooth" for k in ex.library if k[0] == "backlash"))
    if standing:
        un_right = un_d is None or tuple(un_d.get("inputs", ())) == ex.unexplained
    elif ex.unexplained is None:
        un_right = un_d is None
    else:
        un_right = (un_d is not None and tuple(un_d.get("inputs", ())) == ex.unexplained
                    and (ex.kind is None or un_d.get("kind") == ex.kind))
    st = res.stages
    physics = st.get("calibrated_physics_only", st["calibrated"]).pos_mae_mm
    rmap = res.data_info.get("residual_map", {})
    floor = res.noise_floor.floor.pos_mm if res.noise_floor and res.noise_floor.floor else math.nan
    return Run(case.name, seed, truth, found, un_d, bool(named_right), bool(un_right),
               float(res.residual_vs_noise.get("pos_ratio") or math.nan), float(floor),
               float(res.before.pos_mae_mm), float(physics), float(res.after.pos_mae_mm),
               bool(rmap.get("kept", False)), str(rmap.get("acts_on", "") if rmap.get("kept") else ""),
               shapes, seconds=time.perf_counter() - t0, poses=int(n_poses))


# ---- table -------------------------------------------------------------------------------------
def _key(k, shapes: dict | None = None) -> str:
    name, seg = k
    s = f"{name}_{seg}" if seg is not None else ("camera" if name == "camera_misalignment" else name)
    return f"{s} ({shapes[s]})" if shapes and s in shapes else s


def _truth_text(truth: dict) -> str:
    parts = []
    for e in truth["effects"]:
        vals = ", ".join(f"{k} {v:g}" for k, v in e.items() if k not in ("name", "segment") and v != 0.0)
        parts.append(f"{_key((e['name'], e.get('segment')))} ({vals})")
    for u in truth["unmodelled"]:
        vals = ", ".join(f"{k} {v:g}" for k, v in u.items() if k in ("amplitude_mm", "period_mm", "lag_mm",
                                                                       "length_mm", "k1"))
        parts.append(f"*{u['name']}{'_' + str(u['segment']) if 'segment' in u else ''}* ({vals})")
    return "; ".join(parts) or "-"


def _un_text(u: dict | None) -> str:
    if u is None:
        return "-"
    s = f"{', '.join(u.get('inputs', ()))} {u.get('kind', '')}"
    if "period" in u:
        s += f", P {u['period']:.3g}"
    return s


def _dist(v) -> str:
    v = np.asarray([x for x in v if np.isfinite(x)], float)
    if v.size == 0:
        return "-"
    return f"{np.median(v):.2f} [{v.min():.2f}, {v.max():.2f}]"


def _seeds_text(seeds: list[int]) -> str:
    """Seeds as ranges: 0-19, 25."""
    out, i = [], 0
    while i < len(seeds):
        j = i
        while j + 1 < len(seeds) and seeds[j + 1] == seeds[j] + 1:
            j += 1
        out.append(f"{seeds[i]}-{seeds[j]}" if j > i else f"{seeds[i]}")
        i = j + 1
    return ", ".join(out)


def table(runs: list[Run], n_poses, command: str, before: list[Run] | None = None) -> str:
    """The markdown page: a summary per case over the seeds, then every run (``command``: markdown of
    what made the runs; ``before``: the same cases and seeds from another commit, compared run by run)."""
    cases = list(dict.fromkeys(r.case for r in runs))
    seeds = sorted({r.seed for r in runs})
    lines = [
        "# Calibration scorecard: mixed cases, named vs truth, held-out error vs the noise floor",
        "",
        f"Generated by {command} ({len(cases)} cases x noise seeds {_seeds_text(seeds)}, {n_poses} settled",
        "poses each; sizes drawn per seed, the pipeline is told neither the effects nor their sizes;",
        "camera noise 0.05 mm / 0.25 deg, 2 % dropouts, 1 % wild points; the plant's sensor description is",
        "the noise floor). Effects in *italics* are outside the calibration library (`plant/unmodelled.py`).",
        "`x floor`: held-out residual (robust 1-sigma per axis) over the camera noise; median [min, max]",
        "over the seeds. `map`: held-out position MAE (mm) of the physics alone -> with the residual map.",
        "",
        "| case | right (named and unexplained) | `unexplained` in | x floor | held-out MAE as given -> calibrated (mm) | physics -> with map (mm) |",
        "|---|---|---|---|---|---|",
    ]
    for c in cases:
        rs = [r for r in runs if r.case == c]
        right = sum(r.right for r in rs)
        maps = [r for r in rs if r.map_kept]
        map_txt = (f"{np.median([r.mae_physics_mm for r in maps]):.3f} -> {np.median([r.mae_after_mm for r in maps]):.3f}"
                   f" ({len(maps)}/{len(rs)} kept)" if maps else f"no map (0/{len(rs)})")
        n_un = sum(r.unexplained is not None for r in rs)
        lines.append(f"| {c} | {right}/{len(rs)} | {n_un}/{len(rs)} | {_dist([r.pos_ratio for r in rs])} |"
                     f" {np.median([r.mae_before_mm for r in rs]):.3f} -> {np.median([r.mae_after_mm for r in rs]):.3f} |"
                     f" {map_txt} |")
    n_right = sum(r.right for r in runs)
    per_seed = [sum(r.right for r in runs if r.seed == s) for s in seeds]
    in_lib = [r for r in runs if not r.truth["unmodelled"]]
    stand_in = {c.name for c in CASES if c.expected.stand_in}
    out_lib = [r for r in runs if r.truth["unmodelled"] and r.case not in stand_in]
    dahl = [r for r in runs if r.case in stand_in]
    lines += [
        "",
        f"Right in {n_right} of {len(runs)} runs; per seed {per_seed} of {len(cases)} cases.",
        f"In-library cases within 2x the floor: {sum(r.pos_ratio <= 2.0 for r in in_lib)} of {len(in_lib)}"
        f" runs (x floor {_dist([r.pos_ratio for r in in_lib])}).",
    ]
    if out_lib:
        halved = [r for r in out_lib if r.mae_after_mm <= 0.5 * r.mae_physics_mm]
        flagged = [r for r in out_lib if r.unexplained is not None]
        lines.append(f"Out-of-library cases (transmission error, lens distortion): flagged `unexplained` in {len(flagged)}"
                     f" of {len(out_lib)} runs; the residual map halved the physics' held-out MAE in {len(halved)} of"
                     f" {len(out_lib)}.")
    if dahl:
        shapes = [sh for r in dahl for sh in r.shapes.values()]
        lines.append(f"Sheath hysteresis cases: a backlash stands for it in {sum(bool(r.shapes) for r in dahl)} of"
                     f" {len(dahl)} runs, its shape test says " + ", ".join(f"{k} {shapes.count(k)}" for k in
                                                                          ("play", "smooth", "undecided")) + ".")
    if before:
        lines += _comparison(runs, before)
    lines += ["", "## Every run", "",
              "| case | seed | poses | plant (drawn) | found | unexplained | right | x floor | MAE before -> physics -> after (mm) | map | s |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        ok = "yes" if r.right else ("named wrong" if not r.named_right else "unexplained wrong")
        lines.append(f"| {r.case} | {r.seed} | {r.poses or '?'} | {_truth_text(r.truth)} | {', '.join(_key(k, r.shapes) for k in r.found) or '-'} |"
                     f" {_un_text(r.unexplained)} | {ok} | {r.pos_ratio:.2f} |"
                     f" {r.mae_before_mm:.3f} -> {r.mae_physics_mm:.3f} -> {r.mae_after_mm:.3f} |"
                     f" {r.map_on or '-'} | {r.seconds:.0f} |")
    notes = sorted({c.expected.note for c in CASES if c.name in cases and c.expected.note})
    tol = [f"{c.name}: {', '.join(_key(k) for k in c.expected.tolerated)}" for c in CASES
           if c.name in cases and c.expected.tolerated]
    if tol:
        lines += ["", "Tolerated beside an unmodelled effect (reported, not counted wrong): " + "; ".join(tol)
                  + (f" ({'; '.join(notes)})" if notes else "") + "."]
    return "\n".join(lines) + "\n"


def _run_text(r: Run) -> str:
    ok = "right" if r.right else ("named wrong" if not r.named_right else "unexplained wrong")
    return (f"{ok}, {', '.join(_key(k) for k in r.found) or '-'}, un. {_un_text(r.unexplained)}, {r.pos_ratio:.2f}x,"
            f" {r.mae_physics_mm:.3f} -> {r.mae_after_mm:.3f}")


def _comparison(runs: list[Run], before: list[Run]) -> list[str]:
    """Before -> after per case on the (case, seed) runs both sets have, and every run that changed."""
    old = {(r.case, r.seed, r.poses): r for r in before}
    pairs = [(old[(r.case, r.seed, r.poses)], r) for r in runs if (r.case, r.seed, r.poses) in old]
    if not pairs:
        return ["", "## Before -> after", "", "No (case, seed, poses) in both sets of runs."]
    lines = ["", "## Before -> after (the same cases and seeds, saved from the commit before)", "",
             "The same case, seed and pose count in both sets of runs.", "",
             "| case | runs | right | `unexplained` in | x floor median [max] | held-out MAE median (mm) |",
             "|---|---|---|---|---|---|"]
    for c in dict.fromkeys(a.case for _, a in pairs):
        ps = [(b, a) for b, a in pairs if a.case == c]
        n = len(ps)

        def med(f, side):
            return float(np.median([f(p[side]) for p in ps]))

        lines.append(f"| {c} | {n} | {sum(b.right for b, _ in ps)} -> {sum(a.right for _, a in ps)} |"
                     f" {sum(b.unexplained is not None for b, _ in ps)} -> {sum(a.unexplained is not None for _, a in ps)} |"
                     f" {med(lambda r: r.pos_ratio, 0):.2f} [{max(b.pos_ratio for b, _ in ps):.2f}] ->"
                     f" {med(lambda r: r.pos_ratio, 1):.2f} [{max(a.pos_ratio for _, a in ps):.2f}] |"
                     f" {med(lambda r: r.mae_after_mm, 0):.3f} -> {med(lambda r: r.mae_after_mm, 1):.3f} |")
    changed = [(b, a) for b, a in pairs if (b.right, b.found, _un_text(b.unexplained)) != (a.right, a.found, _un_text(a.unexplained))
               or abs(b.pos_ratio - a.pos_ratio) > 0.1]
    lines += ["", f"Runs that changed (named, `unexplained`, or x floor by more than 0.1): {len(changed)} of {len(pairs)}.",
              ""]
    if changed:
        lines += ["| case | seed | before: right, found, unexplained, x floor, physics -> after MAE | after |",
                  "|---|---|---|---|"]
        lines += [f"| {a.case} | {a.seed} | {_run_text(b)} | {_run_text(a)} |" for b, a in changed]
    return lines


def _commit() -> str:
    """The commit the code runs from (``+`` when the calibration's files differ from it), or ``?``."""
    try:
        root = Path(__file__).resolve().parents[2]
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                              timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "tdscr_ctrl"], cwd=root, capture_output=True,
                               text=True, timeout=10).stdout.strip()
        return (head + ("+" if dirty else "")) or "?"
    except (OSError, subprocess.SubprocessError):
        return "?"


def _save(path: str, command: str, poses: int, runs: list[Run], commit: str) -> None:
    Path(path).write_text(json.dumps({"command": command.strip(), "poses": poses, "commit": commit,
                                      "runs": [dataclasses.asdict(r) for r in runs]}, indent=1))


def _load(files: list[str]) -> tuple[list[dict], list[Run]]:
    saved = [json.loads(Path(f).read_text()) for f in files]
    return saved, [Run(**{"poses": s["poses"], **r, "found": tuple(tuple(k) for k in r["found"])})
                   for s in saved for r in s["runs"]]


def _described(saved: list[dict]) -> str:
    """The commands of saved parts, each with its commit."""
    return " + ".join(f"`{s['command']}` (commit {s.get('commit', '?')})" for s in saved)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tdscr_ctrl.calibration.scorecard",
                                description="Calibrate mixed simulated cases (in-library, unmodelled, both) over"
                                            " noise seeds and write the scorecard table.")
    p.add_argument("--seeds", type=int, default=3, help="noise seeds per case (0, 1, ...; default 3)")
    p.add_argument("--first-seed", type=int, default=0, help="first seed (default 0)")
    p.add_argument("--poses", type=int, default=150, help="settled poses per case (default 150)")
    p.add_argument("--only", nargs="*", default=None, metavar="CASE",
                   help="cases named so, or whose name contains one of these words (default: all): "
                        + "; ".join(c.name for c in CASES))
    p.add_argument("--out", default=None, metavar="FILE", help="write the markdown table here (default: stdout only)")
    p.add_argument("--quiet", action="store_true", help="no line per run on stderr")
    p.add_argument("--runs-json", default=None, metavar="FILE", help="also save the runs as JSON here")
    p.add_argument("--from-json", nargs="+", default=None, metavar="FILE",
                   help="no calibration: write the table of runs saved by --runs-json (e.g. of parallel parts)")
    p.add_argument("--compare", nargs="+", default=None, metavar="FILE",
                   help="with --from-json: runs saved from another commit; the same cases and seeds before -> after")
    p.add_argument("--compare-commit", default=None, metavar="COMMIT",
                   help="the commit of --compare files saved without one (before the runs recorded it)")
    a = p.parse_args(argv)
    cmd = "python -m tdscr_ctrl.calibration.scorecard " + " ".join(argv if argv is not None else sys.argv[1:])
    if a.compare and not a.from_json:
        p.error("--compare needs --from-json")
    if a.from_json:
        saved, runs = _load(a.from_json)
        before = None
        if a.compare:
            saved_b, before = _load(a.compare)
            for sv in saved_b:
                sv.setdefault("commit", a.compare_commit or "?")
            cmd_b = _described(saved_b)
        poses = sorted({s["poses"] for s in saved})
        text = table(runs, "/".join(map(str, poses)), _described(saved), before)
        if a.compare:
            text = text.replace("\n## Before -> after (the same cases and seeds, saved from the commit before)\n",
                                f"\n## Before -> after (the same cases and seeds, saved from the commit before)\n\n"
                                f"Before: {cmd_b}.\n", 1)
        text += f"\nThis page: `{cmd.strip()}`.\n"
        if a.out:
            Path(a.out).write_text(text)
        print(text)
        return 0
    if a.seeds < 1 or a.poses < 60:
        p.error("--seeds must be >= 1 and --poses >= 60")
    names = {c.name for c in CASES}
    cases = [c for c in CASES if not a.only or any(w == c.name if w in names else w in c.name for w in a.only)]
    if not cases:
        p.error(f"no case matches {a.only}")
    runs = []
    commit = _commit()
    for c in cases:
        for s in range(a.first_seed, a.first_seed + a.seeds):
            r = run_case(c, s, a.poses)
            runs.append(r)
            if a.runs_json:  # after every run: a part stopped early keeps what it did
                _save(a.runs_json, cmd, a.poses, runs, commit)
            if not a.quiet:
                print(f"[scorecard] {c.name} seed {s}: found {', '.join(_key(k, r.shapes) for k in r.found) or '-'},"
                      f" unexplained {_un_text(r.unexplained)}, {'right' if r.right else 'WRONG'},"
                      f" x floor {r.pos_ratio:.2f}, MAE {r.mae_before_mm:.3f} -> {r.mae_physics_mm:.3f} ->"
                      f" {r.mae_after_mm:.3f} mm ({r.seconds:.0f} s)", file=sys.stderr, flush=True)
    text = table(runs, a.poses, f"`{cmd.strip()}` (commit {commit})")
    if a.out:
        Path(a.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
