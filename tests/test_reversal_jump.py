"""The planned reversal's tip jump fed forward into the MPC (tdscr_ctrl/reversal_jump.py)."""

from dataclasses import replace

import numpy as np
import pytest

import tdscr_ctrl as td
from tdscr_ctrl.mpc import MPC, Linearizer, MPCSettings
from tdscr_ctrl.reversal_jump import ReversalJump

Q = np.array([1.5, -1.0])  # mm: segment I bent by a pulled tendon 1, segment II the other way
S0 = np.array([1.0, -1.0])  # the model's directions: tendon 1 pulled in, tendon 2 pushed out
N = 8


def _planned(n_before: int) -> np.ndarray:
    """Planned directions over the horizon: tendon 1 reverses after ``n_before`` steps."""
    R = np.tile(S0, (N, 1))
    R[n_before:, 0] = -1.0
    return R


def _fk_pose(model, dirs) -> np.ndarray:
    r = td.fk(model, Q[0], Q[1], dirs=dirs)
    return np.array([r.x_mm, r.y_mm, r.phi_deg])


def test_offsets_are_the_share_of_the_models_jump_after_the_planned_reversal(paper_model):
    jump = ReversalJump(Linearizer(paper_model, compile=False).sibling, paper_model.p_nominal, share=0.5)
    d = jump.offsets(Q, S0, _planned(3))
    # the jump by the model's own forward kinematics (model.tip_pose, not the linearizer)
    expect = _fk_pose(paper_model, [-1, -1]) - _fk_pose(paper_model, [1, -1])
    assert np.linalg.norm(expect[:2]) > 0.2  # the friction jump is real at this bending
    assert np.all(d[:3] == 0.0)
    np.testing.assert_allclose(d[3:], np.tile(0.5 * expect, (N - 3, 1)), atol=1e-6)
    np.testing.assert_allclose(jump.last_mm, expect, atol=1e-6)
    assert jump.steps == 1


def test_no_offsets_when_the_model_has_flipped_or_the_share_is_zero(paper_model):
    jump = ReversalJump(Linearizer(paper_model, compile=False).sibling, paper_model.p_nominal, share=0.5)
    assert jump.offsets(Q, S0, np.tile(S0, (N, 1))) is None  # the model's directions are the plan's
    assert jump.offsets(Q, None, _planned(3)) is None  # no estimator directions: nothing fed forward
    off = ReversalJump(lambda: Linearizer(paper_model, compile=False), paper_model.p_nominal, share=0.0)
    assert off.offsets(Q, S0, _planned(3)) is None
    with pytest.raises(ValueError):
        ReversalJump(lambda: None, paper_model.p_nominal, share=1.5)


def test_the_mpc_moves_towards_the_jumps_counterweight(paper_model):
    """Holding a pose with a reversal planned mid-horizon: fed forward, the MPC's predicted end
    pose moves against the jump (so that the tip lands near the reference after it); without the
    estimator's directions it holds the reference."""
    settings = MPCSettings(compile=False, keep_directions=False, horizon=N)
    pose = _fk_pose(paper_model, S0)
    ins = 100.0
    y = np.array([pose[0], pose[1] + ins, pose[2]])
    u = np.array([Q[0], Q[1], 0.0, ins])
    R = _planned(2)

    def step(model_dirs):
        mpc = MPC(paper_model, settings, control_rate_hz=250.0)
        out = mpc.step(y_est=y, u_meas=u, dirs=S0, u_prev=u, ref_y=np.tile(y, (N, 1)), ref_u=np.tile(u, (N, 1)),
                       ref_dirs=R, model_dirs=model_dirs)
        assert out.status == "solved"
        return out.predicted

    plain, fed = step(None), step(S0)
    d = 0.5 * (_fk_pose(paper_model, [-1, -1]) - _fk_pose(paper_model, [1, -1]))
    assert np.abs(plain[-1, :2] - y[:2]).max() < 0.05 * np.linalg.norm(d[:2])
    # the prediction includes the jump: the tip it predicts ends near the reference ...
    assert np.linalg.norm(fed[-1, :2] - y[:2]) < 0.5 * np.linalg.norm(d[:2])
    # ... because the inputs moved against the jump
    moved = fed[-1, :2] - d[:2] - y[:2]
    assert float(moved @ (-d[:2])) > 0.5 * float(d[:2] @ d[:2])


