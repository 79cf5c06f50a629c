"""3-D IK: tip position and approach direction -> (q1, q2, rot, ins).

The bending plane contains the catheter axis, so the rotation is fixed by the target's
lateral position: ``rot = atan2(Y, X)`` with in-plane offset ``x = +r``, or the same plane
turned by 180 deg with ``x = -r`` (conventions.planar_from_pose3d). In that plane the
direction's projection gives the in-plane heading (also tried +-360 deg when the two
segments can bend that far); the part of the direction normal to the plane cannot be
met by any joint and is reported as ``out_of_plane_deg``. The insertion moves the base
along the axis: ``ins = Z - y_tip``, within the description's insertion stroke.
On the axis (r ~ 0) the plane is free and is turned to contain the direction.
Of the candidates the reachable one with the least error wins, ties (within the solver's
tolerance) going to the rotation closest to ``rot_hint_deg``.
"""

from __future__ import annotations

import time

import numpy as np

from ..conventions import planar_from_pose3d, pose3d_from_planar, wrap_deg
from ..errors import InputError
from .result import IK3DResult
from .settings import POSE_METRIC_MM_PER_DEG, IKSolverName
from .solve import solve_ik

ON_AXIS_MM = 1e-9  #: a target closer than this to the axis leaves the rotation free


def _rot_in_limits(rot_deg: float, limits: tuple[float, float]) -> float | None:
    for cand in (rot_deg, rot_deg - 360.0, rot_deg + 360.0):
        if limits[0] - 1e-9 <= cand <= limits[1] + 1e-9:
            return float(min(max(cand, limits[0]), limits[1]))
    return None


def target_3d(position_mm, direction) -> tuple[np.ndarray, np.ndarray]:
    """A 3-D IK target as (position (3,) mm, unit approach direction (3,)); InputError when it is
    not one (checked before anything is built)."""
    pos = np.asarray(position_mm, dtype=float).ravel()
    d = np.asarray(direction, dtype=float).ravel()
    if pos.shape != (3,) or d.shape != (3,):
        raise InputError(f"3-D IK needs a position (3,) and a direction (3,), got {pos.shape} and {d.shape}")
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(d))):
        raise InputError("3-D IK target must be finite")
    nd = np.linalg.norm(d)
    if nd < 1e-12:
        raise InputError(f"3-D IK approach direction must be a non-zero vector, got {d.tolist()}")
    return pos, d / nd


def solve_ik_3d(model, position_mm, direction, *, solver: IKSolverName = "fast", rot_hint_deg=None, p=None,
                settings=None) -> IK3DResult:
    """Tendons, rotation and insertion for a tip ``position_mm`` (3,) and approach ``direction`` (3,).

    Returns the best candidate (see module docstring); ``reachable`` is False when the
    in-plane IK could not meet the target or the insertion needed is outside its stroke.
    """
    t0 = time.perf_counter()
    pos, d = target_3d(position_mm, direction)
    if rot_hint_deg is not None and not np.isfinite(float(rot_hint_deg)):
        raise InputError("rot_hint_deg must be finite")
    lim = model.desc.limits
    r = float(np.hypot(pos[0], pos[1]))
    if r > ON_AXIS_MM:
        base = float(np.degrees(np.arctan2(pos[1], pos[0])))
    elif np.hypot(d[0], d[1]) > 1e-12:
        base = float(np.degrees(np.arctan2(d[1], d[0])))
    else:
        base = float(rot_hint_deg) if rot_hint_deg is not None else 0.0
    hint = base if rot_hint_deg is None else float(rot_hint_deg)
    tmax2 = 2.0 * model.desc.bending_limit_deg
    cands = []
    for rot in (base, base + 180.0):
        rot_l = _rot_in_limits(float(wrap_deg(rot)), lim.rot_deg)
        if rot_l is None:
            continue
        x, z, phi, out = planar_from_pose3d(pos, d, rot_l)
        for ph in (phi, phi - 360.0, phi + 360.0):
            if abs(ph) > tmax2:
                continue
            res = solve_ik(model, x, ph, solver=solver, p=p, settings=settings)
            ins = z - res.y_mm
            ins_c = float(min(max(ins, lim.ins_mm[0]), lim.ins_mm[1]))
            apos, adir = pose3d_from_planar(res.x_mm, res.y_mm, res.phi_deg, rot_l, ins_c)
            err = float(np.linalg.norm(apos - pos))
            ang = abs(res.phi_deg - ph)
            ok = res.reachable and abs(ins_c - ins) <= 1e-9
            score = err + POSE_METRIC_MM_PER_DEG * ang
            cands.append((not ok, score, abs(float(wrap_deg(rot_l - hint))), rot_l, ins_c, apos, adir, err, ang,
                          float(np.degrees(np.arcsin(np.clip(out, -1, 1)))), res, ok, ins))
    if not cands:
        raise InputError(f"no rotation within the limits {lim.rot_deg} deg reaches the plane of the target")
    # reachable candidates all meet the target within tolerance: the rotation closest to the hint wins
    cands.sort(key=lambda c: (c[0], 0.0 if c[11] else c[1], c[2]))
    c = cands[0]
    _, _, _, rot, ins, apos, adir, err, ang, oop, res, ok, ins_raw = c
    if ok:
        status = "converged"
    elif abs(ins - ins_raw) > 1e-9:
        status = f"insertion_limit (needs {ins_raw:.3f} mm, stroke {lim.ins_mm[0]:g}..{lim.ins_mm[1]:g} mm)"
    else:
        status = res.status
    return IK3DResult(
        q_mm=res.q_mm, dirs=res.dirs, rot_deg=rot, ins_mm=ins, achieved_position_mm=apos, achieved_direction=adir,
        pos_error_mm=err, ang_error_deg=ang, out_of_plane_deg=oop, reachable=bool(ok), status=status,
        solve_time_s=time.perf_counter() - t0, planar=res,
    )
