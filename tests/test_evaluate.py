"""The calibration evaluator's fast paths give what the slow ones give.

- The tip load's Jacobian column at zero load (``evaluate.ZeroLoadTangent``, what the effect
  search's screening asks for at every round) equals central differences of the tip-load
  model's own predictions at a small load of either sign.
- The drive sequence kept between evaluations is the one ``drive_to_tendon`` gives.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calibration_data import synthesize
from tdscr_ctrl.calibration.candidates import initial_values
from tdscr_ctrl.calibration.evaluate import Evaluator
from tdscr_ctrl.description import load_description
from tdscr_ctrl.model.effects import effect

MODEL = Path(__file__).resolve().parents[1] / "models" / "paper_prototype.toml"


@pytest.fixture(scope="module")
def setup():
    desc = load_description(MODEL)
    truth = desc.with_effects((effect("compliance", 2, mm_per_N=0.5), effect("backlash", 1, width_mm=0.1)))
    data = synthesize(truth, 40, seed=5, noise_xy_mm=0.0, noise_phi_deg=0.0)
    return desc, truth, data


@pytest.mark.slow  # builds the tip-load model (~10 s)
def test_zero_load_tangent_equals_differences_of_the_tip_load_model(setup):
    desc, truth, data = setup
    ev = Evaluator(desc, data, sampling="settled")
    values = initial_values(truth)
    names = ("tip_load.fx_N", "tip_load.fy_N", "mu_1", "compliance_2.mm_per_N")
    assert not ev.needs_load(values) and ev.needs_load(values, names)
    pr = ev.predict(values, jac_names=names)
    unloaded = ev.predict(values)
    for i, n in enumerate(names[:2]):
        h = 1e-5  # N: the load fixed point is converged far below this
        up, dn = dict(values), dict(values)
        up[n], dn[n] = h, -h
        pu, pd = ev.predict(up), ev.predict(dn)
        fd = (pu.pose - pd.pose) / (2 * h)
        assert np.max(np.abs(fd)) > 1.0  # mm per N: the load moves the tip
        np.testing.assert_allclose(pr.J_pose[:, :, i], fd, rtol=0, atol=1e-3 * np.max(np.abs(fd)))
    # the other columns and the pose are those of the unloaded model
    ref = ev.predict(values, jac_names=names[2:])
    np.testing.assert_allclose(pr.J_pose[:, :, 2:], ref.J_pose, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(pr.pose, unloaded.pose)


def test_the_kept_drive_sequence_is_drive_to_tendon(setup):
    from tdscr_ctrl.conventions import directions_from_sequence
    from tdscr_ctrl.model.effects import drive_to_tendon

    desc, truth, data = setup
    ev = Evaluator(desc, data, sampling="stream")
    v1 = initial_values(truth)
    v2 = dict(v1)
    v2["backlash_1.width_mm"] = 0.3
    for v, d in ((v1, truth), (v2, truth.with_effects((effect("compliance", 2, mm_per_N=0.5),
                                                        effect("backlash", 1, width_mm=0.3)))), (v1, truth)):
        q, dirs = ev.tendon_mm(v, with_dirs=True)
        ref = drive_to_tendon(d, data.q_mm, data.t_s)
        np.testing.assert_array_equal(q, ref)
        np.testing.assert_array_equal(dirs, directions_from_sequence(ref, deadband_mm=1e-9))
        assert not q.flags.writeable  # shared between evaluations: nobody may change it


@pytest.mark.slow  # builds the tip-load iteration's Jacobian (~7 s) and the full tip-load model (~8 s)
def test_tip_load_poses_and_jacobian_are_the_fixed_points(setup):
    """With a tip load the warm-started iteration gives the full model's poses (its 8 load passes
    converge at 1 mN), and its Jacobian is central differences of the converged poses, also at 5 mN
    where the load fixed point contracts slowly."""
    from tdscr_ctrl.conventions import MM_PER_M

    desc, truth, data = setup
    ev = Evaluator(desc, data, sampling="settled")
    base = initial_values(truth)
    for fx, tol in ((1e-3, 0.01), (5e-3, 0.05)):
        values = dict(base)
        values["tip_load.fx_N"], values["tip_load.fy_N"] = fx, -fx / 3
        names = ("mu_1", "EI_2_Nm2", "compliance_2.mm_per_N", "tip_load.fx_N")
        pr = ev.predict(values, jac_names=names)
        if fx == 1e-3:  # the project's full model, row by row
            sm = ev.mechanics(True)
            p = np.array([values[n] for n in sm.layout.names]).reshape(-1, 1)
            st = ev._state(values, np.arange(ev.n_rows), True)  # noqa: SLF001 - the same rows' inputs
            fk = np.asarray(sm.model.fk.map(ev.n_rows)(st["q_m"], st["s"], p)[0])
            # no camera effect in ``truth``: the camera pose is the base pose
            np.testing.assert_allclose(fk[:2].T * MM_PER_M, pr.pose[:, :2], rtol=0, atol=1e-6)
        for i, n in enumerate(names):
            h = 1e-3 * ev.table[n].typical  # the poses are converged to ~1e-7 mm: a step well above that
            up, dn = dict(values), dict(values)
            up[n], dn[n] = values[n] + h, values[n] - h
            fd = (ev.predict(up).pose - ev.predict(dn).pose) / (2 * h)
            assert np.max(np.abs(fd)) > 0
            np.testing.assert_allclose(pr.J_pose[:, :, i], fd, rtol=0, atol=tol * np.max(np.abs(fd)))
