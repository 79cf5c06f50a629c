"""The tip estimator: hand-computed Kalman steps, exact latency handling, dropouts, outliers,
bad encoder readings, determinism, and the filter against model-alone and camera-alone.

Synthetic runs are generated from the model itself: encoder readings on the 1 um grid ->
model pose (directions as the estimator's own rule) -> truth = model pose + an injected
model error; camera = truth + seeded noise, with latency, dropouts and outliers.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from tdscr_ctrl.conventions import directions_from_sequence
from tdscr_ctrl.errors import InputError
from tdscr_ctrl.estimation import (
    FilterSettings,
    TipEstimator,
    filter_settings_for,
    model_accuracy_sigma,
)
from tdscr_ctrl.model.effects import camera_from_base, effect
from tdscr_ctrl.sensor_spec import CameraSpec, SensorSpec, believed_sensors
from tdscr_ctrl.signals import CameraSample, EncoderState

RATE = 200.0
RES = 1e-3


@pytest.fixture(scope="module")
def settings(paper_desc):
    """The derived settings with the model's directions taken from the encoders (rule 8): the
    exact-filter tests compare against references that do so. Reversal confirmation (on by
    default for a description without a calibrated play) is tested on its own below."""
    return dataclasses.replace(filter_settings_for(paper_desc, SensorSpec(), control_rate_hz=RATE),
                               reversal_play_max_mm=())


def sinus_q(n, rate=RATE, amp=(2.0, 1.5), f=(0.5, 0.8)):
    """Encoder readings on the 1 um grid: both tendons moving, both directions."""
    t = np.arange(n) / rate
    q = np.c_[amp[0] * np.sin(2 * np.pi * f[0] * t), amp[1] * np.sin(2 * np.pi * f[1] * t + 0.7)]
    return t, np.round(q / RES) * RES


def model_poses(model, q, deadband_mm):
    d = directions_from_sequence(q, deadband_mm)
    out = model.tip_pose(q, d)
    return np.c_[out["x_mm"], out["y_mm"], out["phi_deg"]]


def camera_stream(truth, t, every, latency_steps, sigma, seed, outliers=(), dropouts=()):
    """{arrival step: [CameraSample]} for frames every ``every`` steps (frame index in outliers/dropouts)."""
    rng = np.random.default_rng(seed)
    out = {}
    for i, k in enumerate(range(0, len(t), every)):
        z = truth[k] + rng.standard_normal(3) * sigma
        if i in outliers:
            z = truth[k] + 30.0 * np.asarray(sigma)
        valid = i not in dropouts
        s = CameraSample(float(t[k]), float(t[k]) + latency_steps / RATE, *(z if valid else (np.nan,) * 3), valid=valid)
        out.setdefault(k + latency_steps, []).append(s)
    return out


def run(est, t, q, stream, nan_steps=()):
    res = []
    for k in range(len(t)):
        qk = (math.nan, math.nan) if k in nan_steps else (float(q[k, 0]), float(q[k, 1]))
        res.append(est.step(EncoderState(float(t[k]), qk), stream.get(k, [])))
    return res


SIGMA = np.array([0.1, 0.1, 0.5])


# ---- settings ------------------------------------------------------------------------
def test_settings_derivation_and_round_trip(paper_desc, settings):
    cam = CameraSpec()
    assert settings.camera_sigma == (cam.noise_xy_mm, cam.noise_xy_mm, cam.noise_phi_deg)
    np.testing.assert_allclose(settings.R_camera, np.diag([0.01, 0.01, 0.25]))
    assert settings.encoder_sigma_mm == pytest.approx(RES / math.sqrt(12))
    # a-priori model error from the paper's MAE: sigma_xy = MAE / sqrt(pi/2), sigma_phi = MAE sqrt(pi/2)
    pos, phi = paper_desc.accuracy["improved"]
    assert (pos, phi) == (1.44, 2.63)  # paper Table I, from models/paper_prototype.toml
    assert settings.bias_sigma[0] == pytest.approx(pos / math.sqrt(math.pi / 2))
    assert settings.bias_sigma[2] == pytest.approx(phi * math.sqrt(math.pi / 2))
    assert settings.bias_travel_mm == pytest.approx(paper_desc.q_bend_limit_mm())
    assert model_accuracy_sigma(paper_desc, "pcc")[0] > model_accuracy_sigma(paper_desc, "simplified")[0] > settings.bias_sigma[0]
    assert settings.reacquire_after == 3  # 0.01 ** 3 < 1e-6
    assert FilterSettings.from_dict(settings.to_dict()) == settings
    with pytest.raises(InputError):
        FilterSettings.from_dict({**settings.to_dict(), "bogus": 1})
    # a recording made before reversal confirmation existed still loads (confirmation off)
    old = {k: v for k, v in settings.to_dict().items() if k not in ("reversal_play_max_mm", "reversal_confirm_d2")}
    assert FilterSettings.from_dict(old).reversal_play_max_mm == ()
    with pytest.raises(InputError):
        dataclasses.replace(settings, camera_sigma=(0.1, -1.0, 0.5))
    with pytest.raises(InputError):
        filter_settings_for(paper_desc, SensorSpec(), control_rate_hz=float("nan"))


def test_camera_frame_from_a_calibrated_description(paper_desc, paper_model):
    cam = effect("camera_misalignment", rotation_deg=3.0, scale=1.02, offset_x_mm=0.8, offset_y_mm=-0.5)
    desc = paper_desc.with_effects((cam,))
    # (the truth here has no drive play: the model's directions from the encoders are exact)
    st = dataclasses.replace(filter_settings_for(desc, SensorSpec(), control_rate_hz=RATE), reversal_play_max_mm=())
    assert st.camera_frame == (3.0, 1.02, 0.8, -0.5)
    t, q = sinus_q(200)
    truth = model_poses(paper_model, q, st.direction_deadband_mm) + np.array([0.4, -0.3, 1.0])
    xc, yc, pc = camera_from_base(truth[:, 0], truth[:, 1], truth[:, 2], *st.camera_frame)
    seen = np.c_[xc, yc, pc]
    stream = {k: [CameraSample(t[k], t[k], *seen[k])] for k in range(0, 200, 6)}
    est = run(TipEstimator(paper_model, st), t, q, stream)
    err = est[-1].pose - truth[-1]
    assert np.all(np.abs(err) < [0.01, 0.01, 0.02])  # base frame, not camera frame
    assert est[-1].bias == pytest.approx([0.4, -0.3, 1.0], abs=0.02)


# ---- the Kalman filter against hand-computed steps ---------------------------------------
def test_linear_case_matches_hand_computed_kalman_steps(paper_model, settings):
    """Catheter at rest: the model pose is constant, the bias a random walk in time only.

    Reference: a 3-state bias filter written out here (independently of the 6-state filterpy
    filter of the estimator): P- = P + Sb dt/T; S = P- + Qe + R; K = P- S^-1;
    b += K (z - m - b); P = P- - K S K^T; the estimate is m + b with covariance P + Qe.
    """
    st = dataclasses.replace(settings, adapt_updates=0)
    q = np.array([1.0, 0.5])
    n = 12
    t = np.arange(n) / RATE
    b_true = np.array([0.3, -0.2, 1.0])
    # model pose and Jacobian from a different path of the model (fk_jac, not fk_warm/jac_tau)
    pose_si, J_si = (np.asarray(v) for v in paper_model.fk_jac(q / 1e3, [1.0, 1.0], paper_model.p_nominal))
    m = np.array([pose_si[0, 0] * 1e3, pose_si[1, 0] * 1e3, math.degrees(pose_si[2, 0])])
    assert m[2] == pytest.approx(math.degrees((q[0] + q[1]) / 1.4), abs=1e-9)  # heading = sum q / D0 (eq. 18)
    J = J_si.copy()
    J[2] *= 180.0 / math.pi / 1e3
    Qe = st.encoder_sigma_mm**2 * J @ J.T
    R = st.R_camera
    Sb = np.diag(np.square(st.bias_sigma))
    rng = np.random.default_rng(4)
    zs = m + b_true + rng.standard_normal((n, 3)) * SIGMA

    est = TipEstimator(paper_model, st)
    b, P = np.zeros(3), Sb.copy()
    for k in range(n):
        e = est.step(EncoderState(float(t[k]), tuple(q)), [CameraSample(float(t[k]), float(t[k]), *zs[k])])
        if k > 0:
            P = P + Sb * (1.0 / RATE) / st.bias_time_s
        S = P + Qe + R
        K = P @ np.linalg.inv(S)
        b = b + K @ (zs[k] - m - b)
        P = P - K @ S @ K.T
        np.testing.assert_allclose(e.model_pose, m, atol=1e-9)
        np.testing.assert_allclose(e.bias, b, atol=1e-9)
        np.testing.assert_allclose(e.pose, m + b, atol=1e-9)
        np.testing.assert_allclose(est.pose_cov, P + Qe, atol=1e-9)
    # and the very first step, by hand: b1 = Sb (Sb + Qe + R)^-1 (z - m)
    e1 = TipEstimator(paper_model, st).step(EncoderState(0.0, tuple(q)), [CameraSample(0.0, 0.0, *zs[0])])
    np.testing.assert_allclose(e1.bias, Sb @ np.linalg.solve(Sb + Qe + R, zs[0] - m), atol=1e-12)


# ---- reversals with an unknown drive play ------------------------------------------------
def test_reversal_confirmation_is_on_where_the_play_is_unknown(paper_desc):
    from tdscr_ctrl.estimation import REVERSAL_PLAY_MAX_MM
    from tdscr_ctrl.model.effects import effect

    st = filter_settings_for(paper_desc, SensorSpec(), control_rate_hz=RATE)
    assert st.reversal_play_max_mm == (REVERSAL_PLAY_MAX_MM, REVERSAL_PLAY_MAX_MM)
    cal = dataclasses.replace(paper_desc, effects=(effect("backlash", 1, width_mm=0.05),))
    assert filter_settings_for(cal, SensorSpec(), control_rate_hz=RATE).reversal_play_max_mm == (0.0, REVERSAL_PLAY_MAX_MM)


def _released(play_mm):
    """(t, drive q, plant tendon q): q1 pulled up for 1 s, then released; the plant's tendon lags
    by a play of ``play_mm`` (its friction flips only when the play is taken up)."""
    from tdscr_ctrl.model.effects import backlash_sequence

    n = 500
    t = np.arange(n) / RATE
    q1 = np.where(t < 1.0, 1.0 + 1.5 * t, 2.5 - 0.6 * (t - 1.0))
    q = np.round(np.c_[q1, np.full(n, -1.0)] / RES) * RES
    return t, q, backlash_sequence(q, np.array([play_mm, 0.0]), q_tendon0_mm=q[0])


def _filtered(model, t, q, truth, play_max, seed=3):
    """(the estimator, its estimates) of drive readings ``q`` with the camera every 8 steps, 12 steps
    late, seeing ``truth``; ``play_max``: the settings' ``reversal_play_max_mm``."""
    stream = camera_stream(truth, t, every=8, latency_steps=12, sigma=SIGMA, seed=seed)
    st = dataclasses.replace(filter_settings_for(model.desc, SensorSpec(), control_rate_hz=RATE),
                             reversal_play_max_mm=play_max)
    est = TipEstimator(model, st)
    return est, run(est, t, q, stream)


