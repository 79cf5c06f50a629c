"""One PNG of a recorded run: tip pose (reference, truth, estimate, camera), errors, solver time."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .read import RunData


def plot_run(run: RunData, out: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    t = run.t_s
    fig, axes = plt.subplots(5, 1, figsize=(10, 12), sharex=True)
    cam_t = run.camera_t_taken_s
    ok = run.camera_valid & ~run.camera_rejected_flag
    rej = run.camera_valid & run.camera_rejected_flag
    for k, (ax, name) in enumerate(zip(axes[:3], ("x_mm", "y_mm", "phi_deg"))):
        if run.has_reference.any():
            ax.plot(t[run.has_reference], run.reference[run.has_reference, k], "k--", lw=1, label="reference")
        if run.has_truth.any():
            ax.plot(t[run.has_truth], run.truth[run.has_truth, k], color="tab:green", lw=1.2, label="truth")
        if run.has_estimate.any():
            m = run.has_estimate
            ax.plot(t[m], run.estimate_pose[m, k], color="tab:blue", lw=1, label="estimate")
            ax.fill_between(t[m], run.estimate_pose[m, k] - 2 * run.estimate_std[m, k],
                            run.estimate_pose[m, k] + 2 * run.estimate_std[m, k], color="tab:blue", alpha=0.15, lw=0)
            ax.plot(t[m], run.estimate_model_pose[m, k], color="tab:gray", lw=0.8, label="model (encoders)")
        if ok.any():
            ax.plot(cam_t[ok], run.camera_pose[ok, k], ".", color="tab:orange", ms=3, label="camera (t_taken)")
        if rej.any():
            ax.plot(cam_t[rej], run.camera_pose[rej, k], "x", color="tab:red", ms=5, label="camera, rejected")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=7, ncol=3, loc="best")
    ax = axes[3]
    if run.has_tip_error.any():
        ax.plot(t[run.has_tip_error], run.tip_error_mm[run.has_tip_error], color="tab:purple", lw=1, label="tip error mm")
    if run.has_heading_error.any():
        ax.plot(t[run.has_heading_error], np.abs(run.heading_error_deg[run.has_heading_error]), color="tab:brown",
                lw=1, label="|heading error| deg")
    ax.set_ylabel("error")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax = axes[4]
    if run.has_solver.any():
        ax.plot(t[run.has_solver], run.solver_step_time_ms[run.has_solver], lw=0.8, label="step")
        ax.plot(t[run.has_solver], run.solver_qp_time_ms[run.has_solver], lw=0.8, label="QP")
        holds = np.array([s is not None and s.startswith("hold") for s in run.solver_status])
        if holds.any():
            ax.plot(t[holds], run.solver_step_time_ms[holds], "rv", ms=4, label="hold")
        ax.legend(fontsize=7)
    ax.set_ylabel("solver ms")
    ax.set_xlabel("sim time s")
    ax.grid(alpha=0.3)
    fig.suptitle(f"{run.task_name or run.path.name}  ({len(run)} steps, {run.status})", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
