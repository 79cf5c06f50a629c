"""A PNG of a plan: the path with its corridor and the planned tip, the inputs, errors along the path."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..model.catheter import CatheterModel
from .moves import model_reference
from .settings import PlanResult


def plot_plan(result: PlanResult, task, out_path: str | Path, model: CatheterModel | None = None) -> Path:
    """PNG: the path with its corridor and the planned tip; the inputs over time; errors along the path.

    Drawn on a bare Agg figure with fixed margins (no pyplot, no tight layout: each cost about
    a second of a plan's start-up; the figure does not depend on the screen)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    tr = result.trajectory
    fig = Figure(figsize=(16, 5.5))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3)
    fig.subplots_adjust(left=0.045, right=0.955, bottom=0.1, top=0.93, wspace=0.28)
    ax = axes[0]
    if hasattr(task, "corridor_polygon"):
        poly = task.corridor_polygon()
        ax.fill(poly[:, 0], poly[:, 1], color="0.85", label=f"corridor {task.corridor_width_mm:g} mm")
        c = task.centre_line()
        ax.plot(c[:, 0], c[:, 1], "k-", lw=0.8, label="centre line")
    fol = np.array([ph == "follow" for ph in tr.phase])
    ax.plot(tr.ref[fol, 0], tr.ref[fol, 1], "b.", ms=2, label="planned tip reference")
    ax.plot(tr.ref[~fol, 0], tr.ref[~fol, 1], ".", color="tab:orange", ms=2, label="approach / settle / hold")
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z = y + ins (mm)")
    ax.set_title(f"{tr.name}: plan ({result.status})")
    ax.legend(fontsize=8, loc="best")
    ax = axes[1]
    for j, lab in enumerate(("q1 (mm)", "q2 (mm)")):
        ax.plot(tr.t_s, tr.u[:, j], label=lab)
    ax.plot(tr.t_s, tr.u[:, 3] / 10.0, label="ins / 10 (mm)")
    ax.plot(tr.t_s, tr.u[:, 2] / 10.0, label="rot / 10 (deg)")
    ax.set_xlabel("t (s)")
    ax.set_title("planned inputs")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[2]
    ax.plot(tr.t_s, tr.ref[:, 2], label="heading reference (deg)")
    if model is not None:
        tip = model_reference(model, tr.u, tr.dirs)
        ax.plot(tr.t_s, tip[:, 2], "--", label="planned tip heading, model (deg)")
        if hasattr(task, "nearest"):
            d, _ = task.nearest(tip[fol, :2])
            ax2 = ax.twinx()
            ax2.plot(tr.t_s[fol], d, "r-", lw=0.7)
            ax2.set_ylabel("planned tip to the centre line (mm)", color="r")
    ax.set_xlabel("t (s)")
    if math.isfinite(result.max_centre_distance_mm):
        what = f"max distance to the centre line {result.max_centre_distance_mm:.4f} mm"
    else:  # waypoint plans (rings, arch): no centre line
        what = f"max distance to the targets {result.max_position_error_mm:.3f} mm"
    ax.set_title(f"{what}, max heading error {result.max_heading_error_deg:.2f} deg", fontsize=9)
    ax.legend(fontsize=8, loc="lower left")
    ax.grid(alpha=0.3)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, dpi=110)
    return out_path
