"""The effects of the simulated plant, one panel each: ``python -m tdscr_ctrl.plant.figure OUT.png``.

Every curve is simulated when the figure is made: each effect plant of models/plants/
(one effect alone) against the ideal plant, driven through the raw simulated drive
with slow ramps (quasi-static), truth read from the plant. Used in docs/plant.md.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from ..signals import Setpoint
from . import load_plant

PLANTS_DIR = Path(__file__).resolve().parents[2] / "models" / "plants"


def _sweep(plant, path_mm, speed_mm_s=2.0):
    """Drive the raw drive along ``path_mm`` (K, 2) at ``speed_mm_s``; drive q and truth pose per step."""

    plant.reset()
    qs, poses = [], []
    prev = np.zeros(2)
    for target in np.asarray(path_mm, float):
        n = max(int(np.ceil(np.max(np.abs(target - prev)) / (speed_mm_s * plant.dt_s))), 1)
        for i in range(1, n + 1):
            sp = prev + (target - prev) * i / n
            plant.actuator.send(Setpoint((float(sp[0]), float(sp[1]))))
            plant.actuator.wait_until(plant.t_s + plant.dt_s)
            qs.append(plant.drive_positions()[:2])
            poses.append(plant.truth_pose())
        prev = target
    return np.array(qs), np.array(poses)


def make_figure(out: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    rate = 100.0
    P = {n: load_plant(PLANTS_DIR / f"{n}.toml", control_rate_hz=rate) for n in
         ("ideal", "backlash", "compliance", "coupling", "tip_load", "drift", "camera_misalignment")}
    fig, ax = plt.subplots(2, 3, figsize=(13, 8))

    loop = [[3.0, 0.0], [-3.0, 0.0], [3.0, 0.0]]
    for name, style in (("ideal", "k-"), ("backlash", "C3-")):
        q, pose = _sweep(P[name], loop)
        ax[0, 0].plot(q[:, 0], pose[:, 2], style, lw=1, label=name)
    ax[0, 0].set(xlabel="drive q1 (mm)", ylabel="tip phi (deg)", title="backlash (0.1 mm, tendon 1): dead band at reversals")
    a = ax[0, 0].inset_axes([0.58, 0.08, 0.38, 0.38])
    for name, style in (("ideal", "k-"), ("backlash", "C3-")):
        q, pose = _sweep(P[name], loop)
        a.plot(q[:, 0], pose[:, 2], style, lw=1)
    a.set(xlim=(2.6, 3.05), ylim=(103, 125))
    a.tick_params(labelsize=7)
    ax[0, 0].legend(loc="upper left")

    ramp = [[3.5, 0.0], [0.0, 0.0]]
    for name, style in (("ideal", "k-"), ("compliance", "C0-")):
        q, pose = _sweep(P[name], ramp)
        ax[0, 1].plot(q[:, 0], pose[:, 2], style, lw=1, label=name)
    ax[0, 1].set(xlabel="drive q1 (mm)", ylabel="tip phi (deg)",
                 title="compliance: stretch c*T lost from the bending")
    ax[0, 1].legend()

    n1 = P["ideal"].truth.segments[0].cells
    for name, style in (("ideal", "k-"), ("coupling", "C2-")):
        p = P[name]
        p.reset()
        p.actuator.send(Setpoint((0.0, -3.5)))  # settle at the start, then sweep up (one direction)
        p.actuator.wait_until(1.0)
        xs, th = [], []
        for q2 in np.linspace(-3.5, 3.5, 36):
            p.actuator.send(Setpoint((0.0, float(q2))))
            p.actuator.wait_until(p.t_s + 0.3)
            sh = p.truth_shape_mm()
            d = sh[n1] - sh[n1 - 1]
            xs.append(q2)
            th.append(np.degrees(np.arctan2(d[0], d[1])))
        ax[0, 2].plot(xs, th, style, label=name)
    ax[0, 2].set(xlabel="q2 (mm), q1 = 0, pulled in from -3.5 mm", ylabel="segment I end angle (deg)",
                 title="coupling: distal tension bends segment I")
    ax[0, 2].legend()

    for name, style in (("ideal", "k-"), ("tip_load", "C1-")):
        p = P[name]
        for q in ((0.0, 0.0), (1.5, 1.0), (-2.0, 2.5)):
            p.reset()
            p.actuator.send(Setpoint(q))
            p.actuator.wait_until(1.0)
            sh = p.truth_shape_mm()
            ax[1, 0].plot(sh[:, 0], sh[:, 1], style, lw=1, label=name if q == (0.0, 0.0) else None)
    ax[1, 0].annotate("", xytext=(0, 74), xy=(8, 74), arrowprops={"arrowstyle": "->", "color": "C1"})
    ax[1, 0].set(xlabel="x (mm)", ylabel="y (mm)", title="tip load (1 mN along +x): deflection along +x", aspect="equal")
    ax[1, 0].legend()

    for name, style in (("ideal", "k-"), ("drift", "C4-")):
        p = P[name]
        p.reset()
        p.actuator.send(Setpoint((1.0, 0.5)))
        t, phi = [], []
        for k in range(1, 301):
            p.actuator.wait_until(0.1 * k)
            t.append(p.t_s)
            phi.append(p.truth_pose()[2])
        ax[1, 1].plot(t, phi, style, label=name)
    ax[1, 1].set(xlabel="t (s), constant command (1, 0.5) mm", ylabel="tip phi (deg)",
                 title="drift (5 um/s, tendon 1): slow change, encoders still")
    ax[1, 1].legend()

    p = P["camera_misalignment"]
    p.reset()
    q, pose = _sweep(p, [[3.0, -2.0], [-3.0, 2.0]])
    cam = np.array([s.pose() for s in p.camera.poll(p.t_s)])
    truth = np.array([tp for _, tp, _ in p.frame_truth])[: len(cam)]
    ax[1, 2].plot(truth[:, 0], truth[:, 1], "k.", ms=3, label="true tip (base frame)")
    ax[1, 2].plot(cam[:, 0], cam[:, 1], "C5.", ms=3, label="camera")
    ax[1, 2].set(xlabel="x (mm)", ylabel="y (mm)", title="camera misalignment: 3 deg, x1.02, (0.8, -0.5) mm",
                 aspect="equal")
    ax[1, 2].legend()
    for a in ax.ravel():
        a.grid(alpha=0.3)
        a.title.set_fontsize(9)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


if __name__ == "__main__":
    print(make_figure(sys.argv[1] if len(sys.argv) > 1 else "plant_effects.png"))
