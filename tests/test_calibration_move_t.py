"""A move's t statistic at the noise the better fit leaves (calibration/diagnose.py, ``move_gain``).

The round's noise scale comes from the current fit's residuals; a missing effect inflates it
(0.45-0.6 mm against a camera of 0.05 mm), the robust loss is then quadratic and a few rows
carry a move's gain, so its paired t is small although the move removes most of the held-out
loss. Scored at the scale the move leaves, the same gain is significant; a move that does not
lower the noise is scored as before, and a gain carried by one wild row does not gain
significance.
"""

from __future__ import annotations

import numpy as np

from tdscr_ctrl.calibration.diagnose import move_gain
from tdscr_ctrl.calibration.fit import FitSettings
from tdscr_ctrl.calibration.structure import held_out_gain

FS = FitSettings()


def _rows(seed: int, n: int = 20):
    """Residuals (in units of an inflated scale, 9x the camera's) of a model missing a smooth effect
    (a few rows off by up to 2 scales, most by a fraction) and of the model with it (camera noise)."""
    rng = np.random.default_rng(seed)
    effect = 2.0 * np.sin(np.linspace(0, 3 * np.pi, n))[:, None] ** 7 * np.array([1.0, 0.6, 0.8])
    noise = rng.normal(0.0, 1.0 / 9.0, (n, 3))
    return effect + noise, noise


def test_a_move_that_removes_the_inflation_is_significant_at_its_own_scale():
    sig_round, sig_move = np.array([0.45, 0.45, 2.2]), np.array([0.05, 0.05, 0.25])
    ts_round, ts_move = [], []
    for seed in range(10):
        z_h, z_new = _rows(seed)
        ts_round.append(held_out_gain(z_h, z_new, FS.f_scale, FS.loss, (), 3.0, 0.0).t_stat)
        g = move_gain(z_h, z_new, sig_round, sig_move, FS, 3.0)
        ts_move.append(g.t_stat)
        assert g.gain == held_out_gain(z_h, z_new, FS.f_scale, FS.loss, (), 3.0, 0.0).gain  # the gain as scored
    assert np.median(ts_round) < 3.0 <= np.median(ts_move)
    assert all(b > a for a, b in zip(ts_round, ts_move))


def test_a_move_that_leaves_the_noise_is_scored_as_before():
    z_h, z_new = _rows(3)
    sig = np.array([0.1, 0.1, 0.5])
    ref = held_out_gain(z_h, z_new, FS.f_scale, FS.loss, (), 3.0, 0.0)
    for sig_move in (sig, 1.5 * sig):
        assert move_gain(z_h, z_new, sig, sig_move, FS, 3.0) == ref


def test_one_wild_row_does_not_gain_significance():
    rng = np.random.default_rng(7)
    z_h = rng.normal(0.0, 1.0, (20, 3))
    z_new = z_h.copy()
    z_h[4] += 6.0  # the move "explains" one row only
    sig = np.array([0.3, 0.3, 1.5])
    t_round = held_out_gain(z_h, z_new, FS.f_scale, FS.loss, (), 3.0, 0.0).t_stat
    t_move = move_gain(z_h, z_new, sig, sig / 3.0, FS, 3.0).t_stat
    assert t_move <= t_round + 1e-9 and t_move < 3.0
