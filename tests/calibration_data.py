"""Test data for calibration that the simulated plant does not cover (an independent generator).

A truth description (any effects of the library) predicts what its camera reports on a
random sequence of settled poses (``calibration.predict.predict_rows``, i.e.
``effects.predict_measured``), then the camera adds seeded Gaussian noise, a share of
wild points, dropouts (NaN rows) and, optionally, an error that is *not* in the library.
Unlike the plant's Lissajous excitation the poses here are uniform random targets.
"""

from __future__ import annotations

import numpy as np

from tdscr_ctrl.calibration.predict import predict_rows
from tdscr_ctrl.data import MeasuredData


def random_poses(desc, n: int, seed: int, dt_s: float = 0.6, fraction: float = 0.9):
    rng = np.random.default_rng(seed)
    qmax = fraction * min(desc.q_bend_limit_mm(), desc.limits.q_mm[1])
    q = rng.uniform(-qmax, qmax, size=(n, 2))
    t = dt_s * (1 + np.arange(n)) + rng.uniform(0, 0.05, n)
    return t, q


def synthesize(truth, n: int, seed: int, *, noise_xy_mm=0.1, noise_phi_deg=0.5, outliers=0.0, nan_rows=0,
               extra=None, with_tension=False, outlier_sigmas=30.0, sampling="settled") -> MeasuredData:
    """Measured data of ``truth`` on ``n`` random poses; ``extra(t, q, pose) -> pose`` adds an
    out-of-library error to the camera pose (n, 3) before the noise. ``sampling="stream"``
    reads the drive sequence in row order only (a drifting tendon's friction does not follow
    its creep at the rows: the other physics a catheter may have, see calibration/sampling.py)."""
    t, q = random_poses(truth, n, seed)
    blank = MeasuredData(t, q, np.zeros(n), np.zeros(n), np.zeros(n))
    pred, _ = predict_rows(truth, blank, sampling=sampling)
    pose = pred.pose()
    if extra is not None:
        pose = extra(t, q, pose)
    rng = np.random.default_rng(seed + 1000)
    pose = pose + rng.normal(0.0, 1.0, (n, 3)) * np.array([noise_xy_mm, noise_xy_mm, noise_phi_deg])
    if outliers:
        k = int(round(outliers * n))
        idx = rng.choice(n, k, replace=False)
        pose[idx] += rng.normal(0.0, 1.0, (k, 3)) * outlier_sigmas * np.array([max(noise_xy_mm, 0.05)] * 2 + [max(noise_phi_deg, 0.25)])
    if nan_rows:
        idx = rng.choice(n, nan_rows, replace=False)
        pose[idx] = np.nan
    T = None
    if with_tension:
        from tdscr_ctrl.model import build_model
        from tdscr_ctrl.model.effects import predict_measured

        T = predict_measured(truth, build_model(truth), q, t)["T_N"]
    return MeasuredData(t, q, pose[:, 0], pose[:, 1], pose[:, 2], T_N=T, source=f"synthesize({truth.name}, seed {seed})")


def sinusoid_in_q1(amplitude_mm: float = 0.6, period_mm: float = 2.5):
    """Camera x error a sin(2 pi q1 / period): structure in q that no library effect has."""

    def extra(t, q, pose):
        out = pose.copy()
        out[:, 0] += amplitude_mm * np.sin(2 * np.pi * q[:, 0] / period_mm)
        return out

    return extra
