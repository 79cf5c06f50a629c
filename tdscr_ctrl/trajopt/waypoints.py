"""3-D tasks (rings, aortic-arch branches): straight runs of tip targets met by the 3-D IK, joined
by minimum-jerk moves in actuator space (:func:`plan_waypoints`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from ..conventions import EXACT_DEADBAND_MM, directions_from_sequence, planar_from_pose3d
from ..ik import solve_ik_3d
from ..model.catheter import CatheterModel
from .moves import min_jerk, model_reference, move_duration_s, rates_of
from .settings import PlanResult, TrajoptSettings
from .trajectory import make_trajectory


@dataclass(frozen=True)
class WaypointLeg:
    """A straight run of 3-D tip targets (position mm, unit direction) the tip must pass in order.

    ``speed_mm_s`` along the run; ``segment`` the task element it serves (ring, branch);
    ``phase`` its label in the trajectory; ``dwell_s`` a pause at its last target.
    """
    positions_mm: np.ndarray  # (n, 3)
    directions: np.ndarray  # (n, 3)
    speed_mm_s: float
    segment: int
    phase: str
    dwell_s: float = 0.0


def line_targets(a_mm, b_mm, direction, step_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Targets every ``step_mm`` on the segment a -> b, all with the same approach direction."""
    a, b = np.asarray(a_mm, dtype=float), np.asarray(b_mm, dtype=float)
    n = max(1, int(math.ceil(np.linalg.norm(b - a) / step_mm)))
    pts = a + (b - a) * np.linspace(0.0, 1.0, n + 1)[:, None]
    d = np.asarray(direction, dtype=float)
    return pts, np.repeat((d / np.linalg.norm(d))[None, :], len(pts), 0)


def plan_waypoints(name: str, legs: list[WaypointLeg], model: CatheterModel, settings: TrajoptSettings | None = None,
                   *, p=None, progress: Callable[[str], None] | None = None, source: str = "") -> PlanResult:
    """3-D tasks: every target by the 3-D IK (solve_ik_3d: rotation, insertion, both segments);
    consecutive legs joined by minimum-jerk moves in actuator space, within the rate limits.

    Inside a leg the knots are the targets themselves, timed by the leg's speed and the
    rate limits; the reference there is the target expressed in the bending plane of the
    planned rotation; during a joining move it is the model's tip along the move.
    (The in-plane Opti problem of :func:`plan_path` is not used here: the targets are
    few and each is met exactly by the IK.)
    """
    st = settings or TrajoptSettings()
    t_start = time.perf_counter()
    rates = rates_of(model)
    rows_u, rows_ref, rows_t, rows_phase, rows_seg = [], [], [], [], []
    notes, unreachable = [], 0
    rot_hint = 0.0
    t = 0.0
    u_last = np.zeros(4)
    worst_pos = worst_ang = 0.0
    ik_time = 0.0
    for leg in legs:
        t0 = time.perf_counter()
        us, refs = [], []
        for pos, d in zip(leg.positions_mm, leg.directions):
            r = solve_ik_3d(model, pos, d, rot_hint_deg=rot_hint, p=p)
            rot_hint = r.rot_deg
            if not r.reachable:
                unreachable += 1
            worst_pos = max(worst_pos, r.pos_error_mm)
            worst_ang = max(worst_ang, r.ang_error_deg)
            us.append([r.q_mm[0], r.q_mm[1], r.rot_deg, r.ins_mm])
            x, z, phi, _ = planar_from_pose3d(pos, d, r.rot_deg)
            refs.append([x, z, phi])
        ik_time += time.perf_counter() - t0
        us, refs = np.array(us), np.array(refs)
        # join: minimum-jerk move from where we are to the leg's first target
        T = move_duration_s(us[0] - u_last, rates, st.approach_rate_fraction)
        n = max(2, int(math.ceil(T / st.knot_dt_s)))
        mv = min_jerk(u_last, us[0], n)[1:-1] if rows_u else min_jerk(u_last, us[0], n)[:-1]
        if len(mv):
            dirs_mv = directions_from_sequence(np.vstack([u_last[None, :2], mv[:, :2]]), deadband_mm=EXACT_DEADBAND_MM)[1:]
            rows_u.append(mv)
            rows_ref.append(model_reference(model, mv, dirs_mv, p))
            k0 = 1 if rows_t else 0
            rows_t.append(t + (np.arange(len(mv)) + k0) * (T / n))
            rows_phase += ["transit"] * len(mv)
            rows_seg += [-1] * len(mv)
        t += T
        # the leg itself
        for k in range(len(us)):
            if k > 0:
                dist = float(np.linalg.norm(leg.positions_mm[k] - leg.positions_mm[k - 1]))
                t += max(dist / leg.speed_mm_s, float(np.max(np.abs(us[k] - us[k - 1]) / (st.rate_fraction * rates))))
            rows_u.append(us[k:k + 1])
            rows_ref.append(refs[k:k + 1])
            rows_t.append(np.array([t]))
            rows_phase.append(leg.phase)
            rows_seg.append(leg.segment)
        if leg.dwell_s > 0:
            n_d = max(1, int(round(leg.dwell_s / st.knot_dt_s)))
            rows_u.append(np.repeat(us[-1:], n_d, 0))
            rows_ref.append(np.repeat(refs[-1:], n_d, 0))
            rows_t.append(t + st.knot_dt_s * np.arange(1, n_d + 1))
            rows_phase += [leg.phase] * n_d
            rows_seg += [leg.segment] * n_d
            t += st.knot_dt_s * n_d
        u_last = us[-1]
    u = np.vstack(rows_u)
    ref = np.vstack(rows_ref)
    tt = np.concatenate(rows_t)
    keep = np.concatenate([[True], np.diff(tt) > 1e-9])
    traj = make_trajectory(name, tt[keep], u[keep], ref[keep], np.full(int(keep.sum()), np.nan),
                           [ph for ph, k in zip(rows_phase, keep) if k], np.asarray(rows_seg)[keep])
    if unreachable:
        notes.append(f"{unreachable} targets are beyond the model's reach (closest poses used; see the per-target report)")
    total = time.perf_counter() - t_start
    n_rev = int(np.sum(np.any(np.diff(traj.dirs, axis=0) != 0, axis=1)))
    traj = replace(traj, meta={"planner": "trajopt.plan_waypoints (solve_ik_3d + minimum-jerk joins)",
                               "task": source, "model": model.desc.source or model.desc.name,
                               "variant": model.variant, "status": "planned", "unreachable_targets": unreachable,
                               "tendon_reversals": n_rev, "solve_time_s": f"{total:.3f}"})
    if progress:
        progress(f"waypoints: {sum(len(l.positions_mm) for l in legs)} targets by 3-D IK in {ik_time:.2f} s "
                 f"({unreachable} unreachable); {traj.duration_s:.1f} s of motion")
    return PlanResult(traj, "planned" if not unreachable else "planned (some targets unreachable)", 0, 0, total,
                      ik_time, 0.0, worst_pos, float("nan"), worst_ang, float("nan"), unreachable, tuple(notes))
