"""Read a recording back: summary, a plot, and its measured data exported as CSV."""
import sys

import numpy as np

import tdscr_ctrl as td

if len(sys.argv) > 1:
    path = sys.argv[1]  # any logs/*.rrd
else:  # make a short one first
    model = td.load_model()
    plan = td.plan(model, [(20.0, 30.0)], settle_s=1.0)
    path = td.closed_loop(model, plan, duration_s=2.0, logs="logs").recording

run = td.read_run(path)
print(f"{path}: {len(run)} steps over {run.t_s[-1]:.2f} s, task {run.task_name!r}, ended: {run.status}")
print(f"camera: {run.camera_valid.sum()} samples, {run.camera_rejected_flag.sum()} rejected by the filter")
both = run.has_truth & run.has_estimate  # steps with the filter's estimate and the simulation's truth
err = np.linalg.norm(run.estimate_pose[both, :2] - run.truth[both, :2], axis=1)
print(f"filter vs truth: median {np.median(err):.4f} mm, max {err.max():.4f} mm")
print("plot:", td.plot_run(run, "run.png"))
print("measured data:", td.export_csv(run, "run.csv"))  # encoders + camera, CONVENTIONS format (calibrate reads it)
