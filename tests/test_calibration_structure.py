"""Where the residual lives (calibration/locate.py) and the data-driven residual_map (residual_map.py).

Fast tests on synthetic residuals (no model in the loop): each kind of structure is placed in
the right input with the right kind, and pure noise is not placed anywhere (the false-alarm
rate over 20 seeds); the residual map fits, round-trips through a description file, is added
by ``predict_measured`` and falls back to zero outside its range with a warning.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from tdscr_ctrl.calibration.holdout import time_blocks
from tdscr_ctrl.calibration.locate import InputTest, locate
from tdscr_ctrl.calibration.residual_fit import fit_map, map_correction
from tdscr_ctrl.calibration.structure import Gain
from tdscr_ctrl.conventions import directions_from_sequence
from tdscr_ctrl.description import Effect, description_to_toml, load_description, parse_description
from tdscr_ctrl.errors import DescriptionError
from tdscr_ctrl.model import build_model
from tdscr_ctrl import residual_map as rm
from tdscr_ctrl.model.effects import predict_measured

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "paper_prototype.toml"
SIGMA = np.array([0.1, 0.1, 0.5])  # camera noise: mm, mm, deg
N = 220


def _rows(seed: int):
    """Settled random poses in time order (q in mm, t in s) and their motion directions."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-4.5, 4.5, (N, 2))
    t = 0.6 * np.arange(1, N + 1)
    return q, t, directions_from_sequence(q, deadband_mm=1e-9).astype(float)


def _locate(resid_mm, q, t, dirs, seed):
    """locate() on camera residuals (mm, mm, deg) plus noise, every block of time predicted from the others."""
    rng = np.random.default_rng(seed + 100)
    r = resid_mm + rng.normal(size=(N, 3)) * SIGMA
    z = r / SIGMA
    sp = time_blocks(np.ones(N, dtype=bool))
    inputs = {"q1_mm": q[:, 0], "q2_mm": q[:, 1], "t_s": t,
              "x_mm": 30 * np.sin(0.2 * q[:, 0]) + rng.normal(size=N), "y_mm": 60 - q[:, 1] ** 2 * 0.3}
    directions = {"q1_mm": dirs[:, 0], "q2_mm": dirs[:, 1]}
    return locate(inputs, directions, z, sp.block_rows(), SIGMA, SIGMA[0], 2.0, "soft_l1")


@pytest.mark.parametrize("seed", [1, 2])
def test_a_periodic_error_in_q1_is_placed_in_q1_as_periodic_with_its_period(seed):
    q, t, d = _rows(seed)
    resid = np.zeros((N, 3))
    resid[:, 0] = 0.3 * np.sin(2 * np.pi * q[:, 0] / 1.7)
    resid[:, 2] = 0.8 * np.cos(2 * np.pi * q[:, 0] / 1.7)
    loc = _locate(resid, q, t, d, seed)
    assert loc.best is not None
    assert loc.best.inputs == ("q1_mm",) and loc.best.kind == "periodic", loc.best
    assert loc.best.period == pytest.approx(1.7, rel=0.05)
    entry = loc.unexplained_entry()
    assert entry["period_mm"] == loc.best.period and entry["size_mm"] > 0.1
    assert set(entry) >= {"inputs", "kind", "size_mm", "evidence"}


@pytest.mark.parametrize("seed", [1, 2])
def test_a_direction_dependent_error_is_placed_as_hysteretic(seed):
    q, t, d = _rows(seed)
    resid = np.zeros((N, 3))
    resid[:, 0] = 0.25 * d[:, 1]  # tendon 2's direction shifts the tip: a lag, not a function of q2
    resid[:, 1] = 0.1 * d[:, 1]
    loc = _locate(resid, q, t, d, seed)
    assert loc.best is not None and loc.best.kind == "hysteretic" and loc.best.inputs == ("q2_mm",), loc.best