def test_a_tendon_in_its_play_is_not_used_for_feedback(paper_model):
    """The encoders turned tendon 1 but the filter's model still holds it in its play: the MPC's
    prediction gives it no effect on the tip (the estimate does not respond to it there), so it
    follows the plan's input instead of being pushed on; the other tendon still corrects."""
    settings = MPCSettings(compile=False, keep_directions=False, horizon=N, jump_share=0.0, play_blind_error_mm=1.0)
    q, s0 = np.array([1.5, 0.8]), np.array([1.0, 1.0])  # both pulled (tensions well inside their limits)
    r = td.fk(paper_model, q[0], q[1], dirs=s0)
    ins = 100.0
    y = np.array([r.x_mm, r.y_mm + ins, r.phi_deg])
    u = np.array([q[0], q[1], 0.0, ins])
    ref = np.tile(y + np.array([0.3, 0.0, 0.0]), (N, 1))  # the tip should move 0.3 mm in x
    turned = np.array([-1.0, 1.0])  # the encoders' directions: tendon 1 released

    def first_move(play_blind):
        mpc = MPC(paper_model, replace(settings, play_blind=play_blind), control_rate_hz=250.0)
        out = mpc.step(y_est=y, u_meas=u, dirs=turned, u_prev=u, ref_y=ref, ref_u=np.tile(u, (N, 1)),
                       ref_dirs=np.tile(turned, (N, 1)), model_dirs=s0, in_play=np.array([True, False]))
        assert out.status == "solved"
        return out.u - u, mpc.last_lin.J

    du_seen, J_seen = first_move(False)
    du_blind, J_blind = first_move(True)
    assert np.all(J_blind[:, 0] == 0.0) and np.any(J_seen[:, 0] != 0.0)
    assert abs(du_seen[0]) > 1e-3  # without: tendon 1 is used to move the tip
    assert abs(du_blind[0]) < 0.2 * abs(du_seen[0])  # in its play: it stays with the plan
    assert abs(du_blind[1]) > 1e-3  # tendon 2 does the correcting


def test_a_tendon_in_its_play_makes_the_plans_moves_from_where_it_is(paper_model):
    """With ``keep_directions``, a tendon in its play that is ahead of the plan's input is not
    pulled back (it could not follow) nor left standing (it would never cross its play): it makes
    the plan's moves from the last command; and it is blind for at most ``play_blind_max_s``."""
    settings = MPCSettings(compile=False, horizon=N, jump_share=0.0, play_blind=True, play_blind_max_s=0.02)
    q, s0 = np.array([1.5, 0.8]), np.array([1.0, 1.0])
    r = td.fk(paper_model, q[0], q[1], dirs=s0)
    ins = 100.0
    y = np.array([r.x_mm, r.y_mm + ins, r.phi_deg])
    u = np.array([q[0], q[1], 0.0, ins])
    turned = np.array([-1.0, 1.0])  # tendon 1 now released (its plan decreasing), tendon 2 pulled
    plan_rate = -1.0  # mm/s of tendon 1 in the plan
    mpc = MPC(paper_model, settings, control_rate_hz=250.0)
    t = mpc.horizon_s + settings.lead_s
    ref_u = np.tile(u, (N, 1))
    ref_u[:, 0] = u[0] + 0.05 + plan_rate * t  # the plan's input 50 um behind the tendon (pull back: forbidden)
    in_play = np.array([True, False])

    def step():
        out = mpc.step(y_est=y, u_meas=u, dirs=turned, u_prev=u, ref_y=np.tile(y, (N, 1)), ref_u=ref_u,
                       ref_dirs=np.tile(turned, (N, 1)), model_dirs=s0, in_play=in_play)
        assert out.status == "solved"
        return out.u - u

    du = step()
    assert du[0] == pytest.approx(plan_rate * mpc.dt_s, rel=1e-3)  # the plan's move over one period
    np.testing.assert_allclose(mpc.play_inputs(u, ref_u, np.tile(turned, (N, 1)))[:, 0] - u[0],
                               plan_rate * (mpc.horizon_s), rtol=1e-9)
    for _ in range(int(settings.play_blind_max_s / mpc.dt_s) + 1):
        blind = mpc.blind_tendons(in_play)
    assert not blind.any()  # past the bound: the tendon is used as seen again


