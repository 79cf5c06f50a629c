"""Mechanical and drive/camera effects as the model defines them (the plant and calibration share these)."""

from __future__ import annotations

import numpy as np
import pytest

from tdscr_ctrl.model import build_model
from tdscr_ctrl.model.effects import (
    backlash_sequence,
    base_from_camera,
    camera_from_base,
    drive_to_tendon,
    effect,
    predict_measured,
)


@pytest.fixture(scope="module")
def loaded(paper_desc):
    return build_model(paper_desc.with_effects((effect("tip_load", fx_N=0.004, fy_N=0.0),)))


def test_tip_load_deflects_towards_the_force_and_keeps_q(paper_model, loaded):
    q, d = [1.0, -0.5], [1, -1]
    a, b = paper_model.tip_pose(q, d), loaded.tip_pose(q, d)
    assert b["x_mm"] > a["x_mm"] + 0.1  # +x force pushes the tip towards +x
    np.testing.assert_allclose(b["total_angle_deg"], a["total_angle_deg"], atol=1e-9)  # q still fixes the angles
    assert np.max(np.abs(b["q_residual_mm"])) < 1e-9
    # the tendon carries less tension because the load helps bending towards +x in segment I
    assert b["T_N"][0] < a["T_N"][0]


@pytest.mark.slow  # the tip load stays covered by test_tip_load_deflects_towards_the_force_and_keeps_q
def test_tip_load_is_a_converged_equilibrium(paper_desc, loaded):
    """The fk solution is a fixed point: the load angles implied by its shape are the ones used."""
    import tdscr_ctrl.model.catheter as C

    saved = C.TIP_LOAD_FIXED_POINT
    try:
        C.TIP_LOAD_FIXED_POINT = 11
        ref = C.CatheterModel(loaded.desc)
    finally:
        C.TIP_LOAD_FIXED_POINT = saved
    q, d = [2.5, 2.0], [1, 1]
    a, b = loaded.tip_pose(q, d), ref.tip_pose(q, d)
    assert abs(a["x_mm"] - b["x_mm"]) < 1e-5 and abs(a["y_mm"] - b["y_mm"]) < 1e-5


def test_compliance_reduces_bending_under_tension(paper_desc, paper_model):
    m = build_model(paper_desc.with_effects((effect("compliance", 2, mm_per_N=0.5),)))
    q, d = [0.0, 2.0], [1, 1]
    a, b = paper_model.tip_pose(q, d), m.tip_pose(q, d)
    assert 0 < b["phi_deg"] < a["phi_deg"]
    # q = D0 * theta + c * T  exactly
    T2 = b["T_N"][1]
    assert np.radians(b["total_angle_deg"][1]) * paper_desc.D0_mm + 0.5 * T2 == pytest.approx(2.0, abs=1e-10)


def test_coupling_moves_the_proximal_segment_with_distal_tension(paper_desc, paper_model):
    m = build_model(paper_desc.with_effects((effect("coupling", mm_per_N=0.4),)))
    q, d = [0.0, 2.0], [1, 1]
    a, b = paper_model.tip_pose(q, d), m.tip_pose(q, d)
    assert a["total_angle_deg"][0] == pytest.approx(0.0, abs=1e-12)
    th1 = np.radians(b["total_angle_deg"][0])
    assert th1 * paper_desc.D0_mm == pytest.approx(0.4 * b["T_N"][1], rel=1e-9)


def test_backlash_is_a_dead_band_at_reversals():
    q = np.r_[np.linspace(0, 2, 21), np.linspace(2, 1, 11)[1:]][:, None]
    t = backlash_sequence(q, 0.2)[:, 0]
    assert t[20] == pytest.approx(1.9)  # pulling: lags by half the play
    # after the reversal the tendon does not move until the drive has travelled the play (0.2 mm)
    assert np.allclose(t[21:22], 1.9)  # 1.9 mm drive: still in the play
    assert t[-1] == pytest.approx(1.1)  # then lags by half the play on the other side


def test_drift_and_camera(paper_desc):
    d = paper_desc.with_effects((effect("drift", 1, rate_mm_per_s=0.01),))
    q = np.zeros((3, 2))
    out = drive_to_tendon(d, q, [0.0, 10.0, 20.0])
    np.testing.assert_allclose(out[:, 0], [0.0, 0.1, 0.2])
    np.testing.assert_allclose(out[:, 1], 0.0)
    x, y, phi = camera_from_base(np.array([10.0]), np.array([60.0]), np.array([30.0]), 2.0, 1.02, 0.3, -0.2)
    back = base_from_camera(x, y, phi, 2.0, 1.02, 0.3, -0.2)
    np.testing.assert_allclose(np.ravel(back), [10.0, 60.0, 30.0], atol=1e-12)
    assert phi[0] == pytest.approx(32.0)


def test_predict_measured_applies_every_stage(paper_desc, paper_model):
    d = paper_desc.with_effects((effect("camera_misalignment", rotation_deg=0.0, scale=1.0, offset_x_mm=1.0, offset_y_mm=0.0),))
    q = np.column_stack([np.linspace(0, 1, 5), np.zeros(5)])
    pred = predict_measured(d, build_model(d), q, np.arange(5.0))
    plain = paper_model.tip_pose(q, np.ones_like(q, dtype=int))
    np.testing.assert_allclose(pred["x_mm"], plain["x_mm"] + 1.0, atol=1e-9)
