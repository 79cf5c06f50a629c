"""``tdscr simulate`` and the excitation: coverage, agreement with the model's prediction, the file."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tdscr_ctrl import cli
from tdscr_ctrl.data import read_measured, write_measured
from tdscr_ctrl.errors import InputError
from tdscr_ctrl.model.effects import predict_measured
from tdscr_ctrl.plant import ExcitationSettings, excitation_targets, load_plant, run_excitation, simulate_excitation

ROOT = Path(__file__).resolve().parents[1]
PLANTS = ROOT / "models" / "plants"
RATE_HZ = 100.0
TIGHT = ExcitationSettings(settle_tol_mm=0.0005)  # settle to half an encoder count


@pytest.fixture(scope="module")
def plant():
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = load_plant(PLANTS / f"{name}.toml", control_rate_hz=RATE_HZ)
        return cache[name]

    return get


def _reversals(x) -> int:
    d = np.diff(np.r_[0.0, x])
    d = d[np.abs(d) > 1e-12]
    return int(np.sum(np.sign(d[1:]) != np.sign(d[:-1])))


@pytest.mark.parametrize("n", [10, 23, 40])
def test_excitation_covers_both_tendons_directions_and_range(paper_desc, n):
    s = ExcitationSettings()
    q = excitation_targets(paper_desc, n, s)
    assert q.shape == (n, 2)
    a = s.amplitude_fraction * paper_desc.q_bend_limit_mm()  # the bending limit binds before the stroke
    for j in range(2):
        assert q[:, j].max() == pytest.approx(a) and q[:, j].min() == pytest.approx(-a)
        assert _reversals(q[:, j]) >= 3
    assert np.all(np.abs(q) <= a + 1e-12)
    # the poses mix the tendons: all four sign quadrants appear
    assert {(np.sign(x) if x else 0, np.sign(y) if y else 0) for x, y in q} >= {(1, 1), (1, -1), (-1, 1), (-1, -1)}


def test_excitation_rejects_a_bad_pose_count(paper_desc):
    for bad in (0, -3, 2.5, True):
        with pytest.raises(InputError):
            excitation_targets(paper_desc, bad)


@pytest.mark.parametrize("name", ["ideal", "backlash", "compliance"])
def test_settled_rows_agree_with_the_effect_library_prediction(plant, name):
    """The plant and model/effects.predict_measured are one physics: the camera rows of a
    noise-free plant are what predict_measured says for the encoder rows (truth description),
    and an effect shows as a misfit of the nominal description."""
    p = plant(name)
    run = run_excitation(p, 12, settings=TIGHT)
    d = run.data
    assert len(d) == 12 and run.settle_timeouts == 0
    np.testing.assert_allclose(d.q_mm, run.sent_mm, atol=0.0006)
    pred = predict_measured(p.truth, p.model, d.q_mm, d.t_s)
    err = np.abs(np.column_stack([d.x_mm - pred["x_mm"], d.y_mm - pred["y_mm"], d.phi_deg - pred["phi_deg"]]))
    assert err[:, :2].max() < 0.03 and err[:, 2].max() < 0.05  # within half an encoder count of motion
    np.testing.assert_allclose(d.T_N, pred["T_N"], atol=2e-3)
    if name != "ideal":
        nom = predict_measured(p.nominal, p.nominal_model, d.q_mm, d.t_s)
        assert np.abs(d.phi_deg - nom["phi_deg"]).max() > 1.0  # the effect is visible in the data


def test_simulated_data_file_round_trips_and_repeats(plant, tmp_path):
    p = plant("default")
    s = replace(ExcitationSettings(), sample="frames")
    run = run_excitation(p, 4, seed=11, settings=s)
    d = run.data
    assert len(d) == run.frames_arrived >= run.frames - 2  # one row per camera frame (the last in flight)
    n_drop = int(np.isnan(d.x_mm).sum())
    assert 0 < n_drop <= run.dropouts  # the default camera drops frames; they stay rows with NaN
    path = write_measured(tmp_path / "frames.csv", d)
    back = read_measured(path)
    assert len(back) == len(d) - n_drop and back.skipped_rows == n_drop
    back_all = read_measured(path, keep_nan_pose=True)
    np.testing.assert_allclose(back_all.q_mm, d.q_mm, atol=1e-6)
    np.testing.assert_allclose(back_all.pose(), d.pose(), atol=1e-6)
    np.testing.assert_allclose(back_all.T_N, d.T_N, atol=1e-6)
    again = simulate_excitation(p, 4, seed=11, settings=s)
    for a, b in ((d.q_mm, again.q_mm), (d.pose(), again.pose()), (d.t_s, again.t_s)):
        np.testing.assert_array_equal(a, b)
    other = simulate_excitation(p, 4, seed=12, settings=s)
    np.testing.assert_array_equal(d.q_mm, other.q_mm)  # same motion
    assert not np.array_equal(np.nan_to_num(d.pose()), np.nan_to_num(other.pose()))  # other noise


def test_simulate_goes_through_the_safety_layer(plant):
    p = plant("ideal")
    tight = replace(p.nominal, limits=replace(p.nominal.limits, tension_N=(0.3, 0.2)))
    run = run_excitation(p, 6, description=tight, settings=TIGHT)
    assert run.safety.by_limit.get("T1_tension", 0) > 0 and run.safety.by_limit.get("T2_tension", 0) > 0
    assert run.safety.refused == 0
    # the ideal plant's truth is the nominal model: its tensions respect the limits
    assert np.all(np.abs(run.data.T_N) <= np.array([0.3, 0.2]) + 2e-3)
    assert np.any(np.abs(run.sent_mm) < np.abs(run.targets_mm) - 0.1)  # targets were cut back


def test_tdscr_simulate_writes_a_conventions_file_and_a_recording(tmp_path, capsys):
    out = tmp_path / "data.csv"
    logs = tmp_path / "logs"
    rc = cli.main([
        "simulate", "--plant", str(PLANTS / "default.toml"), "--excite", "3", "--out", str(out),
        "--rate-hz", "100", "--seed", "3", "--quiet", "--logs", str(logs),
    ])
    assert rc == 0
    text = capsys.readouterr().out
    assert "wrote" in text and "safety:" in text
    d = read_measured(out, keep_nan_pose=True)
    assert len(d) == 3
    assert d.T_N is not None and d.rot_deg is not None and d.ins_mm is not None
    header = out.read_text().splitlines()[0].split(",")
    assert header[:6] == ["t_s", "q1_mm", "q2_mm", "x_mm", "y_mm", "phi_deg"]
    rrd = list(logs.glob("*_simulate_default.rrd"))
    assert len(rrd) == 1 and rrd[0].stat().st_size > 0
    # bad input: a clear error, exit 2, nothing written
    rc = cli.main(["simulate", "--plant", str(PLANTS / "default.toml"), "--excite", "0", "--out", str(tmp_path / "x.csv")])
    assert rc == 2 and not (tmp_path / "x.csv").exists()
    assert "--excite" in capsys.readouterr().err
