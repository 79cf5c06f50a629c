"""Descriptions: every file in models/ loads and runs; malformed files name file, key and problem."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from tdscr_ctrl.description import (
    description_to_toml,
    load_description,
    parse_description,
)
from tdscr_ctrl.errors import DescriptionError
from tdscr_ctrl.model import build_model

MODELS = Path(__file__).resolve().parents[1] / "models"
DESCRIPTIONS = sorted(MODELS.glob("*.toml"))


@pytest.mark.parametrize("path", DESCRIPTIONS, ids=lambda p: p.name)
def test_every_description_loads_and_runs(path):
    desc = load_description(path)
    m = build_model(desc)
    q = np.full(desc.n_segments, 0.5 * desc.q_bend_limit_mm())
    out = m.tip_pose(q, np.ones(desc.n_segments, dtype=int))
    assert np.isfinite(out["x_mm"]) and out["x_mm"] > 0  # pulled tendons bend towards +x
    total = np.sum(out["total_angle_deg"])
    assert total == pytest.approx(np.degrees(np.sum(q) / desc.D0_mm), abs=1e-8)


def test_paper_prototype_numbers(paper_desc):
    d = paper_desc
    assert d.D0_mm == 1.4 and d.bending_limit_deg == 150.0
    assert [s.length_mm for s in d.segments] == [36.3, 36.3]
    assert [s.cells for s in d.segments] == [40, 40]
    assert [s.EI_Nm2 for s in d.segments] == [11.793e-6, 5.347e-6]
    assert [s.mu for s in d.segments] == [0.2, 0.352]


def _data():
    return tomllib.loads((MODELS / "paper_prototype.toml").read_text())


@pytest.mark.parametrize(
    "mutate, key, problem",
    [
        (lambda d: d["catheter"].pop("D0_mm"), "catheter.D0_mm", "missing"),
        (lambda d: d["segment"][0].update(length_mm=-1.0), "segment[1].length_mm", "within [0.1, 2000]"),
        (lambda d: d["segment"][1].update(length_mm=0.0), "segment[2].length_mm", "within [0.1, 2000]"),
        (lambda d: d["catheter"].update(bending_limit_deg=200.0), "catheter.bending_limit_deg", "at most 180 deg"),
        (lambda d: d["segment"][0].update(stiffness=1.0), "segment[1].stiffness", "unknown key"),
        (lambda d: d.update(colour="red"), "colour", "unknown key"),
        (lambda d: d["segment"][0].update(cells=2.5), "segment[1].cells", "whole number"),
        (lambda d: d["limits"].update(q_mm=[3.0, -3.0]), "limits.q_mm", "above high"),
        (lambda d: d["segment"][0].update(mu=float("nan")), "segment[1].mu", "finite"),
        (lambda d: d.update(effect=[{"name": "magic"}]), "effect[1].name", "unknown effect"),
        (lambda d: d.update(effect=[{"name": "backlash", "segment": 3, "width_mm": 0.1}]), "effect[1].segment", "1..2"),
        (lambda d: d.update(effect=[{"name": "backlash", "segment": 1}]), "effect[1].width_mm", "missing"),
        # physical ranges, each refusal with its reason
        (lambda d: d["segment"][0].update(length_mm=1e-300), "segment[1].length_mm", "a segment from 0.1 mm to 2 m"),
        (lambda d: d["catheter"].update(D0_mm=1e6), "catheter.D0_mm", "moment arm"),
        (lambda d: d["segment"][0].update(mu=1e6), "segment[1].mu", "friction coefficient"),
        (lambda d: d["segment"][1].update(EI_Nm2=-5e-6), "segment[2].EI_Nm2", "bending stiffness"),
        (lambda d: d["segment"][0].update(cells=10**9), "segment[1].cells", "cells of the cell model"),
        (lambda d: d["limits"].update(q_mm=[-1e308, 1e308]), "limits.q_mm", "stroke"),
        (lambda d: d["limits"].update(tension_N=[1.5, 1e9]), "limits.tension_N", "rated tension"),
        (lambda d: d.update(effect=[{"name": "compliance", "segment": 1, "mm_per_N": -50.0}]), "effect[1].mm_per_N",
         "not negative"),
        (lambda d: d.update(effect=[{"name": "camera_misalignment", "rotation_deg": 0.0, "scale": 0.0,
                                     "offset_x_mm": 0.0, "offset_y_mm": 0.0}]), "effect[1].scale", "scale error"),
        (lambda d: d["catheter"].update(D0_mm="1.4"), "catheter.D0_mm", "must be a number"),
        (lambda d: d.update(effect={"name": "drift"}), "effect", "[[effect]] tables"),
    ],
)
def test_bad_descriptions_name_file_key_and_problem(mutate, key, problem):
    data = _data()
    mutate(data)
    with pytest.raises(DescriptionError) as exc:
        parse_description(data, "models/broken.toml")
    msg = str(exc.value)
    assert "models/broken.toml" in msg and key in msg and problem in msg


def test_unreadable_and_invalid_toml(tmp_path):
    with pytest.raises(DescriptionError, match="cannot read"):
        load_description(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [unclosed")
    with pytest.raises(DescriptionError, match="not valid TOML"):
        load_description(bad)


def test_round_trip_with_effects(paper_desc, tmp_path):
    from tdscr_ctrl.model.effects import effect

    desc = paper_desc.with_effects((effect("backlash", 2, width_mm=0.12), effect("tip_load", fx_N=0.001, fy_N=0.0)))
    path = tmp_path / "m.toml"
    path.write_text(description_to_toml(desc, header="calibrated on test data\nsecond line"))
    text = path.read_text()
    assert text.startswith("# calibrated on test data\n# second line\n")
    back = load_description(path)
    assert back.effects == desc.effects
    assert back.segments == desc.segments and back.limits == desc.limits


def test_physical_ranges_contain_the_calibration_bounds():
    """A calibrated description always loads: every fit bound lies inside the file format's range."""
    from tdscr_ctrl.calibration.candidates import EI_REL_SCALE, FIT_SCALES, MU_SCALE
    from tdscr_ctrl.description import EFFECT_RANGES, SEGMENT_RANGES

    assert set(FIT_SCALES) == set(EFFECT_RANGES)
    for key, (_, lo, hi) in FIT_SCALES.items():
        assert EFFECT_RANGES[key].problem(lo) is None and EFFECT_RANGES[key].problem(hi) is None, key
    assert SEGMENT_RANGES["mu"].problem(MU_SCALE[1]) is None and SEGMENT_RANGES["mu"].problem(MU_SCALE[2]) is None
    for desc_file in DESCRIPTIONS:
        for s in load_description(desc_file).segments:
            for rel in EI_REL_SCALE[1:]:
                assert SEGMENT_RANGES["EI_Nm2"].problem(rel * s.EI_Nm2) is None
