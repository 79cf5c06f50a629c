"""``tdscr ik --model MODEL``: inverse kinematics of one target or a task file, printed as a table.

Targets: ``--x MM --phi DEG`` (in-plane), ``--task planners/pose_grid.toml`` (a pose set),
or ``--position X Y Z --direction DX DY DZ`` (3-D: q1, q2, rot, ins). Every row says
whether the target was reached; an unreachable one shows the closest pose and its error.
"""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

from ..description import load_description
from ..errors import InputError
from ..ik import SOLVERS, solve_ik, solve_ik_3d, solve_ik_any_directions, solver_for
from ..ik.spatial import target_3d
from ..model import build_model
from ..tasks import load_task
from ..tasks.pose_set import PoseSet
from ._options import model_path


def _targets(args):
    given = [args.task is not None, args.x is not None or args.phi is not None,
             args.position is not None or args.direction is not None]
    if sum(given) != 1:
        raise InputError("give exactly one target: --x and --phi, --task FILE, or --position and --direction")
    if given[1] and (args.x is None or args.phi is None):
        raise InputError("an in-plane target needs both --x MM and --phi DEG")
    if given[2] and (args.position is None or args.direction is None):
        raise InputError("a 3-D target needs both --position X Y Z and --direction DX DY DZ")

    for name in ("x", "phi", "q_held", "rot_hint"):
        v = getattr(args, name)
        if v is not None and not math.isfinite(v):
            raise InputError(f"--{name.replace('_', '-')} must be finite, got {v}")
    for name in ("position", "direction"):
        v = getattr(args, name)
        if v is not None and not all(math.isfinite(c) for c in v):
            raise InputError(f"--{name} must be finite, got {v}")
    if given[2]:  # refused before the model and the 3-D IK are built
        try:
            target_3d(args.position, args.direction)
        except InputError as exc:
            raise InputError(f"--direction {' '.join(f'{c:g}' for c in args.direction)}: {exc}") from None
    if given[0]:
        task = load_task(args.task)
        if not isinstance(task, PoseSet):
            raise InputError(f"{args.task}: tdscr ik takes a pose_set task, this one is {type(task).__name__}")
        return "planar", list(task.poses), task.name
    if given[1]:
        return "planar", [(args.x, args.phi)], "target"
    return "3d", [(tuple(args.position), tuple(args.direction))], "target"


def run(args) -> int:
    kind, targets, name = _targets(args)
    if args.mode == "II" and args.q_held is None:
        raise InputError("--mode II needs --q-held MM (the held proximal tendon)")
    if kind == "3d" and (args.mode != "I" or args.dirs or args.any_dirs):
        raise InputError("3-D targets are solved in mode I with directions from sign(q)")
    if args.dirs and args.any_dirs:
        raise InputError("--dirs fixes the directions, --any-dirs searches them: give one of the two")

    desc = load_description(model_path(args))

    model = build_model(desc, args.variant)
    solvers = list(SOLVERS) if args.solver == "all" else [args.solver]
    for s in solvers:  # build (for fast: compile) and run once before timing anything
        solver_for(model, s)
        solve_ik(model, 0.0, 0.0, solver=s)
    rows = []
    if kind == "planar":
        header = ["solver", "x_t_mm", "phi_t_deg", "q1_mm", "q2_mm", "dir1", "dir2", "x_mm", "y_mm", "phi_deg",
                  "pos_err_mm", "ang_err_deg", "iter", "time_ms", "reachable", "status"]
        for s in solvers:
            prev = None
            for x, phi in targets:
                if args.any_dirs:
                    r = solve_ik_any_directions(model, x, phi, solver=s, mode=args.mode, q_held_mm=args.q_held)
                else:
                    r = solve_ik(model, x, phi, solver=s, mode=args.mode, q_held_mm=args.q_held, dirs=args.dirs,
                                 warm=prev if args.warm else None)
                prev = r
                rows.append([s, x, phi, r.q_mm[0], r.q_mm[1], int(r.dirs[0]), int(r.dirs[1]), r.x_mm, r.y_mm,
                             r.phi_deg, r.pos_error_mm, r.ang_error_deg, r.iterations, r.solve_time_s * 1e3,
                             "yes" if r.reachable else "NO", r.status])
    else:
        header = ["solver", "X_t_mm", "Y_t_mm", "Z_t_mm", "q1_mm", "q2_mm", "rot_deg", "ins_mm", "X_mm", "Y_mm", "Z_mm",
                  "pos_err_mm", "ang_err_deg", "out_of_plane_deg", "time_ms", "reachable", "status"]
        (pos, d), = targets
        for s in solvers:
            r = solve_ik_3d(model, pos, d, solver=s, rot_hint_deg=args.rot_hint)
            a = r.achieved_position_mm
            rows.append([s, *pos, r.q_mm[0], r.q_mm[1], r.rot_deg, r.ins_mm, a[0], a[1], a[2], r.pos_error_mm,
                         r.ang_error_deg, r.out_of_plane_deg, r.solve_time_s * 1e3,
                         "yes" if r.reachable else "NO", r.status])
    print(f"tdscr ik: {desc.name} ({args.variant}), {name}, mode {args.mode}, {len(targets)} target(s)")
    _print_table(header, rows)
    bad = sum(1 for r in rows if r[-2] == "NO")
    if bad:
        print(f"{bad} of {len(rows)} row(s) NOT reachable: the closest pose within the limits is shown, with its error")
    if args.out:
        out = Path(args.out)
        if not out.parent.exists():
            raise InputError(f"--out: the directory {out.parent} does not exist")
        with open(out, "w", newline="") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(header)
            w.writerows([[_fmt(v, 9, sci=True) for v in r] for r in rows])
        print(f"table written to {out}")
    return 0


def _fmt(v, digits=4, sci=False) -> str:
    if isinstance(v, float):
        if sci and v != 0.0 and (abs(v) < 1e-3 or abs(v) >= 1e5):
            return f"{v:.2e}"
        return f"{v:.{digits}f}"
    return str(v)


def _cell(h: str, v) -> str:
    if h.endswith("err_mm") or h.endswith("err_deg"):
        return _fmt(v, 4, sci=True)
    if h == "time_ms":
        return _fmt(v, 3)
    if h.endswith("_t_mm") or h.endswith("_t_deg") or h.endswith("_t"):
        return _fmt(v, 2)
    return _fmt(v, 4)


def _print_table(header, rows) -> None:
    cells = [[_cell(h, v) for h, v in zip(header, r)] for r in rows]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(header)]
    print("  ".join(h.rjust(w) for h, w in zip(header, widths)))
    for c in cells:
        print("  ".join(v.rjust(w) for v, w in zip(c, widths)))
    sys.stdout.flush()
