"""``kind = "aortic_arch"``: superselection of the branches of an aortic arch, one after the other.

Geometry in the catheter's 3-D frame (CONVENTIONS: ``Z`` along the catheter axis, the
local direction of the arch the catheter advances along; ``X`` the bending-plane ``x``
at ``rot = 0``). Each branch has an entrance (a point on the arch wall, ``entrance_mm``
= [X, Y, Z]), a diameter, and an axis that makes ``angle_to_arch_deg`` with the arch
(``+Z``), leaning towards the entrance's side (its azimuth). The tip *enters* a branch
when it gets ``entry_depth_mm`` past the entrance along the branch axis with its distance
from the axis + ``tip_radius_mm`` inside the branch radius and its heading within
``heading_tolerance_deg`` of the axis. Reaching a branch needs the rotation (the plane of
the branch), the insertion, and both segments (position and heading) — the 3-D IK. After
entering, the tip backs out along the axis and goes on to the next branch. Only the tip
is checked: the vessel walls are not simulated.

File layout::

    kind = "aortic_arch"
    name = "..."
    arch_type = "II"
    tip_radius_mm = 0.7
    heading_tolerance_deg = 10.0
    lead_mm = 8.0          # the tip approaches along the branch axis from this far out
    entry_depth_mm = 6.0
    speed_mm_s = 5.0
    [[branch]]
    name = "LSA"
    angle_to_arch_deg = 40.0
    diameter_mm = 9.4
    entrance_mm = [X, Y, Z]
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..errors import DescriptionError
from ..trajopt.waypoints import WaypointLeg, line_targets, plan_waypoints
from .path import _keys, _num
from .rings import truth_3d

_TOP = {"kind", "name", "description", "arch_type", "tip_radius_mm", "heading_tolerance_deg", "lead_mm",
        "entry_depth_mm", "speed_mm_s", "branch"}
_BRANCH = {"name", "angle_to_arch_deg", "diameter_mm", "entrance_mm"}


@dataclass(frozen=True)
class Branch:
    name: str
    entrance_mm: np.ndarray  # (3,)
    axis: np.ndarray  # (3,) unit, into the branch
    radius_mm: float
    angle_to_arch_deg: float


@dataclass(frozen=True, eq=False)
class ArchTask:
    name: str
    description: str
    arch_type: str
    branches: tuple[Branch, ...]
    tip_radius_mm: float
    heading_tolerance_deg: float
    lead_mm: float
    entry_depth_mm: float
    speed_mm_s: float
    source: str = ""

    @property
    def kind(self) -> str:
        return "aortic_arch"

    def plan(self, model, settings, *, p=None, progress=None):
        """Per branch: along its axis from ``lead_mm`` outside to ``entry_depth_mm`` inside, then back out."""
        legs = []
        for i, b in enumerate(self.branches):
            outside = b.entrance_mm - self.lead_mm * b.axis
            inside = b.entrance_mm + self.entry_depth_mm * b.axis
            pts, dirs = line_targets(outside, inside, b.axis)
            legs.append(WaypointLeg(pts, dirs, self.speed_mm_s, i, f"enter {b.name}", dwell_s=0.5))
            pts, dirs = line_targets(inside, outside, b.axis)
            legs.append(WaypointLeg(pts[1:], dirs[1:], self.speed_mm_s, i, f"leave {b.name}"))
        return plan_waypoints(self.name, legs, model, settings, p=p, progress=progress, source=self.source)


class ArchScorer:
    """At the end: for each branch, how deep the true tip got into it, how far from its axis, at what heading."""

    def __init__(self, task: ArchTask):
        self.task = task

    def step(self, t_s: float, truth_world: np.ndarray):
        return None, None, None

    def static(self) -> dict:
        t = self.task
        return {"task": {"kind": "aortic_arch", "name": t.name, "source": t.source, "arch_type": t.arch_type,
                         "branches": [{"name": b.name, "entrance_mm": b.entrance_mm, "axis": b.axis,
                                       "radius_mm": b.radius_mm} for b in t.branches]}}

    def results(self, run) -> list[dict]:
        """Per branch (true tip): ``branch``, ``entered``, and at the deepest sample (the deepest inside the
        branch when entered) ``depth_mm`` past the entrance, ``radial_mm`` from its axis, ``heading_error_deg``."""
        pos, d = truth_3d(run)
        t = self.task
        out = []
        for b in t.branches:
            rel = pos - b.entrance_mm
            depth = rel @ b.axis
            radial = np.linalg.norm(rel - depth[:, None] * b.axis, axis=1)
            ang = np.degrees(np.arccos(np.clip(d @ b.axis, -1.0, 1.0)))
            inside = (radial + t.tip_radius_mm <= b.radius_mm) & (ang <= t.heading_tolerance_deg)
            deep = np.isfinite(depth) & (depth >= t.entry_depth_mm - 1e-9)
            ok_k = np.flatnonzero(deep & inside)
            k = int(np.nanargmax(np.where(np.isfinite(depth), depth, -np.inf)))
            if ok_k.size:
                k = int(ok_k[np.argmax(depth[ok_k])])
            out.append({"branch": b.name, "entered": bool(ok_k.size), "depth_mm": float(depth[k]),
                        "radial_mm": float(radial[k]), "heading_error_deg": float(ang[k])})
        return out

    def report(self, run) -> list[str]:
        t = self.task
        res = self.results(run)
        lines = [f"{b.name} ({b.angle_to_arch_deg:g} deg to the arch, {2 * b.radius_mm:g} mm): "
                 f"{'entered' if r['entered'] else 'NOT entered'}; deepest {r['depth_mm']:.2f} mm past the entrance "
                 f"(needed {t.entry_depth_mm:g} mm), {r['radial_mm']:.3f} mm from the branch axis, heading error "
                 f"{r['heading_error_deg']:.2f} deg" for b, r in zip(t.branches, res)]
        entered = sum(r["entered"] for r in res)
        return [f"branches entered: {entered} of {len(t.branches)} (true tip; vessel walls not simulated)"] + lines


def parse(data: Mapping[str, Any], path: str = "<aortic_arch>") -> ArchTask:
    _keys(path, data, _TOP, "", _TOP - {"description"})
    tip_r = _num(path, "tip_radius_mm", data["tip_radius_mm"], positive=True)
    branches = data["branch"]
    if not isinstance(branches, list) or not branches:
        raise DescriptionError(path, "branch", "at least one [[branch]] table is needed")
    out = []
    for i, b in enumerate(branches, start=1):
        w = f"branch[{i}]."
        _keys(path, b, _BRANCH, w, _BRANCH)
        ang = _num(path, w + "angle_to_arch_deg", b["angle_to_arch_deg"])
        if not 0.0 < ang < 90.0:
            raise DescriptionError(path, w + "angle_to_arch_deg", f"must be in (0, 90) deg, got {ang}")
        diam = _num(path, w + "diameter_mm", b["diameter_mm"], positive=True)
        if tip_r >= diam / 2:
            raise DescriptionError(path, w + "diameter_mm", f"the tip ({tip_r} mm radius) does not fit ({diam} mm)")
        e = b["entrance_mm"]
        if not isinstance(e, list) or len(e) != 3:
            raise DescriptionError(path, w + "entrance_mm", f"must be [X, Y, Z] in mm, got {e!r}")
        ent = np.array([_num(path, w + "entrance_mm", v) for v in e])
        if math.hypot(ent[0], ent[1]) < 1e-9:
            raise DescriptionError(path, w + "entrance_mm", "an entrance must lie off the catheter axis (its side sets the plane)")
        az = math.atan2(ent[1], ent[0])
        a = math.radians(ang)
        axis = np.array([math.sin(a) * math.cos(az), math.sin(a) * math.sin(az), math.cos(a)])
        out.append(Branch(str(b["name"]), ent, axis, diam / 2, ang))
    return ArchTask(
        name=str(data["name"]), description=str(data.get("description", "")), arch_type=str(data["arch_type"]),
        branches=tuple(out), tip_radius_mm=tip_r,
        heading_tolerance_deg=_num(path, "heading_tolerance_deg", data["heading_tolerance_deg"], positive=True),
        lead_mm=_num(path, "lead_mm", data["lead_mm"], positive=True),
        entry_depth_mm=_num(path, "entry_depth_mm", data["entry_depth_mm"], positive=True),
        speed_mm_s=_num(path, "speed_mm_s", data["speed_mm_s"], positive=True), source=str(path),
    )