def test_a_smooth_error_and_a_drift_in_time_are_placed():
    q, t, d = _rows(3)
    resid = np.zeros((N, 3))
    resid[:, 1] = 0.08 * q[:, 1] ** 2 - 0.5
    loc = _locate(resid, q, t, d, 3)
    assert loc.best is not None and loc.best.inputs[0] in ("q2_mm", "y_mm") and loc.best.kind == "smooth", loc.best
    resid = np.zeros((N, 3))
    resid[:, 0] = 0.6 * (t / t[-1]) ** 2
    loc = _locate(resid, q, t, d, 3)
    assert loc.best is not None and loc.best.inputs == ("t_s",) and loc.best.kind == "time", loc.best


def test_pure_noise_is_placed_nowhere_in_at_least_19_of_20_seeds():
    alarms = []
    for seed in range(20):
        q, t, d = _rows(seed)
        loc = _locate(np.zeros((N, 3)), q, t, d, seed)
        alarms.append(loc.best is not None)
    assert sum(alarms) <= 1, alarms


def test_a_structure_below_the_noise_floor_is_not_reported():
    q, t, d = _rows(4)
    resid = np.zeros((N, 3))
    resid[:, 0] = 0.02 * np.sin(2 * np.pi * q[:, 0] / 1.7)  # 0.02 mm: a fifth of the camera noise
    assert _locate(resid, q, t, d, 4).best is None


def test_the_periodogram_is_scipys_floating_mean_lomb_scargle_and_each_fold_sees_only_its_rows():
    from scipy.signal import lombscargle

    from tdscr_ctrl.calibration.locate import fold_periodogram, periodogram

    rng = np.random.default_rng(7)
    u = rng.uniform(-4.0, 4.0, 130)
    z = rng.normal(size=(130, 2))
    z[:, 0] += np.sin(2 * np.pi * u / 1.3)
    w = 2 * np.pi / np.geomspace(3.0, 0.3, 60)
    ref = lombscargle(u, z[:, 0], w, floating_mean=True, normalize="normalize")  # the independent reference
    np.testing.assert_allclose(periodogram(u, z[:, :1], w), ref, atol=1e-12)
    assert 2 * np.pi / w[np.argmax(ref)] == pytest.approx(1.3, rel=0.05)
    label = np.arange(130) // 11
    folds = fold_periodogram(u, z, label, 12, w)
    for k in range(12):
        np.testing.assert_allclose(folds[k], periodogram(u[label != k], z[label != k], w), atol=1e-12)
    np.testing.assert_allclose(folds[-1], periodogram(u, z, w), atol=1e-12)


def test_every_block_is_scored_and_a_weak_periodic_error_in_120_rows_is_placed():
    """Every usable row is scored (each block predicted from the others): on 120 settled rows of a coarse
    excitation (readings on a 0.15 mm grid) a periodic error of 1.6 sigma is placed in 5 of 5 seeds
    (scored on the three held-out blocks alone it was placed in 2 of 10)."""
    n = 120
    sig = np.array([0.05, 0.05, 0.25])
    placed = []
    for seed in range(5):
        rng = np.random.default_rng(seed)
        q = np.round(rng.uniform(-4.5, 4.5, (n, 2)) / 0.15) * 0.15
        d = directions_from_sequence(q, deadband_mm=1e-9).astype(float)
        r = np.zeros((n, 3))
        r[:, 0] = 0.08 * np.sin(2 * np.pi * q[:, 0] / 1.1) * (1 + 0.1 * q[:, 0])
        r[:, 2] = 0.32 * np.cos(2 * np.pi * q[:, 0] / 1.1)
        z = (r + rng.normal(size=(n, 3)) * sig) / sig
        sp = time_blocks(np.ones(n, dtype=bool))
        loc = locate({"q1_mm": q[:, 0], "q2_mm": q[:, 1], "t_s": 0.6 * np.arange(1, n + 1)},
                     {"q1_mm": d[:, 0], "q2_mm": d[:, 1]}, z, sp.block_rows(), sig, sig[0], 2.0, "soft_l1")
        assert all(t.gain.n_rows == n for t in loc.tests)  # every row scored, not only the held-out quarter
        placed.append(loc.best is not None and loc.best.inputs == ("q1_mm",) and loc.best.kind == "periodic")
    assert all(placed), placed


