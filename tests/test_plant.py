"""The simulated plant: plant files, servo, sensors, and every effect doing what its physics says."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tdscr_ctrl.actuator import SafeActuator
from tdscr_ctrl.conventions import rad_to_deg
from tdscr_ctrl.errors import DescriptionError, InputError
from tdscr_ctrl.model.effects import camera_from_base, drive_to_tendon
from tdscr_ctrl.plant import load_plant, load_plant_config, parse_plant
from tdscr_ctrl.plant.sensors import SimCamera, quantise
from tdscr_ctrl.plant.servo import servo_step
from tdscr_ctrl.sensor_spec import CameraSpec, load_sensor_spec, parse_sensor_spec
from tdscr_ctrl.signals import Setpoint

ROOT = Path(__file__).resolve().parents[1]
PLANTS = ROOT / "models" / "plants"
RATE_HZ = 200.0  # integration/control rate of these tests (the servo step is exact at any step)


@pytest.fixture(scope="module")
def plants():
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = load_plant(PLANTS / f"{name}.toml", control_rate_hz=RATE_HZ)
        p = cache[name]
        p.reset()
        return p

    return get


def drive_to(plant, q1, q2, settle_s=0.6):
    """Command the raw drive to (q1, q2) and integrate until the servo has settled."""
    plant.actuator.send(Setpoint((q1, q2)))
    plant.actuator.wait_until(plant.t_s + settle_s)
    return plant.truth_pose()


def phi_exact_deg(plant, extra_q_mm=(0.0, 0.0)):
    """Tip heading from eq. 18: phi = sum of the segment angles = sum(q_j + extra_j) / D0."""
    q = plant.tendon_mm() + np.asarray(extra_q_mm)
    return float(rad_to_deg(np.sum(q) / plant.truth.D0_mm))


# ---- plant files ------------------------------------------------------------------------
def test_every_plant_file_loads_and_runs():
    expected = {
        "ideal": set(), "backlash": {"backlash_1"}, "compliance": {"compliance_1", "compliance_2"},
        "coupling": {"coupling"}, "tip_load": {"tip_load"}, "drift": {"drift_1"},
        "camera_misalignment": {"camera_misalignment"},
        "default": {"backlash_1", "backlash_2", "compliance_1", "compliance_2"},
    }
    files = sorted(PLANTS.glob("*.toml"))
    assert {f.stem for f in files} == set(expected)
    for f in files:
        cfg = load_plant_config(f)
        assert {e.key() for e in cfg.truth.effects} == expected[f.stem], f.stem
        assert cfg.nominal.name == "paper_prototype"
    cfg = load_plant_config(PLANTS / "default.toml")
    assert cfg.truth.segments[0].mu != cfg.nominal.segments[0].mu  # the truth differs from the description
    assert cfg.sensors.camera.dropout_prob > 0 and cfg.sensors.camera.outlier_prob > 0
    assert cfg.sensors.camera.noise_xy_mm > 0


def _base():
    return {"name": "t", "truth": str(ROOT / "models" / "paper_prototype.toml"), "seed": 1}


@pytest.mark.parametrize(
    "change, key",
    [
        ({"colour": "red"}, "colour"),
        ({"truth": "nowhere.toml"}, "truth"),
        ({"overrides": {"mu": [0.2]}}, "overrides.mu"),
        ({"overrides": {"friction": [0.2, 0.3]}}, "overrides.friction"),
        ({"effect": [{"name": "wobble"}]}, "effect[1].name"),
        ({"effect": [{"name": "backlash", "segment": 3, "width_mm": 0.1}]}, "effect[1].segment"),
        ({"camera": {"dropout_prob": 1.5}}, "camera.dropout_prob"),
        ({"camera": {"rate_hz": 0}}, "camera.rate_hz"),
        ({"encoders": {"resolution_um": 1}}, "encoders.resolution_um"),
        ({"servo": {"time_constant_s": -1.0}}, "servo.time_constant_s"),
        ({"variant": "magic"}, "variant"),
        ({"seed": -2}, "seed"),
    ],
)
def test_malformed_plant_files_name_the_key(change, key, tmp_path):
    data = {**_base(), **change}
    with pytest.raises(DescriptionError) as err:
        parse_plant(data, tmp_path / "bad.toml")
    assert err.value.key == key


def test_sensor_spec_defaults_and_checks():
    assert load_sensor_spec(PLANTS / "default.toml") == load_plant_config(PLANTS / "default.toml").sensors
    s = parse_sensor_spec(None, {"rate_hz": 60})
    assert s.camera.rate_hz == 60.0 and s.camera.latency_s == CameraSpec().latency_s
    with pytest.raises(DescriptionError):
        parse_sensor_spec(None, {"noise_xy_mm": "0.1"})
    with pytest.raises(DescriptionError):
        parse_sensor_spec(None, {"dropout_prob": 0.6, "outlier_prob": 0.6})


# ---- servo and encoders ------------------------------------------------------------------
def test_servo_is_a_rate_limited_first_order_lag():
    tau, v = 0.02, 10.0
    # small step: pure lag, 1 - exp(-t/tau)
    x = servo_step([0.0], [0.1], 0.03, tau, [v])
    assert x[0] == pytest.approx(0.1 * (1 - math.exp(-0.03 / tau)), rel=1e-12)
    # large step: full speed until the error is v*tau, then the lag
    x = servo_step([0.0], [2.0], 0.1, tau, [v])
    assert x[0] == pytest.approx(1.0)
    t_sat = (2.0 - v * tau) / v
    x = servo_step([0.0], [2.0], 0.25, tau, [v])
    assert x[0] == pytest.approx(2.0 - v * tau * math.exp(-(0.25 - t_sat) / tau), rel=1e-12)
    # exact at any step length, monotone, no overshoot
    y = np.array([0.0, 0.0])
    for _ in range(250):
        y_new = servo_step(y, [2.0, -0.3], 0.001, tau, [v, v])
        assert np.all(y_new[0] >= y[0]) and np.all(y_new[1] <= y[1]) and y_new[0] <= 2.0 and y_new[1] >= -0.3
        y = y_new
    z = servo_step([0.0, 0.0], [2.0, -0.3], 0.25, tau, [v, v])
    np.testing.assert_allclose(y, z, atol=1e-12)


def test_encoders_quantise_the_drive_not_the_tendon(plants):
    p = plants("backlash")
    drive_to(p, 2.0, 0.0)
    drive_to(p, 1.9537, 0.0)  # a reversal inside the 0.1 mm play
    enc = p.actuator.read()
    assert enc.q_mm[0] == pytest.approx(1.954, abs=1e-12)  # 1 um resolution
    assert enc.q_mm[0] == float(quantise(p.drive_positions()[0], 0.001))
    assert p.tendon_mm()[0] == pytest.approx(2.0 - 0.05, abs=1e-6)  # the tendon did not move back
    q = np.round(np.array(enc.q_mm) / 0.001)
    np.testing.assert_allclose(q * 0.001, enc.q_mm, atol=1e-12)


def test_truth_is_the_model_at_the_tendon_state(plants):
    p = plants("default")
    for q in ((1.0, 0.5), (2.5, -1.0), (2.2, -0.8), (-1.0, 2.0)):
        pose = drive_to(p, *q, settle_s=0.3)
        ref = p.model.tip_pose(p.tendon_mm(), p.directions(), p.p)
        np.testing.assert_allclose(pose, [ref["x_mm"], ref["y_mm"], ref["phi_deg"]], atol=1e-9)
        np.testing.assert_allclose(p.truth_tension_N(), ref["T_N"], atol=1e-9)
        shape = p.truth_shape_mm()
        assert shape.shape == (81, 2)
        np.testing.assert_allclose(shape[-1], pose[:2], atol=1e-9)
        np.testing.assert_allclose(shape[0], [0.0, 0.0], atol=1e-12)


def test_raw_drive_rejects_non_finite(plants):
    p = plants("ideal")
    with pytest.raises(InputError):
        p.actuator.send(Setpoint((math.nan, 0.0)))
    with pytest.raises(InputError):
        p.actuator.wait_until(math.inf)


# ---- effects -------------------------------------------------------------------------------
def _reversal_response(plant, tendon: int, back_mm):
    """Pull ``tendon`` to 2 mm, then reverse by each of ``back_mm``: change of the tip pose (mm, deg)."""
    q = [0.0, 0.0]
    q[tendon] = 2.0
    ref = drive_to(plant, *q)
    out = []
    for b in back_mm:
        q[tendon] = 2.0 - b
        out.append(np.abs(drive_to(plant, *q) - ref).max())
    return np.array(out)


def test_backlash_dead_band_at_reversals_of_its_tendon_only(plants):
    back = [0.02, 0.06, 0.09, 0.12, 0.2]  # the proximal play is 0.1 mm
    b1 = _reversal_response(plants("backlash"), 0, back)
    i1 = _reversal_response(plants("ideal"), 0, back)
    assert np.all(b1[:3] == 0.0)  # inside the play nothing moves at all
    assert np.all(b1[3:] > 0.1)  # beyond it the catheter follows
    assert np.all(i1 > 0.1)  # without backlash the reversal moves the tip at once
    b2 = _reversal_response(plants("backlash"), 1, back)
    i2 = _reversal_response(plants("ideal"), 1, back)
    np.testing.assert_allclose(b2, i2, atol=1e-9)  # the distal drive has no play
    assert np.all(b2 > 0.1)


def test_compliance_bends_less_under_more_tension(plants):
    deficits = []
    for q1 in (1.0, 2.0, 3.0):
        pc = plants("compliance")
        phi_c = drive_to(pc, q1, 0.0)[2]
        T1 = pc.truth_tension_N()[0]
        c1 = pc.truth.effects[0].params["mm_per_N"]
        pi = plants("ideal")
        phi_i = drive_to(pi, q1, 0.0)[2]
        assert phi_i == pytest.approx(phi_exact_deg(pi), abs=1e-7)
        # the stretch c*T is lost from the bending: phi = (q - c T) / D0 (eq. 18 with compliance)
        assert phi_c == pytest.approx(phi_exact_deg(pc, (-c1 * T1, 0.0)), abs=1e-7)
        deficits.append(phi_i - phi_c)
    assert deficits[0] > 0 and deficits[0] < deficits[1] < deficits[2]
    # the distal segment too
    pc = plants("compliance")
    phi_c = drive_to(pc, 0.0, 2.5)[2]
    T2 = pc.truth_tension_N()[1]
    c2 = pc.truth.effects[1].params["mm_per_N"]
    assert phi_c == pytest.approx(phi_exact_deg(pc, (0.0, -c2 * T2)), abs=1e-7)
    assert phi_c < drive_to(plants("ideal"), 0.0, 2.5)[2] - 1.0


def test_coupling_distal_tension_bends_the_proximal_segment(plants):
    n1 = plants("ideal").truth.segments[0].cells
    for q2, sign in ((3.0, 1.0), (-3.0, -1.0)):
        pi = plants("ideal")
        drive_to(pi, 0.0, q2)
        assert abs(pi.truth_shape_mm()[n1, 0]) < 1e-12  # ideal decoupling: segment I stays straight
        pc = plants("coupling")
        phi = drive_to(pc, 0.0, q2)[2]
        T2 = pc.truth_tension_N()[1]
        c = pc.truth.effects[0].params["mm_per_N"]
        assert sign * T2 > 0
        # segment I bends by c*T2/D0, towards the side the distal tendon pulls
        assert sign * pc.truth_shape_mm()[n1, 0] > 0.05
        assert phi == pytest.approx(phi_exact_deg(pc, (c * T2, 0.0)), abs=1e-7)


@pytest.mark.slow  # builds the tip-load model (~10 s); the model's own tip-load test is in make test
def test_tip_load_deflects_in_the_load_direction(plants):
    pl = plants("tip_load")
    fx = pl.truth.effects[0].params["fx_N"]
    assert fx > 0
    x_load = drive_to(pl, 0.0, 0.0)[0]
    x_ideal = drive_to(plants("ideal"), 0.0, 0.0)[0]
    assert x_ideal == pytest.approx(0.0, abs=1e-12)
    assert x_load > 0.2
    for q in ((1.5, 1.0), (-1.5, -1.0)):
        assert drive_to(plants("tip_load"), *q)[0] > drive_to(plants("ideal"), *q)[0] + 0.05


def test_drift_slowly_changes_the_catheter_at_constant_command(plants):
    p = plants("drift")
    rate = p.truth.effects[0].params["rate_mm_per_s"]
    drive_to(p, 1.0, 0.5)
    enc0, phi0, t0 = p.actuator.read(), p.truth_pose()[2], p.t_s
    p.actuator.wait_until(t0 + 10.0)
    enc1, phi1 = p.actuator.read(), p.truth_pose()[2]
    assert enc1.q_mm == enc0.q_mm  # the encoders see nothing
    np.testing.assert_allclose(p.tendon_mm(), drive_to_tendon(p.truth, p.drive_positions()[:2], [p.t_s])[0], atol=1e-12)
    assert phi1 - phi0 == pytest.approx(float(rad_to_deg(rate * 10.0 / p.truth.D0_mm)), rel=1e-6)
    assert phi1 - phi0 > 1.0


def test_camera_misalignment_maps_the_true_pose(plants):
    p = plants("camera_misalignment")
    m = p.truth.effects[0].params
    drive_to(p, 2.0, -1.0, settle_s=0.5)
    samples = p.camera.poll(p.t_s)
    assert len(samples) >= 10
    truth = {round(t, 9): pose for t, pose, _ in p.frame_truth}
    for s in samples:
        tp = truth[round(s.t_taken_s, 9)]
        exp = camera_from_base(tp[0], tp[1], tp[2], m["rotation_deg"], m["scale"], m["offset_x_mm"], m["offset_y_mm"])
        np.testing.assert_allclose(s.pose(), np.array(exp, dtype=float), atol=1e-12)
        assert np.abs(s.pose()[:2] - tp[:2]).max() > 0.3  # and it is not the true pose


# ---- camera --------------------------------------------------------------------------------
def test_camera_rate_latency_and_arrival_order(plants):
    p = plants("default")
    spec = p.sensors.camera
    safe = SafeActuator(p.actuator, p.nominal, model=p.nominal_model)
    got = []
    for k in range(1, 201):  # 1 s at 200 Hz
        t = k * p.dt_s
        safe.send(Setpoint((0.5 * t, 0.0)))
        safe.wait_until(t)
        for s in p.camera.poll(t):
            got.append((t, s))
    taken = np.array([s.t_taken_s for _, s in got])
    np.testing.assert_allclose(np.diff(taken), 1.0 / spec.rate_hz, atol=1e-12)
    for t_poll, s in got:
        assert s.t_arrival_s == pytest.approx(s.t_taken_s + spec.latency_s)
        assert s.t_arrival_s <= t_poll + 1e-12 < s.t_arrival_s + p.dt_s + 1e-12  # returned at the first poll after arrival
    assert len(got) == int(math.floor((1.0 - spec.latency_s) * spec.rate_hz)) + 1
    assert p.camera.poll(10.0) == []  # nothing from the future


def test_camera_noise_dropouts_outliers_statistics():
    spec = CameraSpec()
    cam = SimCamera(spec, np.random.default_rng(5), (0.0, 1.0, 0.0, 0.0), clock=lambda: 1e9)
    n = 20000
    true = np.array([10.0, 60.0, 30.0])
    for k in range(n):
        cam.take(k / spec.rate_hz, true)
    s = cam.poll(1e9)
    assert len(s) == n
    valid = np.array([x.valid for x in s])
    err = np.array([x.pose() - true for x in s])
    assert np.all(np.isnan(err[~valid]))
    p_drop = 1 - valid.mean()
    assert abs(p_drop - spec.dropout_prob) < 5 * math.sqrt(spec.dropout_prob / n)
    sigma = np.array([spec.noise_xy_mm, spec.noise_xy_mm, spec.noise_phi_deg])
    norm = np.linalg.norm(err[valid] / sigma, axis=1)
    out = norm > 10  # a Gaussian frame is 10 sigma off with probability ~1e-20
    assert abs(out.sum() / n - spec.outlier_prob) < 5 * math.sqrt(spec.outlier_prob / n)
    np.testing.assert_allclose(norm[out], spec.outlier_scale, rtol=1e-9)
    assert cam.dropouts == (~valid).sum() and cam.outliers == out.sum()
    std = err[valid][~out].std(axis=0)
    np.testing.assert_allclose(std, sigma, rtol=0.05)


def _run(plant, seed):
    plant.reset(seed)
    safe = SafeActuator(plant.actuator, plant.nominal, model=plant.nominal_model)
    enc, cam = [], []
    for k in range(1, 301):
        t = k * plant.dt_s
        safe.send(Setpoint((2.0 * math.sin(2.0 * t), 1.5 * math.sin(3.0 * t))))
        safe.wait_until(t)
        enc.append(safe.read().as_array())
        cam.extend(s.pose() for s in plant.camera.poll(t))
    return np.array(enc), np.array(cam), plant.truth_pose()


def test_seeded_run_repeats_exactly(plants):
    p = plants("default")
    e1, c1, t1 = _run(p, 7)
    e2, c2, t2 = _run(p, 7)
    np.testing.assert_array_equal(e1, e2)
    np.testing.assert_array_equal(c1, c2)  # NaN (dropouts) in the same places
    np.testing.assert_array_equal(t1, t2)
    e3, c3, _ = _run(p, 8)
    np.testing.assert_array_equal(e1, e3)  # the encoders have no noise
    assert c3.shape == c1.shape and not np.allclose(np.nan_to_num(c1), np.nan_to_num(c3))
    # a fresh plant from the file with the same seed gives the same run
    e4, c4, _ = _run(load_plant(PLANTS / "default.toml", control_rate_hz=RATE_HZ), 7)
    np.testing.assert_array_equal(c1, c4)