def _play_run(paper_model, play_mm, play_max):
    """:func:`_released` with a play of ``play_mm``. Camera every 8 steps, 12 steps late."""
    t, q, q_plant = _released(play_mm)
    truth = model_poses(paper_model, q_plant, 1e-9)
    est, got = _filtered(paper_model, t, q, truth, play_max)
    err = np.array([np.hypot(*(e.pose[:2] - truth[k, :2])) for k, e in enumerate(got)])
    return est, err, t, truth


def test_a_reversal_waits_for_the_camera_when_the_play_is_unknown(paper_model):
    play = 0.06
    est, err, t, truth = _play_run(paper_model, play, (0.3, 0.3))
    jump = np.hypot(*(truth[299, :2] - truth[230, :2]))  # (the plant's flip lies in between)
    ev = [e for e in est.reversals if e.tendon == 1]
    assert len(ev) == 1 and ev[0].how == "camera"
    assert ev[0].t_detected_s == pytest.approx(1.0, abs=0.02)
    # the play it measured: the flip is placed halfway between the camera frame that shows it and
    # the one before, so within half a frame period of travel (0.6 mm/s x 4 steps / 250 Hz = 9.6 um)
    assert abs(ev[0].travel_mm - play) <= 0.0096 + 1e-3
    assert est.play_mm[0] == pytest.approx(ev[0].travel_mm) and np.isnan(est.play_mm[1])
    # without confirmation the model flips at the first encoder counts: the estimate is off by
    # about the jump while the play is taken up; with it, it is right until the plant flips and
    # off only until the camera shows the flip (one frame + latency)
    _, err_off, _, _ = _play_run(paper_model, play, ())
    win = (t > 1.0) & (t < 1.4)
    assert jump > 0.5
    assert err_off[win].max() > 0.5 * jump
    assert err[win].mean() < 0.5 * err_off[win].mean()
    assert np.count_nonzero(err[win] > 0.5) < 0.5 * np.count_nonzero(err_off[win] > 0.5)
    # a play beyond what the camera can confirm: the travel bound makes the flip
    est2, _, _, _ = _play_run(paper_model, 0.25, (0.1, 0.1))
    assert [e.how for e in est2.reversals if e.tendon == 1] == ["travel"]


