"""The noise floor: from the sensor description, from repeated rows, from differences along slow motion."""

from __future__ import annotations

import numpy as np
import pytest

from tdscr_ctrl.calibration.noise_floor import from_differences, from_repeated_rows, noise_floor, verdict
from tdscr_ctrl.data import MeasuredData
from tdscr_ctrl.sensor_spec import CameraSpec, SensorSpec


def _smooth_pose(q):
    """A smooth, strongly varying tip pose of the readings (mm, deg): tens of mm over the stroke."""
    return np.column_stack([12 * np.sin(0.4 * q[:, 0]) + 3 * q[:, 1], 40 - q[:, 0] ** 2, 8 * q[:, 0] + 5 * q[:, 1]])


def _data(q, t, sigma_xy, sigma_phi, seed):
    rng = np.random.default_rng(seed)
    pose = _smooth_pose(q) + rng.normal(size=(len(t), 3)) * [sigma_xy, sigma_xy, sigma_phi]
    return MeasuredData(t, q, pose[:, 0], pose[:, 1], pose[:, 2])


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_repeated_rows_give_the_camera_noise(seed):
    # a camera stream: each pose held for 6 frames (identical encoder readings), 60 poses
    rng = np.random.default_rng(seed)
    q = np.repeat(rng.uniform(-4, 4, (60, 2)), 6, axis=0)
    t = np.arange(len(q)) / 30.0
    est = from_repeated_rows(_data(q, t, 0.07, 0.4, seed))
    assert est is not None and est.method == "repeated"
    assert est.pos_mm == pytest.approx(0.07, rel=0.15)
    assert est.ang_deg == pytest.approx(0.4, rel=0.2)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_differences_along_slow_motion_give_the_camera_noise(seed):
    # a slow sweep at 30 frames/s, 1.2 mm/s: the pose changes by up to ~0.5 mm per frame, far above the noise
    t = np.arange(900) / 30.0
    q = np.column_stack([4 * np.sin(0.3 * t), 3 * np.cos(0.2 * t)])
    est = from_differences(_data(q, t, 0.05, 0.3, seed))
    assert est is not None and est.method == "differences"
    assert est.pos_mm == pytest.approx(0.05, rel=0.2)
    assert est.ang_deg == pytest.approx(0.3, rel=0.2)


def test_fast_random_poses_give_no_estimate_from_the_data():
    rng = np.random.default_rng(4)
    q = rng.uniform(-4, 4, (200, 2))
    nf = noise_floor(_data(q, np.arange(200) * 0.6, 0.1, 0.5, 4))
    assert nf.repeated is None and nf.differences is None and nf.floor is None
    with_spec = noise_floor(_data(q, np.arange(200) * 0.6, 0.1, 0.5, 4), SensorSpec(camera=CameraSpec(noise_xy_mm=0.05)))
    assert with_spec.floor.method == "sensor" and with_spec.floor.pos_mm == 0.05


def test_verdict_says_not_explained_above_the_floor():
    rng = np.random.default_rng(5)
    spec = noise_floor(MeasuredData(np.zeros(1), np.zeros((1, 2)), *np.zeros((3, 1))), SensorSpec()).floor
    at_floor = rng.normal(size=(300, 3)) * [0.1, 0.1, 0.5]
    v = verdict(at_floor, spec, (0.1, 0.5))
    assert v["explained"] is True and "explained (at the noise floor)" in v["text"]
    big = at_floor + np.column_stack([0.8 * np.sin(np.arange(300)), np.zeros(300), np.zeros(300)])
    v = verdict(big, spec, (0.1, 0.5))
    assert v["explained"] is False and "not explained" in v["text"] and v["pos_ratio"] > 2
