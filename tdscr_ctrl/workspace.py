"""Workspace and dexterity of the two-segment catheter (paper sec. IV-B, Fig. 6).

Definitions (the paper's): for each radial offset ``x`` of the tip, the workspace is the
set of tip orientations reachable with each segment within the bending limit and the
axial rotation allowed; dexterity = (measure of that set) / 360 deg. The tip's axial
position is free (insertion), so only (x, phi) matter.

Method (exact up to the sampling of headings):

- For a heading ``phi`` the segment angles lie on the line ``theta_I + theta_II = phi``
  inside the box ``|theta_j| <= limit``. ``x`` is continuous along that segment of line,
  so the offsets reachable with heading ``phi`` form one interval ``[x_min(phi), x_max(phi)]``.
  Each line is sampled (``samples`` points) and its extremes refined by a parabola
  through the best sample and its neighbours, re-evaluated in the model.
- Segment angles map to first-cell angles through the model's own chain (monotone
  per segment, tabulated); every (x, phi) used is an exact model output. Tendon motion
  directions are those of a tendon reaching its q from the straight catheter (sign q).
- Rotation by 180 deg maps (x, phi) to (-x, -phi); orientations are directions on the
  circle (phi and phi +- 360 are the same). So the set at offset x is
  ``{phi mod 360 : x in [x_min, x_max](phi)} U {-phi mod 360 : -x in [x_min, x_max](phi)}``,
  measured on cells of ``heading_step_deg``.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import casadi as ca
import numpy as np

from .conventions import MM_PER_M, wrap_deg
from .errors import InputError
from .ik.compiled import compile_function
from .ik.problem import LimitBox

#: The paper's statements about the prototype's workspace (sec. IV-B, Fig. 6).
PAPER_OFFSET_RANGE_MM = 60.0  # "radial offset range of the catheter tip is [-60, 60] mm"
PAPER_DEXTERITY_HALF_MM = 50.0  # "within [-50, 50] mm the dexterity exceeds 0.5"
PAPER_BEST_BAND_MM = (30.0, 45.0)  # "within [-45, -30] and [30, 45] mm the dexterity is the largest"
PAPER_BEST_RANGE_DEG = 210.0  # "... and the controllable orientation angle range is 210 deg"

TABLE_POINTS = 801  #: first-cell angle samples per segment and side for the theta -> tau table
CHUNK = 512  #: evaluations per call of the (compiled) batch function


@dataclass(frozen=True, eq=False)
class Workspace:
    """Workspace of a model. Headings are line values (deg); ``reach`` is on the circle cells."""

    model_name: str
    variant: str
    bending_limit_deg: float
    heading_deg: np.ndarray  # (H,) headings of the lines, [-2 limit, 2 limit]
    x_min_mm: np.ndarray  # (H,) offset interval of each heading
    x_max_mm: np.ndarray
    offsets_mm: np.ndarray  # (B,) offset bin centres
    cell_deg: np.ndarray  # (C,) centres of the orientation cells on the circle, [-180, 180)
    reach: np.ndarray  # (B, C) bool: orientation reachable at that offset with rotation
    range_deg: np.ndarray  # (B,) measure of the reachable orientations
    dexterity: np.ndarray  # (B,) range / 360
    heading_step_deg: float
    evaluations: int
    wrapped: bool = True  # headings beyond +-180 deg folded onto the circle (False: dropped)
    offset_step_mm: float = 1.0

    def refold(self, wrap: bool) -> "Workspace":
        """The same heading lines folded with or without wrapping headings beyond +-180 deg."""
        return fold(self.model_name, self.variant, self.bending_limit_deg, self.heading_deg, self.x_min_mm,
                    self.x_max_mm, self.heading_step_deg, self.offset_step_mm, wrap, self.evaluations)

    @property
    def max_offset_mm(self) -> float:
        """Largest |x| the tip reaches (any heading), from the line extremes."""
        return float(max(np.max(self.x_max_mm), -np.min(self.x_min_mm)))

    def reachable_without_rotation(self, x_mm: float) -> np.ndarray:
        """Headings (line values, deg) reachable at offset ``x_mm`` with no rotation."""
        return self.heading_deg[(self.x_min_mm <= x_mm) & (x_mm <= self.x_max_mm)]

    def band(self, threshold: float) -> tuple[float, float]:
        """The contiguous offset interval around 0 where dexterity > threshold (bin centres)."""
        ok = self.dexterity > threshold
        i0 = int(np.argmin(np.abs(self.offsets_mm)))
        if not ok[i0]:
            return (float("nan"), float("nan"))
        lo = hi = i0
        while lo > 0 and ok[lo - 1]:
            lo -= 1
        while hi < len(ok) - 1 and ok[hi + 1]:
            hi += 1
        return float(self.offsets_mm[lo]), float(self.offsets_mm[hi])

    def summary(self) -> dict:
        """Figures to set next to the paper's statements."""
        best = float(np.max(self.range_deg))
        near = self.offsets_mm[self.range_deg >= best - 2 * self.heading_step_deg]
        a, b = PAPER_BEST_BAND_MM
        in_band = (np.abs(self.offsets_mm) >= a) & (np.abs(self.offsets_mm) <= b)
        reached = self.offsets_mm[self.range_deg > 0]
        return {
            "offset_range_mm": (float(reached.min()), float(reached.max())) if reached.size else (np.nan, np.nan),
            "max_offset_mm": self.max_offset_mm,
            "dexterity_above_half_mm": self.band(0.5),
            "max_range_deg": best,
            "max_range_at_abs_offset_mm": (float(np.min(np.abs(near))), float(np.max(np.abs(near)))),
            "range_deg_at_30_45_mm": (float(np.min(self.range_deg[in_band])), float(np.max(self.range_deg[in_band])))
            if in_band.any() else (np.nan, np.nan),
            "range_deg_at_0_mm": float(self.range_deg[int(np.argmin(np.abs(self.offsets_mm)))]),
        }