@pytest.mark.parametrize("acts_on", ["camera", "tendon1"])
def test_the_map_keep_decision_never_predicts_a_block_with_a_map_that_saw_it(acts_on):
    """cv_map_correction: changing one block's residual changes no prediction of that block (its map
    was fitted on the other blocks, a tendon map's period chosen there too) but changes the others'."""
    from tdscr_ctrl.calibration.residual_fit import cv_map_correction, fit_tendon_map

    m, q, d, truth = _periodic_map()
    rng = np.random.default_rng(5)
    J = np.stack([np.column_stack([np.full(N, 20.0), np.full(N, -5.0), np.full(N, 8.0)]),
                  np.column_stack([np.full(N, 6.0), np.full(N, 2.0), np.full(N, 9.0)])], axis=2)  # (N, 3, 2)
    test = InputTest(("q1_mm",), "periodic", Gain(0, 0, 0, 0, True, {"x": 1.0, "y": 1.0, "phi": 1.0}), 0, 0, True, 1.7)
    if acts_on == "tendon1":
        resid = J[:, :, 0] * (0.02 * np.sin(2 * np.pi * q[:, 0] / 1.7))[:, None] + rng.normal(size=(N, 3)) * SIGMA
        m = fit_tendon_map(test, 0, q, d, resid, J, np.arange(N), SIGMA)
    else:
        resid = truth + rng.normal(size=(N, 3)) * SIGMA
    blocks = time_blocks(np.ones(N, dtype=bool)).block_rows()
    pose = np.zeros((N, 3))
    base = cv_map_correction(m, test, q, d, resid, J, pose, blocks, SIGMA)
    changed = resid.copy()
    changed[blocks[4]] += 0.3
    again = cv_map_correction(m, test, q, d, changed, J, pose, blocks, SIGMA)
    np.testing.assert_allclose(again[blocks[4]], base[blocks[4]], atol=1e-12)
    others = np.concatenate([b for i, b in enumerate(blocks) if i != 4])
    assert np.max(np.abs(again[others] - base[others])) > 1e-3
    assert np.sqrt(np.nanmean((base - (truth if acts_on == "camera" else resid)) ** 2)) < 0.3  # it does predict


# ---- the residual map ---------------------------------------------------------------------------
def _periodic_map(seed=1):
    q, t, d = _rows(seed)
    truth = np.zeros((N, 3))
    truth[:, 0] = 0.4 * np.sin(2 * np.pi * q[:, 0] / 1.7) * (1 + 0.1 * q[:, 1])
    rng = np.random.default_rng(seed)
    meas = truth + rng.normal(size=(N, 3)) * SIGMA
    test = InputTest(("q1_mm",), "periodic", Gain(0, 0, 0, 0), 0, 0, True, 1.7)
    return fit_map(test, q, d, meas, np.arange(N)), q, d, truth


def test_residual_map_recovers_a_periodic_error():
    m, q, d, truth = _periodic_map()
    c = map_correction(m, q, d)
    assert np.sqrt(np.mean((c - truth) ** 2, axis=0))[0] < 0.15 * np.sqrt(np.mean(truth[:, 0] ** 2))
    assert 0 < m.sd[0] < 0.05  # its uncertainty: small against the 0.28 mm RMS it models, not zero


def test_residual_map_round_trips_through_a_description_and_is_predicted(tmp_path):
    m, q, d, truth = _periodic_map()
    desc = load_description(MODEL)
    with_map = desc.with_effects((Effect(rm.NAME, None, rm.to_params(m)),))
    path = tmp_path / "model.toml"
    path.write_text(description_to_toml(with_map))
    back = load_description(path)
    assert back.effects == with_map.effects
    model = build_model(desc)
    qq, tt = q[:40], 0.6 * np.arange(1, 41)
    plain = predict_measured(desc, model, qq, tt)
    corrected = predict_measured(back, model, qq, tt)
    dirs = plain["dirs"]
    expect = rm.correction(back, qq, dirs, plain["T_N"], np.column_stack([plain["x_mm"], plain["y_mm"], plain["phi_deg"]]))
    np.testing.assert_allclose(corrected["x_mm"] - plain["x_mm"], expect[:, 0], atol=1e-12)
    assert np.max(np.abs(expect[:, 0])) > 0.2


