"""The fk, ik and workspace commands: reference reproduced, tables printed, bad input refused (exit 2)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from tdscr_ctrl.cli import main

ROOT = Path(__file__).resolve().parents[1]
MODEL = str(ROOT / "models" / "paper_prototype.toml")


def _read(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_fk_reproduces_the_reference_csv(reference_csv, tmp_path):
    out = tmp_path / "fk.csv"
    assert main(["fk", "--model", MODEL, "--in", str(reference_csv), "--out", str(out)]) == 0
    ref, got = _read(reference_csv), _read(out)
    assert len(got) == len(ref)
    for r, g in zip(ref, got):
        assert (g["q1_mm"], g["q2_mm"], g["dir1"], g["dir2"]) == (r["q1_mm"], r["q2_mm"], r["dir1"], r["dir2"])
        for c in ("x_mm", "y_mm", "phi_deg", "T1_N", "T2_N"):
            assert abs(float(g[c]) - float(r[c])) < 1e-6, (c, r, g)


def test_fk_adds_columns_and_keeps_others(tmp_path):
    inp = tmp_path / "in.csv"
    inp.write_text("t_s,q1_mm,q2_mm,dir1,dir2\n0.0,1.0,-0.5,1,-1\n0.1,1.2,-0.4,1,1\n")
    out = tmp_path / "out.csv"
    assert main(["fk", "--model", MODEL, "--in", str(inp), "--out", str(out), "--variant", "pcc"]) == 0
    rows = _read(out)
    assert list(rows[0]) == ["t_s", "q1_mm", "q2_mm", "dir1", "dir2", "x_mm", "y_mm", "phi_deg", "T1_N", "T2_N"]
    assert rows[1]["t_s"] == "0.1"
    # PCC: two arcs, heading = (q1 + q2) / D0
    assert float(rows[0]["phi_deg"]) == pytest.approx(np.degrees(0.5 / 1.4), abs=1e-6)


@pytest.mark.parametrize("text, message", [
    ("q1_mm,q2_mm,dir1\n1,2,1\n", "missing column"),
    ("q1_mm,q2_mm,dir1,dir2\n1,nan,1,1\n", "not finite"),
    ("q1_mm,q2_mm,dir1,dir2\n1,abc,1,1\n", "not a number"),
    ("q1_mm,q2_mm,dir1,dir2\n1,2,0,1\n", "must be +1"),
    ("q1_mm,q2_mm,dir1,dir2\n", "no data rows"),
])
def test_fk_bad_input_is_a_clear_error(tmp_path, capsys, text, message):
    inp = tmp_path / "bad.csv"
    inp.write_text(text)
    assert main(["fk", "--model", MODEL, "--in", str(inp), "--out", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err
    assert message in err and "bad.csv" in err
    assert not (tmp_path / "o.csv").exists()


def test_ik_one_target_and_unreachable_flag(capsys):
    assert main(["ik", "--model", MODEL, "--x", "20", "--phi", "45"]) == 0
    out = capsys.readouterr().out
    row = [ln for ln in out.splitlines() if ln.strip().startswith("fast")]
    assert len(row) == 1 and " yes " in row[0] and "converged" in row[0]
    assert main(["ik", "--model", MODEL, "--x", "80", "--phi", "0", "--solver", "paper"]) == 0
    out = capsys.readouterr().out
    assert " NO " in out and "NOT reachable" in out


def test_ik_any_dirs_reaches_the_grid_pose_out_of_reach_from_the_straight_catheter(capsys):
    assert main(["ik", "--model", MODEL, "--x", "40", "--phi", "-45"]) == 0
    assert " NO " in capsys.readouterr().out
    assert main(["ik", "--model", MODEL, "--x", "40", "--phi", "-45", "--any-dirs"]) == 0
    row = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip().startswith("fast")]
    assert len(row) == 1 and " yes " in row[0] and row[0].split()[5:7] == ["1", "1"]  # q2 < 0 arriving pulled
    assert main(["ik", "--model", MODEL, "--x", "40", "--phi", "-45", "--any-dirs", "--dirs", "1", "1"]) == 2
    assert "give one of the two" in capsys.readouterr().err


def test_ik_task_table_and_csv(tmp_path, capsys):
    out_csv = tmp_path / "ik.csv"
    task = str(ROOT / "planners" / "pose_grid.toml")
    assert main(["ik", "--model", MODEL, "--task", task, "--warm", "--out", str(out_csv)]) == 0
    out = capsys.readouterr().out
    assert "pose_grid" in out
    rows = _read(out_csv)
    assert len(rows) == 20
    assert {r["solver"] for r in rows} == {"fast"}
    for r in rows:
        if r["reachable"] == "yes":
            assert abs(float(r["x_mm"]) - float(r["x_t_mm"])) < 1e-6
            assert abs(float(r["phi_deg"]) - float(r["phi_t_deg"])) < 1e-6


def test_ik_3d_and_mode_II(capsys):
    assert main(["ik", "--model", MODEL, "--position", "20", "10", "80", "--direction", "0.3", "0.15", "1"]) == 0
    out = capsys.readouterr().out
    assert "rot_deg" in out and "out_of_plane_deg" in out
    assert main(["ik", "--model", MODEL, "--x", "30", "--phi", "20", "--mode", "II", "--q-held", "1.2"]) == 0
    out = capsys.readouterr().out
    assert "1.2000" in out and "mode II" in out


@pytest.mark.parametrize("argv, message", [
    (["--x", "10"], "both --x"),
    (["--x", "nan", "--phi", "0"], "finite"),
    (["--x", "10", "--phi", "0", "--mode", "II"], "--q-held"),
    (["--x", "10", "--phi", "0", "--task", "planners/pose_grid.toml"], "exactly one target"),
])
def test_ik_bad_input(capsys, argv, message):
    assert main(["ik", "--model", MODEL, *argv]) == 2
    assert message in capsys.readouterr().err


def test_ik_zero_direction_is_refused_before_any_model_is_built(capsys, monkeypatch):
    from tdscr_ctrl.model import catheter

    def no_build(*args, **kwargs):
        raise AssertionError("a model was built for a target that is refused")

    monkeypatch.setattr(catheter.CatheterModel, "__init__", no_build)
    monkeypatch.setattr(catheter, "_MODELS", {})  # no model built by an earlier test either
    assert main(["ik", "--model", MODEL, "--position", "10", "0", "50", "--direction", "0", "0", "0"]) == 2
    err = capsys.readouterr().err
    assert "--direction 0 0 0" in err and "non-zero" in err and len(err.strip().splitlines()) == 1


def test_workspace_command_writes_png_and_csv(tmp_path, capsys):
    d = tmp_path / "ws"
    assert main(["workspace", "--model", MODEL, "--out-dir", str(d), "--heading-step", "3", "--samples", "21", "--no-compile",
                 "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "paper" in out and "dexterity > 0.5" in out and "[-60, 60]" in out
    png = d / "workspace_paper_prototype_improved.png"
    assert png.exists() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = _read(d / "workspace_paper_prototype_improved.csv")
    assert {"offset_mm", "range_deg", "dexterity"} <= set(rows[0])
    dex = np.array([float(r["dexterity"]) for r in rows])
    assert np.all((dex >= 0) & (dex <= 1)) and dex.max() > 0.5