class _Evaluator:
    """Batched (x_mm, phi_deg, theta_1, theta_2) of first-cell angles, in chunks of CHUNK."""

    def __init__(self, model, p, compiled: bool):
        tau, s, pp = ca.SX.sym("tau", 2), ca.SX.sym("s", 2), ca.SX.sym("p", len(model.p_nominal))
        c = model.chain(tau=tau, s=s, p=pp)
        pose, total = c["pose"], c["total_angle"]
        f = ca.Function("ws_point", [tau, s, pp], [ca.vertcat(pose[0], pose[2], total)], {"cse": True})
        fm = ca.Function("ws_batch", [(t := ca.MX.sym("tau", 2, CHUNK)), (ss := ca.MX.sym("s", 2, CHUNK)),
                                      (pm := ca.MX.sym("p", len(model.p_nominal)))],
                         [f.map(CHUNK)(t, ss, ca.repmat(pm, 1, CHUNK))])
        self.fn = compile_function(fm, purpose=f"workspace sweep of {model.desc.name}/{model.variant}", enabled=compiled)
        self.p = np.asarray(p, dtype=float)
        self.count = 0

    def __call__(self, tau: np.ndarray) -> np.ndarray:
        """tau (N, 2) rad -> (N, 4): x_mm, phi_deg, theta_1 rad, theta_2 rad; directions sign(tau)."""
        n = tau.shape[0]
        out = np.empty((n, 4))
        for a in range(0, n, CHUNK):
            blk = tau[a:a + CHUNK]
            m = blk.shape[0]
            t = np.zeros((2, CHUNK))
            t[:, :m] = blk.T
            s = np.where(t < 0, -1.0, 1.0)
            r = self.fn(t, s, self.p)[0].reshape(4, CHUNK, order="F")
            out[a:a + m] = r[:, :m].T
        self.count += n
        out[:, 0] *= MM_PER_M
        out[:, 1] = np.degrees(out[:, 1])
        return out