def test_residual_map_is_zero_outside_its_range_with_a_warning():
    m, q, d, _ = _periodic_map()
    far = np.array([[m.range[0][1] + 1.0, 0.0], [0.5 * (m.range[0][0] + m.range[0][1]), 0.0]])
    with pytest.warns(rm.ResidualMapWarning, match="outside the range"):
        c = map_correction(m, far, np.ones((2, 2)), warn=True)
    assert np.all(c[0] == 0.0) and np.any(c[1] != 0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        map_correction(m, q, d, warn=True)  # inside: no warning


def test_a_bad_residual_map_in_a_file_is_a_clear_error():
    m, *_ = _periodic_map()
    data = tomllib.loads(description_to_toml(load_description(MODEL)))
    params = rm.to_params(m)
    params["coef_x_mm"] = params["coef_x_mm"][:-1]
    data["effect"] = [{"name": "residual_map", **params}]
    with pytest.raises(DescriptionError, match="coef_x_mm, coef_y_mm, coef_phi_deg must each have"):
        parse_description(data, "bad.toml")
    params = rm.to_params(m)
    params["kind"] = "wavy"
    data["effect"] = [{"name": "residual_map", **params}]
    with pytest.raises(DescriptionError, match="kind must be one of"):
        parse_description(data, "bad.toml")


PLANT = """name = "map_plant"
truth = "{truth}"
variant = "improved"
seed = 5
[servo]
time_constant_s = 0.02
q_rate_mm_s = 10.0
rot_rate_deg_s = 180.0
ins_rate_mm_s = 40.0
[camera]
rate_hz = 30.0
latency_s = 0.0
noise_xy_mm = 0.0
noise_phi_deg = 0.0
dropout_prob = 0.0
outlier_prob = 0.0
"""


def test_a_plant_whose_truth_has_a_residual_map_shows_it_to_its_camera(tmp_path):
    from tdscr_ctrl.plant import load_plant, simulate_excitation

    m, *_ = _periodic_map()
    desc = load_description(MODEL)
    files = {}
    for name, d in (("plain", desc), ("mapped", desc.with_effects((Effect(rm.NAME, None, rm.to_params(m)),)))):
        (tmp_path / f"{name}.toml").write_text(description_to_toml(d))
        files[name] = tmp_path / f"{name}_plant.toml"
        files[name].write_text(PLANT.format(truth=(tmp_path / f"{name}.toml").as_posix()))
    runs = {k: simulate_excitation(load_plant(f, control_rate_hz=100.0), 12, seed=3) for k, f in files.items()}
    a, b = runs["plain"], runs["mapped"]
    np.testing.assert_array_equal(a.q_mm, b.q_mm)  # the same drive sequence: only the camera differs
    dirs = directions_from_sequence(a.q_mm, deadband_mm=1e-9)
    expect = map_correction(m, a.q_mm, dirs)
    np.testing.assert_allclose(b.pose() - a.pose(), expect, atol=2e-3)  # encoders quantised to 1 um
    assert np.max(np.abs(expect[:, 0])) > 0.1


# ---- play or smooth hysteresis (calibration/hysteresis_shape.py) ------------------------------
def _shape_case(truth: str, seed: int, step_mm: float):
    """A tendon swept back and forth (reversals every 2 mm) at ``step_mm`` per row; the pose sees
    its hysteresis offset through a constant Jacobian, plus camera noise."""
    from tdscr_ctrl.calibration.hysteresis_shape import shape_test
    from tdscr_ctrl.model.effects import backlash_sequence
    from tdscr_ctrl.plant.unmodelled import hysteresis_sequence

    rng = np.random.default_rng(seed)
    n = int(round(12 * 2.0 / step_mm))
    u = 2.0 * np.abs(((np.arange(n) * step_mm / 4.0) % 1.0) * 2 - 1) - 1.0  # triangle, 2 mm strokes
    off = (backlash_sequence(u[:, None], 0.2)[:, 0] - u) if truth == "play" else (hysteresis_sequence(u, 0.1, 0.2) - u)
    J = np.tile([1.0, 0.5, 20.0], (n, 1))  # mm / mm, mm / mm, deg / mm
    sigma = np.array([0.05, 0.05, 0.25])
    r_off = -J * off[:, None] + rng.normal(size=(n, 3)) * sigma
    blocks = np.array_split(np.arange(n), 12)
    return shape_test(u, r_off, J, sigma, blocks, 0.2, 1, 2.0, "soft_l1", 3.0)


@pytest.mark.parametrize("truth", ["play", "smooth"])
def test_dense_rows_after_reversals_tell_a_play_from_a_dahl_loop(truth):
    st = _shape_case(truth, 1, 0.04)
    assert st.shape == truth, st.note()
    if truth == "smooth":  # the loop's own lag and length come back
        assert st.dahl_lag_mm == pytest.approx(0.1, rel=0.2) and st.dahl_length_mm == pytest.approx(0.2, rel=0.35)
    else:
        assert st.play_width_mm == pytest.approx(0.2, rel=0.15)


@pytest.mark.parametrize("truth", ["play", "smooth"])
def test_rows_far_apart_after_reversals_leave_the_shape_undecided(truth):
    # one row every 0.5 mm: the ~0.3 mm after a reversal where the shapes differ is not sampled
    st = _shape_case(truth, 2, 0.5)
    assert st.shape in ("undecided", truth), st.note()
    assert st.shape != ({"play": "smooth", "smooth": "play"}[truth])


def test_the_estimator_takes_a_camera_map_off_the_frames(paper_model):
    """A calibrated description with a camera residual_map: the filter using it estimates the
    physics' pose from frames that carry the map (what a calibrated plant's camera shows); the
    same filter without the map is pulled off by it."""
    import copy
    import dataclasses

    from tdscr_ctrl.estimation import TipEstimator, filter_settings_for
    from tdscr_ctrl.sensor_spec import SensorSpec
    from tdscr_ctrl.signals import CameraSample, EncoderState

    m, *_ = _periodic_map()
    desc = load_description(MODEL)
    mapped = desc.with_effects((Effect(rm.NAME, None, rm.to_params(m)),))
    rate, n = 200.0, 300
    t = np.arange(n) / rate
    q = np.round(np.c_[2.0 * np.sin(2 * np.pi * 0.5 * t), 1.5 * np.sin(2 * np.pi * 0.8 * t + 0.7)] / 1e-3) * 1e-3
    # a camera map is outside the symbolic chain: the built chain is the same (as build_model shares
    # it between equal chains), only the description the estimator reads differs
    plain_model = paper_model
    mapped_model = copy.copy(paper_model)
    mapped_model.desc = mapped
    st = dataclasses.replace(filter_settings_for(desc, SensorSpec(), control_rate_hz=rate), reversal_play_max_mm=())
    dirs = directions_from_sequence(q, st.direction_deadband_mm)
    tip = plain_model.tip_pose(q, dirs)
    physics = np.c_[tip["x_mm"], tip["y_mm"], tip["phi_deg"]]
    seen = physics + map_correction(m, q, dirs)  # the camera of a plant whose truth has the map
    rng = np.random.default_rng(5)
    errors = {}
    for name, model in (("with", mapped_model), ("without", plain_model)):
        est = TipEstimator(model, st)
        out = []
        for k in range(n):
            z = seen[k] + rng.normal(size=3) * [0.02, 0.02, 0.1] if k % 5 == 0 else None
            cams = [CameraSample(float(t[k]), float(t[k]), *z)] if z is not None else []
            out.append(est.step(EncoderState(float(t[k]), (float(q[k, 0]), float(q[k, 1]))), cams).pose)
        errors[name] = np.sqrt(np.mean((np.asarray(out)[n // 4:, 0] - physics[n // 4:, 0]) ** 2))
    assert errors["without"] > 0.1, errors  # the map's 0.4 mm in x pulls the plain filter off
    assert errors["with"] < 0.3 * errors["without"], errors
