"""``kind = "rings"``: a sequence of rings the tip must pass, centre first, heading along each ring's axis.

Geometry in the catheter's 3-D frame (CONVENTIONS: ``Z`` along the axis, distal; ``X``
the bending-plane ``x`` at ``rot = 0``). Ring ``i`` sits at ``Z = first_z_mm + (i-1)
spacing_mm`` with a lateral offset ``offset_mm`` ``[X, Y]``; its axis leans by
``tilt_deg`` from ``+Z`` towards the direction of its offset (the paper's rings are
"rotated ... along the offset direction"). A ring is *passed* when the tip crosses the
ring's plane moving forwards with ``distance from the centre + tip_radius_mm <= inner
radius`` and its heading within ``heading_tolerance_deg`` of the axis. Only the tip is
checked: contact of the catheter's body with a ring is not simulated.

File layout::

    kind = "rings"
    name = "..."
    inner_diameter_mm = 8.0
    spacing_mm = 65.0
    first_z_mm = 80.0
    tip_radius_mm = 0.7
    heading_tolerance_deg = 15.0
    lead_mm = 8.0            # the tip runs along each ring's axis from lead before to lead after
    speed_mm_s = 5.0
    [[ring]]
    offset_mm = [0.0, 0.0]
    tilt_deg = 0.0
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..conventions import pose3d_from_planar
from ..errors import DescriptionError
from ..trajopt.waypoints import WaypointLeg, line_targets, plan_waypoints
from .path import _keys, _num

_TOP = {"kind", "name", "description", "inner_diameter_mm", "spacing_mm", "first_z_mm", "tip_radius_mm",
        "heading_tolerance_deg", "lead_mm", "speed_mm_s", "ring"}
_RING = {"offset_mm", "tilt_deg"}


@dataclass(frozen=True)
class Ring:
    """One ring: centre (3,) mm, unit axis (3,), inner radius mm."""

    centre_mm: np.ndarray
    axis: np.ndarray
    inner_radius_mm: float
    tilt_deg: float


@dataclass(frozen=True, eq=False)
class RingsTask:
    name: str
    description: str
    rings: tuple[Ring, ...]
    tip_radius_mm: float
    heading_tolerance_deg: float
    lead_mm: float
    speed_mm_s: float
    source: str = ""

    @property
    def kind(self) -> str:
        return "rings"

    def plan(self, model, settings, *, p=None, progress=None):
        """IK waypoints along each ring's axis, joined in actuator space (trajopt.plan_waypoints)."""
        legs = []
        for i, r in enumerate(self.rings):
            pts, dirs = line_targets(r.centre_mm - self.lead_mm * r.axis, r.centre_mm + self.lead_mm * r.axis, r.axis)
            legs.append(WaypointLeg(pts, dirs, self.speed_mm_s, i, f"ring{i + 1}", dwell_s=0.3))
        return plan_waypoints(self.name, legs, model, settings, p=p, progress=progress, source=self.source)


def plane_crossings(pos_mm: np.ndarray, dir_unit: np.ndarray, centre_mm: np.ndarray, axis: np.ndarray):
    """Forward crossings of the plane through ``centre`` normal to ``axis`` by a tip trajectory.

    Returns a list of (index, radial distance mm, heading error deg) at each crossing
    (linear interpolation between the samples around it).
    """
    sd = (pos_mm - centre_mm) @ axis
    out = []
    ok = np.isfinite(sd)
    idx = np.flatnonzero(ok[:-1] & ok[1:] & (sd[:-1] < 0) & (sd[1:] >= 0))
    for k in idx:
        w = -sd[k] / (sd[k + 1] - sd[k])
        p = pos_mm[k] + w * (pos_mm[k + 1] - pos_mm[k])
        d = dir_unit[k] + w * (dir_unit[k + 1] - dir_unit[k])
        d = d / np.linalg.norm(d)
        radial = float(np.linalg.norm((p - centre_mm) - ((p - centre_mm) @ axis) * axis))
        ang = float(np.degrees(np.arccos(np.clip(d @ axis, -1.0, 1.0))))
        out.append((int(k), radial, ang))
    return out


def truth_3d(run) -> tuple[np.ndarray, np.ndarray]:
    """The true tip position (N, 3) and direction (N, 3) in 3-D from a loop run (true rot and ins)."""
    tw = np.asarray(run.truth_world, dtype=float)
    ri = np.asarray(run.truth_rot_ins, dtype=float)
    pos, d = pose3d_from_planar(tw[:, 0], tw[:, 1] - ri[:, 1], tw[:, 2], ri[:, 0], ri[:, 1])
    return pos, d


