"""The in-plane IK entry points: a solver by name, one target, and a target with any tendon directions."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..errors import InputError
from .fast import fast_ik
from .ipopt import ipopt_ik
from .paper import paper_ik
from .result import IKResult
from .settings import POSE_METRIC_MM_PER_DEG, SOLVERS, IKMode, IKSettings, IKSolverName, check_settings


def solver_for(model, solver: IKSolverName):
    """The (cached, built once per model) solver object of a name."""
    if solver == "fast":
        return fast_ik(model)
    if solver == "paper":
        return paper_ik(model)
    if solver == "ipopt":
        return ipopt_ik(model)
    raise InputError(f"unknown IK solver {solver!r}; choose one of {', '.join(SOLVERS)}")


def solve_ik(model, x_mm, phi_deg, *, solver: IKSolverName = "fast", mode: IKMode = "I", dirs=None,
             q_held_mm=None, warm=None, p=None, settings: IKSettings | None = None) -> IKResult:
    """Tendon displacements that put the tip at lateral offset ``x_mm`` with heading ``phi_deg``.

    ``dirs`` (2,) fixes the tendon motion directions (+1 pulled, -1 released), as the
    control loop knows them; by default each tendon reaches its q from the straight
    catheter (direction sign(q)). ``mode="II"`` holds the proximal tendon at
    ``q_held_mm``. ``warm``: a previous IKResult or first-cell angles (rad). ``p``: model
    parameters (default nominal). Raises InputError on a non-finite target.
    """
    st = check_settings(solver, settings)
    return solver_for(model, solver).solve(x_mm, phi_deg, warm=warm, dirs=dirs, mode=mode, q_held_mm=q_held_mm,
                                           p=p, settings=st)


def solve_ik_any_directions(model, x_mm, phi_deg, *, solver: IKSolverName = "fast", mode: IKMode = "I",
                            q_held_mm=None, p=None, settings: IKSettings | None = None) -> IKResult:
    """As :func:`solve_ik` from the straight catheter, and where that target is out of reach,
    with each other pair of tendon motion directions too.

    Friction makes a segment whose tendon arrives pulled bend more than one whose tendon
    arrives released at the same q (the paper's hysteresis), so a pose beyond the reach
    from the straight catheter (direction sign(q), CONVENTIONS 8) may be reached by a tendon
    that goes past its q and comes back: its last motion, hence its direction, is then the
    other one. Returns the straight-catheter solution if it is reachable; else the reachable
    solution of the least total |q| among the other directions; else the closest pose of all.
    ``result.dirs`` says which; :func:`tdscr_ctrl.trajopt.approach_via` builds the motion
    that arrives with them. ``solve_time_s`` is that of all the solves made.
    """
    first = solve_ik(model, x_mm, phi_deg, solver=solver, mode=mode, q_held_mm=q_held_mm, p=p, settings=settings)
    if first.reachable:
        return first
    tried = [first]
    held = () if mode == "I" else (int(first.dirs[0]),)  # mode II: the held tendon keeps its direction
    for d1 in (held or (1, -1)):
        for d2 in (1, -1):
            if (d1, d2) == tuple(int(v) for v in first.dirs):
                continue
            tried.append(solve_ik(model, x_mm, phi_deg, solver=solver, mode=mode, dirs=(d1, d2), q_held_mm=q_held_mm,
                                  p=p, settings=settings))
    ok = [r for r in tried if r.reachable]
    if ok:
        best = min(ok, key=lambda r: float(np.sum(np.abs(r.q_mm))))
    else:
        best = min(tried, key=lambda r: r.pos_error_mm + POSE_METRIC_MM_PER_DEG * r.ang_error_deg)
    return replace(best, solve_time_s=float(sum(r.solve_time_s for r in tried)))  # the time of all the solves
