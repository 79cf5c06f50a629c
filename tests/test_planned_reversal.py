"""The loop's feed-forward through a planned tendon reversal (loop.through_planned_reversal,
tdscr poses): the plan's inputs while the plan reverses a tendon the filter's model has not
flipped; at a dwell, a reversed tendon the filter holds in its play goes on slowly in the
planned direction; a tendon the plan holds still and the filter does not hold in a play is fed
back."""

from types import SimpleNamespace

import numpy as np
import pytest

from tdscr_ctrl.loop import LoopSettings, through_planned_reversal
from tdscr_ctrl.mpc import MPC, ControlStep, MPCSettings
from tdscr_ctrl.trajopt import Trajectory

RATE_HZ = 250.0
TAKE_UP_MM_S = LoopSettings().take_up_mm_s


def _plan() -> Trajectory:
    """q1 pulled to 1.1 mm and q2 reversed by 0.03 mm (less than a drive play) over 1 s, then a 2 s dwell."""
    t = np.linspace(0.0, 1.0, 51)
    u = np.zeros((len(t), 4))
    u[:, 0] = 1.1 * t
    u[:, 1] = -0.03 * t
    t = np.concatenate([t, [1.5, 2.0, 3.0]])
    u = np.vstack([u, np.tile(u[-1], (3, 1))])
    ref = np.column_stack([30.0 * t / 3.0, np.full(len(t), 72.6), np.zeros(len(t))])
    phase = ["move"] * 51 + ["dwell"] * 3
    return Trajectory.from_rows("dwell", t_s=t, u=u, ref=ref, phase=phase)


@pytest.fixture(scope="module")
def mpc(paper_model):
    return MPC(paper_model, MPCSettings(compile=False), control_rate_hz=RATE_HZ)


def _qp_answer(u) -> ControlStep:
    return ControlStep(np.asarray(u, dtype=float), "solved", 5, 1e-4, 1e-5, "osqp", None)


def test_the_plan_through_a_reversal_the_model_has_not_made(mpc):
    plan = _plan()
    est = SimpleNamespace(model_directions=np.array([1.0, 1.0]), in_play=np.array([False, True]))
    u_prev = np.array([0.55, -0.015, 0.0, 0.0])
    qp = _qp_answer([0.56, -0.01, 0.0, 0.0])  # the QP pushes q2 back: what the plan's direction forbids
    out = through_planned_reversal(qp, mpc, est, plan, 0.5, u_prev, TAKE_UP_MM_S)
    _, u_plan = plan.sample(np.array([0.5]))
    np.testing.assert_allclose(out.u, u_plan[0], atol=1e-12)  # the plan's move is inside the rate limit
    # once the model has flipped (its directions are the plan's) the QP's answer stands
    flipped = SimpleNamespace(model_directions=np.array([1.0, -1.0]), in_play=np.array([False, False]))
    assert through_planned_reversal(qp, mpc, flipped, plan, 0.5, u_prev, TAKE_UP_MM_S) is qp


def test_at_a_dwell_a_tendon_in_its_play_goes_on_slowly_in_the_planned_direction(mpc):
    plan = _plan()
    est = SimpleNamespace(model_directions=np.array([1.0, 1.0]), in_play=np.array([False, True]))
    _, u_end = plan.sample(np.array([2.0]))
    u_prev = u_end[0] + np.array([0.0, -0.004, 0.0, 0.0])  # already 4 um past the plan's q2
    qp = _qp_answer(u_end[0] + np.array([0.05, 0.0, 0.0, 0.0]))
    out = through_planned_reversal(qp, mpc, est, plan, 2.0, u_prev, TAKE_UP_MM_S)
    assert out is not qp
    assert out.u[0] == pytest.approx(u_end[0][0], abs=1e-12)  # the other tendon stands on the plan
    assert out.u[1] == pytest.approx(u_prev[1] - TAKE_UP_MM_S / RATE_HZ, abs=1e-12)  # on, at the take-up rate, the planned way
    # the take-up off: the QP's answer
    assert through_planned_reversal(qp, mpc, est, plan, 2.0, u_prev, 0.0) is qp


def test_at_a_dwell_a_tendon_not_in_a_play_is_fed_back(mpc):
    plan = _plan()
    # the model's q2 direction is not the plan's, but the filter holds no play: nothing to take up
    est = SimpleNamespace(model_directions=np.array([1.0, 1.0]), in_play=np.array([False, False]))
    _, u_end = plan.sample(np.array([2.0]))
    qp = _qp_answer(u_end[0] + np.array([0.05, -0.01, 0.0, 0.0]))
    assert through_planned_reversal(qp, mpc, est, plan, 2.0, u_end[0], TAKE_UP_MM_S) is qp
    # an estimator without directions: the QP's answer everywhere
    assert through_planned_reversal(qp, mpc, SimpleNamespace(), plan, 0.5, u_end[0], TAKE_UP_MM_S) is qp
