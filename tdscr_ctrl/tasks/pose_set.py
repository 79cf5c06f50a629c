"""``kind = "pose_set"``: a set of in-plane tip poses (x_mm, phi_deg), e.g. the paper's pose grid.

A file gives a ``[grid]`` table (``x_mm`` and ``phi_deg`` lists, crossed: x outer, phi
inner), or a list of ``[[pose]]`` tables (``x_mm``, ``phi_deg``), or both (grid first).
Poses are in the bending-plane base frame (CONVENTIONS), mm and degrees.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any, Mapping

import numpy as np

from .. import schema
from ..errors import DescriptionError
from ..schema import Range
from ..ik import solve_ik_any_directions
from ..trajopt import PoseTarget, TrajoptSettings, plan_poses

_TOP = {"kind", "name", "description", "grid", "pose"}
_GRID = {"x_mm", "phi_deg"}
_POSE = {"x_mm", "phi_deg"}


@dataclass(frozen=True)
class PoseSet:
    """In-plane target poses: ``poses[i] = (x_mm, phi_deg)``."""

    name: str
    description: str
    poses: tuple[tuple[float, float], ...]
    source: str = ""

    def as_array(self) -> np.ndarray:
        """(N, 2) array of x_mm, phi_deg."""
        return np.array(self.poses, dtype=float).reshape(-1, 2)

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def kind(self) -> str:
        return "pose_set"

    def plan(self, model, settings: TrajoptSettings | None = None, *, p=None, progress=None, settle_s: float = 2.0):
        """Visit every pose from rest and dwell ``settle_s`` (trajopt.plan_poses): each pose by the IK
        with any tendon directions (:func:`~tdscr_ctrl.ik.solve_ik_any_directions`), the reference at
        the asked-for x and phi (the axial position the model's); a pose out of reach is planned at
        its closest pose (PlanResult.notes)."""
        t0 = time.perf_counter()
        results = [solve_ik_any_directions(model, float(x), float(phi), p=p) for x, phi in self.poses]
        ik_s = time.perf_counter() - t0
        targets = [PoseTarget.of(r, x, phi) for r, (x, phi) in zip(results, self.poses)]
        res = plan_poses(model, targets, settings, settle_s=settle_s, name=self.name, ik_results=results,
                         ik_time_s=ik_s, source=self.source)
        if progress:
            progress(f"poses: {len(self.poses)} targets by IK in {ik_s:.2f} s ({res.ik_unreachable} unreachable); "
                     f"{res.trajectory.duration_s:.1f} s of motion")
        return res


def fixed_axially(desc):
    """The description with the catheter fixed axially (the paper's pose experiment, sec. V-B):
    insertion stroke [0, 0]."""
    return replace(desc, limits=replace(desc.limits, ins_mm=(0.0, 0.0)))


#: physical ranges of a pose (tdscr_ctrl.schema)
_POSE_RANGES = {
    "x_mm": Range(-1000.0, 1000.0, "a tip's lateral offset, within 1 m"),
    "phi_deg": Range(-360.0, 360.0, "a tip heading, within one turn either way"),
}


def _number(path: str, key: str, v: Any) -> float:
    return schema.number(path, key, v, _POSE_RANGES[key.rsplit(".", 1)[-1]])


def _numbers(path: str, key: str, v: Any) -> list[float]:
    if not isinstance(v, list) or not v:
        raise DescriptionError(path, key, f"must be a non-empty list of numbers, got {v!r}")
    return [_number(path, key, x) for x in v]


def _keys(path: str, table: Mapping[str, Any], allowed: set[str], where: str, required: set[str]) -> None:
    if not isinstance(table, Mapping):
        raise DescriptionError(path, where.rstrip("."), "must be a table")
    for k in sorted(set(table) - allowed):
        raise DescriptionError(path, where + k, f"unknown key (allowed: {', '.join(sorted(allowed))})")
    for k in sorted(required - set(table)):
        raise DescriptionError(path, where + k, "missing")


def parse(data: Mapping[str, Any], path: str = "<pose_set>") -> PoseSet:
    _keys(path, data, _TOP, "", {"kind", "name"})
    poses: list[tuple[float, float]] = []
    if "grid" in data:
        g = data["grid"]
        _keys(path, g, _GRID, "grid.", _GRID)
        xs, phis = _numbers(path, "grid.x_mm", g["x_mm"]), _numbers(path, "grid.phi_deg", g["phi_deg"])
        poses += [(x, phi) for x in xs for phi in phis]
    if "pose" in data:
        if not isinstance(data["pose"], list):
            raise DescriptionError(path, "pose", "must be a list of [[pose]] tables")
        for i, p in enumerate(data["pose"], start=1):
            _keys(path, p, _POSE, f"pose[{i}].", _POSE)
            poses.append((_number(path, f"pose[{i}].x_mm", p["x_mm"]), _number(path, f"pose[{i}].phi_deg", p["phi_deg"])))
    if not poses:
        raise DescriptionError(path, "grid", "a pose set needs a [grid] table or [[pose]] entries")
    return PoseSet(name=str(data["name"]), description=str(data.get("description", "")), poses=tuple(poses),
                   source=str(path))
