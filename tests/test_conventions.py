"""Frames, units and motion directions (CONVENTIONS.md)."""

from __future__ import annotations

import numpy as np
import pytest

from tdscr_ctrl.conventions import (
    directions_from_sequence,
    planar_from_pose3d,
    planar_rotation,
    pose3d_from_planar,
    wrap_deg,
)


def test_rotation_is_clockwise_positive():
    # heading phi = 90 deg points along +x: R(pi/2) maps the local +y (0, 1) to (+1, 0)
    np.testing.assert_allclose(planar_rotation(np.pi / 2) @ [0.0, 1.0], [1.0, 0.0], atol=1e-15)


def test_pose3d_rot_turns_the_bending_plane_about_plus_z():
    pos, d = pose3d_from_planar(10.0, 50.0, 90.0, 90.0, 5.0)
    np.testing.assert_allclose(pos, [0.0, 10.0, 55.0], atol=1e-12)  # x axis turned onto +Y
    np.testing.assert_allclose(d, [0.0, 1.0, 0.0], atol=1e-12)
    pos, d = pose3d_from_planar(10.0, 50.0, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(pos, [10.0, 0.0, 50.0])
    np.testing.assert_allclose(d, [0.0, 0.0, 1.0])


@pytest.mark.parametrize("rot", [-170.0, -30.0, 0.0, 45.0, 120.0])
def test_planar_round_trip(rot):
    pos, d = pose3d_from_planar(-12.0, 40.0, 33.0, rot, 7.0)
    x, z, phi, out = planar_from_pose3d(pos, d, rot)
    assert (x, z, phi) == pytest.approx((-12.0, 47.0, 33.0), abs=1e-9)
    assert out == pytest.approx(0.0, abs=1e-12)


def test_out_of_plane_component_is_reported():
    x, z, phi, out = planar_from_pose3d([10.0, 0.0, 50.0], [0.0, 1.0, 1.0], 0.0)
    assert out == pytest.approx(np.sqrt(0.5))
    assert phi == pytest.approx(0.0)


def test_directions_follow_the_last_motion_and_hold():
    q = np.array([[0.0], [0.5], [1.0], [1.0], [0.8], [0.8], [0.9]])
    np.testing.assert_array_equal(directions_from_sequence(q)[:, 0], [1, 1, 1, 1, -1, -1, 1])
    # pushed from straight: released (-1) from the start
    np.testing.assert_array_equal(directions_from_sequence([[-0.2], [-0.5]])[:, 0], [-1, -1])
    # a deadband ignores encoder jitter
    jitter = np.array([[1.0], [1.0004], [0.9997], [1.0002]])
    np.testing.assert_array_equal(directions_from_sequence(jitter, deadband_mm=0.001)[:, 0], [1, 1, 1, 1])


def test_wrap():
    np.testing.assert_allclose(wrap_deg([190.0, -190.0, 180.0, 0.0]), [-170.0, 170.0, -180.0, 0.0])
