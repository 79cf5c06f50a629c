"""A calibrated drive play in the controller: the filter says when a drive sits inside it, and
the MPC keeps such a tendon out of the feedback while the tip tracks a reversal's offset reference."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import tdscr_ctrl as td
from tdscr_ctrl.estimation import TipEstimator, filter_settings_for
from tdscr_ctrl.model import build_model
from tdscr_ctrl.model.effects import effect
from tdscr_ctrl.mpc import MPC, MPCSettings
from tdscr_ctrl.sensor_spec import SensorSpec
from tdscr_ctrl.signals import EncoderState

RATE = 200.0
PLAY = 0.06  # mm: the calibrated backlash of tendon 1


def test_the_filter_holds_a_drive_inside_its_calibrated_play(paper_desc):
    """From rest the drive sits in the middle of its play (the play operator's start): in it for
    the first half width; pulled on, out; reversed, in it again for one whole width of travel back."""
    cal = dataclasses.replace(paper_desc, effects=(effect("backlash", 1, width_mm=PLAY),))
    model = build_model(cal, "improved")
    est = TipEstimator(model, filter_settings_for(cal, SensorSpec(), control_rate_hz=RATE), compile=False)
    assert est.in_play is None  # before the first reading
    t = np.arange(300) / RATE
    top = 0.6  # mm, reached at t = 0.6 s (1 mm/s), then back at 0.5 mm/s
    q1 = np.where(t <= 0.6, t, top - 0.5 * (t - 0.6))
    got = []
    for k in range(len(t)):
        est.step(EncoderState(float(t[k]), (float(q1[k]), 0.0)), [])
        got.append(est.in_play.copy())
    got = np.array(got)
    assert not got[:, 1].any()  # tendon 2 has no play in the description and has not moved
    margin = 0.002  # mm: away from the edges by more than a step's travel
    pulling_in = (t <= 0.6) & (q1 < PLAY / 2 - margin)
    pulling_out = (t <= 0.6) & (q1 > PLAY / 2 + margin)
    back_in = (t > 0.6) & (top - q1 < PLAY - margin)
    back_out = (t > 0.6) & (top - q1 > PLAY + margin)
    assert pulling_in.sum() > 3 and back_in.sum() > 10 and back_out.sum() > 10
    assert got[pulling_in, 0].all() and not got[pulling_out, 0].any()
    assert got[back_in, 0].all() and not got[back_out, 0].any()
    # without the play in the description, a reversal is the filter's unknown play, not this one
    plain = TipEstimator(build_model(paper_desc, "improved"),
                         filter_settings_for(paper_desc, SensorSpec(), control_rate_hz=RATE), compile=False)
    plain.step(EncoderState(0.0, (0.0, 0.0)), [])
    assert not plain.in_play.any()  # at rest, no known play


@pytest.mark.parametrize("tracked", ["offset", "plain"])
def test_a_tendon_in_its_play_is_judged_against_the_reference_it_tracks(paper_model, tracked):
    """A planned reversal pending (the model has not flipped): the MPC tracks the reference minus
    half the jump (reversal_jump.py). A tip right where that offset reference wants it is on track:
    the tendon in its play stays out of the feedback; a tip on the plain reference, more than
    ``play_blind_error_mm`` across from the tracked one, releases it."""
    N = 8
    q, s0 = np.array([1.5, -1.0]), np.array([1.0, -1.0])
    turned = np.array([-1.0, -1.0])  # the encoders (and the plan) released tendon 1
    r = td.fk(paper_model, q[0], q[1], dirs=s0)
    jump = td.fk(paper_model, q[0], q[1], dirs=turned)
    ins = 100.0
    ref = np.array([r.x_mm, r.y_mm + ins, 0.0])  # heading 0: across is x
    half = 0.5 * np.array([jump.x_mm - r.x_mm, jump.y_mm - r.y_mm, jump.phi_deg - r.phi_deg])
    settings = MPCSettings(compile=False, horizon=N, keep_directions=False, jump_share=0.5, play_blind=True,
                           play_blind_error_mm=0.15, weight_tangential=0.05)
    mpc = MPC(paper_model, settings, control_rate_hz=250.0)
    assert mpc.tracking_error_mm(ref - half, ref) > 2 * settings.play_blind_error_mm  # the offset is across
    y = ref - half if tracked == "offset" else ref
    u = np.array([q[0], q[1], 0.0, ins])
    out = mpc.step(y_est=y, u_meas=u, dirs=turned, u_prev=u, ref_y=np.tile(ref, (N, 1)), ref_u=np.tile(u, (N, 1)),
                   ref_dirs=np.tile(turned, (N, 1)), model_dirs=s0, in_play=np.array([True, False]))
    assert out.status == "solved"
    blind = bool(np.all(mpc.last_lin.J[:, 0] == 0.0))
    assert blind == (tracked == "offset")


@pytest.mark.parametrize("hold", [True, False])
def test_progress_along_the_path_waits_while_a_reversed_tendon_stands_in_its_play(paper_model, hold):
    """The tip 2 mm behind the (offset) reference along the path, on it across: while the
    reversed tendon stands blind in its play the tip cannot follow the time law, and chasing it
    with the insertion would move the tip across the path (it runs at an angle to the insertion
    axis elsewhere), so with ``play_hold_progress`` the error along costs nothing and the
    insertion stays; without it, the insertion chases."""
    N = 8
    q, s0 = np.array([1.5, -1.0]), np.array([1.0, -1.0])
    turned = np.array([-1.0, -1.0])
    r = td.fk(paper_model, q[0], q[1], dirs=s0)
    jump = td.fk(paper_model, q[0], q[1], dirs=turned)
    ins = 100.0
    ref = np.array([r.x_mm, r.y_mm + ins, 0.0])  # heading 0: along is z, the insertion's axis
    half = 0.5 * np.array([jump.x_mm - r.x_mm, jump.y_mm - r.y_mm, jump.phi_deg - r.phi_deg])
    settings = MPCSettings(compile=False, horizon=N, keep_directions=False, jump_share=0.5, play_blind=True,
                           play_blind_error_mm=0.15, weight_tangential=0.05, play_hold_progress=hold)
    mpc = MPC(paper_model, settings, control_rate_hz=250.0)
    y = ref - half - np.array([0.0, 2.0, 0.0])  # 2 mm behind along, on the tracked reference across
    u = np.array([q[0], q[1], 0.0, ins])
    out = mpc.step(y_est=y, u_meas=u, dirs=turned, u_prev=u, ref_y=np.tile(ref, (N, 1)), ref_u=np.tile(u, (N, 1)),
                   ref_dirs=np.tile(turned, (N, 1)), model_dirs=s0, in_play=np.array([True, False]))
    assert out.status == "solved" and np.all(mpc.last_lin.J[:, 0] == 0.0)  # tendon 1 blind either way
    d_ins = out.u[3] - u[3]
    if hold:
        assert abs(d_ins) < 1e-3
    else:
        assert d_ins > 0.01  # towards the reference along z
