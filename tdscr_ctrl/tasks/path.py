"""``kind = "path"``: a planar path with a corridor, to be followed by the catheter tip.

The path lives in the *world plane* of the catheter at ``rot = 0``: ``x_mm`` is the
bending-plane lateral offset and ``z_mm = y + ins`` the axial coordinate (the 3-D ``Z``
of CONVENTIONS: the base-frame ``y`` of the tip plus the insertion). A heading is
measured as the tip heading ``phi`` (from ``+z``, clockwise positive, towards ``+x``).

File layout (mm, degrees)::

    kind = "path"
    name = "..."
    corridor_width_mm = 3.0      # full width of the corridor around the centre line
    speed_mm_s = 8.0             # tip speed along the path when it is followed
    [start]                      # the first point of the centre line
    x_mm = ...
    z_mm = ...
    [[segment]]                  # in order; each starts where the previous one ended
    type = "line"
    length_mm = 40.0
    heading_deg = 45.0           # direction of the line (a corner if it differs from the last heading)
    [[segment]]
    type = "arc"
    radius_mm = 53.0
    turn_deg = -135.0            # signed: + turns clockwise (heading grows, towards +x)
    start_heading_deg = 15.0     # optional: default tangent to the previous segment

:class:`PathTask` holds the parsed file and its exact geometry: points and tangents at
an arc length, the distance of any point to the centre line (exact for lines and
arcs), and the corridor as a polygon (the centre line offset by half the width on both
sides, mitred at corners, square caps at the ends) for the paper's ray-casting test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from .. import schema
from ..errors import DescriptionError, InputError
from ..schema import Range
from ..trajopt.path import plan_path

_TOP = {"kind", "name", "description", "corridor_width_mm", "speed_mm_s", "start", "segment", "layout"}
_START = {"x_mm", "z_mm"}
_LINE = {"type", "length_mm", "heading_deg"}
_ARC = {"type", "radius_mm", "turn_deg", "start_heading_deg"}
#: spacing of the dense centre line used for the corridor polygon (mm)
POLYGON_STEP_MM = 0.25


@dataclass(frozen=True)
class PathElement:
    """One piece of the centre line: a line (``curvature_per_mm`` = 0) or a circular arc.

    Starts at ``(x0_mm, z0_mm)`` with heading ``heading0_deg`` and runs ``length_mm``;
    the heading changes by ``curvature_per_mm`` (rad/mm, + clockwise) along it. ``s0_mm``
    is the arc length of the path at its start.
    """

    kind: str
    x0_mm: float
    z0_mm: float
    heading0_deg: float
    length_mm: float
    curvature_per_mm: float
    s0_mm: float

    def point(self, u_mm):
        """(x, z, heading_deg) at distance ``u_mm`` (array) from the element's start."""
        u = np.asarray(u_mm, dtype=float)
        h0 = math.radians(self.heading0_deg)
        k = self.curvature_per_mm
        if k == 0.0:
            x = self.x0_mm + u * math.sin(h0)
            z = self.z0_mm + u * math.cos(h0)
            h = np.full_like(u, h0)
        else:
            h = h0 + k * u
            x = self.x0_mm + (math.cos(h0) - np.cos(h)) / k
            z = self.z0_mm + (np.sin(h) - math.sin(h0)) / k
        return x, z, np.degrees(h)

    def nearest(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance (mm) of each point (N, 2) to this element and the element's arc length there."""
        h0 = math.radians(self.heading0_deg)
        p0 = np.array([self.x0_mm, self.z0_mm])
        L, k = self.length_mm, self.curvature_per_mm
        if k == 0.0:
            t = np.array([math.sin(h0), math.cos(h0)])
            u = np.clip((pts - p0) @ t, 0.0, L)
            d = np.linalg.norm(pts - (p0 + u[:, None] * t), axis=1)
            return d, u
        R = 1.0 / abs(k)
        c = p0 + np.array([math.cos(h0), -math.sin(h0)]) / k
        v = pts - c
        r = np.linalg.norm(v, axis=1)
        sg = math.copysign(1.0, k)
        h = np.arctan2(sg * v[:, 1], -sg * v[:, 0])  # heading of the arc point on the ray c -> p
        h_mid = h0 + k * L / 2.0
        dh = (h - h_mid + math.pi) % (2.0 * math.pi) - math.pi
        inside = np.abs(dh) <= abs(k) * L / 2.0
        u_in = (h_mid + dh - h0) / k
        x1, z1, _ = self.point(L)
        d0 = np.linalg.norm(pts - p0, axis=1)
        d1 = np.linalg.norm(pts - np.array([float(x1), float(z1)]), axis=1)
        d_end = np.minimum(d0, d1)
        u_end = np.where(d0 <= d1, 0.0, L)
        d = np.where(inside, np.abs(r - R), d_end)
        u = np.where(inside, u_in, u_end)
        return d, u


@dataclass(frozen=True)
class PathTask:
    """A parsed path task (see the module docstring). Coordinates: world plane at rot = 0, mm/deg."""

    name: str
    description: str
    corridor_width_mm: float
    speed_mm_s: float
    elements: tuple[PathElement, ...]
    layout: str = ""
    source: str = ""
    _polygon: np.ndarray = field(default=None, repr=False, compare=False)

    @property
    def kind(self) -> str:
        return "path"

    def plan(self, model, settings, *, p=None, progress=None):
        """Optimise the following of the path (:func:`tdscr_ctrl.trajopt.path.plan_path`)."""
        return plan_path(self, model, settings, p=p, progress=progress)

    @property
    def length_mm(self) -> float:
        e = self.elements[-1]
        return e.s0_mm + e.length_mm

    @property
    def half_width_mm(self) -> float:
        return 0.5 * self.corridor_width_mm

    def corners(self) -> list[tuple[float, float]]:
        """(arc length mm, heading jump deg) of every corner of the centre line."""
        out = []
        for a, b in zip(self.elements[:-1], self.elements[1:]):
            h_end = float(a.point(a.length_mm)[2])
            jump = (b.heading0_deg - h_end + 180.0) % 360.0 - 180.0
            if abs(jump) > 1e-9:
                out.append((b.s0_mm, jump))
        return out

    def point_at(self, s_mm):
        """Centre-line point (x_mm, z_mm) and tangent heading (deg) at arc length ``s_mm`` (clipped to the path)."""
        s = np.clip(np.asarray(s_mm, dtype=float), 0.0, self.length_mm)
        x, z, h = np.empty_like(s), np.empty_like(s), np.empty_like(s)
        starts = np.array([e.s0_mm for e in self.elements])
        idx = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(self.elements) - 1)
        first, last = (int(idx.min()), int(idx.max())) if idx.size else (0, -1)
        if first == last:  # (the usual case of a horizon or a single point: one element, no masks)
            x[...], z[...], h[...] = self.elements[first].point(s - self.elements[first].s0_mm)
            return x, z, h
        for i in range(first, last + 1):  # (idx is monotone in s only when s is: check each element in range)
            e = self.elements[i]
            m = idx == i
            if np.any(m):
                x[m], z[m], h[m] = e.point(s[m] - e.s0_mm)
        return x, z, h

    def heading_reference(self, s_mm, blend_mm: float) -> np.ndarray:
        """Tangent heading (deg) at ``s_mm`` with every corner blended linearly over ``blend_mm``.

        At a corner the tangent jumps; a tip cannot turn in no distance, so the reference
        heading ramps from the old to the new heading over ``blend_mm`` centred on it.
        """
        s = np.asarray(s_mm, dtype=float)
        _, _, h = self.point_at(s)
        if blend_mm <= 0:
            return h
        for s_c, jump in self.corners():
            w = np.clip((s - (s_c - blend_mm / 2.0)) / blend_mm, 0.0, 1.0)  # 0 before, 1 after
            after = s >= s_c
            h = h + jump * (w - after.astype(float))
        return h

    def nearest(self, points_mm) -> tuple[np.ndarray, np.ndarray]:
        """Distance (mm) of each world point (N, 2) = (x_mm, z_mm) to the centre line, and the arc length there."""
        pts = np.atleast_2d(np.asarray(points_mm, dtype=float))
        if pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
            raise InputError(f"path points must be finite (N, 2) x_mm, z_mm, got shape {pts.shape}")
        best = np.full(len(pts), np.inf)
        s_best = np.zeros(len(pts))
        for e in self.elements:
            d, u = e.nearest(pts)
            better = d < best
            best = np.where(better, d, best)
            s_best = np.where(better, e.s0_mm + u, s_best)
        return best, s_best

    def centre_line(self, step_mm: float = POLYGON_STEP_MM) -> np.ndarray:
        """Dense centre line (M, 3): x_mm, z_mm, heading_deg; every element end and corner is a vertex."""
        rows = []
        for e in self.elements:
            n = max(1, int(math.ceil(e.length_mm / step_mm)))
            u = np.linspace(0.0, e.length_mm, n + 1)
            x, z, h = e.point(u)
            rows.append(np.column_stack([x, z, h]))
        return np.vstack(rows)

    def corridor_polygon(self) -> np.ndarray:
        """The corridor (K, 2): left offset forwards, right offset backwards, mitred corners, square caps."""
        if self._polygon is not None:
            return self._polygon
        c = self.centre_line()
        pts = c[:, :2]
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9])
        pts = pts[keep]
        seg = np.diff(pts, axis=0)
        t = seg / np.linalg.norm(seg, axis=1)[:, None]
        n = np.column_stack([-t[:, 1], t[:, 0]])  # left normal of (x, z) travel
        hw = self.half_width_mm
        normals = np.vstack([n[:1], n[:-1] + n[1:], n[-1:]])
        normals /= np.linalg.norm(normals, axis=1)[:, None]
        nb = np.vstack([n[:1], n])  # normal of the segment before each vertex (first: its own)
        scale = hw / np.clip(np.sum(normals * nb, axis=1), 0.2, None)  # miter length
        left = pts + normals * scale[:, None]
        right = pts - normals * scale[:, None]
        # square caps: push the end edges out by half the width along the path
        left[0] -= t[0] * hw
        right[0] -= t[0] * hw
        left[-1] += t[-1] * hw
        right[-1] += t[-1] * hw
        poly = np.vstack([left, right[::-1]])
        object.__setattr__(self, "_polygon", poly)
        return poly

    def inside_corridor(self, points_mm) -> np.ndarray:
        """Ray casting (even-odd rule, as the paper): is each world point (N, 2) inside the corridor polygon?"""
        pts = np.atleast_2d(np.asarray(points_mm, dtype=float))
        return points_in_polygon(pts, self.corridor_polygon())


