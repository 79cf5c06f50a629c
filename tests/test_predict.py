"""``tdscr predict``: one row per input row, the description's own prediction, settled rows read right."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calibration_data import synthesize
from tdscr_ctrl import cli
from tdscr_ctrl.calibration.predict import predict_rows
from tdscr_ctrl.data import read_measured, write_measured
from tdscr_ctrl.description import load_description
from tdscr_ctrl.model import build_model
from tdscr_ctrl.model.effects import effect, predict_measured

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "paper_prototype.toml"


def test_predict_writes_one_row_per_input_row(tmp_path, capsys):
    desc = load_description(MODEL)
    truth = desc.with_effects((effect("backlash", 2, width_mm=0.2), effect("compliance", 1, mm_per_N=0.4)))
    data = synthesize(truth, 50, seed=3, nan_rows=4)
    src = write_measured(tmp_path / "data.csv", data)
    lines = src.read_text().splitlines()
    cols = lines[3].split(",")
    cols[2] = ""  # row 3: the q2 encoder reading is missing -> the reader skips and counts it
    lines[3] = ",".join(cols)
    src.write_text("\n".join(lines) + "\n")
    model = tmp_path / "truth.toml"
    from tdscr_ctrl.description import write_description

    write_description(truth, model, "truth of the test data")
    out = tmp_path / "pred.csv"
    assert cli.main(["predict", str(src), "--model", str(model), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "1 input rows skipped" in text and "position MAE" in text
    pred = read_measured(out)
    assert len(pred) == 49  # every readable row, camera dropouts included (their pose is predicted)
    back = read_measured(src, keep_nan_pose=True)
    ref, sampling = predict_rows(truth, back)
    assert sampling == "settled"
    np.testing.assert_allclose(pred.x_mm, ref.x_mm, atol=2e-6)  # the CSV keeps 6 decimals
    np.testing.assert_allclose(pred.phi_deg, ref.phi_deg, atol=2e-6)
    np.testing.assert_array_equal(pred.q_mm, back.q_mm)
    # stream rows: exactly effects.predict_measured of the description
    ref2, _ = predict_rows(truth, back, sampling="stream")
    direct = predict_measured(truth, build_model(truth), back.q_mm, back.t_s)
    np.testing.assert_allclose(ref2.y_mm, direct["y_mm"], atol=1e-12)


def test_settled_rows_follow_a_drifting_tendons_creep():
    """At a settled row a drifting tendon's last motion is the creep (CONVENTIONS rule 8), as in the plant."""
    from tdscr_ctrl.plant import load_plant, simulate_excitation

    plant = load_plant(ROOT / "models" / "plants" / "drift.toml", control_rate_hz=100.0)  # noise-free camera
    data = simulate_excitation(plant, 40, seed=1)
    truth = plant.config.truth
    settled, s = predict_rows(truth, data)
    assert s == "settled"
    err = np.hypot(settled.x_mm - data.x_mm, settled.y_mm - data.y_mm)
    assert err.max() < 0.05  # encoder quantisation (1 um) and servo settling only
    stream, _ = predict_rows(truth, data, sampling="stream")
    assert np.hypot(stream.x_mm - data.x_mm, stream.y_mm - data.y_mm).max() > 1.0  # row order alone is wrong
    # without a drift both readings agree exactly
    nominal = load_description(MODEL)
    a, _ = predict_rows(nominal, data, sampling="settled")
    b, _ = predict_rows(nominal, data, sampling="stream")
    np.testing.assert_array_equal(a.pose(), b.pose())


def test_predict_rejects_a_bad_model_file(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n')
    data = write_measured(tmp_path / "d.csv", synthesize(load_description(MODEL), 10, seed=1))
    assert cli.main(["predict", str(data), "--model", str(bad), "--out", str(tmp_path / "p.csv")]) == 2
    assert "missing" in capsys.readouterr().err
    assert cli.main(["predict", str(bad)]) == 2  # the parser's one-line error (no --out), as a status
