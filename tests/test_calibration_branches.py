"""The calibration's loss has no step where a drive reverses by about its play (calibration/fit.py).

On a drive sequence that reverses by 0.15 mm, the model's (Coulomb) friction of the row after
the reversal flips when the play crosses 0.15 mm, and its predicted tension and pose jump
(~0.2 N, ~2 mm). With ``play_band_mm`` the row is scored on both friction branches and the
closer one is taken: the loss is continuous across the reversal; rows far from their play's
edge are scored as the model predicts them.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tdscr_ctrl.calibration.candidates import initial_values
from tdscr_ctrl.calibration.evaluate import Evaluator
from tdscr_ctrl.calibration.fit import FitSettings, Noise, residuals, robust_loss
from tdscr_ctrl.data import MeasuredData
from tdscr_ctrl.description import load_description
from tdscr_ctrl.model.effects import effect

MODEL = Path(__file__).resolve().parents[1] / "models" / "paper_prototype.toml"
W = "backlash_1.width_mm"
NOISE = Noise(0.05, 0.25, 1e-3)


@pytest.fixture(scope="module")
def reversal():
    """Drive 1 up to 3 mm, back by 0.15 mm, then on; drive 2 moving; measured: a play of 0.1503 mm."""
    desc = load_description(MODEL)
    q1 = np.array([0.5, 1.5, 3.0, 2.85, 2.5, 1.0])
    q2 = np.array([0.2, 0.6, 1.0, 1.4, 1.8, 2.2])
    n = q1.size
    t = 0.6 * (1 + np.arange(n))
    blank = MeasuredData(t, np.column_stack([q1, q2]), np.zeros(n), np.zeros(n), np.zeros(n), T_N=np.zeros((n, 2)))
    values = initial_values(desc.with_effects((effect("backlash", 1, width_mm=0.1503),)))
    pr = Evaluator(desc, blank, sampling="settled").predict(values)
    data = MeasuredData(t, blank.q_mm, pr.pose[:, 0], pr.pose[:, 1], pr.pose[:, 2], T_N=pr.T_N)
    return Evaluator(desc, data, sampling="settled"), values


def _loss(ev, values, width, band):
    v = dict(values)
    v[W] = width
    z, _ = residuals(ev, v, np.arange(ev.n_rows), NOISE, replace(FitSettings(), play_band_mm=band))
    return float(robust_loss(z, 2.0).sum())


def test_the_coulomb_loss_steps_at_the_reversal(reversal):
    ev, values = reversal
    below, above = _loss(ev, values, 0.1499, 0.0), _loss(ev, values, 0.1501, 0.0)
    assert above < 1.0  # the measured branch: the tendon did not move back
    assert below > 100.0 * max(above, 1.0)  # 0.2 um of play lower: the other branch, hundreds of sigmas


def test_both_branches_make_the_loss_continuous(reversal):
    ev, values = reversal
    widths = np.linspace(0.1440, 0.1560, 25)
    loss = np.array([_loss(ev, values, w, 0.01) for w in widths])
    assert np.all(loss < 50.0)  # no row on the far branch within the band
    assert np.max(np.abs(np.diff(loss))) < 10.0  # 0.5 um of play moves the loss by little
    assert int(np.argmin(loss)) in (12, 13)  # lowest at the measured play (0.1503)


def test_rows_far_from_the_play_edge_are_the_models(reversal):
    ev, values = reversal
    v = dict(values)
    v[W] = 0.1  # the tendon moves back by 50 um: 5x the band
    assert ev.other_branch(v, 0.01) is None
    z_band, _ = residuals(ev, v, np.arange(ev.n_rows), NOISE, FitSettings())
    z_off, _ = residuals(ev, v, np.arange(ev.n_rows), NOISE, replace(FitSettings(), play_band_mm=0.0))
    np.testing.assert_array_equal(z_band, z_off)
    v[W] = 0.146  # 4 um back: the other branch is offered for the row after the reversal only
    alt = ev.other_branch(v, 0.01)
    dirs = ev.tendon_mm(v, with_dirs=True)[1]
    assert alt is not None and np.flatnonzero(np.any(alt != dirs, axis=1)).tolist() == [3]
