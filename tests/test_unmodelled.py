"""Effects only the plant knows (plant/unmodelled.py): their shapes, the plant files, the plant hook."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tdscr_ctrl import cli
from tdscr_ctrl.data import read_measured
from tdscr_ctrl.errors import DescriptionError
from tdscr_ctrl.description import EFFECT_PARAMS
from tdscr_ctrl.model.effects import backlash_sequence
from tdscr_ctrl.plant import SimulatedPlant, load_plant_config, parse_plant, simulate_excitation
from tdscr_ctrl.plant.unmodelled import (
    UNMODELLED, LensDistortion, SheathHysteresis, TransmissionError, distort, hysteresis_sequence,
)

ROOT = Path(__file__).resolve().parents[1]
UNMOD = ROOT / "models" / "plants" / "unmodelled"


# ---- the physics, effect by effect --------------------------------------------------------
def test_the_library_does_not_know_these_effects():
    assert not set(UNMODELLED) & set(EFFECT_PARAMS)


def test_transmission_error_is_periodic_in_drive_travel():
    te = TransmissionError(segment=1, amplitude_mm=0.015, period_mm=1.0, phase_deg=30.0)
    q = np.random.default_rng(0).uniform(-3.8, 3.8, 200)
    e = te.offset_mm(q)
    assert np.allclose(te.offset_mm(q + te.period_mm), e, atol=1e-12)
    assert not np.allclose(te.offset_mm(q + 0.5 * te.period_mm), e, atol=1e-3)  # half a period: opposite sign
    assert np.allclose(te.offset_mm(q + 0.5 * te.period_mm), -e, atol=1e-12)
    grid = np.linspace(0.0, 1.0, 2001)
    assert np.max(te.offset_mm(grid)) == pytest.approx(0.015, rel=1e-5)
    assert te.offset_mm(0.0) == pytest.approx(0.015 * math.sin(math.radians(30.0)))


def _loop(lag_mm=0.03, length_mm=0.15, step_mm=0.001):
    up = np.arange(0.0, 1.0 + 1e-12, step_mm)
    u = np.r_[up, up[::-1][1:], -up[1:], -up[::-1][1:]]  # 0 -> 1 -> 0 -> -1 -> 0
    return u, hysteresis_sequence(u, lag_mm, length_mm)


def test_sheath_hysteresis_makes_a_loop_that_does_not_depend_on_the_rate():
    u, y = _loop()
    n = (len(u) - 1) // 4
    rising, falling = y[n // 2], y[n + n // 2]  # u = 0.5 on the way up, then on the way down
    assert u[n // 2] == pytest.approx(u[n + n // 2])
    # the Dahl loop, closed form: from 0 up by 0.5, and from 0 up by 1 then down by 0.5
    lag, L = 0.03, 0.15
    z_up = lag * (1 - math.exp(-0.5 / L))
    z_top = lag * (1 - math.exp(-1.0 / L))
    z_down = -lag + (z_top + lag) * math.exp(-0.5 / L)
    assert rising == pytest.approx(0.5 - z_up, abs=1e-9) and falling == pytest.approx(0.5 - z_down, abs=1e-9)
    assert falling - rising > 1.8 * lag  # 3 relaxation lengths after the reversal: nearly 2 lag apart
    # rate independence: the same path stepped ten times coarser gives the same loop at its points
    u10, y10 = _loop(step_mm=0.01)
    assert np.allclose(np.interp(u10[:101], u[: n + 1], y[: n + 1]), y10[:101], atol=1e-9)
    assert np.allclose(y10[100:201], np.interp(u10[100:201], u[n: 2 * n + 1][::-1], y[n: 2 * n + 1][::-1]), atol=1e-9)


def test_sheath_hysteresis_is_not_backlash():
    lag, length = 0.03, 0.15
    u, y = _loop(lag, length)
    n = (len(u) - 1) // 4
    b = backlash_sequence(u.reshape(-1, 1), 2 * lag)[:, 0]
    # just after the reversal at u = 1: backlash does not move at all, the sheath moves at once
    # at 1 - 2 lag / length of the drive's rate
    k = 5
    assert b[n] - b[n + k] == pytest.approx(0.0, abs=1e-12)
    rate = (y[n] - y[n + k]) / (u[n] - u[n + k])
    assert rate == pytest.approx(1 - 2 * lag / length, rel=0.05)
    assert np.all(np.diff(y[:n + 1]) > 0)  # the tendon never runs against its drive


def test_lens_distortion_grows_with_the_cube_of_the_radius_and_bends_the_heading_consistently():
    ld = LensDistortion(k1=-0.002, radius_mm=40.0, center_x_mm=1.0, center_y_mm=50.0)
    ang = np.random.default_rng(1).uniform(0, 2 * np.pi, 50)
    shift = {}
    for r in (10.0, 20.0, 40.0):
        x, y = ld.center_x_mm + r * np.sin(ang), ld.center_y_mm + r * np.cos(ang)
        xd, yd, _ = distort(ld, x, y, np.zeros_like(x))
        d = np.hypot(xd - x, yd - y)
        assert np.allclose(d, abs(ld.k1) * r ** 3 / ld.radius_mm ** 2, rtol=1e-9)
        # radial (barrel: towards the centre)
        assert np.allclose(np.hypot(xd - ld.center_x_mm, yd - ld.center_y_mm), r - d, rtol=1e-9)
        shift[r] = d.mean()
    assert shift[20.0] / shift[10.0] == pytest.approx(8.0) and shift[40.0] / shift[20.0] == pytest.approx(8.0)
    xd, yd, phid = distort(ld, ld.center_x_mm, ld.center_y_mm, 17.0)
    assert (xd, yd, phid) == pytest.approx((ld.center_x_mm, ld.center_y_mm, 17.0))
    # the heading is the image of the tangent: a small step along the tip tangent, distorted
    rng = np.random.default_rng(2)
    x, y, phi = rng.uniform(-40, 40, 30), rng.uniform(10, 75, 30), rng.uniform(-150, 150, 30)
    h = 1e-6
    x1, y1, _ = distort(ld, x, y, phi)
    x2, y2, _ = distort(ld, x + h * np.sin(np.radians(phi)), y + h * np.cos(np.radians(phi)), phi)
    phi_fd = np.degrees(np.arctan2(x2 - x1, y2 - y1))
    _, _, phid = distort(ld, x, y, phi)
    assert np.allclose((phid - phi_fd + 180) % 360 - 180, 0.0, atol=1e-5)
    assert np.max(np.abs(phid - phi)) > 0.05  # it does bend the heading


# ---- plant files and the plant ---------------------------------------------------------------
EXPECTED = {
    "transmission_error": ({"transmission_error_1"}, set()),
    "sheath_hysteresis": ({"sheath_hysteresis_2"}, set()),
    "lens_distortion": ({"lens_distortion"}, set()),
    "transmission_error_backlash_compliance": ({"transmission_error_1"}, {"backlash_1", "compliance_1", "compliance_2"}),
    "sheath_hysteresis_coupling": ({"sheath_hysteresis_2"}, {"coupling"}),
    "lens_distortion_camera_misalignment": ({"lens_distortion"}, {"camera_misalignment"}),
    "all_unmodelled": ({"transmission_error_1", "sheath_hysteresis_2", "lens_distortion"}, {"backlash_1"}),
}


def test_every_unmodelled_plant_file_loads():
    from tdscr_ctrl.plant.unmodelled import key_of

    files = sorted(UNMOD.glob("*.toml"))
    assert {f.stem for f in files} == set(EXPECTED)
    for f in files:
        cfg = load_plant_config(f)
        unmod, lib = EXPECTED[f.stem]
        assert {key_of(u) for u in cfg.unmodelled} == unmod, f.stem
        assert {e.key() for e in cfg.truth.effects} == lib, f.stem  # the description never carries them
        assert cfg.sensors.camera.noise_xy_mm == pytest.approx(0.05)


def _base():
    return {"name": "t", "truth": str(ROOT / "models" / "paper_prototype.toml"), "seed": 1}


@pytest.mark.parametrize("table, key", [
    ({"name": "wobble"}, "unmodelled[1].name"),
    ({"name": "transmission_error", "segment": 3, "amplitude_mm": 0.01, "period_mm": 1.0}, "unmodelled[1].segment"),
    ({"name": "transmission_error", "segment": 1, "amplitude_mm": 0.01}, "unmodelled[1].period_mm"),
    ({"name": "transmission_error", "segment": 1, "amplitude_mm": 0.5, "period_mm": 1.0}, "unmodelled[1].amplitude_mm"),
    ({"name": "transmission_error", "segment": 1, "amplitude_mm": float("nan"), "period_mm": 1.0}, "unmodelled[1].amplitude_mm"),
    ({"name": "sheath_hysteresis", "segment": 1, "lag_mm": 0.1, "length_mm": 0.1}, "unmodelled[1].lag_mm"),
    ({"name": "lens_distortion", "k1": 0.01, "radius_mm": 40.0, "colour": 1}, "unmodelled[1].colour"),
    ({"name": "lens_distortion", "k1": 5.0, "radius_mm": 40.0}, "unmodelled[1].k1"),
])
def test_bad_unmodelled_tables_name_the_key(table, key):
    with pytest.raises(DescriptionError) as exc:
        parse_plant({**_base(), "unmodelled": [table]}, ROOT / "x.toml")
    assert exc.value.key == key


def test_an_unmodelled_effect_listed_twice_is_refused():
    t = {"name": "sheath_hysteresis", "segment": 1, "lag_mm": 0.01, "length_mm": 0.1}
    with pytest.raises(DescriptionError, match="twice"):
        parse_plant({**_base(), "unmodelled": [t, dict(t)]}, ROOT / "x.toml")


def _ramp(plant: SimulatedPlant, q_mm, rate_s=0.01):
    """Set the drives along q_mm (k, 2), advancing ``rate_s`` each; returns drives and tendons."""
    drv, ten = [], []
    for i, q in enumerate(q_mm, 1):
        plant._setpoint = np.r_[q, 0.0, 0.0]  # noqa: SLF001 - the raw drive, no safety layer needed here
        plant.advance(i * rate_s)
        drv.append(plant.drive_positions()[:2])
        ten.append(plant.tendon_mm())
    return np.asarray(drv), np.asarray(ten)


def test_the_plant_applies_the_transmission_error_to_its_tendon():
    cfg = load_plant_config(UNMOD / "transmission_error.toml")
    te = cfg.unmodelled[0]
    plant = SimulatedPlant(cfg, control_rate_hz=200.0)
    q = np.column_stack([np.linspace(0, 2.5, 120), np.zeros(120)])
    drv, ten = _ramp(plant, q)
    assert np.allclose(ten[:, 0] - drv[:, 0], te.offset_mm(drv[:, 0]), atol=1e-12)
    assert np.allclose(ten[:, 1], drv[:, 1], atol=1e-12)  # the other tendon untouched


def test_the_plant_applies_the_sheath_hysteresis_after_backlash():
    cfg = load_plant_config(UNMOD / "sheath_hysteresis_coupling.toml")
    h = cfg.unmodelled[0]
    assert isinstance(h, SheathHysteresis) and h.segment == 2
    plant = SimulatedPlant(cfg, control_rate_hz=200.0)
    q2 = np.r_[np.linspace(0, 1.5, 60), np.linspace(1.5, -1.0, 100)]
    drv, ten = _ramp(plant, np.column_stack([np.zeros_like(q2), q2]))
    # the plant steps at its control rate; the loop is rate-independent, so the drive samples suffice
    expected = hysteresis_sequence(np.r_[0.0, drv[:, 1]], h.lag_mm, h.length_mm)[1:]
    assert np.allclose(ten[:, 1], expected, atol=1e-4)
    assert np.max(np.abs(ten[:, 1] - drv[:, 1])) == pytest.approx(h.lag_mm, rel=0.02)


def test_lens_distortion_reaches_the_camera_and_the_run_repeats():
    cfg = load_plant_config(UNMOD / "lens_distortion_camera_misalignment.toml")
    plain = replace(cfg, unmodelled=())
    d1 = simulate_excitation(SimulatedPlant(cfg, control_rate_hz=100.0), 8)
    d2 = simulate_excitation(SimulatedPlant(cfg, control_rate_hz=100.0), 8)
    d0 = simulate_excitation(SimulatedPlant(plain, control_rate_hz=100.0), 8)
    assert np.array_equal(d1.pose(), d2.pose())  # seeded: deterministic
    assert np.array_equal(d1.q_mm, d0.q_mm)  # the drives do not know about the lens
    shift = np.hypot(d1.x_mm - d0.x_mm, d1.y_mm - d0.y_mm)  # same seed: same noise, so the lens alone
    # what the distortion predicts for the (noisy) undistorted image, in the camera frame
    ld = cfg.unmodelled[0]
    xd, yd, _ = distort(ld, d0.x_mm, d0.y_mm, d0.phi_deg)
    assert np.allclose(shift, np.hypot(xd - d0.x_mm, yd - d0.y_mm), atol=5e-3)  # noise moves the point a little
    assert shift.max() > 3 * cfg.sensors.camera.noise_xy_mm


def test_tdscr_simulate_makes_data_from_an_unmodelled_plant(tmp_path, capsys):
    out = tmp_path / "data.csv"
    rc = cli.main(["simulate", str(UNMOD / "transmission_error.toml"), "--excite", "4", "--out", str(out),
                   "--rate-hz", "100", "--quiet", "--logs-dir", str(tmp_path / "logs")])
    assert rc == 0
    assert "transmission_error_1" in capsys.readouterr().out
    assert len(read_measured(out)) == 4
