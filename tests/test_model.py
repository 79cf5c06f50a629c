"""The symbolic cell model: independent references, analytic cases and physical properties."""

from __future__ import annotations

import csv
import math

import casadi as ca
import numpy as np
import pytest

from tdscr_ctrl.conventions import initial_direction
from tdscr_ctrl.model import build_model
from tdscr_ctrl.model.propagation import residual_eq10


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_reproduces_reference_table(paper_model, reference_csv):
    rows = _rows(reference_csv)
    q = np.array([[float(r["q1_mm"]), float(r["q2_mm"])] for r in rows])
    d = np.array([[int(r["dir1"]), int(r["dir2"])] for r in rows])
    out = paper_model.tip_pose(q, d)
    for key, col in [("x_mm", "x_mm"), ("y_mm", "y_mm"), ("phi_deg", "phi_deg")]:
        ref = np.array([float(r[col]) for r in rows])
        # the file carries 6 decimals: agreement to its rounding is 5e-7
        assert np.max(np.abs(out[key] - ref)) < 1e-6, key
    for j, col in enumerate(["T1_N", "T2_N"]):
        ref = np.array([float(r[col]) for r in rows])
        assert np.max(np.abs(out["T_N"][:, j] - ref)) < 1e-6, col


def test_segment_total_angle_is_q_over_D0(paper_model, paper_desc):
    rng = np.random.default_rng(1)
    q = rng.uniform(-3.6, 3.6, size=(50, 2))
    d = rng.choice([-1, 1], size=(50, 2))
    out = paper_model.tip_pose(q, d)
    np.testing.assert_allclose(np.radians(out["total_angle_deg"]), q / paper_desc.D0_mm, atol=1e-12)
    assert np.max(np.abs(out["q_residual_mm"])) < 1e-9  # 1e-12 m


def test_frictionless_equals_constant_curvature_arc(paper_desc):
    desc = paper_desc.with_friction((0.0, 0.0))
    m = build_model(desc, "improved")
    D0, L = desc.D0_mm, desc.segments[0].length_mm
    for q1 in (-3.0, -1.0, 0.5, 2.5):
        out = m.tip_pose([q1, 0.0], [1, 1])
        th = q1 / D0
        R = L / th - D0 / 2  # spring-axis arc radius
        x, y = R * (1 - math.cos(th)), R * math.sin(th)
        # the straight distal segment continues along the tangent, length L
        x += L * math.sin(th)
        y += L * math.cos(th)
        assert out["x_mm"] == pytest.approx(x, abs=1e-9)
        assert out["y_mm"] == pytest.approx(y, abs=1e-9)
        assert out["phi_deg"] == pytest.approx(math.degrees(th), abs=1e-9)
        # and all cells carry the same tension
        assert np.ptp(np.asarray(m.chain(m.fk(np.array([q1, 0]) * 1e-3, [1, 1], m.p_nominal)[2], [1, 1], m.p_nominal)[4])[:40]) < 1e-14


def test_pcc_is_two_arcs(paper_desc):
    m = build_model(paper_desc, "pcc")
    D0, L = paper_desc.D0_mm, paper_desc.segments[0].length_mm
    q1, q2 = 1.5, -2.0
    t1, t2 = q1 / D0, q2 / D0
    out = m.tip_pose([q1, q2], [1, -1])
    # arc I, then arc II rotated by t1 (clockwise-positive rotation, eq. 16)
    p1 = np.array([L / t1 * (1 - math.cos(t1)), L / t1 * math.sin(t1)])
    a2 = np.array([L / t2 * (1 - math.cos(t2)), L / t2 * math.sin(t2)])
    R = np.array([[math.cos(t1), math.sin(t1)], [-math.sin(t1), math.cos(t1)]])
    tip = p1 + R @ a2
    assert out["x_mm"] == pytest.approx(tip[0], abs=1e-9)
    assert out["y_mm"] == pytest.approx(tip[1], abs=1e-9)
    assert out["phi_deg"] == pytest.approx(math.degrees(t1 + t2), abs=1e-9)


@pytest.mark.parametrize("variant", ["improved", "simplified", "pcc"])
def test_mirror_symmetry(paper_desc, variant):
    """q -> -q (with directions) mirrors the backbone, heading and tensions exactly.

    The spring axis lies D0/2 from the backbone on the tendon side (CONVENTIONS 6), so the
    axis tip is the backbone tip plus (D0/2)(cos t - 1, -sin t) in the base frame (t = tip
    heading): x(q) + x(-q) = D0 (cos t - 1) and y(q) - y(-q) = -D0 sin t. PCC has no offset.
    """
    m = build_model(paper_desc, variant)
    rng = np.random.default_rng(2)
    q = rng.uniform(-3.5, 3.5, size=(20, 2))
    d = rng.choice([-1, 1], size=(20, 2))
    a, b = m.tip_pose(q, d), m.tip_pose(-q, -d)
    t = np.radians(a["phi_deg"])
    D0 = 0.0 if variant == "pcc" else paper_desc.D0_mm
    np.testing.assert_allclose(a["x_mm"] + b["x_mm"], D0 * (np.cos(t) - 1), atol=1e-10)
    np.testing.assert_allclose(a["y_mm"] - b["y_mm"], -D0 * np.sin(t), atol=1e-10)
    np.testing.assert_allclose(a["phi_deg"], -b["phi_deg"], atol=1e-10)
    np.testing.assert_allclose(a["T_N"], -b["T_N"], atol=1e-12)