def points_in_polygon(pts: np.ndarray, poly: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """Even-odd ray casting: a horizontal ray from each point crosses the polygon's edges an odd number of times."""
    a = poly
    b = np.roll(poly, -1, axis=0)
    out = np.zeros(len(pts), dtype=bool)
    for i in range(0, len(pts), chunk):
        p = pts[i : i + chunk]
        px, pz = p[:, :1], p[:, 1:2]
        z_a, z_b = a[None, :, 1], b[None, :, 1]
        straddle = (z_a > pz) != (z_b > pz)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = a[None, :, 0] + (pz - z_a) * (b[None, :, 0] - a[None, :, 0]) / (z_b - z_a)
        hits = straddle & (px < x_cross)
        out[i : i + chunk] = (np.count_nonzero(hits, axis=1) % 2) == 1
    return out


# ---- parsing -------------------------------------------------------------------------------
#: physical ranges of a path task's numbers (tdscr_ctrl.schema: one validator, one error format)
_LENGTH = Range(0.0, 10000.0, "a length along a catheter's path, at most 10 m", low_open=True)
_COORD = Range(-10000.0, 10000.0, "a position in the base frame, within 10 m")
_ANGLE = Range(-3600.0, 3600.0, "a heading, within ten turns")
_SPEED = Range(0.0, 1000.0, "a tip speed, at most 1 m/s", low_open=True)


#: the rings' and the arch's sizes (mm, mm/s, deg) and their other numbers
_TASK_SIZE = Range(0.0, 10000.0, "a size of a task (mm, mm/s, deg), at most 1e4", low_open=True)
_TASK_NUMBER = Range(-10000.0, 10000.0, "a number of a task (mm, deg), within 1e4 in size")


def _num(path: str, key: str, v: Any, rng: Range | None = None, *, positive: bool = False) -> float:
    """A finite number of a task file inside ``rng`` (default: a size with ``positive``, else a number)."""
    return schema.number(path, key, v, rng or (_TASK_SIZE if positive else _TASK_NUMBER))


def _keys(path: str, table: Any, allowed: set[str], where: str, required: set[str]) -> None:
    schema.keys(path, table, required, allowed - required, where)


def parse(data: Mapping[str, Any], path: str = "<path>") -> PathTask:
    _keys(path, data, _TOP, "", {"kind", "name", "corridor_width_mm", "speed_mm_s", "start", "segment"})
    width = _num(path, "corridor_width_mm", data["corridor_width_mm"], _LENGTH)
    speed = _num(path, "speed_mm_s", data["speed_mm_s"], _SPEED)
    st = data["start"]
    _keys(path, st, _START, "start.", _START)
    x, z = _num(path, "start.x_mm", st["x_mm"], _COORD), _num(path, "start.z_mm", st["z_mm"], _COORD)
    segs = data["segment"]
    if not isinstance(segs, list) or not segs:
        raise DescriptionError(path, "segment", "a path needs at least one [[segment]] table")
    elements: list[PathElement] = []
    heading = None
    s0 = 0.0
    for i, sg in enumerate(segs, start=1):
        w = f"segment[{i}]."
        if not isinstance(sg, Mapping) or "type" not in sg:
            raise DescriptionError(path, w + "type", "missing (\"line\" or \"arc\")")
        if sg["type"] == "line":
            _keys(path, sg, _LINE, w, _LINE)
            L = _num(path, w + "length_mm", sg["length_mm"], _LENGTH)
            h = _num(path, w + "heading_deg", sg["heading_deg"], _ANGLE)
            e = PathElement("line", x, z, h, L, 0.0, s0)
        elif sg["type"] == "arc":
            _keys(path, sg, _ARC, w, {"type", "radius_mm", "turn_deg"})
            R = _num(path, w + "radius_mm", sg["radius_mm"], _LENGTH)
            turn = _num(path, w + "turn_deg", sg["turn_deg"], _ANGLE)
            if turn == 0.0 or abs(turn) >= 360.0:
                raise DescriptionError(path, w + "turn_deg", f"must be non-zero and below 360 deg in size, got {turn}")
            if "start_heading_deg" in sg:
                h = _num(path, w + "start_heading_deg", sg["start_heading_deg"], _ANGLE)
            elif heading is None:
                raise DescriptionError(path, w + "start_heading_deg", "the first segment's heading must be given")
            else:
                h = heading
            L = R * math.radians(abs(turn))
            e = PathElement("arc", x, z, h, L, math.copysign(1.0 / R, turn), s0)
        else:
            raise DescriptionError(path, w + "type", f"must be \"line\" or \"arc\", got {sg['type']!r}")
        elements.append(e)
        xe, ze, he = e.point(e.length_mm)
        x, z, heading = float(xe), float(ze), float(he)
        s0 += e.length_mm
    return PathTask(
        name=str(data["name"]),
        description=str(data.get("description", "")),
        corridor_width_mm=width,
        speed_mm_s=speed,
        elements=tuple(elements),
        layout=str(data.get("layout", "")),
        source=str(path),
    )


# ---- scoring ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class PathScore:
    """How a tip trajectory did on a path: the paper's metrics (sec. V-C) and ours.

    ``inside_pct``: % of samples inside the corridor polygon (ray casting, as the paper);
    ``outside_mae_mm`` / ``outside_max_mm``: mean / largest distance *beyond the corridor's
    edge* of the samples outside it (0 when none is); ``centre_mae_mm`` /
    ``centre_max_mm``: mean / largest distance to the centre line over all samples;
    heading error against the path tangent at the nearest centre-line point (corners
    blended over ``blend_mm``, as the reference).
    """

    samples: int
    inside_pct: float
    outside_samples: int
    outside_mae_mm: float
    outside_max_mm: float
    outside_centre_mae_mm: float
    centre_mae_mm: float
    centre_max_mm: float
    heading_mae_deg: float
    heading_max_deg: float
    heading_rms_deg: float

    def lines(self) -> list[str]:
        return [
            f"tip samples inside the corridor: {self.inside_pct:.2f} % of {self.samples} (ray casting)",
            f"samples outside: {self.outside_samples}; beyond the edge MAE {self.outside_mae_mm:.3f} mm, "
            f"max {self.outside_max_mm:.3f} mm (from the centre line: MAE {self.outside_centre_mae_mm:.3f} mm)",
            f"distance to the centre line: MAE {self.centre_mae_mm:.3f} mm, max {self.centre_max_mm:.3f} mm",
            f"heading error (path tangent): MAE {self.heading_mae_deg:.2f} deg, RMS {self.heading_rms_deg:.2f} deg, "
            f"max {self.heading_max_deg:.2f} deg",
        ]


def score_path(task: PathTask, xz_mm, heading_deg, blend_mm: float) -> PathScore:
    """Score tip samples (N, 2) world x_mm, z_mm with headings (N,) against the path (see :class:`PathScore`)."""
    pts = np.atleast_2d(np.asarray(xz_mm, dtype=float))
    h = np.asarray(heading_deg, dtype=float).reshape(-1)
    ok = np.all(np.isfinite(pts), axis=1) & np.isfinite(h)
    if not np.any(ok):
        raise InputError("no finite tip samples to score")
    pts, h = pts[ok], h[ok]
    inside = task.inside_corridor(pts)
    d, s = task.nearest(pts)
    href = task.heading_reference(s, blend_mm)
    he = np.abs((h - href + 180.0) % 360.0 - 180.0)
    out = ~inside
    beyond = np.maximum(d[out] - task.half_width_mm, 0.0)
    return PathScore(
        samples=int(len(pts)),
        inside_pct=100.0 * float(np.mean(inside)),
        outside_samples=int(np.count_nonzero(out)),
        outside_mae_mm=float(beyond.mean()) if beyond.size else 0.0,
        outside_max_mm=float(beyond.max()) if beyond.size else 0.0,
        outside_centre_mae_mm=float(d[out].mean()) if beyond.size else 0.0,
        centre_mae_mm=float(d.mean()),
        centre_max_mm=float(d.max()),
        heading_mae_deg=float(he.mean()),
        heading_max_deg=float(he.max()),
        heading_rms_deg=float(np.sqrt(np.mean(he**2))),
    )
