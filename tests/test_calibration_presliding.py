"""The calibration's loss has no step where a reversal is as long as the play (calibration/presliding.py).

- The pre-sliding friction direction turns linearly over its travel after a reversal and is the
  Coulomb direction beyond it, and none at travel 0.
- On a drive sequence that reverses by about the play width, the model's (Coulomb) tension of
  the row after the reversal jumps when the fitted play crosses the reversal; with the loss's
  pre-sliding it changes continuously, and the evaluator's Jacobian in the play width is its
  derivative (differences of the predictions).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tdscr_ctrl.calibration.candidates import initial_values
from tdscr_ctrl.calibration.evaluate import Evaluator
from tdscr_ctrl.calibration.presliding import presliding_directions
from tdscr_ctrl.conventions import directions_from_sequence
from tdscr_ctrl.data import MeasuredData
from tdscr_ctrl.description import load_description
from tdscr_ctrl.model.effects import effect

MODEL = Path(__file__).resolve().parents[1] / "models" / "paper_prototype.toml"
W = "backlash_1.width_mm"


def test_presliding_turns_linearly_over_its_travel():
    q = np.array([0.0, 1.0, 2.0, 1.996, 1.99, 1.98, 1.5, 1.504, 3.0])[:, None]
    d = directions_from_sequence(q, deadband_mm=1e-9)
    s = presliding_directions(q, d, 0.01)
    np.testing.assert_array_equal(presliding_directions(q, d, 0.0), d)
    # 4 um back: 40 % of the way from +1 to -1; 10 um and more: -1
    np.testing.assert_allclose(s[:, 0], [1, 1, 1, 0.2, -1, -1, -1, -0.2, 1], atol=1e-12)
    assert np.all(np.abs(s) <= 1.0)
    # a turn left half-way is continued from where it was
    q2 = np.array([0.0, 2.0, 1.9975, 1.999, 3.0])[:, None]
    s2 = presliding_directions(q2, directions_from_sequence(q2, deadband_mm=1e-9), 0.01)
    np.testing.assert_allclose(s2[:, 0], [1, 1, 0.5, 0.8, 1], atol=1e-12)


@pytest.fixture(scope="module")
def reversal():
    """Drive 1 up to 3 mm, back by 0.15 mm (the play is about that), then on; drive 2 moving."""
    desc = load_description(MODEL)
    q1 = np.array([0.5, 1.5, 3.0, 2.85, 2.5, 1.0])
    q2 = np.array([0.2, 0.6, 1.0, 1.4, 1.8, 2.2])
    n = q1.size
    t = 0.6 * (1 + np.arange(n))
    data = MeasuredData(t, np.column_stack([q1, q2]), np.zeros(n), np.zeros(n), np.zeros(n),
                        T_N=np.zeros((n, 2)))
    truth = desc.with_effects((effect("backlash", 1, width_mm=0.15),))
    return Evaluator(desc, data, sampling="settled"), initial_values(truth)


def test_tension_is_continuous_in_the_play_with_presliding(reversal):
    ev, values = reversal
    row = 3  # the row after the reversal by 0.15 mm

    def T1(width, pre):
        v = dict(values)
        v[W] = width
        return float(ev.predict(v, presliding_mm=pre).T_N[row, 0])

    # the model's Coulomb friction: a step of ~0.1 N between plays 1 um apart
    assert abs(T1(0.1495, 0.0) - T1(0.1505, 0.0)) > 0.05
    # with pre-sliding: 1 um of play moves the tension by at most 1/10 of that step
    step = abs(T1(0.1495, 0.0) - T1(0.1505, 0.0))
    for w in (0.1405, 0.1455, 0.1495):
        assert abs(T1(w, 0.01) - T1(w + 0.001, 0.01)) < 0.15 * step
    # a play far from the reversal: the loss's prediction is the model's
    assert T1(0.1, 0.01) == pytest.approx(T1(0.1, 0.0), abs=1e-12)


def test_play_jacobian_includes_the_turn_of_the_friction(reversal):
    ev, values = reversal
    v = dict(values)
    v[W] = 0.146  # the tendon moves back by 4 um: in the turn
    pr = ev.predict(v, jac_names=(W,), presliding_mm=0.01)
    h = 1e-5
    up, dn = dict(v), dict(v)
    up[W], dn[W] = v[W] + h, v[W] - h
    fd_T = (ev.predict(up, presliding_mm=0.01).T_N - ev.predict(dn, presliding_mm=0.01).T_N) / (2 * h)
    fd_p = (ev.predict(up, presliding_mm=0.01).pose - ev.predict(dn, presliding_mm=0.01).pose) / (2 * h)
    assert abs(fd_T[3, 0]) > 1.0  # N per mm: the turn shows in the tension
    np.testing.assert_allclose(pr.J_T[:, :, 0], fd_T, rtol=0, atol=2e-3 * np.max(np.abs(fd_T)))
    np.testing.assert_allclose(pr.J_pose[:, :, 0], fd_p, rtol=0, atol=2e-3 * np.max(np.abs(fd_p)) + 1e-9)
