"""``tdscr bench`` section "model": forward kinematics and the three IK solvers on the paper's pose grid.

Everything is measured in this run, interleaved (each round runs every solver over the
grid, so machine load hits all of them alike):

- FK: ``model.fk`` single call per pose, and ``model.fk_batch(20)`` per pose.
- A compiled Function (the MPC's ``lin_at_tau``) called with its outputs by position, by
  ``CompiledFunction.outputs(*names)`` (names resolved once) and by ``named()``.
- IK per pose over the reachable poses of planners/pose_grid.toml: cold (from the
  solver's own initial guess) and warm (from the previous grid pose's solution), for
  ``paper`` (the baseline), ``fast`` at its default tolerance and at the paper's
  tolerance, and ``ipopt``; plus ``fast`` tracking a target that moves 0.05 mm and
  0.25 deg per call (the control-loop case). Ratios are ``paper`` median / median
  with the same start. The tolerance reached is the largest error over those poses.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from ..description import load_description
from ..ik import FastSettings, PaperIK, solver_for
from ..model import build_model
from ..mpc import Linearizer
from ..tasks import load_task
from . import Row, time_calls, timing_row

SECTION = "model"
ROOT = Path(__file__).resolve().parents[2]


def _setup():
    desc = load_description(ROOT / "models" / "paper_prototype.toml")
    model = build_model(desc, "improved")
    grid = load_task(ROOT / "planners" / "pose_grid.toml").as_array()

    solvers = {s: solver_for(model, s) for s in ("paper", "fast", "ipopt")}
    solvers["paper_c"] = PaperIK(model, compiled_fkm=True)
    return model, grid, solvers, FastSettings(pos_tol_mm=0.1, ang_tol_deg=0.5)


def run(quick: bool = False) -> list[Row]:
    load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    model, grid, solvers, fast_loose = _setup()
    rows: list[Row] = []
    rounds = 3 if quick else 30
    ipopt_rounds = 1 if quick else 5

    # which grid poses are reachable (decided by the exact solvers, reported)
    ref = [solvers["ipopt"].solve(x, phi) for x, phi in grid]
    reach = [i for i, r in enumerate(ref) if r.reachable]
    poses = grid[reach]
    q = np.array([ref[i].q_mm for i in reach]) / 1e3
    d = np.array([ref[i].dirs for i in reach], dtype=float)
    p = model.p_nominal

    # --- forward kinematics --------------------------------------------------------------
    k = [0]

    def fk_one():
        i = k[0] % len(q)
        k[0] += 1
        model.fk(q[i], d[i], p)

    t = time_calls(fk_one, repeat=len(q) * (5 if quick else 50))
    rows.append(timing_row(SECTION, "fk single call (model.fk, CasADi VM), per pose", t, "ms"))
    fb = model.fk_batch(len(q))
    t = time_calls(lambda: fb(q.T, d.T, p), repeat=5 if quick else 50) / len(q)
    rows.append(timing_row(SECTION, f"fk batched (fk_batch({len(q)})), per pose", t, "ms"))

    # --- a compiled Function's outputs: by position, by outputs(names), by named() ----------------
    ev = Linearizer(model).evaluate  # the MPC's lin_at_tau (compiled C where a compiler is)
    tau0 = np.array([0.3, 0.2])
    by_name = ev.outputs(*ev.out_names)
    calls = {"outputs by position": lambda: ev(tau0, d[0], p),
             "outputs(*names)": lambda: by_name(tau0, d[0], p),
             "named() and a lookup per output":
                 lambda: [o[n] for o in (ev.named(tau0, d[0], p),) for n in ev.out_names]}
    per_call = {c: [] for c in calls}
    for _ in range(rounds):  # interleaved
        for c, fn in calls.items():
            per_call[c].append(time_calls(fn, repeat=50))
    base = float(np.median(np.concatenate(per_call["outputs by position"])))
    for c, ts in per_call.items():
        t = np.concatenate(ts)
        rows.append(timing_row(SECTION, f"a compiled Function (the MPC's lin_at_tau, {ev.backend}), {c}", t, "us",
                               note=f"{(float(np.median(t)) - base) * 1e6:+.1f} us over positional"))

    # --- IK ----------------------------------------------------------------------------------
    cases = [
        ("paper", "paper", None),
        ("paper_c", "paper_c", None),
        ("fast", "fast", None),
        ("fast_loose", "fast", fast_loose),
        ("ipopt", "ipopt", None),
    ]
    times = {(c, w): [] for c, _, _ in cases for w in ("cold", "warm")}
    errors = {c: [0.0, 0.0] for c, _, _ in cases}
    iters = {(c, w): [] for c, _, _ in cases for w in ("cold", "warm")}
    for rnd in range(rounds):
        for name, s, st in cases:
            if name == "ipopt" and rnd >= ipopt_rounds:
                continue
            solver = solvers[s]
            prev = solver.solve(*poses[-1], settings=st) if st else solver.solve(*poses[-1])
            for warm in ("cold", "warm"):
                for i, (x, phi) in enumerate(poses):
                    w = None if warm == "cold" else prev
                    t0 = time.perf_counter()
                    r = solver.solve(x, phi, warm=w, settings=st) if st else solver.solve(x, phi, warm=w)
                    times[(name, warm)].append(time.perf_counter() - t0)
                    iters[(name, warm)].append(r.iterations)
                    if not r.reachable:
                        raise RuntimeError(f"bench: {name} did not reach grid pose {x}, {phi}: {r.status}")
                    errors[name][0] = max(errors[name][0], r.pos_error_mm)
                    errors[name][1] = max(errors[name][1], r.ang_error_deg)
                    prev = r
    labels = {
        "paper": "ik paper (baseline; eq. 19 guess, FD Jacobian, eq. 21), tol 0.1 mm / 0.5 deg",
        "paper_c": "ik paper, same but its FKM compiled to C, tol 0.1 mm / 0.5 deg",
        "fast": "ik fast (compiled LM loop), tol 1e-6 mm / 1e-6 deg",
        "fast_loose": "ik fast (compiled LM loop), tol 0.1 mm / 0.5 deg",
        "ipopt": "ik ipopt (nlpsol), tol 1e-6 mm / 1e-6 deg",
    }
    backend = solvers["fast"].backend
    for warm in ("cold", "warm"):
        base = float(np.median(times[("paper", warm)]))
        for name, _, _ in cases:
            tt = np.asarray(times[(name, warm)])
            med = float(np.median(tt))
            note = f"{len(poses)} reachable grid poses, mean {np.mean(iters[(name, warm)]):.1f} iterations"
            if name.startswith("fast") or name == "paper_c":
                note += f", backend {backend}"
            rows.append(timing_row(
                SECTION, f"{labels[name]}, {warm}, per pose", tt, "ms",
                ratio=None if name == "paper" else base / med, baseline=None if name == "paper" else f"paper {warm}",
                note=note,
            ))
    for name, _, _ in cases:
        rows.append(Row(SECTION, f"{labels[name]}: max position error", errors[name][0], "mm",
                        note=f"over {len(poses)} reachable grid poses, cold and warm"))
        rows.append(Row(SECTION, f"{labels[name]}: max heading error", errors[name][1], "deg"))

    # --- control-loop case: fast tracking a slowly moving target ---------------------------------
    fast = solvers["fast"]
    steps = 200 if quick else 2000
    prev = fast.solve(20.0, 0.0)
    tt, its = np.empty(steps), []
    for kk in range(steps):
        x = 20.0 + 10.0 * np.sin(kk * 0.005)
        phi = 30.0 * np.sin(kk * 0.0083)
        t0 = time.perf_counter()
        prev = fast.solve(x, phi, warm=prev)
        tt[kk] = time.perf_counter() - t0
        its.append(prev.iterations)
        if not prev.reachable:
            raise RuntimeError(f"bench: fast tracking lost the target at step {kk}: {prev.status}")
    rows.append(timing_row(SECTION, "ik fast tracking (warm, target moves <= 0.05 mm, 0.25 deg per call)", tt,
                           "ms", note=f"mean {np.mean(its):.2f} iterations, tol 1e-6 mm / 1e-6 deg"))
    load1 = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    rows.append(Row(SECTION, "machine load (1-min load average) at start / end of the section", load0, "",
                    note=f"end {load1:.2f} on {os.cpu_count()} cores: other work on the machine slows every row"))
    rows.append(Row(SECTION, "grid poses reachable in our model (of 20)", float(len(poses)), "poses",
                    note="unreachable: " + ", ".join(f"({grid[i][0]:g} mm, {grid[i][1]:g} deg)"
                                                     for i in range(len(grid)) if i not in reach)))
    return rows
