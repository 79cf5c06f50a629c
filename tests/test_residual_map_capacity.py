"""The camera map's capacity (degree, ridge, channels) chosen leave-one-training-block-out, and the
fit's second start from a bound it stopped on (fast: no model is built)."""

import numpy as np

from tdscr_ctrl.calibration.fit import stuck_on_bound
from tdscr_ctrl.calibration.holdout import time_blocks
from tdscr_ctrl.calibration.locate import InputTest
from tdscr_ctrl.calibration.residual_fit import camera_capacity, fit_map, map_correction
from tdscr_ctrl.calibration.structure import Gain

SIGMA = np.array([0.05, 0.05, 0.25])
PAIR = InputTest(("x_mm", "y_mm"), "smooth", Gain(0, 0, 0, 0), 0, 0, True)


def _tri(x):
    return 2.0 * np.abs(2.0 * (x - np.floor(x + 0.5))) - 1.0


def _path(n=120):
    """Tip positions (mm) of a two-arc catheter along a Lissajous path of its two bendings, in time order:
    a curved workspace of ~120 x 90 mm, each time block a stretch of the path."""
    s = np.linspace(0.0, 1.0, n, endpoint=False)
    th1, th2 = 1.0 * _tri(2.0 * s), 1.4 * _tri(3.0 * s + 0.1)
    x = 40 * np.sin(th1) + 40 * np.sin(th1 + th2)
    y = 40 * np.cos(th1) + 40 * np.cos(th1 + th2) - 20
    return np.column_stack([x, y]), np.column_stack([2.5 * _tri(2.0 * s), 3.0 * _tri(3.0 * s + 0.1)])


def _lens_residual(p, k1=-0.005, radius=40.0, centre=(3.0, 45.0)):
    """What a radial distortion about ``centre`` leaves after the best affine correction (a camera frame
    effect takes that part): a smooth, cubic field over the image."""
    d = p - np.asarray(centre)
    field = k1 / radius**2 * d * np.sum(d * d, axis=1, keepdims=True)
    A = np.column_stack([np.ones(len(p)), p])
    return field - A @ np.linalg.lstsq(A, field, rcond=None)[0]


def _held_out_mae(seed, choose: bool):
    rng = np.random.default_rng(seed)
    p, q = _path()
    n = len(p)
    truth = np.zeros((n, 3))
    truth[:, :2] = _lens_residual(p)
    resid = truth + rng.normal(size=(n, 3)) * SIGMA  # measured - predicted of a physics without the field
    pose = np.column_stack([p, np.zeros(n)])
    dirs = np.ones((n, 2))
    split = time_blocks(np.ones(n, dtype=bool))
    blocks = split.block_rows(held_out=False)
    if choose:
        cap = camera_capacity(PAIR, q, dirs, resid, pose, blocks, SIGMA)
        m = fit_map(PAIR, q, dirs, resid, split.train, cap.channels, pose, cap.degree, cap.ridge)
    else:  # a fixed capacity: degree 4, almost no ridge
        m = fit_map(PAIR, q, dirs, resid, split.train, np.array([True, True, False]), pose)
    h = split.held_out
    after = resid[h, :2] - map_correction(m, q, dirs, pose=pose)[h, :2]
    return float(np.mean(np.hypot(*resid[h, :2].T))), float(np.mean(np.hypot(*after.T))), \
        float(np.mean(np.hypot(*(resid - truth)[h, :2].T)))


SEEDS = range(8)


def test_a_lens_like_field_in_x_y_is_halved_by_the_map_on_held_out_blocks():
    """On 120 poses of a path, three time blocks held out (each a stretch of the path the map must reach
    into): the map whose capacity the training blocks chose halves the held-out MAE in at least 6 of 8
    noise seeds, and in the median; a fixed high-capacity map (degree 4, ridge 1e-6) does not (2 of 8)."""
    chosen, fixed = [], []
    for seed in SEEDS:
        before, after, noise = _held_out_mae(seed, choose=True)
        assert before > 4 * noise  # the field is there
        chosen.append(after / before)
        fixed.append(_held_out_mae(seed, choose=False)[1] / before)
    assert sum(r <= 0.5 for r in chosen) >= 6 and np.median(chosen) <= 0.5, np.round(chosen, 3)
    assert np.median(fixed) > 0.5 and np.median(chosen) < np.median(fixed), (np.round(chosen, 3), np.round(fixed, 3))


def test_a_channel_without_structure_is_not_corrected():
    rng = np.random.default_rng(3)
    p, q = _path()
    n = len(p)
    resid = rng.normal(size=(n, 3)) * SIGMA
    resid[:, 0] += _lens_residual(p)[:, 0] * 3  # x only
    split = time_blocks(np.ones(n, dtype=bool))
    cap = camera_capacity(PAIR, q, np.ones((n, 2)), resid, np.column_stack([p, np.zeros(n)]),
                          split.block_rows(held_out=False), SIGMA)
    assert cap.channels[0] and not cap.channels[2]
    assert cap.cv_map[0] < cap.cv_none[0]


def test_stuck_on_bound_names_only_a_bound_the_cost_falls_away_from():
    lb, ub = np.array([0.0, -1.0, 0.0, -5.0]), np.array([10.0, 1.0, 10.0, 2.0])
    u = np.array([1e-10, 0.3, 1e-10, 2.0])  # on the lower bound, inside, on the lower bound, on the upper
    g = np.array([-40.0, -40.0, 40.0, 3.0])  # cost falls inward, (inside), rises inward, falls inward (down)
    np.testing.assert_array_equal(stuck_on_bound(u, g, lb, ub), [True, False, False, True])
    assert not stuck_on_bound(u, np.array([-0.5, 0, 0, 0.5]), lb, ub).any()  # too little to matter
