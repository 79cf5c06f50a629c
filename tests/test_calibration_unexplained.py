"""Calibration with an effect nobody wrote down, identifiability, and no false alarms.

- A plant with a periodic transmission error of drive 1 (outside the library, plant/unmodelled.py)
  *and* backlash and compliance (in the library), at sizes the pipeline is not told: the
  in-library effects are still found, the rest is ``unexplained`` in q1, periodic, with its
  period, and the data-driven ``residual_map`` at least halves the held-out error it leaves.
- Data that cannot identify a parameter (a tendon held still, a frozen camera): the parameter
  stays at its filed value, "not identifiable from this data" with the reason.
- Clean data and in-library effects: no spurious ``unexplained`` (a few seeds here; 20 in the
  slow test).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from calibration_data import synthesize
from tdscr_ctrl import cli
from tdscr_ctrl.calibration import calibrate
from tdscr_ctrl.calibration.metrics import metrics
from tdscr_ctrl.calibration.predict import predict_rows
from tdscr_ctrl.data import MeasuredData, write_measured
from tdscr_ctrl.description import load_description
from tdscr_ctrl import residual_map as rm
from tdscr_ctrl.model.effects import effect

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "paper_prototype.toml"
UNMODELLED = ROOT / "models" / "plants" / "unmodelled"


@pytest.fixture(scope="module")
def transmission(tmp_path_factory):
    """tdscr calibrate on 180 settled poses of the transmission error + backlash + compliance plant."""
    from tdscr_ctrl.plant import load_plant, simulate_excitation

    plant_file = UNMODELLED / "transmission_error_backlash_compliance.toml"
    plant = load_plant(plant_file, control_rate_hz=100.0)
    root = tmp_path_factory.mktemp("transmission")
    data = simulate_excitation(plant, 180, seed=3)
    fresh = simulate_excitation(plant, 70, seed=4)
    csv = write_measured(root / "data.csv", data)
    out = root / "out"
    code = cli.main(["calibrate", str(csv), "--model", str(MODEL), "--out-dir", str(out), "--quiet",
                     "--sensors", str(plant_file)])
    assert code == 0
    return plant, json.loads((out / "report.json").read_text()), out, fresh


def test_an_unknown_periodic_drive_error_is_placed_in_q1_with_its_period(transmission):
    plant, rep, _, _ = transmission
    un = [e for e in rep["effects"] if e["name"] == "unexplained"]
    assert len(un) == 1, rep["effects"]
    u = un[0]
    assert u["inputs"] == ["q1_mm"] and u["kind"] == "periodic", u
    period = plant.config.unmodelled[0].period_mm
    assert u["period_mm"] == pytest.approx(period, rel=0.03)
    assert u["size_mm"] > 2 * rep["noise_floor"]["pos_mm"]  # far above the camera noise


def test_the_in_library_effects_are_still_found_alongside(transmission):
    plant, rep, _, _ = transmission
    found = {(e["name"], e["segment"]) for e in rep["effects"] if e["name"] != "unexplained"}
    assert found == {(e.name, e.segment) for e in plant.config.truth.effects}, rep["effects"]


def test_the_residual_map_at_least_halves_the_held_out_error_it_leaves(transmission):
    _, rep, out, fresh = transmission
    rmap = rep["data"]["residual_map"]
    assert rmap["kept"] and rmap["acts_on"] == "tendon1", rmap
    physics, both = rep["stages"]["calibrated_physics_only"]["pos_mae_mm"], rep["after"]["pos_mae_mm"]
    assert both <= 0.5 * physics, (physics, both)
    assert rep["residual_vs_noise"]["explained"] is True, rep["residual_vs_noise"]
    # written into model.toml, reported as data-driven, and used by predict on fresh data
    desc = load_description(out / "model.toml")
    maps = rm.maps_of(desc)
    assert len(maps) == 1 and maps[0].acts_on == "tendon1"
    assert "residual_map" not in {e["name"] for e in rep["effects"]}  # never listed as a physical effect
    without = desc.with_effects(tuple(e for e in desc.effects if e.name != rm.NAME))
    ok = np.all(np.isfinite(fresh.pose()), axis=1)
    e_with = metrics(predict_rows(desc, fresh)[0].pose()[ok], fresh.pose()[ok])
    e_without = metrics(predict_rows(without, fresh)[0].pose()[ok], fresh.pose()[ok])
    assert e_with.pos_mae_mm <= 0.5 * e_without.pos_mae_mm, (e_with, e_without)
    md = (out / "report.md").read_text()
    assert "Data-driven term" in md and (out / "residuals_unexplained.png").stat().st_size > 5000
    assert "against a camera noise of 0.05 mm" in md


# ---- identifiability ------------------------------------------------------------------------------
@pytest.mark.slow  # (36 s; the frozen camera below is the fast case of "not identifiable")
def test_a_tendon_held_still_leaves_its_parameters_at_the_filed_values():
    desc = load_description(MODEL)
    truth = desc.with_effects((effect("compliance", 2, mm_per_N=0.5),))
    data = synthesize(truth, 90, seed=21)
    still = synthesize(truth, 90, seed=21, noise_xy_mm=0.0, noise_phi_deg=0.0)  # for the readings only
    q = np.column_stack([still.q_mm[:, 0], np.full(len(still), 0.8)])  # tendon 2 held at 0.8 mm
    pred, _ = predict_rows(truth, MeasuredData(data.t_s, q, data.x_mm, data.y_mm, data.phi_deg))
    rng = np.random.default_rng(3)
    pose = pred.pose() + rng.normal(size=(len(q), 3)) * [0.1, 0.1, 0.5]
    res = calibrate(MeasuredData(data.t_s, q, pose[:, 0], pose[:, 1], pose[:, 2]), desc)
    assert ("compliance", 2) not in {(e.name, e.segment) for e in res.effects}
    for name in ("mu_2", "EI_2_Nm2"):
        assert "not identifiable from this data" in res.nominal["fixed"][name]
        assert "tendon 2" in res.nominal["fixed"][name]
        assert res.nominal["params"][name] == res.nominal["filed"][name]
        assert name not in res.nominal["uncertainty"]  # no sd for what the data does not pin down
    assert {"backlash_2", "compliance_2", "coupling"} <= set(res.identifiability["not_identifiable_effects"])


def test_a_frozen_camera_identifies_nothing():
    desc = load_description(MODEL)
    data = synthesize(desc, 80, seed=22)
    rng = np.random.default_rng(4)
    frozen = MeasuredData(data.t_s, data.q_mm, 3.0 + 0.01 * rng.normal(size=80), 95.0 + 0.01 * rng.normal(size=80),
                          np.full(80, 2.0))
    res = calibrate(frozen, desc)
    assert res.effects == ()  # no effect, no unexplained, no residual map
    for name, why in res.nominal["fixed"].items():
        assert "frozen camera" in why, (name, why)
        assert res.nominal["params"][name] == res.nominal["filed"][name]
    assert set(res.nominal["fixed"]) == set(res.nominal["params"])
    assert not any(e.name == rm.NAME for e in res.description.effects)


# ---- no false alarms ----------------------------------------------------------------------------
CLEAN_CASES = {
    "clean": (),
    "coupling": (effect("coupling", None, mm_per_N=0.4),),
    "backlash_1": (effect("backlash", 1, width_mm=0.12),),
}


def _unexplained(truth_effects, seed: int):
    desc = load_description(MODEL)
    data = synthesize(desc.with_effects(tuple(truth_effects)), 160, seed=seed, outliers=0.01)
    res = calibrate(data, desc)
    return [e for e in res.effects if e.name == "unexplained"], res


@pytest.mark.parametrize("case,seed", [("clean", 31), pytest.param("coupling", 32, marks=pytest.mark.slow)])
def test_no_spurious_unexplained_on_clean_data_and_an_in_library_effect(case, seed):
    un, res = _unexplained(CLEAN_CASES[case], seed)
    assert un == [], [u.extra for u in un]
    assert not any(e.name == rm.NAME for e in res.description.effects)


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CLEAN_CASES))
def test_unexplained_false_alarms_at_most_one_in_20_seeds(case):
    alarms = [bool(_unexplained(CLEAN_CASES[case], 100 + seed)[0]) for seed in range(20)]
    assert sum(alarms) <= 1, alarms


@pytest.mark.slow
def test_a_tip_load_frees_the_stiffness_ratio():
    desc = load_description(MODEL)
    seg = list(desc.segments)
    from dataclasses import replace

    seg[1] = replace(seg[1], EI_Nm2=1.4 * seg[1].EI_Nm2)  # the catheter's distal stiffness differs from the file
    truth = replace(desc, segments=tuple(seg)).with_effects((effect("tip_load", None, fx_N=-0.002, fy_N=0.0),))
    res = calibrate(synthesize(truth, 200, seed=23, noise_xy_mm=0.05, noise_phi_deg=0.25), desc)
    assert ("tip_load", None) in {(e.name, e.segment) for e in res.effects}
    assert res.data_info["stiffness_ratio"]["kept"]
    assert "EI_2_Nm2" not in res.nominal["fixed"] and "EI_1_Nm2" in res.nominal["fixed"]
    assert res.nominal["params"]["EI_2_Nm2"] == pytest.approx(seg[1].EI_Nm2, rel=0.1)


@pytest.mark.slow
def test_a_library_effect_the_search_missed_takes_its_structure_before_a_map():
    """A backlash of tendon 1 that the effect search does not take (here: no search rounds at all) shows
    as a hysteretic structure in q1; the backlash, not a residual map, must then explain it
    (calibration/library_first.py): found with its width, no map, nothing unexplained."""
    from tdscr_ctrl.calibration import CalibrationSettings
    from tdscr_ctrl.calibration.diagnose import SearchSettings

    desc = load_description(MODEL)
    truth = desc.with_effects((effect("backlash", 1, width_mm=0.15),))
    data = synthesize(truth, 100, seed=41, noise_xy_mm=0.05, noise_phi_deg=0.25)
    res = calibrate(data, desc, CalibrationSettings(search=SearchSettings(max_rounds=0)))
    assert [(e.name, e.segment) for e in res.effects] == [("backlash", 1)], [e.as_dict() for e in res.effects]
    assert res.effects[0].params["width_mm"] == pytest.approx(0.15, rel=0.1)
    assert res.data_info["library_before_map"]["effect"] == "backlash_1"
    assert not any(e.name == rm.NAME for e in res.description.effects)


#: the scorecard's clean and in-library cases (calibration/scorecard.py), through the simulated plant
PLANT_CASES = ("clean", "backlash_2", "compliance_1", "coupling", "camera", "drift_1", "tip_load, EI off",
               "backlash_1 + compliance_2")


@pytest.mark.slow
@pytest.mark.parametrize("name", PLANT_CASES)
def test_through_the_plant_unexplained_at_most_once_in_20_seeds(name):
    """The real plant (servo lag, 1 um encoders, camera dropouts and wild points), sizes drawn per
    seed: over 20 noise seeds at most one spurious ``unexplained``, and the effects named right in
    at least 18."""
    from tdscr_ctrl.calibration.scorecard import CASES, run_case

    case = next(c for c in CASES if c.name == name)
    runs = [run_case(case, 200 + seed, n_poses=120) for seed in range(20)]
    alarms = [r.seed for r in runs if r.unexplained is not None]
    assert len(alarms) <= 1, (alarms, [r.unexplained for r in runs if r.unexplained])
    assert sum(r.named_right for r in runs) >= 18, [(r.seed, r.found) for r in runs if not r.named_right]