def compute_workspace(model, *, heading_step_deg: float = 0.5, samples: int = 61, offset_step_mm: float = 1.0,
                      p=None, compiled: bool = True, wrap: bool = True,
                      progress: Callable[[float], None] | None = None) -> Workspace:
    """Workspace and dexterity of ``model`` (see module docstring). ``progress(fraction)`` is called as it goes."""
    if model.nseg != 2:
        raise InputError(f"the workspace needs a two-segment catheter; {model.desc.name} has {model.nseg}")
    if not (heading_step_deg > 0 and 360.0 / heading_step_deg == round(360.0 / heading_step_deg)):
        raise InputError(f"heading_step_deg must divide 360, got {heading_step_deg}")
    if samples < 5 or offset_step_mm <= 0:
        raise InputError("samples must be >= 5 and offset_step_mm > 0")
    pp = model.p_nominal if p is None else np.asarray(p, dtype=float)
    ev = _Evaluator(model, pp, compiled)
    tmax = np.radians(model.desc.bending_limit_deg)
    # theta -> tau per segment: the chain's own total angle, monotone in tau (directions sign(tau))
    box = LimitBox(model)
    lo_neg, _ = box.box([-1, -1], pp)
    _, hi_pos = box.box([1, 1], pp)
    tables = []
    for j in range(2):
        taus = np.concatenate([np.linspace(lo_neg[j], 0.0, TABLE_POINTS)[:-1], np.linspace(0.0, hi_pos[j], TABLE_POINTS)])
        t2 = np.zeros((taus.size, 2))
        t2[:, j] = taus
        th = ev(t2)[:, 2 + j]
        if np.any(np.diff(th) <= 0):
            raise InputError(f"segment {j + 1}: bending angle is not monotone in the tendon angle; cannot tabulate")
        tables.append((th, taus))

    def to_tau(theta1, theta2):
        out = np.empty((theta1.size, 2))
        for j, th in enumerate((theta1, theta2)):
            tt, ta = tables[j]
            out[:, j] = np.interp(np.clip(th, tt[0], tt[-1]), tt, ta)
        return out

    n_lines = int(round(2 * 2 * model.desc.bending_limit_deg / heading_step_deg)) + 1
    headings = np.linspace(-2 * model.desc.bending_limit_deg, 2 * model.desc.bending_limit_deg, n_lines)
    xmin, xmax = np.empty(n_lines), np.empty(n_lines)
    batch = max(1, 4096 // samples)
    for a in range(0, n_lines, batch):
        ph = np.radians(headings[a:a + batch])
        lo = np.maximum(-tmax, ph - tmax)
        hi = np.minimum(tmax, ph + tmax)
        u = np.linspace(0.0, 1.0, samples)
        th1 = lo[:, None] + (hi - lo)[:, None] * u[None, :]
        th2 = ph[:, None] - th1
        pts = ev(to_tau(th1.ravel(), th2.ravel()))
        x = pts[:, 0].reshape(th1.shape)
        ref_th1, ref_th2 = [], []
        for sign in (+1, -1):
            k = np.argmax(sign * x, axis=1)
            # parabola through the best sample and its neighbours (interior only)
            kk = np.clip(k, 1, samples - 2)
            rows = np.arange(th1.shape[0])
            y0, y1, y2 = (sign * x[rows, kk + o] for o in (-1, 0, 1))
            den = y0 - 2 * y1 + y2
            off = np.where((k == kk) & (den < 0), 0.5 * (y0 - y2) / np.where(den < 0, den, -1.0), 0.0)
            h = (hi - lo) / (samples - 1)
            t1 = th1[rows, kk] + off * h
            ref_th1.append(t1)
            ref_th2.append(ph - t1)
        ref = ev(to_tau(np.concatenate(ref_th1), np.concatenate(ref_th2)))[:, 0]
        m = th1.shape[0]
        xmax[a:a + m] = np.maximum(x.max(axis=1), ref[:m])
        xmin[a:a + m] = np.minimum(x.min(axis=1), ref[m:])
        if progress is not None:
            progress(min(1.0, (a + m) / n_lines))

    return fold(model.desc.name, model.variant, model.desc.bending_limit_deg, headings, xmin, xmax,
                heading_step_deg, offset_step_mm, wrap, ev.count)


def fold(model_name: str, variant: str, limit_deg: float, headings, xmin, xmax, heading_step_deg: float,
         offset_step_mm: float, wrap: bool = True, evaluations: int = 0) -> Workspace:
    """Orientation sets per offset bin from the heading lines' offset intervals, rotation allowed.

    ``wrap=False`` drops headings outside [-180, 180) instead of folding them onto the circle
    (for comparison with a reading of the paper that only counts those).
    """
    n_cells = int(round(360.0 / heading_step_deg))
    cell = -180.0 + heading_step_deg * np.arange(n_cells)
    cell_of = lambda phi: np.round((wrap_deg(phi) + 180.0) / heading_step_deg).astype(int) % n_cells  # noqa: E731
    span = np.ceil(max(np.max(xmax), -np.min(xmin)) / offset_step_mm) * offset_step_mm
    offsets = np.arange(-span, span + 0.5 * offset_step_mm, offset_step_mm)
    reach = np.zeros((offsets.size, n_cells), dtype=bool)
    c_pos, c_neg = cell_of(headings), cell_of(-headings)
    inside = np.ones(headings.size, dtype=bool) if wrap else (headings >= -180.0) & (headings < 180.0)
    inside_neg = np.ones(headings.size, dtype=bool) if wrap else (-headings >= -180.0) & (-headings < 180.0)
    for i, x0 in enumerate(offsets):
        direct = (xmin <= x0) & (x0 <= xmax) & inside  # heading phi at +x0
        mirrored = (xmin <= -x0) & (-x0 <= xmax) & inside_neg  # heading phi at -x0, rotated: -phi at +x0
        reach[i, c_pos[direct]] = True
        reach[i, c_neg[mirrored]] = True
    rng = reach.sum(axis=1) * heading_step_deg
    return Workspace(
        model_name=model_name, variant=variant, bending_limit_deg=limit_deg, heading_deg=headings, x_min_mm=xmin,
        x_max_mm=xmax, offsets_mm=offsets, cell_deg=cell, reach=reach, range_deg=rng, dexterity=rng / 360.0,
        heading_step_deg=heading_step_deg, evaluations=evaluations, wrapped=wrap, offset_step_mm=offset_step_mm,
    )


def intervals_deg(ws: Workspace, i: int) -> list[tuple[float, float]]:
    """Reachable orientation intervals (deg, on [-180, 180)) at offset bin ``i``."""
    r = ws.reach[i]
    if r.all():
        return [(-180.0, 180.0)]
    h = ws.heading_step_deg
    out = []
    n = r.size
    start = int(np.argmin(r))  # begin at an unreachable cell so intervals do not wrap mid-way
    k = 0
    while k < n:
        idx = (start + k) % n
        if r[idx]:
            a = idx
            while k < n and r[(start + k) % n]:
                k += 1
            b = (start + k - 1) % n
            out.append((float(ws.cell_deg[a] - h / 2), float(ws.cell_deg[b] + h / 2)))
        else:
            k += 1
    return out


def write_csv(ws: Workspace, path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["offset_mm", "range_deg", "dexterity", "intervals_deg"])
        for i, x in enumerate(ws.offsets_mm):
            iv = ";".join(f"{a:.1f}..{b:.1f}" for a, b in intervals_deg(ws, i))
            w.writerow([f"{x:.3f}", f"{ws.range_deg[i]:.2f}", f"{ws.dexterity[i]:.4f}", iv])


def plot(ws: Workspace, path: Path) -> None:
    """Fig. 6 (b, c) for our model: reachable (offset, orientation) set and dexterity, paper marks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.8))
    h = ws.heading_step_deg
    a.imshow(ws.reach.T, origin="lower", aspect="auto", cmap="Blues",
             extent=[ws.offsets_mm[0], ws.offsets_mm[-1], -180 - h / 2, 180 - h / 2])
    a.set_xlabel("radial offset x (mm)")
    a.set_ylabel("tip orientation phi (deg)")
    a.set_title(f"workspace, rotation allowed, each segment <= {ws.bending_limit_deg:g} deg")
    for v in (-PAPER_OFFSET_RANGE_MM, PAPER_OFFSET_RANGE_MM):
        a.axvline(v, color="tab:red", ls="--", lw=1)
    a.text(PAPER_OFFSET_RANGE_MM, 170, " paper: +-60 mm", color="tab:red", fontsize=8, va="top")
    b.plot(ws.offsets_mm, ws.dexterity, color="tab:blue", label=f"our model ({ws.model_name}, {ws.variant})")
    b.axhline(0.5, color="gray", lw=0.8)
    b.axhline(PAPER_BEST_RANGE_DEG / 360.0, color="tab:red", ls=":", lw=1, label="paper: 210 deg at |x| 30-45 mm")
    b.axvspan(-PAPER_DEXTERITY_HALF_MM, PAPER_DEXTERITY_HALF_MM, color="tab:red", alpha=0.06,
              label="paper: dexterity > 0.5 within +-50 mm")
    for sgn in (-1, 1):
        b.axvspan(sgn * PAPER_BEST_BAND_MM[0], sgn * PAPER_BEST_BAND_MM[1], color="tab:orange", alpha=0.12)
    b.set_xlabel("radial offset x (mm)")
    b.set_ylabel("dexterity = orientation range / 360 deg")
    b.set_ylim(0, 1.05)
    b.legend(fontsize=8, loc="lower center")
    b.set_title("dexterity (paper Fig. 6c)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
