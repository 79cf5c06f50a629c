"""Offline trajectory optimisation: a task -> a time-stamped actuator trajectory the loop follows.

Data flow (:func:`plan_path`)::

    PathTask ──time law (speed, ramps)──> reference (x, z, heading) at the knots
       └─ IK at every knot (solve_ik, warm-started along the path) ──> q, ins: the warm start
    warm start ──┬─> linearise the model at every knot (mpc.Linearizer: model.jac_tau)  <──┐
                 └─> Opti + Ipopt: tip error, heading (soft), smoothness; position, rate,   │
                     acceleration, tension and bending limits ──> new plan ─── until the ──┘
                                                                   true model agrees
    plan ──exact model (model.tip_pose)──> planned tip, errors ──> Trajectory (+ approach, settle, hold)

Why sequential linearisation, not one Opti problem over the full model: the tip pose
goes through the 80-cell chain with the improved propagation (a Newton solve per cell),
whose exact Hessian costs ~3 ms per knot in CasADi (measured: 0.4 s per Ipopt iteration
for 118 knots, 20-50 s per plan; the SX-expanded problem takes 30 s to build). The
trajectory problem with the model linearised at the current plan is a convex QP over
the actuator trajectories that Opti + Ipopt solve in a fraction of a second; the
linearisation (exact Jacobians, the same ones the MPC uses) is refreshed at the new
plan until the true model's tip pose agrees with the linear prediction to
``agree_tol_mm`` (2-4 rounds from the IK warm start). A trust region keeps each round
where the linearisation holds. The returned errors are those of the true model.

The trajectory starts from the plant's rest state (straight catheter, all drives at 0):
an *approach* (minimum-jerk in actuator space at a fraction of the rate limits), a
*settle* dwell at the start of the path, the *follow* phase (the optimised knots) and a
final *hold*. Only the follow phase is scored by the loop.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Callable

import numpy as np

from ..conventions import PLAN_DEADBAND_MM
from ..errors import UnreachableError
from ..ik import solve_ik
from ..model.catheter import CatheterModel
from .moves import approach, model_reference
from .qp import optimise_knots
from .reversals import direction_plan, monotone_projection, place_reversals
from .settings import PlanResult, TrajoptSettings
from .time_law import corner_time_law
from .trajectory import Trajectory, make_trajectory


def ik_along(model: CatheterModel, x_mm: np.ndarray, phi_deg: np.ndarray, *, p=None):
    """In-plane IK at every point of a sequence, with the tendon directions the motion itself sets.

    The friction of the model makes the tip pose depend on each tendon's direction of
    motion (CONVENTIONS 8), so each point is solved with the directions in force
    (those of the last motion); where the solution moves a tendon against its assumed
    direction, that tendon reverses and the point is solved again with the new direction
    (a *reversal*: the model's tip jumps there unless the tendon travels the friction gap).
    Returns (q (N, 2), y (N,), dirs (N, 2), reversals [(index, tendon, gap_mm)], unreachable).
    """
    n = len(x_mm)
    q, y, dirs = np.zeros((n, 2)), np.zeros(n), np.zeros((n, 2), dtype=int)
    r0 = solve_ik(model, float(x_mm[0]), float(phi_deg[0]), p=p)
    r1 = solve_ik(model, float(x_mm[min(1, n - 1)]), float(phi_deg[min(1, n - 1)]), warm=r0, p=p)
    d = np.where(r1.q_mm - r0.q_mm < 0, -1, 1)
    r = solve_ik(model, float(x_mm[0]), float(phi_deg[0]), dirs=d, p=p)
    reversals, unreachable = [], 0
    q_prev = r.q_mm
    for k in range(n):
        if k > 0:
            r = solve_ik(model, float(x_mm[k]), float(phi_deg[k]), dirs=d, warm=r, p=p)
            dq = r.q_mm - q_prev
            bad = (np.abs(dq) > PLAN_DEADBAND_MM) & (np.sign(dq) != d)
            if bad.any():
                d2 = d.copy()
                d2[bad] *= -1
                r2 = solve_ik(model, float(x_mm[k]), float(phi_deg[k]), dirs=d2, warm=r, p=p)
                for j in np.flatnonzero(bad):
                    reversals.append((k, int(j) + 1, float(abs(r2.q_mm[j] - r.q_mm[j]))))
                r, d = r2, d2
        unreachable += 0 if r.reachable else 1
        q[k], y[k], dirs[k] = r.q_mm, r.y_mm, d
        q_prev = r.q_mm
    return q, y, dirs, reversals, unreachable


def plan_path(task, model: CatheterModel, settings: TrajoptSettings | None = None, *, p=None,
              progress: Callable[[str], None] | None = None) -> PlanResult:
    """Plan the following of a :class:`~tdscr_ctrl.tasks.path.PathTask` (module docstring)."""
    st = settings or TrajoptSettings()
    t_start = time.perf_counter()
    notes = []
    # 1. time law and reference at the knots
    t_f, s_f = corner_time_law(task.length_mm, task.speed_mm_s, st.ramp_s, st.knot_dt_s, task.corners(),
                               st.corner_slow_per_90deg, st.corner_slow_width_mm)
    x, z, tangent_deg = task.point_at(s_f)
    h = task.heading_reference(s_f, st.corner_blend_mm)
    ref = np.column_stack([x, z, h])
    K = len(t_f)
    # 2. IK warm start along the path, with the directions of the motion
    t0 = time.perf_counter()
    q_w, y_w, dirs_w, reversals, unreachable = ik_along(model, x, h, p=p)
    u_w = np.column_stack([q_w, np.zeros(K), z - y_w])
    ik_time = time.perf_counter() - t0
    if unreachable == K:  # nothing of the path can be followed: no plan (a trajectory would mislead)
        raise UnreachableError(f"{getattr(task, 'name', 'path')}: all {K} knots of the path are beyond the "
                               f"model's reach ({model.desc.name}); nothing planned")
    if unreachable:
        notes.append(f"{unreachable} of {K} knots are beyond the model's reach (IK closest poses used)")
    if reversals:
        notes.append(f"the IK warm start reverses a tendon {len(reversals)} times (largest friction gap "
                     f"{max(g for _, _, g in reversals):.3f} mm)")
    if progress:
        progress(f"IK warm start: {K} knots in {ik_time:.2f} s ({unreachable} unreachable, {len(reversals)} reversals)")
    # 3. optimisation (the first knot starts at rest), keeping the planned tendon directions; each
    #    reversal placed where the model's tip jump is smallest across the path (at the warm start,
    #    then once more at the optimised plan when that moves it)
    t0 = time.perf_counter()
    tangent = np.column_stack([np.sin(np.radians(tangent_deg)), np.cos(np.radians(tangent_deg))])
    dirs = direction_plan(dirs_w, s_f, st.min_run_mm)
    u_p = u_w.copy()
    u_p[:, :2] = monotone_projection(u_w[:, :2], dirs)
    dirs, moved = place_reversals(model, u_p, dirs, s_f, tangent, st.reversal_window_mm, st.reversal_drop_mm, p)
    u, status, rounds, iters = optimise_knots(model, ref, u_w, u_w[0], dirs, dt_s=st.knot_dt_s, settings=st, p=p,
                                              tangent=tangent, progress=progress)
    dirs2, moved2 = dirs, moved
    if st.reversal_refine:
        dirs2, moved2 = place_reversals(model, u, dirs, s_f, tangent, st.reversal_window_mm / 3.0, st.reversal_drop_mm, p)
    if np.any(dirs2 != dirs):
        if progress:
            progress("  reversal moved at the optimised plan: optimising again")
        u, status, r2, it2 = optimise_knots(model, ref, u, u_w[0], dirs2, dt_s=st.knot_dt_s, settings=st, p=p,
                                            tangent=tangent, progress=progress)
        kept = [m for m in moved if not math.isnan(m[2])]
        if len(kept) == len(moved2):  # where each reversal the IK had ended up
            moved = [m for m in moved if math.isnan(m[2])] + [(b[0], a[1], b[2], b[3]) for a, b in zip(kept, moved2)]
        dirs, rounds, iters = dirs2, rounds + r2, iters + it2
    for j, s_a, s_b, jn in moved:
        if math.isnan(s_b):
            notes.append(f"tendon {j}: the IK's reversal at s = {s_a:.1f} mm is not made (its tip jump across the "
                         f"path is {jn:.3f} mm or more within {st.reversal_window_mm:g} mm); the tendon is held")
        else:
            notes.append(f"tendon {j} reverses at s = {s_b:.1f} mm (IK: {s_a:.1f} mm), where the model's tip jumps "
                         f"{jn:.3f} mm across the path")
    opt_time = time.perf_counter() - t0
    n_rev = int(np.sum(np.abs(np.diff(dirs, axis=0)) > 0))
    if n_rev:
        notes.append(f"the plan reverses a tendon {n_rev} times during the follow phase")
    # 4. approach from rest (straight catheter, drives at 0), settle, follow, hold
    traj = _assemble(task.name, model, u, dirs[0], ref, s_f, t_f, st, p)
    # 5. the true model's tip along the plan, with the directions of the planned motion itself
    fol = np.array([ph == "follow" for ph in traj.phase])
    tip = model_reference(model, traj.u[fol], traj.dirs[fol], p)
    pos_err = np.hypot(tip[:, 0] - ref[:, 0], tip[:, 1] - ref[:, 1])
    centre, _ = task.nearest(tip[:, :2])
    head_err = tip[:, 2] - ref[:, 2]
    total = time.perf_counter() - t_start
    meta = {
        "planner": "trajopt.plan_path (Opti + Ipopt, sequential linearisation)",
        "task": task.source, "model": model.desc.source or model.desc.name, "variant": model.variant,
        "status": status, "rounds": rounds, "ipopt_iterations": iters, "knot_dt_s": st.knot_dt_s,
        "solve_time_s": f"{total:.3f}", "tendon_reversals": n_rev,
        "max_centre_distance_mm": f"{centre.max():.6f}", "max_heading_error_deg": f"{np.abs(head_err).max():.4f}",
    }
    traj = replace(traj, meta=meta)
    return PlanResult(traj, status, rounds, iters, total, ik_time, opt_time, float(pos_err.max()),
                      float(centre.max()), float(np.abs(head_err).max()), float(np.sqrt(np.mean(head_err**2))),
                      unreachable, tuple(notes))


def _assemble(name: str, model: CatheterModel, u_f: np.ndarray, d0: np.ndarray, ref_f: np.ndarray,
              s_f: np.ndarray, t_f: np.ndarray, st: TrajoptSettings, p) -> Trajectory:
    """Approach (minimum jerk from rest) + settle + follow + hold, one Trajectory."""
    dt = st.knot_dt_s
    u_app, ref_app, t_app, T_app = approach(model, u_f[0], d0, st, p=p)
    n_app = len(t_app)
    n_set = max(1, int(round(st.settle_s / dt)))
    t_set = T_app + np.arange(n_set) * dt
    t_fol = T_app + n_set * dt + t_f
    n_hold = max(1, int(round(st.hold_s / dt)))
    t_hold = t_fol[-1] + dt * np.arange(1, n_hold + 1)
    t = np.concatenate([t_app, t_set, t_fol, t_hold])
    u = np.vstack([u_app, np.repeat(u_f[:1], n_set, 0), u_f, np.repeat(u_f[-1:], n_hold, 0)])
    ref = np.vstack([ref_app, np.repeat(ref_f[:1], n_set, 0), ref_f, np.repeat(ref_f[-1:], n_hold, 0)])
    s = np.concatenate([np.full(n_app, np.nan), np.zeros(n_set), s_f, np.full(n_hold, s_f[-1])])
    phase = ["approach"] * n_app + ["settle"] * n_set + ["follow"] * len(t_f) + ["hold"] * n_hold
    return make_trajectory(name, t, u, ref, s, phase)
