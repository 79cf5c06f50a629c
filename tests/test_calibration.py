"""Calibration: hidden effects found on simulated plants, nothing forced, a report a user can trust.

The heavy part (simulate + calibrate) runs once per case in a module cache and through the
real command (``tdscr calibrate``), so the tests check what a user gets: DIR/model.toml,
DIR/report.json, DIR/report.md. Effect sizes and segments differ from the plant files'
(the pipeline is told nothing); the camera is noisy, with dropouts and wild points.
Cases the plant cannot make (an error outside the library, NaN rows) come from the
independent generator in ``calibration_data.py``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from calibration_data import sinusoid_in_q1, synthesize
from tdscr_ctrl import cli
from tdscr_ctrl.calibration import CalibrationSettings, calibrate
from tdscr_ctrl.calibration.candidates import description_with, initial_values, library
from tdscr_ctrl.calibration.evaluate import Evaluator
from tdscr_ctrl.calibration.fit import robust_loss
from tdscr_ctrl.calibration.holdout import time_blocks
from tdscr_ctrl.calibration.metrics import metrics
from tdscr_ctrl.calibration.predict import predict_rows
from tdscr_ctrl.calibration.sampling import detect_sampling
from tdscr_ctrl.data import MeasuredData, write_measured
from tdscr_ctrl.description import EFFECT_PARAMS, load_description
from tdscr_ctrl.errors import DataError
from tdscr_ctrl.model import build_model
from tdscr_ctrl.model.effects import effect, predict_measured

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "paper_prototype.toml"
RATE_HZ = 100.0  # plant integration rate: quasi-static poses, 10x faster than the default 1 kHz
N_POSES, N_FRESH = 120, 70  # fresh data: other poses (another count), other noise (another seed)
LIBRARY_NAMES = set(EFFECT_PARAMS) | {"unexplained"}

PLANT = """name = "{name}"
description = "calibration test plant"
truth = "{truth}"
variant = "improved"
seed = 11
{effects}
[servo]
time_constant_s = 0.02
q_rate_mm_s = 10.0
rot_rate_deg_s = 180.0
ins_rate_mm_s = 40.0
[encoders]
resolution_mm = 0.001
resolution_deg = 0.01
[camera]
rate_hz = 30.0
latency_s = 0.05
noise_xy_mm = 0.1
noise_phi_deg = 0.5
dropout_prob = 0.02
outlier_prob = {outliers}
outlier_scale = 30.0
"""

#: case -> (effects of the plant, expected (name, segment) set, truth parameters to recover)
PLANT_CASES = {
    "backlash2+camera": (
        [dict(name="backlash", segment=2, width_mm=0.15),
         dict(name="camera_misalignment", rotation_deg=-2.0, scale=0.985, offset_x_mm=-0.6, offset_y_mm=0.4)],
        {("backlash", 2), ("camera_misalignment", None)},
    ),
    "compliance1+drift2": (
        [dict(name="compliance", segment=1, mm_per_N=0.6), dict(name="drift", segment=2, rate_mm_per_s=-0.004)],
        {("compliance", 1), ("drift", 2)},
    ),
    "coupling": ([dict(name="coupling", mm_per_N=0.45)], {("coupling", None)}),
    "tip_load": ([dict(name="tip_load", fx_N=-0.0015, fy_N=0.0)], {("tip_load", None)}),
    "none": ([], set()),
}


#: the cases of the search tests: one library effect in `make test`; two at once and the tip load (its
#: model is ~7x slower to evaluate) in `make test-all` (the scorecard, docs/calibration.md, runs them all)
FAST_CASES = ("coupling",)
SEARCH_CASES = [n if n in FAST_CASES else pytest.param(n, marks=pytest.mark.slow) for n in PLANT_CASES if n != "none"]


def _effects_toml(effects) -> str:
    out = []
    for e in effects:
        out.append("[[effect]]\n" + "\n".join(f"{k} = {json.dumps(v)}" for k, v in e.items()))
    return "\n".join(out)


class Case:
    """One simulated data set, calibrated through ``tdscr calibrate``; fresh data from the same plant."""

    def __init__(self, root: Path, name: str, effects, outliers=0.01):
        from tdscr_ctrl.plant import load_plant, simulate_excitation

        self.dir = root / name.replace("+", "_")
        self.dir.mkdir(parents=True)
        plant_file = self.dir / "plant.toml"
        plant_file.write_text(PLANT.format(name=name, truth=MODEL.as_posix(), effects=_effects_toml(effects),
                                           outliers=outliers))
        plant = load_plant(plant_file, control_rate_hz=RATE_HZ)
        self.truth = plant.config.truth
        self.data = simulate_excitation(plant, N_POSES, seed=3)
        self.fresh = simulate_excitation(plant, N_FRESH, seed=4)
        self.csv = write_measured(self.dir / "data.csv", self.data)
        self.out = self.dir / "out"
        code = cli.main(["calibrate", str(self.csv), "--model", str(MODEL), "--out", str(self.out), "--quiet"])
        assert code == 0
        self.report = json.loads((self.out / "report.json").read_text())
        self.model_path = self.out / "model.toml"

    def found(self) -> set:
        return {(e["name"], e["segment"]) for e in self.report["effects"] if e["name"] != "unexplained"}

    def fresh_errors(self):
        ok = np.all(np.isfinite(self.fresh.pose()), axis=1)
        nominal = load_description(MODEL)
        before = predict_rows(nominal, self.fresh)[0].pose()[ok]
        after = predict_rows(load_description(self.model_path), self.fresh)[0].pose()[ok]
        return metrics(before, self.fresh.pose()[ok]), metrics(after, self.fresh.pose()[ok])


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    root = tmp_path_factory.mktemp("calibration")
    cache: dict[str, Case] = {}

    def get(name: str) -> Case:
        if name not in cache:
            effects, _ = PLANT_CASES[name]
            cache[name] = Case(root, name, effects, outliers=0.03 if name == "none" else 0.01)
        return cache[name]

    return get


# ---- the acceptance tests -------------------------------------------------------
@pytest.mark.parametrize("name", SEARCH_CASES)
def test_hidden_effects_are_found_and_fresh_error_falls(case, name):
    c = case(name)
    expected = PLANT_CASES[name][1]
    assert c.found() == expected, c.report["search"]
    assert not [e for e in c.report["effects"] if e["name"] == "unexplained"]
    before, after = c.fresh_errors()
    assert after.pos_mae_mm <= 0.3 * before.pos_mae_mm, (before, after)
    # and the held-out figures of the report say the same
    assert c.report["after"]["pos_mae_mm"] <= 0.3 * c.report["before"]["pos_mae_mm"]


@pytest.mark.parametrize("name", SEARCH_CASES)
def test_fitted_parameters_are_the_plants(case, name):
    c = case(name)
    truth = {e.key(): e for e in c.truth.effects}
    for e in c.report["effects"]:
        key = e["name"] if e["segment"] is None else f"{e['name']}_{e['segment']}"
        for k, v in e["params"].items():
            t = truth[key].params[k]
            if e["name"] == "tip_load" and k == "fy_N":
                continue  # an axial load is barely seen by a catheter that is mostly bent sideways
            tol = max(0.1 * abs(t), 5 * e["uncertainty"][k], {"offset_x_mm": 0.05, "offset_y_mm": 0.05}.get(k, 0.0))
            assert v == pytest.approx(t, abs=tol), (key, k, v, t, e["uncertainty"][k])


def test_clean_data_with_outliers_yields_no_effect(case):
    c = case("none")
    assert c.report["effects"] == [], c.report["search"]
    assert c.report["after"]["pos_mae_mm"] < 0.25  # noise level: 0.1 mm per axis
    for n in ("mu_1", "mu_2"):  # the filed friction is the plant's: the fit stays there
        assert c.report["nominal"]["params"][n] == pytest.approx(c.report["nominal"]["filed"][n], abs=0.03)


@pytest.fixture(scope="module")
def outside_library():
    desc = load_description(MODEL)
    data = synthesize(desc, 200, seed=5, outliers=0.02, nan_rows=6, extra=sinusoid_in_q1(0.6, 2.5))
    return data, calibrate(data, desc)


def test_structure_outside_the_library_is_reported_unexplained(outside_library):
    _, res = outside_library
    names = [e.name for e in res.effects]
    assert names == ["unexplained"], names  # and no library effect forced onto it
    assert "q1" in res.effects[0].extra["correlates_with"]
    assert res.effects[0].params["pos_rms_mm"] > 0.2  # a 0.6 mm sine: 0.42 mm RMS


def test_nan_rows_are_skipped_and_counted(outside_library, tmp_path):
    data, res = outside_library
    assert res.data_info["rows_skipped_nan"] == 6 and res.data_info["rows_nan_pose"] == 6
    assert res.data_info["rows_used"] == len(data) - 6
    # through the file reader: a NaN encoder row is skipped by the reader and counted too
    from tdscr_ctrl.calibration.source import read_data
    from tdscr_ctrl.calibration.pipeline import _usable_rows

    path = write_measured(tmp_path / "d.csv", data)
    lines = path.read_text().splitlines()
    cols = lines[1].split(",")
    cols[1] = "nan"
    lines[1] = ",".join(cols)
    path.write_text("\n".join(lines) + "\n")
    back = read_data(path)
    _, info = _usable_rows(back, CalibrationSettings())
    assert info["rows_skipped_nan"] == 7 and info["rows_nan_encoder_or_time"] == 1


def test_too_little_data_is_a_clear_error():
    desc = load_description(MODEL)
    data = synthesize(desc, 45, seed=2)
    with pytest.raises(DataError, match=r"needs at least 60 usable rows"):
        calibrate(data, desc)
    still = synthesize(desc, 100, seed=2)
    still = MeasuredData(still.t_s, np.full_like(still.q_mm, 0.5), still.x_mm, still.y_mm, still.phi_deg)
    with pytest.raises(DataError, match="hardly move"):
        calibrate(still, desc)


# ---- what the command writes ------------------------------------------------------------
def test_report_json_has_the_documented_schema(case):
    c = case("coupling")
    rep = c.report
    assert rep["schema"] == "tdscr-calibration-report/1"
    for e in rep["effects"]:
        assert set(e) >= {"name", "segment", "params", "uncertainty"}
        assert e["name"] in LIBRARY_NAMES and e["segment"] in (1, 2, None)
        assert set(e["uncertainty"]) <= set(e["params"])
    for k in ("before", "after"):
        assert set(rep[k]) == {"pos_mae_mm", "ang_mae_deg", "pos_max_mm", "ang_max_deg"}
        assert all(np.isfinite(v) and v >= 0 for v in rep[k].values())
    assert rep["data"]["rows_read"] == N_POSES
    assert rep["held_out"]["rows"] > 0.15 * N_POSES
    md = (c.out / "report.md").read_text()
    assert "| coupling |" in md and "residuals_coupling.png" in md
    for png in ("errors.png", "residuals_coupling.png", "residuals_time.png"):
        assert (c.out / png).stat().st_size > 5000


@pytest.mark.slow
def test_report_of_two_effects_draws_each_and_calls_a_play_a_play(case):
    c = case("backlash2+camera")
    for e in c.report["effects"]:
        if e["name"] == "backlash":  # a plant's play is never called a smooth hysteresis
            assert e["shape"]["shape"] in ("play", "undecided") and e["shape"]["note"], e["shape"]
    md = (c.out / "report.md").read_text()
    assert "| backlash | 2 |" in md and "residuals_camera_misalignment.png" in md
    for png in ("errors.png", "residuals_backlash_2.png", "residuals_camera_misalignment.png", "residuals_time.png"):
        assert (c.out / png).stat().st_size > 5000


def test_calibrated_model_is_a_description_ik_mpc_and_plant_accept(case, tmp_path):
    from tdscr_ctrl.plant import load_plant

    c = case("coupling")
    text = c.model_path.read_text()
    assert str(c.csv) in text.split("\nname =")[0]  # provenance comment names the data
    desc = load_description(c.model_path)
    assert {(e.name, e.segment) for e in desc.effects} == c.found()
    m = build_model(desc)  # what IK and MPC take
    out = m.tip_pose([1.0, -0.5], [1, -1])
    assert np.isfinite(out["x_mm"])
    # a plant built on the calibrated description (its effects are the plant's truth)
    plant_file = tmp_path / "plant.toml"
    plant_file.write_text(PLANT.format(name="calibrated", truth=c.model_path.as_posix(), effects="", outliers=0.0))
    assert load_plant(plant_file, control_rate_hz=RATE_HZ).config.truth.effects == desc.effects


# ---- the machinery -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rich():
    desc = load_description(MODEL)
    truth = desc.with_effects((
        effect("backlash", 1, width_mm=0.1), effect("compliance", 2, mm_per_N=0.5), effect("coupling", None, mm_per_N=0.2),
        effect("drift", 1, rate_mm_per_s=0.003), effect("drift", 2, rate_mm_per_s=-0.002),
        effect("camera_misalignment", None, rotation_deg=1.5, scale=1.01, offset_x_mm=0.3, offset_y_mm=-0.2),
    ))
    data = synthesize(truth, 70, seed=9, noise_xy_mm=0.0, noise_phi_deg=0.0, with_tension=True)
    return desc, truth, data


@pytest.mark.parametrize("sampling", ["settled", "stream"])
def test_evaluator_is_predict_measured_of_the_description(rich, sampling):
    desc, truth, data = rich
    ev = Evaluator(desc, data, sampling=sampling)
    values = initial_values(truth)
    pr = ev.predict(values)
    ref, _ = predict_rows(truth, data, sampling=sampling)
    np.testing.assert_allclose(pr.pose, ref.pose(), atol=1e-9)
    if sampling == "stream":
        direct = predict_measured(truth, build_model(truth), data.q_mm, data.t_s)
        np.testing.assert_allclose(pr.pose[:, 0], direct["x_mm"], atol=1e-9)
        np.testing.assert_allclose(pr.T_N, direct["T_N"], atol=1e-12)
    # the values -> description map is the inverse of initial_values
    back = description_with(desc, values, tuple(c for c in library(desc) if c.key in {e.key() for e in truth.effects}))
    assert back.effects == tuple(sorted(truth.effects, key=lambda e: [c.key for c in library(desc)].index(e.key())))


def test_jacobian_matches_central_differences(rich):
    desc, truth, data = rich
    ev = Evaluator(desc, data, sampling="settled")
    values = initial_values(truth)
    # (a drift rate through 0 flips the creep direction at settled rows: tested away from 0)
    names = tuple(n for n in ev.table if not n.startswith("tip_load") and not n.startswith("backlash"))
    pr = ev.predict(values, jac_names=names)
    for i, n in enumerate(names):
        h = 1e-2 * ev.table[n].typical  # warm-started FK converges to 1e-11 m: steps well above that
        up, dn = dict(values), dict(values)
        up[n] += h
        dn[n] -= h
        pu, pd = ev.predict(up), ev.predict(dn)
        fd = (pu.pose - pd.pose) / (2 * h)
        scale = max(np.max(np.abs(fd)), 1e-3 / h)
        assert np.max(np.abs(fd - pr.J_pose[:, :, i])) <= 2e-3 * scale, n
        fdT = (pu.T_N - pd.T_N) / (2 * h)
        assert np.max(np.abs(fdT - pr.J_T[:, :, i])) <= 2e-3 * max(np.max(np.abs(fdT)), 1e-6 / h), n
    # a play is piecewise linear in its width: one-sided differences from above agree
    bn = ("backlash_1.width_mm",)
    prb = ev.predict(values, jac_names=bn)
    up = dict(values)
    up[bn[0]] += 1e-6
    fd = (ev.predict(up).pose - prb.pose) / 1e-6
    assert np.max(np.abs(fd - prb.J_pose[:, :, 0])) <= 1e-2 * np.max(np.abs(fd))


def test_holdout_is_contiguous_blocks_spread_over_time():
    usable = np.ones(240, dtype=bool)
    usable[[5, 50, 51]] = False
    sp = time_blocks(usable, n_blocks=12, every=4)
    assert np.intersect1d(sp.train, sp.held_out).size == 0
    assert np.union1d(sp.train, sp.held_out).size == usable.sum()
    held = [b for b in sp.blocks if b[2]]
    assert len(held) == 3 and held[0][0] > 0 and held[-1][1] < 239  # neither only the start nor the end
    for a, b, _ in held:  # each held-out block is one stretch of time
        assert set(range(a, b + 1)) - set(np.flatnonzero(~usable)) == set(sp.held_out[(sp.held_out >= a) & (sp.held_out <= b)])


def test_robust_loss_grows_linearly_for_wild_points():
    z = np.array([0.0, 0.5, 1.0, 30.0])
    l2 = robust_loss(z, 2.0, "linear")
    s = robust_loss(z, 2.0, "soft_l1")
    assert s[1] == pytest.approx(l2[1], rel=0.05)  # quadratic near zero
    assert s[3] < 0.15 * l2[3]  # a 30-sigma point weighs like ~4 sigmas squared, not 900


def test_sampling_is_detected_from_the_rows(case):
    assert detect_sampling(case("coupling").data) == "settled"
    t = np.arange(300) / 30.0
    q = np.repeat(np.linspace(-1, 1, 30), 10)[:, None] * np.ones((1, 2))
    z = np.zeros(300)
    assert detect_sampling(MeasuredData(t, q, z, z, z)) == "stream"


@pytest.mark.slow  # ~3 min loaded; stream reading stays covered by the evaluator and sampling tests
def test_a_drift_whose_friction_ignores_the_creep_is_read_as_a_stream(tmp_path):
    """Settled-looking rows, but the catheter's friction follows the row order (no creep reversal):
    the search tries both readings, the held-out blocks choose, and tdscr predict follows the choice."""
    from tdscr_ctrl.data import read_measured

    desc = load_description(MODEL)
    truth = desc.with_effects((effect("drift", 2, rate_mm_per_s=0.004),))
    data = synthesize(truth, 160, seed=12, outliers=0.01, sampling="stream")
    fresh = synthesize(truth, 60, seed=13, sampling="stream")
    assert detect_sampling(data) == "settled"
    src, new = write_measured(tmp_path / "data.csv", data), write_measured(tmp_path / "fresh.csv", fresh)
    out = tmp_path / "out"
    assert cli.main(["calibrate", str(src), "--model", str(MODEL), "--out", str(out), "--quiet"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert [(e["name"], e["segment"]) for e in rep["effects"]] == [("drift", 2)]
    assert rep["data"]["sampling"] == "stream"
    assert rep["effects"][0]["params"]["rate_mm_per_s"] == pytest.approx(0.004, rel=0.05)
    pred = tmp_path / "pred.csv"
    assert cli.main(["predict", str(out / "model.toml"), str(new), "--out", str(pred)]) == 0
    m = metrics(read_measured(pred).pose(), fresh.pose())
    assert m.pos_mae_mm < 0.2  # the camera noise (0.1 mm per axis): the recorded reading was used