def test_a_flip_the_camera_shows_but_cannot_time_learns_the_play_s_upper_bound(paper_model):
    """The plant's friction jump differs from the model's (its friction off: 0.8 mm across the
    motion, 0.5 mm along it): after the flip no flip time fits the frame without the flip's renewed
    model error, so the frame tells *that* the tendon left its play, not *when*. The likeliest
    flip time of such a poorly fitting model is no measurement of the play: here it is the
    previous frame's (the jump's error along the motion reads as travel), 48 um where the play is
    60 (in a wall-clock run one put it 20 um after the turn, the drive's play 60 um: the next
    reversal then flipped by travel 40 um early, the estimate 3 mm off for 0.35 s). The drive's
    travel up to the frame is learned instead: an upper bound."""
    from tdscr_ctrl.conventions import directions_from_sequence

    play = 0.06
    t, q, q_plant = _released(play)
    truth = model_poses(paper_model, q_plant, 1e-9)
    k_flip = int(np.flatnonzero(np.diff(directions_from_sequence(q_plant, 1e-9)[:, 0]))[0]) + 1  # the plant's
    along = truth[k_flip + 20, :2] - truth[k_flip + 2, :2]
    along /= np.hypot(*along)
    truth[k_flip:, :2] += 0.8 * np.array([-along[1], along[0]]) + 0.5 * along
    est, _ = _filtered(paper_model, t, q, truth, (0.3, 0.3))
    ev = [e for e in est.reversals if e.tendon == 1]
    assert [e.how for e in ev] == ["camera"] and not ev[0].resolved
    k_frame = 8 * (k_flip // 8 + 1)  # the first frame after the plant's flip: it confirms the flip
    assert ev[0].t_made_s == pytest.approx(t[k_frame - 8])  # (the likeliest time: the frame before's)
    assert ev[0].travel_mm == pytest.approx(q[:k_frame, 0].max() - q[k_frame, 0], abs=RES / 2)  # (up to the frame)
    assert ev[0].travel_mm >= play and est.play_mm[0] == ev[0].travel_mm  # (never short: no early flip by travel)


def test_an_untimed_flip_learns_the_upper_bound_of_a_real_reversal_only(paper_desc):
    """The travel up to the sample is an upper bound of the play: learned as a real reversal's
    play, never as the first motion from rest's lower bound (the likeliest time's travel there)."""
    from tdscr_ctrl.estimation.reversals import ReversalTracker

    st = dataclasses.replace(filter_settings_for(paper_desc, SensorSpec(), control_rate_hz=RATE),
                             reversal_play_max_mm=(0.3, 0.3))
    for rest, plays, lower in ((True, [], 0.03), (False, [0.07], math.nan)):
        rev = ReversalTracker(2, st, np.zeros(2))
        rev.committed = np.array([1.0, 1.0])
        rev.rev_d0[0] = rev.rev_q0[0] = 2.5
        rev.rev_t0[0], rev.rev_rest[0] = 1.0, rest
        rev.confirm({0: (1.05, 2.47)}, upper_drv_mm=np.array([2.43, -1.0]))  # (likeliest: 30 um; by the sample: 70)
        ev = rev.events[-1]
        assert not ev.resolved and ev.from_rest == rest and ev.t_made_s == 1.05
        assert rev.plays[0] == pytest.approx(plays) and ev.travel_mm == pytest.approx(0.03 if rest else 0.07)
        assert np.isnan(lower) and np.isnan(rev.play_lower_mm[0]) or rev.play_lower_mm[0] == pytest.approx(lower)


def test_a_flip_made_by_travel_too_early_is_moved_to_the_next_frame(paper_model):
    """The play measured at earlier reversals (injected: 71 um) is shorter than this reversal's
    (74 um): the model flips by travel one step before the tendon does, and a camera frame is
    taken in between. That frame still shows the tip where it sat: the flip moves to the frame's
    time. Without the test the frame is applied to the
    flipped model (whose renewed model error lets it stretch that far), the estimate is dragged
    by the friction jump and the next frames are gated out until a re-acquisition."""
    t, q, q_plant = _released(0.074)
    truth = model_poses(paper_model, q_plant, 1e-9)
    stream = camera_stream(truth, t, every=8, latency_steps=12, sigma=SIGMA, seed=3)  # frames at k = 8 i
    base = dataclasses.replace(filter_settings_for(paper_model.desc, SensorSpec(), control_rate_hz=RATE),
                               reversal_play_max_mm=(0.3, 0.3))
    assert base.retime_window_s == pytest.approx(1.5 / CameraSpec().rate_hz)

    def go(window_s):
        est = TipEstimator(paper_model, dataclasses.replace(base, retime_window_s=window_s))
        rev = est.reversal_tracker
        rev.plays[0], rev.play_mm[0] = [0.071], 0.071  # as if measured (a little short) at an earlier reversal
        got = run(est, t, q, stream)
        err = np.array([np.hypot(*(e.pose[:2] - truth[k, :2])) for k, e in enumerate(got)])
        return est, err

    est, err = go(1.5 * 8 / RATE)
    ev = [e for e in est.reversals if e.tendon == 1]
    assert [e.how for e in ev] == ["travel", "retimed"]
    assert ev[0].t_made_s == pytest.approx(t[224])  # the drive 72 um back: the frame at k = 224 sees it still sit
    assert ev[1].t_made_s == pytest.approx(t[224]) and ev[1].travel_mm == pytest.approx(0.072, abs=RES / 2)
    assert est.play_mm[0] == 0.071 and est.counts.retimed == 1  # (a lower bound of the play: not learned)
    off, err_off = go(0.0)
    assert [e.how for e in off.reversals if e.tendon == 1] == ["travel"]
    jump = np.hypot(*(truth[260, :2] - truth[220, :2]))
    win = slice(224 + 12 + 1, 320)  # from the frame's arrival (12 steps late) on
    assert jump > 2.0 and err_off[win].max() > 0.4 * jump  # dragged by the jump
    assert err[win].max() < 0.05 * jump  # the filter's error stays near the camera's


def test_a_wiggle_from_rest_before_the_first_motion_is_still_from_rest(paper_model):
    """A controller's first command nudges the drive 3 um the other way (past the encoders'
    deadband) before it releases the tendon: the turn that follows is still the first motion
    from the straight catheter (the drive started somewhere inside its 60 um play), so its
    travel bounds the play from below and is not learned as the play."""
    from tdscr_ctrl.model.effects import backlash_sequence

    n = 300
    t = np.arange(n) / RATE
    q1 = np.where(t < 0.05, 0.06 * t, 0.003 - 2.0 * (t - 0.05))  # up to +3 um, then released
    q = np.round(np.c_[q1, np.full(n, 0.0)] / RES) * RES
    truth = model_poses(paper_model, backlash_sequence(q, np.array([0.06, 0.0])), 1e-9)
    st = dataclasses.replace(filter_settings_for(paper_model.desc, SensorSpec(), control_rate_hz=RATE),
                             reversal_play_max_mm=(0.3, 0.3))
    est = TipEstimator(paper_model, st)
    run(est, t, q, camera_stream(truth, t, every=8, latency_steps=12, sigma=SIGMA, seed=3))
    ev = [e for e in est.reversals if e.tendon == 1]
    assert ev and ev[0].from_rest and ev[0].t_detected_s > 0.05
    assert est.reversal_tracker.plays[0] == [] and est.play_lower_mm[0] == ev[0].travel_mm


def test_a_first_motion_from_rest_does_not_count_as_the_play(paper_model):
    """Released from the straight catheter, the drive starts centred in its play of 60 um: the
    first engagement comes after ~30 um, a lower bound of the play (``play_lower_mm``), not
    counted as a measurement. The first real reversal does not flip there (that would be before
    the tendon does): the camera finds the flip after the whole play, which is then measured."""
    from tdscr_ctrl.model.effects import backlash_sequence

    n = 500
    t = np.arange(n) / RATE
    q1 = np.where(t < 1.0, -2.0 * t, -2.0 + 0.6 * (t - 1.0))
    q = np.round(np.c_[q1, np.full(n, 0.0)] / RES) * RES
    st = dataclasses.replace(filter_settings_for(paper_model.desc, SensorSpec(), control_rate_hz=RATE),
                             reversal_play_max_mm=(0.3, 0.3))

    def go(play_mm):
        truth = model_poses(paper_model, backlash_sequence(q, np.array([play_mm, 0.0])), 1e-9)
        est = TipEstimator(paper_model, st)
        run(est, t, q, camera_stream(truth, t, every=8, latency_steps=12, sigma=SIGMA, seed=3))
        ev = [e for e in est.reversals if e.tendon == 1]
        assert ev[0].from_rest and ev[0].t_detected_s < 0.05
        assert abs(ev[0].travel_mm - play_mm / 2) <= 0.0096 + 1e-3 and est.play_lower_mm[0] == ev[0].travel_mm
        real = [e for e in ev if not e.from_rest]
        assert len(real) == 1 and real[0].t_detected_s == pytest.approx(1.0, abs=0.02)
        return est, ev[0], real[0]

    est, rest, real = go(0.06)
    assert real.how == "camera" and real.travel_mm == pytest.approx(0.06, abs=0.6 * 8 / RATE / 2 + RES)
    assert est.play_mm[0] == real.travel_mm and est.play_lower_mm[0] == rest.travel_mm


def _turn_run(paper_model, play_mm, play_max, turn_window_s=None, outliers=()):
    """q1 pulled up to a smooth turn at t = 1 s (zero speed there: the 1 um encoders stand still
    for ~0.2 s either side of it), then released; q2 held. The 'plant' is the exact model on the true
    (unquantised) q, its friction flipping at the true turn (or after a play of ``play_mm``).
    Camera every 8 steps, 12 steps late."""
    from tdscr_ctrl.model.effects import backlash_sequence

    n = 400
    t = np.arange(n) / RATE
    q_true = np.c_[2.5 - 0.05 * (t - 1.0) ** 2, np.full(n, -1.0)]
    q = np.round(q_true / RES) * RES
    q_plant = backlash_sequence(q_true, np.array([play_mm, 0.0]), q_tendon0_mm=q_true[0]) if play_mm else q_true
    truth = model_poses(paper_model, q_plant, 1e-12)
    stream = camera_stream(truth, t, every=8, latency_steps=12, sigma=SIGMA, seed=5, outliers=outliers)
    st = dataclasses.replace(filter_settings_for(paper_model.desc, SensorSpec(), control_rate_hz=RATE),
                             reversal_play_max_mm=play_max)
    if turn_window_s is not None:
        st = dataclasses.replace(st, turn_window_s=turn_window_s)
    est = TipEstimator(paper_model, st)
    got = run(est, t, q, stream)
    err = np.array([np.hypot(*(e.pose[:2] - truth[k, :2])) for k, e in enumerate(got)])
    return est, err, t, q


def test_the_camera_shows_a_turn_inside_the_encoder_deadband(paper_model):
    """Drives known to be free of play (reversal_play_max_mm 0: rule 8)."""
    est, err, t, q = _turn_run(paper_model, 0.0, ())
    # the encoders show the reversal only once q1 has dropped two counts below its highest reading
    t_enc = t[np.flatnonzero((t > 1.0) & (q[:, 0] <= q[:, 0].max() - 2 * RES))[0]]
    assert t_enc > 1.15
    ev = [e for e in est.reversals if e.tendon == 1]
    assert [e.how for e in ev] == ["turn"]
    assert 1.0 <= ev[0].t_made_s < t_enc and ev[0].travel_mm == 0.0
    # after the turn the model's friction is right before the encoders say so: the estimate is
    # back within 0.5 mm once the first frame taken after the turn is in (one frame period of
    # 8 steps plus the latency of 12), while the model flipping at the encoders is off until then
    _, err_off, _, _ = _turn_run(paper_model, 0.0, (), turn_window_s=0.0)

    def back_at(e):  # first time from which the error stays below 0.5 mm
        return t[np.flatnonzero(e > 0.5)[-1] + 1]

    assert err_off[(t > 1.0) & (t < t_enc)].min() > 0.5
    assert back_at(err_off) >= t_enc
    assert back_at(err) <= 1.0 + (8 + 12) / RATE + 1e-9
    # and once the encoders move the new way, the flip stands (no second reversal of the model)
    assert not est.reversal_tracker.early[0] and est.reversal_tracker.committed[0] == -1.0


def test_a_turn_is_looked_for_once_the_camera_has_measured_no_play(paper_model):
    """A drive of unknown play: its first reversal waits for the camera, which measures (almost)
    no play; from then on its turns are looked for. Turns at t = 1.5 s and 3 s (zero speed; the
    encoders stand still ~0.2 s around each)."""
    n = 720
    t = np.arange(n) / RATE
    q_true = np.c_[2.4 + 0.023 * np.cos(2.0 * np.pi * t / 3.0), np.full(n, -1.0)]
    q = np.round(q_true / RES) * RES
    truth = model_poses(paper_model, q_true, 1e-12)
    est, _ = _filtered(paper_model, t, q, truth, (0.3, 0.3), seed=5)
    ev = [e for e in est.reversals if e.tendon == 1]
    assert ev[0].how == "camera" and ev[0].travel_mm <= 2 * RES  # the first reversal: no play seen
    turns = [e for e in ev[1:] if e.how == "turn"]
    assert len(turns) == 2 and len(ev) == 3
    for e, t_turn in zip(turns, (1.5, 3.0)):
        assert t_turn <= e.t_made_s <= t_turn + 0.1


def test_wild_samples_at_a_stop_confirm_no_turn(paper_model):
    """A drive free of play (settings: rule 8) pulled up and stopped at t = 1 s: the encoders
    stand still, turns are looked for, and three wild samples (30 sigma) right after the stop
    are rejected without being read as a turn."""
    n = 300
    t = np.arange(n) / RATE
    q = np.round(np.c_[2.0 + 0.5 * np.minimum(t, 1.0), np.full(n, -1.0)] / RES) * RES
    truth = model_poses(paper_model, q, 1e-12)
    st = dataclasses.replace(filter_settings_for(paper_model.desc, SensorSpec(), control_rate_hz=RATE),
                             reversal_play_max_mm=())
    for outliers in ((), (26, 27, 28)):
        est = TipEstimator(paper_model, st)
        run(est, t, q, camera_stream(truth, t, every=8, latency_steps=12, sigma=SIGMA, seed=5, outliers=outliers))
        assert not est.reversals
        assert len(est.rejected) >= len(outliers)
    # the worst case (camera seed 5 of the default plant had one): a wild sample on the side a
    # turn would move the tip to, 7 mm beyond it across. "Turned" explains it far better than "not
    # turned", yet it fails the gate even with a turn's model-error renewal: no turn
    k = 26 * 8
    flipped = paper_model.tip_pose(q[k:k + 1], np.array([[-1, -1]]))  # q1 turned (q2 was released already)
    m1 = np.array([flipped["x_mm"][0], flipped["y_mm"][0], flipped["phi_deg"][0]])
    jump = m1 - truth[k]
    across = np.array([-jump[1], jump[0]]) / np.hypot(jump[0], jump[1])
    stream = camera_stream(truth, t, every=8, latency_steps=12, sigma=SIGMA, seed=5)
    wild = dataclasses.replace(stream[k + 12][0], x_mm=m1[0] + 7.0 * across[0], y_mm=m1[1] + 7.0 * across[1], phi_deg=m1[2])
    stream[k + 12] = [wild]
    assert np.hypot(*jump[:2]) > 2.0
    est = TipEstimator(paper_model, st)
    run(est, t, q, stream)
    assert not est.reversals and est.rejected[0].t_taken_s == pytest.approx(t[k])


def test_no_turn_where_the_play_is_unknown(paper_model):
    """A drive of unknown play is not tested for turns (it may well have a play): its reversal
    waits for the camera and is made when the play is taken up."""
    est, _, _, _ = _turn_run(paper_model, 0.03, (0.3, 0.3), outliers=(26, 27, 28))  # taken up at t = 1.77 s
    assert [e.how for e in est.reversals if e.tendon == 1] == ["camera"]
    # directly: a drive that moved and stopped is a turn candidate only if its play is known to be nil
    q = (2.0, -1.0)
    for play_max, expect in (((0.3, 0.3), []), ((), [0, 1])):
        st = dataclasses.replace(filter_settings_for(paper_model.desc, SensorSpec(), control_rate_hz=RATE),
                                 reversal_play_max_mm=play_max)
        est = TipEstimator(paper_model, st)
        est.step(EncoderState(0.0, (0.0, 0.0)), [])
        for k in range(1, 20):
            est.step(EncoderState(k / RATE, q), [])
        assert list(est.reversal_tracker.turn_candidates(10 / RATE)) == expect


# ---- latency ---------------------------------------------------------------------------
def brute_force_rollback(settings, t, q, m, stream):
    """Reference for latency: a 6-state KF stepped at every control step; a delayed sample
    rolls the filter back to the step it was taken at, updates, and re-propagates step by
    step to now. No closed form, no anchors (encoder quantisation noise off: Q_e = 0). The model
    error's random walk grows with tendon travel and time; at each tendon reversal (directions
    by CONVENTIONS rule 8 with the filter's deadband) it is scaled by reversal_keep and renewed
    by reversal_sigma^2."""
    F = np.block([[np.zeros((3, 3)), np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
    H = np.hstack([np.eye(3), np.zeros((3, 3))])
    sb2 = np.square(settings.bias_sigma)
    R = settings.R_camera
    n = len(t)
    xs, Ps, dQ = [None] * n, [None] * n, [None] * n
    Sb = np.diag(sb2)
    xs[0], Ps[0] = np.r_[m[0], 0, 0, 0], np.block([[Sb, Sb], [Sb, Sb]])
    dirs = directions_from_sequence(q, settings.direction_deadband_mm)
    rev2 = np.square(settings.reversal_sigma)
    Fk = [F] * n
    for k in range(1, n):
        travel = np.abs(q[k] - q[k - 1]).sum()
        r = np.count_nonzero(dirs[k] != dirs[k - 1])
        # a reversal: b -> keep b + renewal (each), then the random walk of this step's travel
        renew = sum(settings.reversal_keep ** (2 * i) for i in range(r)) * rev2
        dC = np.diag(sb2 * (travel / settings.bias_travel_mm + (t[k] - t[k - 1]) / settings.bias_time_s) + renew)
        dQ[k] = np.block([[dC, dC], [dC, dC]])
        Fk[k] = settings.reversal_keep**r * F
    out = []
    for k in range(n):
        if k > 0:
            xs[k] = Fk[k] @ xs[k - 1] + np.r_[m[k], 0, 0, 0]
            Ps[k] = Fk[k] @ Ps[k - 1] @ Fk[k].T + dQ[k]
        for smp in stream.get(k, []):
            j = int(round(smp.t_taken_s * RATE))
            y = smp.pose() - H @ xs[j]
            S = H @ Ps[j] @ H.T + R
            K = Ps[j] @ H.T @ np.linalg.inv(S)
            xs[j] = xs[j] + K @ y
            Ps[j] = (np.eye(6) - K @ H) @ Ps[j]
            for i in range(j + 1, k + 1):  # re-propagate to now
                xs[i] = Fk[i] @ xs[i - 1] + np.r_[m[i], 0, 0, 0]
                Ps[i] = Fk[i] @ Ps[i - 1] @ Fk[i].T + dQ[i]
        out.append((xs[k][:3].copy(), Ps[k][:3, :3].copy()))
    return out


@pytest.mark.parametrize("keep", [1.0, 0.5])
def test_latency_closed_form_equals_brute_force_rollback(paper_model, settings, keep):
    st = dataclasses.replace(settings, adapt_updates=0, encoder_sigma_mm=0.0, reversal_keep=keep)
    t, q = sinus_q(240)
    m = model_poses(paper_model, q, st.direction_deadband_mm)
    truth = m + np.array([0.5, -0.4, 2.0]) + 0.3 * np.sin(t)[:, None]
    stream = camera_stream(truth, t, every=6, latency_steps=10, sigma=SIGMA, seed=1)
    est = TipEstimator(paper_model, st)
    got = run(est, t, q, stream)
    assert est.counts.camera_rejected == 0 and est.counts.camera_used > 30
    assert np.count_nonzero(np.diff(directions_from_sequence(q, st.direction_deadband_mm), axis=0)) >= 2
    # the reference runs on the estimator's own model poses (the filter's input; fk_warm agrees
    # with the batch fk only to the warm-start tolerance)
    ref = brute_force_rollback(st, t, q, np.array([e.model_pose for e in got]), stream)
    for e, (x_ref, P_ref) in zip(got, ref):
        np.testing.assert_allclose(e.pose, x_ref, atol=1e-9)
        np.testing.assert_allclose(e.std, np.sqrt(np.diag(P_ref)), atol=1e-9)
    np.testing.assert_allclose(est.pose_cov, ref[-1][1], atol=1e-12)


def test_delayed_camera_ends_where_undelayed_camera_ends(paper_model, settings):
    """Same samples, 50 ms latency or none (adaptation and quantisation noise on): once the
    delayed ones are in, the estimate is the same, bit for bit."""
    t, q = sinus_q(260)
    m = model_poses(paper_model, q, settings.direction_deadband_mm)
    truth = m + np.array([0.5, -0.4, 2.0])
    late = camera_stream(truth[:240], t[:240], every=6, latency_steps=10, sigma=SIGMA, seed=2)
    now = camera_stream(truth[:240], t[:240], every=6, latency_steps=0, sigma=SIGMA, seed=2)
    a = run(TipEstimator(paper_model, settings), t, q, late)
    b = run(TipEstimator(paper_model, settings), t, q, now)
    assert not np.array_equal(a[200].pose, b[200].pose)  # in flight, the delayed one knows less
    for attr in ("pose", "std", "bias"):
        np.testing.assert_array_equal(getattr(a[-1], attr), getattr(b[-1], attr))


def test_out_of_order_samples_are_rolled_back(paper_model, settings):
    t, q = sinus_q(200)
    m = model_poses(paper_model, q, settings.direction_deadband_mm)
    stream = camera_stream(m + [0.3, 0.2, -1.0], t, every=6, latency_steps=10, sigma=SIGMA, seed=3)
    swapped = {k: list(v) for k, v in stream.items()}
    # two consecutive frames arrive swapped: the later-taken one first
    k1, k2 = sorted(swapped)[5], sorted(swapped)[6]
    swapped[k1], swapped[k2] = swapped[k2], swapped[k1]
    est = TipEstimator(paper_model, settings)
    a = run(est, t, q, swapped)
    b = run(TipEstimator(paper_model, settings), t, q, stream)
    assert est.counts.out_of_order == 1
    np.testing.assert_allclose(a[-1].pose, b[-1].pose, atol=1e-9)
    np.testing.assert_allclose(a[-1].std, b[-1].std, atol=1e-9)


# ---- dropouts, outliers, bad readings -------------------------------------------------
def test_dropouts_predict_only_and_the_covariance_grows(paper_model, settings):
    t, q = sinus_q(200)
    m = model_poses(paper_model, q, settings.direction_deadband_mm)
    drop = set(range(10, 20))  # frames 10..19: steps 60..114
    stream = camera_stream(m + [0.3, 0.2, -1.0], t, every=6, latency_steps=0, sigma=SIGMA, seed=5, dropouts=drop)
    est = TipEstimator(paper_model, settings)
    res = run(est, t, q, stream)
    assert est.counts.camera_dropouts == len(drop)
    assert sum(e.camera_dropouts for e in res) == len(drop)
    window = res[61:114]
    var = [np.sum(e.std**2) for e in window]
    assert all(b > a for a, b in zip(var, var[1:]))  # moving catheter: grows at every step
    for e in window:  # prediction only: the model error stays where the last sample left it
        np.testing.assert_array_equal(e.bias, window[0].bias)
        np.testing.assert_allclose(e.pose, e.model_pose + e.bias, atol=1e-12)
    assert all(e.ok for e in res)


def test_outliers_are_gated_counted_and_change_nothing(paper_model, settings):
    t, q = sinus_q(200)
    m = model_poses(paper_model, q, settings.direction_deadband_mm)
    truth = m + [0.3, 0.2, -1.0]
    wild = camera_stream(truth, t, every=6, latency_steps=10, sigma=SIGMA, seed=6, outliers={12, 20})
    lost = camera_stream(truth, t, every=6, latency_steps=10, sigma=SIGMA, seed=6, dropouts={12, 20})
    est = TipEstimator(paper_model, settings)
    a = run(est, t, q, wild)
    b = run(TipEstimator(paper_model, settings), t, q, lost)
    assert est.counts.camera_rejected == 2 and est.counts.reacquisitions == 0
    assert sum(e.camera_rejected for e in a) == 2
    assert est.rejected_t_taken_s == pytest.approx((t[72], t[120]))
    assert all(r.reason == "gate" and r.mahalanobis2 > settings.gate_d2 for r in est.rejected)
    for ea, eb in zip(a, b):
        np.testing.assert_array_equal(ea.pose, eb.pose)


def test_a_jump_of_the_model_error_is_reacquired(paper_model, settings):
    """A catheter at rest (no reversal renews the error) whose model error jumps: gated at
    first, then re-acquired from consecutive samples that agree with each other."""
    t = np.arange(240) / RATE
    q = np.tile([1.2, -0.8], (240, 1))
    m = model_poses(paper_model, q, settings.direction_deadband_mm)
    truth = m + np.where(t[:, None] < 0.5, [0.2, 0.1, 0.5], [3.2, -2.9, 8.5])  # a 3 mm, 8 deg jump
    stream = camera_stream(truth, t, every=6, latency_steps=10, sigma=0.2 * SIGMA, seed=7)
    est = TipEstimator(paper_model, settings)
    res = run(est, t, q, stream)
    assert est.counts.reacquisitions == 1 and est.counts.camera_rejected == settings.reacquire_after
    assert np.all(np.abs(res[-1].pose - truth[-1]) < [0.05, 0.05, 0.2])


def test_nan_encoder_gives_not_ok_and_loses_no_camera_sample(paper_model, settings):
    t, q = sinus_q(120)
    m = model_poses(paper_model, q, settings.direction_deadband_mm)
    stream = camera_stream(m + [0.3, 0.2, -1.0], t, every=6, latency_steps=10, sigma=SIGMA, seed=8)
    nan_steps = {40, 41, 52}  # 40 and 52 are arrival steps: their samples are applied at 42 and 53
    assert 40 in stream and 52 in stream and 42 not in stream and 53 not in stream
    est = TipEstimator(paper_model, settings)
    res = run(est, t, q, stream, nan_steps=nan_steps)
    assert [k for k, e in enumerate(res) if not e.ok] == sorted(nan_steps)
    assert all(np.all(np.isfinite(e.pose)) for e in res)
    assert res[42].camera_used == 1 and res[53].camera_used == 1
    assert est.counts.camera_used == sum(len(v) for k, v in stream.items() if k < 120)
    # time that does not advance is bad input too
    e = est.step(EncoderState(float(t[-1]), (0.0, 0.0)), [])
    assert not e.ok
    assert est.step(EncoderState(float(t[-1]) + 1 / RATE, tuple(q[-1])), []).ok


def test_replay_determinism(paper_model, settings):
    t, q = sinus_q(200)
    m = model_poses(paper_model, q, settings.direction_deadband_mm)
    stream = camera_stream(m + [0.3, 0.2, -1.0], t, every=6, latency_steps=10, sigma=SIGMA, seed=9,
                           outliers={4}, dropouts={9})
    a = run(TipEstimator(paper_model, settings), t, q, stream)
    b = run(TipEstimator(paper_model, settings), t, q, stream)
    for ea, eb in zip(a, b):
        for attr in ("pose", "std", "model_pose", "bias"):
            np.testing.assert_array_equal(getattr(ea, attr), getattr(eb, attr))
        assert (ea.camera_used, ea.camera_rejected, ea.camera_dropouts, ea.ok) == (eb.camera_used, eb.camera_rejected, eb.camera_dropouts, eb.ok)



def test_prepare_between_the_steps_changes_nothing(paper_model, settings):
    """``TipEstimator.prepare`` (the loop calls it between the steps: the history's trim and the
    time-base check's comparisons then) gives bit for bit the estimates and time-base states of
    the same run without it, read after each step."""
    t, q = sinus_q(400)
    m = model_poses(paper_model, q, settings.direction_deadband_mm)
    stream = camera_stream(m + [0.3, 0.2, -1.0], t, every=6, latency_steps=10, sigma=SIGMA, seed=9,
                           outliers={4}, dropouts={9})
    out = []
    for prepare in (True, False):
        est, got = TipEstimator(paper_model, settings), []
        for k in range(len(t)):
            e = est.step(EncoderState(float(t[k]), (float(q[k, 0]), float(q[k, 1]))), stream.get(k, []))
            got.append((e.pose.tobytes(), e.std.tobytes(), e.bias.tobytes(), est.pose_cov.tobytes(), est.time_base,
                        e.camera_used, e.camera_rejected, e.ok))
            if prepare:
                est.prepare()
        out.append((got, est._timebase._pairs, len(est._hist.t)))
    (a, pairs_a, n_a), (b, pairs_b, n_b) = out
    assert a == b and pairs_a == pairs_b > 10 and n_a == n_b

# ---- against model-alone and camera-alone, on the simulated plant ----------------------
@pytest.mark.parametrize("plant", ["default", "compliance"])
def test_filter_beats_model_and_camera_on_a_short_simulated_run(plant):
    from tdscr_ctrl.bench.estimation import evaluate_plant

    c = evaluate_plant(plant, duration_s=2.5, control_rate_hz=200.0)
    assert c.filter.pos_mae_mm < min(c.model.pos_mae_mm, c.camera.pos_mae_mm)
    assert c.filter.phi_mae_deg < min(c.model.phi_mae_deg, c.camera.phi_mae_deg)
    assert c.camera_used > 50
    assert 0.0 < c.nees_inside_95 <= 1.0
    # the three shares of the two-sided test partition the usable steps
    assert c.nees_inside_95 + c.nees_below_95 + c.nees_above_95 == pytest.approx(1.0, abs=1e-12)
    # the sinusoid turns both drives within 2.5 s; near and away recombine into the whole
    assert 0.0 < c.near_turns_share < 1.0
    f = c.near_turns_share
    assert f * c.nees_inside_near_turns + (1 - f) * c.nees_inside_away == pytest.approx(c.nees_inside_95, abs=1e-12)


def test_turn_window_marks_the_steps_around_a_drive_turn():
    from tdscr_ctrl.bench.estimation import NEES_TURN_WINDOW_S, _near_turns

    t = np.arange(0.0, 1.0, 0.01)
    q = np.column_stack([np.where(t < 0.5, t, 1.0 - t), np.zeros_like(t)])  # tendon 1 turns at 0.5 s
    near = _near_turns(t, q, 1e-6)
    assert near[(t > 0.51 - NEES_TURN_WINDOW_S[0] + 1e-9) & (t < 0.51 + NEES_TURN_WINDOW_S[1] - 1e-9)].all()
    assert not near[t < 0.4].any() and not near[t > 0.8].any()


@pytest.mark.slow  # a property of tdscr bench; camera calibration stays covered by tests/test_calibration.py
def test_the_bench_calibrates_the_camera_frame_it_gives_the_filter():
    """The calibrated-camera case of the estimation bench uses the camera frame the calibration
    pipeline finds on simulated excitation data, not the plant's truth."""
    from tdscr_ctrl.bench.estimation import PLANTS_DIR, calibrated_camera_effects
    from tdscr_ctrl.plant import load_plant

    path = PLANTS_DIR / "camera_misalignment.toml"
    (found,) = calibrated_camera_effects(path)
    (truth,) = [e for e in load_plant(path).truth.effects if e.name == "camera_misalignment"]
    assert found.params != truth.params  # fitted on noisy data: close to the truth, never the truth itself
    for k, tol in (("rotation_deg", 0.02), ("scale", 1e-3), ("offset_x_mm", 0.01), ("offset_y_mm", 0.01)):
        assert found.params[k] == pytest.approx(truth.params[k], abs=tol)


def test_the_sub_count_fit_reads_a_moving_encoder_between_its_counts(paper_model, paper_desc):
    """A ramp at 1 mm/s (5 counts of 1 um per step at 200 Hz, a count-fraction offset that
    wanders): the model pose from the fitted reading is closer to the model at the true q than
    the one from the raw counts (heading: only quantisation); at rest the fit is the reading."""
    n = 200
    t = np.arange(n) / RATE
    q_true = np.c_[1.0 + 1.0 * t, -0.5 - 0.37 * t]
    q = np.round(q_true / RES) * RES
    truth = model_poses(paper_model, q_true, 1e-9)
    errs = {}
    for steps in (8, 0):
        st = dataclasses.replace(filter_settings_for(paper_desc, SensorSpec(), control_rate_hz=RATE),
                                 reversal_play_max_mm=(), encoder_fit_steps=steps)
        est = TipEstimator(paper_model, st)
        got = run(est, t, q, {})
        errs[steps] = np.mean([abs(e.model_pose[2] - truth[k, 2]) for k, e in enumerate(got) if k >= 10])
    assert errs[8] < 0.8 * errs[0]
    # at rest: no count moves, the fit is the reading itself
    st = dataclasses.replace(filter_settings_for(paper_desc, SensorSpec(), control_rate_hz=RATE),
                             reversal_play_max_mm=(), encoder_fit_steps=8)
    est = TipEstimator(paper_model, st)
    got = run(est, t, np.repeat(q[:1], n, axis=0), {})
    raw = model_poses(paper_model, q[:1], 1.5 * RES)[0]
    np.testing.assert_allclose(got[-1].model_pose, raw, atol=1e-9)


# ---- believed sensors -------------------------------------------------------------------
def test_the_filter_believes_its_sensors_description_not_the_truth(paper_model, paper_desc, tmp_path):
    """The filter is sized from a sensors description (default: the plant file's own tables), so
    believed and true sensors can differ: the truth's camera noise is SIGMA here; a filter that
    believes it 4x cleaner is overconfident (larger NEES), one that believes it 4x noisier is
    conservative (smaller NEES)."""
    own = SensorSpec()
    assert believed_sensors(None, own) is own
    f = tmp_path / "believed.toml"
    f.write_text("[camera]\nnoise_xy_mm = 0.4\nnoise_phi_deg = 2.0\n")
    from_file = believed_sensors(f, own)
    assert (from_file.camera.noise_xy_mm, from_file.camera.noise_phi_deg) == (0.4, 2.0)
    assert from_file.encoder == own.encoder and from_file.camera.rate_hz == own.camera.rate_hz
    with pytest.raises(InputError):
        believed_sensors(3.0, own)
    # at rest and without noise adaptation, so that the camera noise alone sets the covariance
    t = np.arange(400) / RATE
    q = np.tile([1.2, -0.8], (400, 1))
    truth = model_poses(paper_model, q, 1.5 * RES) + [0.3, 0.2, -1.0]
    stream = camera_stream(truth, t, every=6, latency_steps=10, sigma=SIGMA, seed=8)
    nees = {}
    for k in (0.25, 1.0, 4.0):
        spec = SensorSpec(camera=dataclasses.replace(CameraSpec(), noise_xy_mm=0.1 * k, noise_phi_deg=0.5 * k))
        st = dataclasses.replace(filter_settings_for(paper_desc, spec, control_rate_hz=RATE), adapt_updates=0)
        assert st.camera_sigma == pytest.approx((0.1 * k, 0.1 * k, 0.5 * k))
        res = run(TipEstimator(paper_model, st), t, q, stream)
        nees[k] = np.mean([np.sum(((e.pose - truth[i]) / e.std) ** 2) for i, e in enumerate(res) if i >= 100])
    # 3 if consistent; the believed noise variance 16x too small / too large
    assert 0.3 < nees[1.0] < 9.0
    assert nees[0.25] > 4.0 * nees[1.0] and nees[4.0] < nees[1.0] / 4.0


# ---- honest uncertainty over a camera loss ------------------------------------------------
@pytest.mark.parametrize("loss_s", [1.0, 3.0])
def test_the_covariance_grows_with_the_true_error_over_a_camera_loss(tmp_path, loss_s):
    """The default plant (backlash, compliance, friction and stiffness off: a model error of
    millimetres that changes along the motion) driven along the bench's sines, the camera lost
    (a [[fault]] camera_loss, as models/plants/faults/) for 1 s and 3 s: over the loss the NEES of
    the filter's pose against the plant's truth stays below the chi-square(3) 99.9 % point
    (before the gap noise: up to 26 at the end of a 1 s loss, the 1-sigma 1.25 mm for a 4 mm error)."""
    from tdscr_ctrl.actuator import SafeActuator
    from tdscr_ctrl.bench.estimation import PLANTS_DIR, sinusoid_setpoint
    from tdscr_ctrl.plant import load_plant
    from scipy.stats import chi2

    start_s, rate = 1.5, 50.0
    f = tmp_path / "loss.toml"
    f.write_text(f'name = "loss"\nbase = "{(PLANTS_DIR / "default.toml").as_posix()}"\n[[fault]]\n'
                 f'kind = "camera_loss"\nstart_s = {start_s}\nduration_s = {loss_s}\n')
    plant = load_plant(f, control_rate_hz=rate)
    model = plant.nominal_model
    est = TipEstimator(model, filter_settings_for(plant.nominal, plant.sensors, control_rate_hz=rate))
    safe = SafeActuator(plant.actuator, plant.nominal, model=model)
    nees, used_in_loss = [], 0
    for k in range(int((start_s + loss_s) * rate)):
        enc = safe.read()
        e = est.step(enc, plant.camera.poll(enc.t_s))
        err = plant.truth_pose() - e.pose
        if enc.t_s > start_s + est.settings.gap_after_s:
            nees.append(float(err @ np.linalg.solve(est.pose_cov, err)))
            used_in_loss += e.camera_used
        safe.send(sinusoid_setpoint(plant.nominal, (k + 1) / rate))
        safe.wait_until((k + 1) / rate)
    assert used_in_loss == 0 and len(nees) > 0.8 * loss_s * rate
    assert max(nees) < chi2.ppf(0.999, 3)


# ---- the camera's time base against the encoders' motion ------------------------------------
@pytest.mark.parametrize("stamp_error_s", [0.0, 0.1, -0.1])
def test_a_wrong_camera_time_base_is_measured_from_the_motion_and_not_followed(paper_model, settings, stamp_error_s):
    """The camera's stamps are off by 0 / +100 / -100 ms (its latency as the stream says, 50 ms):
    the time-base check finds the offset from the encoders' motion (to 10 ms), flags the wrong
    ones, and the filter applies the samples at the corrected instants: its error then is as
    small as with right stamps."""
    t, q = sinus_q(800)
    truth = model_poses(paper_model, q, settings.direction_deadband_mm) + [0.3, 0.2, -1.0]
    stream = camera_stream(truth, t, every=6, latency_steps=10, sigma=SIGMA, seed=9)
    stream = {k: [dataclasses.replace(s, t_taken_s=s.t_taken_s + stamp_error_s) for s in v] for k, v in stream.items()}
    est = TipEstimator(paper_model, dataclasses.replace(settings, restamp=True))
    res = run(est, t, q, stream)
    tb = est.time_base
    assert tb.informed
    assert tb.offset_s == pytest.approx(-stamp_error_s, abs=0.01)
    assert tb.wrong == (stamp_error_s != 0.0)
    assert (est.counts.restamped > 0) == (stamp_error_s != 0.0)
    err = np.mean([np.hypot(*(e.pose - truth[i])[:2]) for i, e in enumerate(res) if i >= 600])
    assert err < 0.1


def test_the_time_base_check_says_nothing_before_it_has_compared_enough_frame_pairs():
    """The first frame pairs of a run (the catheter moving off from rest) cannot tell 5 ms trial
    offsets apart: whatever their motion and contrast, the check is not informed (and so never
    wrong) before MIN_PAIRS pairs; with right stamps it is informed and right after them."""
    from tdscr_ctrl.estimation.timebase import MIN_PAIRS, TimeBase

    rate, cam_every, latency_s = 250.0, 8, 0.05
    t = np.arange(0.0, 3.0, 1.0 / rate)
    pose = np.column_stack([8.0 * np.sin(2.0 * t), 4.0 * np.cos(1.3 * t), 20.0 * np.sin(0.9 * t)])
    tb = TimeBase(np.array([0.05**2, 0.05**2, 0.2**2]))
    frames = [(t[i], pose[i]) for i in range(0, t.size, cam_every)]
    k, seen = 0, []
    for i, ti in enumerate(t):
        tb.add_model(float(ti), pose[i])
        while k < len(frames) and frames[k][0] + latency_s <= ti:
            tb.add_sample(float(frames[k][0]), frames[k][1])
            k += 1
        st = tb.state  # (the comparisons due made: then the pairs they counted)
        seen.append((tb._pairs, st))
    early = [st for n, st in seen if n < MIN_PAIRS]
    late = [st for n, st in seen if n >= MIN_PAIRS]
    assert early and not any(st.informed or st.wrong for st in early)
    assert late and late[-1].informed and abs(late[-1].offset_s) < 0.005 and not any(st.wrong for st in late)