def test_pull_and_release_differ_in_the_physical_sense(paper_model):
    """Same q: pulling needs a higher base tension (friction resists), and concentrates
    bending at the base; releasing concentrates it towards the tip."""
    m = paper_model
    q = np.array([0.0, 2.5])
    pull, rel = m.tip_pose(q, [1, 1]), m.tip_pose(q, [1, -1])
    assert pull["T_N"][1] > rel["T_N"][1] > 0
    assert pull["phi_deg"] == pytest.approx(rel["phi_deg"], abs=1e-9)  # total angle fixed by q
    # same heading, different shape: with bending concentrated proximally the tip swings further out
    assert pull["x_mm"] > rel["x_mm"] + 0.1
    phis_pull = np.asarray(m.chain(m.fk(q * 1e-3, [1, 1], m.p_nominal)[2], [1, 1], m.p_nominal)[4]).ravel()[40:]
    phis_rel = np.asarray(m.chain(m.fk(q * 1e-3, [1, -1], m.p_nominal)[2], [1, -1], m.p_nominal)[4]).ravel()[40:]
    assert np.all(np.diff(phis_pull) < 0) and np.all(np.diff(phis_rel) > 0)


def test_improved_equation_residual_below_1e_12_over_workspace(paper_model, paper_desc):
    """Eq. (10) in the paper's own form holds in every cell, for the whole actuation range."""
    m = paper_model
    k = [paper_desc.D0_mm * 1e-3 * s.l0_mm * 1e-3 / s.EI_Nm2 for s in paper_desc.segments]
    mu = [s.mu for s in paper_desc.segments]
    worst = 0.0
    for q1 in np.linspace(-3.665, 3.665, 9):
        for q2 in np.linspace(-3.665, 3.665, 9):
            for d in [(1, 1), (-1, -1), (1, -1), (-1, 1)]:
                tau = m.fk(np.array([q1, q2]) * 1e-3, d, m.p_nominal)[2]
                phis = np.asarray(m.chain(tau, d, m.p_nominal)[4]).ravel()
                for j in range(2):
                    ph = phis[40 * j : 40 * (j + 1)]
                    T = ph / k[j]
                    r = residual_eq10(T[:-1], T[1:], ph[:-1], ph[1:], d[j], mu[j])
                    worst = max(worst, float(np.max(np.abs(r))))
    assert worst < 1e-12


def test_force_control_matches_displacement_control(paper_model):
    m = paper_model
    out = m.tip_pose([1.2, -0.8], [1, -1])
    ft = m.tip_pose_tension(out["T_N"], [1, -1])
    np.testing.assert_allclose(ft["q_mm"], [1.2, -0.8], atol=1e-10)
    assert ft["x_mm"] == pytest.approx(out["x_mm"], abs=1e-9)
    assert ft["phi_deg"] == pytest.approx(out["phi_deg"], abs=1e-9)


def test_jacobian_matches_finite_differences(paper_model):
    m = paper_model
    p = m.p_nominal
    for q, d in [([1.0, 0.5], [1, 1]), ([-2.0, 1.5], [-1, 1]), ([0.0, 0.0], [1, 1]), ([3.0, -3.0], [1, -1])]:
        q = np.array(q) * 1e-3
        pose, J = m.fk_jac(q, d, p)
        J = np.asarray(J)
        h = 1e-9
        Jfd = np.column_stack(
            [(np.asarray(m.fk(q + h * e, d, p)[0]) - np.asarray(m.fk(q - h * e, d, p)[0])).ravel() / (2 * h) for e in np.eye(2)]
        )
        np.testing.assert_allclose(J, Jfd, rtol=1e-5, atol=1e-6)


def test_parameter_derivatives_match_finite_differences(paper_model):
    m = paper_model
    q, s, p = ca.SX.sym("q", 2), ca.SX.sym("s", 2), ca.SX.sym("p", len(m.p_nominal))
    pose = m.fk(q, s, p)[0]
    Jp = ca.Function("Jp", [q, s, p], [ca.jacobian(pose, p)])
    q0, s0, p0 = np.array([2.0e-3, 1.5e-3]), [1, 1], m.p_nominal
    J = np.asarray(Jp(q0, s0, p0))
    for i, name in enumerate(m.layout.names):
        h = 1e-6 * max(abs(p0[i]), 1e-6)
        dp = np.zeros_like(p0)
        dp[i] = h
        fd = (np.asarray(m.fk(q0, s0, p0 + dp)[0]) - np.asarray(m.fk(q0, s0, p0 - dp)[0])).ravel() / (2 * h)
        np.testing.assert_allclose(J[:, i], fd, rtol=1e-4, atol=1e-9 / h * 1e-6, err_msg=name)
    # under displacement control the shape does not depend on EI (only the tensions do)
    assert np.max(np.abs(J[:, m.layout.index("EI_1_Nm2")])) < 1e-9


def test_nan_input_is_refused(paper_model):
    from tdscr_ctrl.errors import InputError

    with pytest.raises(InputError, match="finite"):
        paper_model.tip_pose([np.nan, 0.0], [1, 1])
    with pytest.raises(InputError, match="directions"):
        paper_model.tip_pose([1.0, 0.0], [0, 1])


def test_initial_direction_is_sign_of_q():
    np.testing.assert_array_equal(initial_direction([-1.0, 0.0, 2.0]), [-1, 1, 1])
