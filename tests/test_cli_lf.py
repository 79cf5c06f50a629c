"""Every CSV the commands write ends its lines with a plain LF (no CRLF): fk, simulate, predict, inspect, ik."""

from __future__ import annotations

from pathlib import Path

from tdscr_ctrl.cli import main

ROOT = Path(__file__).resolve().parents[1]
MODEL = str(ROOT / "models" / "paper_prototype.toml")
PLANT = str(ROOT / "models" / "plants" / "default.toml")


def _lf_only(path: Path) -> None:
    raw = path.read_bytes()
    assert raw.count(b"\n") >= 2, f"{path}: fewer than two lines"
    assert b"\r" not in raw, f"{path}: has CR characters (CRLF line endings)"
    assert raw.endswith(b"\n")


def test_csv_outputs_have_lf_line_endings(tmp_path):
    q = tmp_path / "q.csv"
    q.write_text("q1_mm,q2_mm,dir1,dir2\n0.5,0.2,1,1\n-0.3,0.1,-1,1\n")
    assert main(["fk", "--model", MODEL, "--in", str(q), "--out", str(tmp_path / "fk.csv")]) == 0
    data = tmp_path / "data.csv"
    assert main(["simulate", "--plant", PLANT, "--excite", "3", "--out", str(data), "--rate-hz", "100",
                 "--seed", "3", "--quiet", "--logs", str(tmp_path / "logs")]) == 0
    assert main(["predict", str(data), "--model", MODEL, "--out", str(tmp_path / "pred.csv")]) == 0
    rrd = next((tmp_path / "logs").glob("*.rrd"))
    assert main(["inspect", str(rrd), "--out", str(tmp_path / "measured.csv")]) == 0
    assert main(["ik", "--model", MODEL, "--x", "20", "--phi", "45", "--out", str(tmp_path / "ik.csv")]) == 0
    for name in ("fk.csv", "data.csv", "pred.csv", "measured.csv", "ik.csv"):
        _lf_only(tmp_path / name)
