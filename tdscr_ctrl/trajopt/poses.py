"""Pose targets (a pose set, IK solutions): from rest to each pose, a dwell, back to rest (:func:`plan_poses`)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from ..conventions import EXACT_DEADBAND_MM, directions_from_sequence, planar_from_pose3d
from ..errors import InputError
from ..model.catheter import CatheterModel
from .moves import approach_via, min_jerk, model_reference, move_duration_s, rates_of
from .settings import PlanResult, TrajoptSettings
from .trajectory import Trajectory


@dataclass(frozen=True, eq=False)
class PoseTarget:
    """One pose to go to and dwell at: inputs ``u`` (4,) q1_mm, q2_mm, rot_deg, ins_mm, the tip
    reference ``ref`` (3,) x_mm, z_mm, phi_deg (world plane) and the tendon directions ``dirs`` (2,)
    the inputs assume (an IK solution's)."""

    u: np.ndarray
    ref: np.ndarray
    dirs: np.ndarray

    @classmethod
    def of(cls, result, x_mm: float | None = None, phi_deg: float | None = None) -> "PoseTarget":
        """The target of an IK result (in-plane :class:`~tdscr_ctrl.ik.IKResult`, or 3-D
        :class:`~tdscr_ctrl.ik.IK3DResult`). In-plane: rot = ins = 0, reference at the result's
        achieved pose, with ``x_mm``/``phi_deg`` (the asked-for target) in its place when given
        (the axial position stays the model's)."""
        if hasattr(result, "rot_deg"):  # 3-D: the achieved pose in the bending plane of its rotation
            u = np.array([result.q_mm[0], result.q_mm[1], result.rot_deg, result.ins_mm], dtype=float)
            x, z, phi, _ = planar_from_pose3d(result.achieved_position_mm, result.achieved_direction, result.rot_deg)
            ref = np.array([x, z, phi], dtype=float)
        else:
            u = np.array([result.q_mm[0], result.q_mm[1], 0.0, 0.0], dtype=float)
            ref = np.array([result.x_mm, result.y_mm, result.phi_deg], dtype=float)
        if x_mm is not None:
            ref[0] = float(x_mm)
        if phi_deg is not None:
            ref[2] = float(phi_deg)
        return cls(u, ref, np.asarray(result.dirs, dtype=int))


def pose_trajectory(model: CatheterModel, targets, settle_s: float, st: TrajoptSettings, name: str = "pose_grid"):
    """One trajectory over all poses: from rest to each target, dwell ``settle_s``, back to rest.

    ``targets``: :class:`PoseTarget` or (u (4,), ref (3,), dirs (2,)) tuples. A target whose
    directions are not those of the straight move is reached by going past it and back
    (:func:`approach_via`). Phases ``pose<i> move``, ``move past``, ``move back``, ``dwell``,
    ``back``, then ``rest``; segment = the pose's index. Returns the trajectory and the
    (start, end) time of each dwell (s)."""
    rest = np.zeros(4)
    rows_u, rows_ref, rows_t, phases, segs, dwells = [], [], [], [], [], []
    t = 0.0
    rates = rates_of(model)
    dt = st.knot_dt_s
    for i, tg in enumerate(targets):
        u_t, ref_t, dirs_t = (tg.u, tg.ref, tg.dirs) if isinstance(tg, PoseTarget) else tg
        u_t, ref_t = np.asarray(u_t, dtype=float), np.asarray(ref_t, dtype=float)
        via = approach_via(model, rest, u_t, dirs_t, st.limit_margin)
        legs = [(rest, u_t, "move")] if via is None else [(rest, via, "move past"), (via, u_t, "move back")]
        for a, b, label in legs + [(u_t, u_t, "dwell"), (u_t, rest, "back")]:
            if label == "dwell":
                n = max(1, int(round(settle_s / dt)))
                dwells.append((t, t + n * dt))
                u = np.repeat(u_t[None, :], n, 0)
                ref = np.repeat(ref_t[None, :], n, 0)
                T = n * dt
            else:
                T = move_duration_s(b - a, rates, st.approach_rate_fraction)
                n = max(2, int(math.ceil(T / dt)))
                u = min_jerk(a, b, n)[:-1]
                d = directions_from_sequence(np.vstack([a[None, :2], u[:, :2]]), deadband_mm=EXACT_DEADBAND_MM)[1:]
                if label == "move back":  # a tendon that does not move here keeps the direction it came with
                    d = np.where(np.abs(b[:2] - a[:2]) > 0, d, np.asarray(dirs_t, dtype=int))
                ref = model_reference(model, u, d)
            rows_u.append(u)
            rows_ref.append(ref)
            rows_t.append(t + np.arange(len(u)) * (T / len(u)))
            phases += [f"pose{i + 1} {label}"] * len(u)
            segs += [i] * len(u)
            t += T
    rows_u.append(rest[None, :])
    rows_ref.append(model_reference(model, rest[None, :], np.ones((1, 2), dtype=int)))
    rows_t.append(np.array([t]))
    phases.append("rest")
    segs.append(-1)
    traj = Trajectory.from_rows(name, t_s=np.concatenate(rows_t), u=np.vstack(rows_u), ref=np.vstack(rows_ref),
                                phase=phases, segment=segs)
    return traj, dwells


def dwell_spans(trajectory: Trajectory) -> list[tuple[float, float]]:
    """(start, end) times (s) of the dwells of a :func:`pose_trajectory`, in pose order: from
    its first ``dwell`` row to the row after its last."""
    spans = []
    rows = [i for i, ph in enumerate(trajectory.phase) if ph.endswith(" dwell")]
    for i in rows:
        if spans and spans[-1][2] == i - 1 and trajectory.segment[i] == trajectory.segment[i - 1]:
            spans[-1][2] = i
        else:
            spans.append([i, i, i])
    t = trajectory.t_s
    return [(float(t[a]), float(t[min(b + 1, len(t) - 1)])) for a, _, b in spans]


def plan_poses(model: CatheterModel, targets, settings: TrajoptSettings | None = None, *, settle_s: float = 2.0,
               name: str = "poses", ik_results=(), ik_time_s: float = 0.0, source: str = "") -> PlanResult:
    """Plan a visit of pose targets (:func:`pose_trajectory`) as a :class:`PlanResult`; ``ik_results``
    (the IK behind the targets, if any) fill its errors and unreachable count."""
    t0 = time.perf_counter()
    st = settings or TrajoptSettings()
    if not (math.isfinite(settle_s) and settle_s > 0):
        raise InputError(f"settle_s must be > 0 s, got {settle_s!r}")
    targets = list(targets)
    if not targets:
        raise InputError("no pose targets to plan")
    traj, _ = pose_trajectory(model, targets, settle_s, st, name=name)
    bad = [r for r in ik_results if not r.reachable]
    notes = tuple(f"target {i + 1} is beyond the model's reach: the closest pose is used "
                  f"({r.pos_error_mm:.3f} mm, {r.ang_error_deg:.3f} deg off)"
                  for i, r in enumerate(ik_results) if not r.reachable)
    pos = max((r.pos_error_mm for r in ik_results), default=0.0)
    ang = max((r.ang_error_deg for r in ik_results), default=0.0)
    total = ik_time_s + time.perf_counter() - t0
    traj = replace(traj, meta={"planner": "trajopt.plan_poses (IK targets + minimum-jerk moves)", "task": source,
                               "model": model.desc.source or model.desc.name, "variant": model.variant,
                               "settle_s": settle_s, "unreachable_targets": len(bad), "solve_time_s": f"{total:.3f}"})
    return PlanResult(traj, "planned" if not bad else "planned (some targets unreachable)", 0, 0, total,
                      ik_time_s, 0.0, pos, float("nan"), ang, float("nan"), len(bad), notes)