class RingsScorer:
    """Per step: distance of the true tip to the reference; at the end: one line per ring."""

    def __init__(self, task: RingsTask):
        self.task = task
        self._traj = None

    def step(self, t_s: float, truth_world: np.ndarray):
        return None, None, None

    def static(self) -> dict:
        t = self.task
        return {"task": {"kind": "rings", "name": t.name, "source": t.source,
                         "rings": [{"centre_mm": r.centre_mm, "axis": r.axis, "inner_radius_mm": r.inner_radius_mm}
                                   for r in t.rings]}}

    def results(self, run) -> list[dict]:
        """Per ring (true tip): ``ring``, ``tilt_deg``, ``reached``, ``passed``; where reached the crossing's
        ``t_s``, ``radial_mm`` (tip centre from the ring's centre), ``heading_error_deg``; else ``closest_mm``
        (closest approach to its plane)."""
        pos, d = truth_3d(run)
        out = []
        for i, r in enumerate(self.task.rings, start=1):
            cr = plane_crossings(pos, d, r.centre_mm, r.axis)
            if not cr:
                sd = (pos - r.centre_mm) @ r.axis
                out.append({"ring": i, "tilt_deg": r.tilt_deg, "reached": False, "passed": False,
                            "closest_mm": float(np.nanmin(np.abs(sd)))})
                continue
            k, radial, ang = min(cr, key=lambda c: c[1])
            ok = radial + self.task.tip_radius_mm <= r.inner_radius_mm and ang <= self.task.heading_tolerance_deg
            out.append({"ring": i, "tilt_deg": r.tilt_deg, "reached": True, "passed": bool(ok),
                        "t_s": float(run.t_s[k]), "radial_mm": float(radial), "heading_error_deg": float(ang)})
        return out

    def report(self, run) -> list[str]:
        t = self.task
        res = self.results(run)
        lines = []
        for r, ring in zip(res, t.rings):
            if not r["reached"]:
                lines.append(f"ring {r['ring']} (tilt {r['tilt_deg']:g} deg): NOT reached (closest approach to its "
                             f"plane {r['closest_mm']:.1f} mm)")
                continue
            lines.append(f"ring {r['ring']} (tilt {r['tilt_deg']:g} deg): {'passed' if r['passed'] else 'MISSED'} at "
                         f"t = {r['t_s']:.2f} s; tip {r['radial_mm']:.3f} mm from the centre (aperture radius "
                         f"{ring.inner_radius_mm:g} mm, tip radius {t.tip_radius_mm:g} mm), heading error "
                         f"{r['heading_error_deg']:.2f} deg (tolerance {t.heading_tolerance_deg:g} deg)")
        passed = sum(r["passed"] for r in res)
        return [f"rings passed: {passed} of {len(t.rings)} (true tip; only the tip is checked)"] + lines


def parse(data: Mapping[str, Any], path: str = "<rings>") -> RingsTask:
    _keys(path, data, _TOP, "", _TOP - {"description"})
    inner = 0.5 * _num(path, "inner_diameter_mm", data["inner_diameter_mm"], positive=True)
    spacing = _num(path, "spacing_mm", data["spacing_mm"], positive=True)
    z0 = _num(path, "first_z_mm", data["first_z_mm"])
    tip_r = _num(path, "tip_radius_mm", data["tip_radius_mm"], positive=True)
    if tip_r >= inner:
        raise DescriptionError(path, "tip_radius_mm", f"the tip ({tip_r} mm) does not fit the aperture ({inner} mm)")
    rings = data["ring"]
    if not isinstance(rings, list) or not rings:
        raise DescriptionError(path, "ring", "at least one [[ring]] table is needed")
    out = []
    for i, r in enumerate(rings, start=1):
        w = f"ring[{i}]."
        _keys(path, r, _RING, w, _RING)
        off = r["offset_mm"]
        if not isinstance(off, list) or len(off) != 2:
            raise DescriptionError(path, w + "offset_mm", f"must be [X, Y] in mm, got {off!r}")
        ox, oy = (_num(path, w + "offset_mm", v) for v in off)
        tilt = _num(path, w + "tilt_deg", r["tilt_deg"])
        if not 0.0 <= tilt < 90.0:
            raise DescriptionError(path, w + "tilt_deg", f"must be in [0, 90) deg, got {tilt}")
        az = math.atan2(oy, ox) if (ox or oy) else 0.0
        t = math.radians(tilt)
        axis = np.array([math.sin(t) * math.cos(az), math.sin(t) * math.sin(az), math.cos(t)])
        out.append(Ring(np.array([ox, oy, z0 + (i - 1) * spacing]), axis, inner, tilt))
    return RingsTask(
        name=str(data["name"]), description=str(data.get("description", "")), rings=tuple(out),
        tip_radius_mm=tip_r,
        heading_tolerance_deg=_num(path, "heading_tolerance_deg", data["heading_tolerance_deg"], positive=True),
        lead_mm=_num(path, "lead_mm", data["lead_mm"], positive=True),
        speed_mm_s=_num(path, "speed_mm_s", data["speed_mm_s"], positive=True), source=str(path),
    )
