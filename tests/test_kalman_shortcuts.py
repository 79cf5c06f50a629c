"""The filter's shortcuts against the plain computations they replace, bit for bit, on random
cases: the Kalman update (filterpy's ``update``), the camera -> base frame map
(``base_from_camera``) and the turn candidates of the reversal tracker."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from filterpy.kalman import update as filterpy_update

from tdscr_ctrl.estimation import filter_settings_for, kalman
from tdscr_ctrl.estimation.camera_frame import CameraToBase
from tdscr_ctrl.estimation.reversals import ReversalTracker
from tdscr_ctrl.estimation.settings import TURN_PLAY_FREE
from tdscr_ctrl.model.effects import base_from_camera
from tdscr_ctrl.sensor_spec import SensorSpec


def _bits(a) -> bytes:
    return np.asarray(a, dtype=float).tobytes()


def test_update_is_filterpys_bit_for_bit():
    rng = np.random.default_rng(3)
    for i in range(400):
        A = rng.normal(size=(6, 6)) * rng.uniform(0.01, 3.0)
        P = A @ A.T + np.eye(6) * rng.uniform(1e-6, 1.0)
        B = rng.normal(size=(3, 3)) * rng.uniform(0.01, 1.0)
        R = B @ B.T + np.eye(3) * 1e-4
        x, z = rng.normal(size=6) * 5.0, rng.normal(size=3) * 5.0
        xf, Pf = filterpy_update(x, P, z, R, kalman.H)
        S = P[:3, :3] + R if i % 2 else None  # (given by the innovation, or made here)
        xu, Pu = kalman.update(x, P, z, R, S)
        assert _bits(xu) == _bits(xf)
        assert _bits(Pu) == _bits(0.5 * (Pf + Pf.T))


def test_innovation_covariance_is_the_updates():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(6, 6))
    P = A @ A.T + np.eye(6)
    meas = kalman.Measurement(0.0, 0.0, rng.normal(size=3), np.eye(3) * 0.01, np.zeros(3), np.zeros(8), np.zeros((3, 3)))
    z, y, d2, S = kalman.innovation(rng.normal(size=6), P, meas)
    assert _bits(S) == _bits(np.dot(np.dot(kalman.H, P), kalman.H.T) + meas.R)
    assert math.isclose(d2, float(y @ np.linalg.solve(S, y)), rel_tol=1e-12)


def test_camera_to_base_is_base_from_camera_bit_for_bit():
    rng = np.random.default_rng(5)
    frames = [(0.0, 1.0, 0.0, 0.0), (90.0, 1.0, 0.0, 0.0), (-3.0, 1.02, 1.5, -2.0)]
    frames += [tuple(float(v) for v in (rng.normal() * 20.0, rng.uniform(0.8, 1.2), rng.normal() * 5.0,
                                        rng.normal() * 5.0)) for _ in range(30)]
    for frame in frames:
        to_base = CameraToBase(frame)
        for x, y, phi in rng.normal(size=(40, 3)) * [30.0, 30.0, 90.0]:
            ref = np.array(base_from_camera(float(x), float(y), float(phi), *frame), dtype=float)
            assert _bits(to_base(float(x), float(y), float(phi))) == _bits(ref)


def _plain_turn_candidates(rev: ReversalTracker, t: float) -> np.ndarray:
    """ReversalTracker.turn_candidates as it was written before its shortcut."""
    since = t - rev.t_moved
    free = np.array([pm <= 0 or (bool(p) and float(play) <= TURN_PLAY_FREE * rev.tracker.deadband_mm)
                     for pm, p, play in zip(rev.play_max, rev.plays, rev.play_mm)])
    ok = rev.turn_ok & free & rev.moved & np.isnan(rev.rev_q0) & (since > 0)
    return np.flatnonzero(ok & ((since <= rev.settings.turn_window_s) | rev.early))


def test_turn_candidates_are_the_plain_rule(paper_desc):
    rng = np.random.default_rng(6)
    base = dataclasses.replace(filter_settings_for(paper_desc, SensorSpec(), control_rate_hz=250.0), turn_window_s=0.1)
    n = 2
    for _ in range(300):
        rev = ReversalTracker(n, base, np.where(rng.random(n) < 0.2, 0.1, 0.0))
        rev.play_max = np.where(rng.random(n) < 0.5, 0.0, 0.3)
        rev.moved = rng.random(n) < 0.8
        rev.rev_q0 = np.where(rng.random(n) < 0.2, 1.0, np.nan)
        rev.t_moved = rng.uniform(-0.3, 1.2, n)
        rev.early = rng.random(n) < 0.2
        rev.plays = [list(rng.uniform(0.0, 0.01, rng.integers(0, 3))) for _ in range(n)]
        rev.play_mm = np.array([np.mean(p) if p else np.nan for p in rev.plays])
        t = float(rng.uniform(0.0, 1.0))
        got, ref = rev.turn_candidates(t), _plain_turn_candidates(rev, t)
        assert got.dtype == ref.dtype and got.tolist() == ref.tolist()


def test_wrap1_is_wrap_deg_bit_for_bit():
    from tdscr_ctrl.conventions import wrap_deg

    rng = np.random.default_rng(7)
    values = list(rng.normal(size=2000) * 400.0) + [-180.0, 180.0, 540.0, -540.0, 0.0, -0.0, 1e-300, -1e-300, 1e300,
                                                     359.99999999999994, math.inf, -math.inf, math.nan]
    with np.errstate(invalid="ignore"):
        for v in values:
            assert _bits(kalman.wrap1_deg(float(v))) == _bits(float(wrap_deg(v)))


def test_bias_noise_without_decay_is_the_plain_formula():
    rng = np.random.default_rng(8)
    for _ in range(300):
        Ca = np.abs(rng.normal(size=8))
        Cb = Ca + np.abs(rng.normal(size=8)) * (rng.random(8) < 0.7)
        Cb[6] = Ca[6] + (rng.random() < 0.3)  # (a reversal in between, or none)
        lam, keep = np.abs(rng.normal(size=3)) + 0.1, float(rng.uniform(0.5, 1.0))
        f, q = kalman.bias_noise(Ca, Cb, lam, keep)
        assert f == (1.0 if Cb[6] == Ca[6] else keep ** (Cb[6] - Ca[6]))
        assert _bits(q) == _bits(lam * (Cb[:3] - f * f * Ca[:3]) + (Cb[3:6] - f * f * Ca[3:6]))