def test_a_tendon_in_its_play_is_fed_back_again_once_the_tip_moves_off(paper_model):
    """A drive taken to sit in its play while the tip moves off the reference has no play (or has
    left it): the tendon is used as seen again, for the rest of that stay, even if the error shrinks."""
    settings = MPCSettings(compile=False, horizon=N, play_blind=True, play_blind_error_mm=0.15,
                           weight_tangential=0.05)
    mpc = MPC(paper_model, settings, control_rate_hz=250.0)
    in_play = np.array([True, False])
    ref = np.array([0.0, 100.0, 0.0])  # heading 0: the path runs along z, across is x
    assert mpc.tracking_error_mm([0.0, 100.4, 0.0], ref) == pytest.approx(0.0)  # along: progress
    assert mpc.tracking_error_mm([0.1, 100.0, 0.0], ref) == pytest.approx(0.1)
    assert mpc.blind_tendons(in_play, 0.1).tolist() == [True, False]
    assert mpc.blind_tendons(in_play, 0.2).tolist() == [False, False]
    assert mpc.blind_tendons(in_play, 0.0).tolist() == [False, False]  # released for the rest of the stay
    mpc.blind_tendons(np.array([False, False]), 0.0)  # the stay ends
    assert mpc.blind_tendons(in_play, 0.0).tolist() == [True, False]


def test_a_tendon_in_its_play_that_is_fed_back_crawls(paper_model):
    """A tendon the plan has reversed that the filter still holds in its play, fed back again (the
    tip moved off, or the blind bound passed), moves at most ``play_crawl_mm_s`` (or the plan's pace
    where faster): where it leaves the play, the tip jumps by an amount the model does not know, and
    a slow tendon lets the camera see the jump before the tendon has gone far past it. A tendon not
    in its play, or whose model has made the plan's reversal, keeps the full rate."""
    q, s0 = np.array([1.5, 0.8]), np.array([1.0, 1.0])
    r = td.fk(paper_model, q[0], q[1], dirs=s0)
    ins = 100.0
    y = np.array([r.x_mm, r.y_mm + ins, r.phi_deg])
    u = np.array([q[0], q[1], 0.0, ins])
    ref = np.tile(y + np.array([2.0, 0.0, 0.0]), (N, 1))  # far off: both tendons want to move fast
    turned = np.array([-1.0, 1.0])

    def first_move(crawl_mm_s, in_play, model_dirs=s0):
        settings = MPCSettings(compile=False, keep_directions=False, horizon=N, jump_share=0.0,
                               play_blind=True, play_blind_error_mm=0.0, play_crawl_mm_s=crawl_mm_s)
        mpc = MPC(paper_model, settings, control_rate_hz=250.0)
        out = mpc.step(y_est=y, u_meas=u, dirs=turned, u_prev=u, ref_y=ref, ref_u=np.tile(u, (N, 1)),
                       ref_dirs=np.tile(turned, (N, 1)), model_dirs=model_dirs, in_play=in_play)
        assert out.status == "solved"
        return np.abs(out.u - u), mpc.dt_s

    fast, dt = first_move(0.0, np.array([True, False]))
    slow, _ = first_move(0.5, np.array([True, False]))
    free, _ = first_move(0.5, np.array([False, False]))
    assert fast[0] > 2.0 * 0.5 * dt  # without the crawl, the released tendon moves faster than 0.5 mm/s
    assert slow[0] <= 0.5 * dt + 1e-12  # with it, at most the crawl rate
    assert free[0] == pytest.approx(fast[0], rel=1e-6)  # not in its play: the full rate
    flipped, _ = first_move(0.5, np.array([True, False]), model_dirs=turned)
    assert flipped[0] == pytest.approx(fast[0], rel=1e-6)  # the model has made the plan's reversal: full rate
    with pytest.raises(Exception):
        MPCSettings(play_crawl_mm_s=-1.0)
