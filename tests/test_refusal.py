"""Bad measured data is refused (one line: file, line, column, problem; exit 2), and
``calibrate``/``predict`` write nothing unless the whole run succeeds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tdscr_ctrl import cli
from tdscr_ctrl.calibration.source import read_data
from tdscr_ctrl.data import DataBounds, read_measured, write_measured
from tdscr_ctrl.description import load_description
from tdscr_ctrl.errors import DataError, InputError
from tdscr_ctrl.outputs import staged_dir, staged_file

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "paper_prototype.toml"
HEADER = "t_s,q1_mm,q2_mm,x_mm,y_mm,phi_deg,T1_N,T2_N\n"
GOOD = ["0.0,0.0,0.0,0.0,72.6,0.0,0.0,0.0", "0.5,1.0,0.5,20.1,65.2,40.5,0.2,0.1", "1.0,2.0,-0.5,30.3,50.0,60.0,0.4,0.1"]


@pytest.fixture(scope="module")
def desc():
    return load_description(MODEL)


def _csv(tmp_path, rows, header=HEADER, name="d.csv"):
    p = tmp_path / name
    p.write_text(header + "".join(r + "\n" for r in rows))
    return p


# ---- the reader: each refusal names file, line, column and problem ---------------------------
@pytest.mark.parametrize("header, rows, where, problem", [
    (HEADER, GOOD + ["1.5,2.5,0.1,31.0"], "line 5", "truncated: 4 of 8 fields.*T1_N, T2_N"),
    (HEADER, GOOD[:1] + ["0.5,1.0,0.5,20.1,65.2"] + GOOD[2:], "line 3", "truncated"),
    (HEADER, GOOD + ["1.5,2.5,0.1,31.0,50,60,0.1,0.1,7"], "line 5", "9 fields, the header has 8"),
    ("t_s,q1_mm,q2_mm,x_mm,y_mm,x_mm,phi_deg\n", ["0,0,0,0,72,0,0"], "line 1", "column 'x_mm' appears twice"),
    ("t_s,q1_mm,x_mm,y_mm,phi_deg\n", ["0,0,0,72,0"], "", "missing column.*q2_mm"),
    (HEADER, GOOD + ["1.5,inf,0.1,31.0,50,60,0.1,0.1"], "line 5, column q1_mm", "not a finite value"),
    (HEADER, GOOD + ["1.5,2.5,0.1,31.0,50,60,-inf,0.1"], "line 5, column T1_N", "not a finite value"),
    (HEADER, GOOD + ["1.5,2.5,0.1,31.0,50,60,1e308,0.1"], "line 5, column T1_N", "physical tension bound"),
    (HEADER, GOOD + ["1.5,2.5,0.1,1e308,50,60,0.1,0.1"], "line 5, column x_mm", "beyond the reach"),
    (HEADER, GOOD + ["1.5,1e308,0.1,31,50,60,0.1,0.1"], "line 5, column q1_mm", "outside the stroke"),
    (HEADER, GOOD + ["1.5,0.1,0.1,31,50,1e308,0.1,0.1"], "line 5, column phi_deg", "beyond"),
    (HEADER, GOOD + ["1e308,0.1,0.1,31,50,60,0.1,0.1"], "line 5, column t_s", "beyond"),
    (HEADER, GOOD + ["1.5,0.1,zero,31,50,60,0.1,0.1"], "line 5, column q2_mm", "not a number: 'zero'"),
    (HEADER, GOOD + ["1.5,0.1,0.1,31,50,60,,0.1"], "line 5, column T1_N", "empty while other rows have tension"),
])
def test_bad_rows_and_columns_are_refused_with_file_line_column(tmp_path, desc, header, rows, where, problem):
    p = _csv(tmp_path, rows, header)
    with pytest.raises(DataError, match=problem) as exc:
        read_data(p, desc)
    msg = str(exc.value)
    assert msg.startswith(str(p)) and where in msg and "\n" not in msg


def test_beyond_the_stroke_of_the_description_but_within_unit_sanity(tmp_path, desc):
    lo, hi = desc.limits.q_mm
    p = _csv(tmp_path, GOOD + [f"1.5,{hi + 1.0},0.1,31,50,60,0.1,0.1"])
    assert len(read_measured(p)) == 4  # without a description: only unit sanity
    with pytest.raises(DataError, match=rf"line 5, column q1_mm: {hi + 1.0:g} is outside the stroke .*{desc.name}"):
        read_data(p, desc)
    at_stroke = _csv(tmp_path, GOOD + [f"1.5,{hi},{lo},31,50,60,0.1,0.1"], name="ok.csv")
    assert len(read_data(at_stroke, desc)) == 4  # at the stroke itself: fine


def test_a_tension_beyond_the_physical_bound_of_its_tendon(tmp_path, desc):
    bound = DataBounds.of(desc).tension_N
    assert bound[0] == pytest.approx(10 * desc.limits.tension_N[0])
    ok = _csv(tmp_path, GOOD + [f"1.5,0.1,0.1,31,50,60,{0.9 * bound[0]},0.1"], name="ok.csv")
    assert len(read_data(ok, desc)) == 4
    bad = _csv(tmp_path, GOOD + [f"1.5,0.1,0.1,31,50,60,0.1,{1.1 * bound[1]}"])
    with pytest.raises(DataError, match="line 5, column T2_N"):
        read_data(bad, desc)


@pytest.mark.parametrize("content, problem", [
    (b"t_s,q1_mm\x00\x01\x02\xff", "line 1: a NUL byte: a binary file"),
    (HEADER.encode() + b"0,0,0,0,72.6,0,0,0\n0.5,1,0,20,65,40,0.2,0.1 \xe9t\xe9\n", "line 3: not UTF-8"),
    (b"\x89PNG\r\n\x1a\n" + bytes(range(256)), "binary file|not UTF-8"),
])
def test_binary_and_non_utf8_files_are_refused(tmp_path, desc, content, problem):
    p = tmp_path / "d.csv"
    p.write_bytes(content)
    with pytest.raises(DataError, match=problem) as exc:
        read_data(p, desc)
    assert "\n" not in str(exc.value)


def test_a_utf8_bom_and_blank_lines_are_fine(tmp_path, desc):
    p = tmp_path / "d.csv"
    p.write_bytes(b"\xef\xbb\xbf" + (HEADER + "\n".join(GOOD) + "\n\n").encode())
    d = read_data(p, desc)
    assert len(d) == 3 and d.T_N is not None and d.lines.tolist() == [2, 3, 4]


def test_a_dropout_stays_a_missing_value_not_an_error(tmp_path, desc):
    p = _csv(tmp_path, GOOD + ["1.5,0.1,0.1,,,,0.1,0.1"])
    d = read_data(p, desc)
    assert len(d) == 4 and np.isnan(d.x_mm[3])


def test_a_bad_recording_is_a_data_error(tmp_path, desc):
    p = tmp_path / "run.rrd"
    p.write_bytes(b"not a recording at all" * 10)
    with pytest.raises(DataError, match="run.rrd") as exc:
        read_data(p, desc)
    assert "\n" not in str(exc.value)


# ---- staged output ------------------------------------------------------------------------
def test_staged_dir_writes_all_or_nothing(tmp_path):
    target = tmp_path / "a" / "b" / "out"
    with pytest.raises(RuntimeError):
        with staged_dir(target) as tmp:
            (tmp / "model.toml").write_text("x")
            raise RuntimeError("mid-run")
    assert not (tmp_path / "a").exists()  # even the parents it made are gone
    with staged_dir(target) as tmp:
        (tmp / "model.toml").write_text("new")
        (tmp / "report.json").write_text("{}")
    assert sorted(f.name for f in target.iterdir()) == ["model.toml", "report.json"]
    # into an existing folder: the old files stay until a run succeeds, and no temporary is left
    (target / "keep.txt").write_text("mine")
    with pytest.raises(RuntimeError):
        with staged_dir(target) as tmp:
            (tmp / "model.toml").write_text("half")
            raise RuntimeError
    assert (target / "model.toml").read_text() == "new" and (target / "keep.txt").exists()
    assert [p.name for p in target.parent.iterdir()] == ["out"]


def test_staged_file_replaces_only_on_success(tmp_path):
    target = tmp_path / "pred.csv"
    with pytest.raises(RuntimeError):
        with staged_file(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError
    assert list(tmp_path.iterdir()) == []
    with staged_file(target) as tmp:
        tmp.write_text("all")
    assert target.read_text() == "all" and list(tmp_path.iterdir()) == [target]
    with pytest.raises(InputError, match="does not exist"):
        with staged_file(tmp_path / "nowhere" / "p.csv"):
            pass


# ---- the commands ---------------------------------------------------------------------------
def _simulated(tmp_path, n=70) -> Path:
    from tdscr_ctrl.plant import load_plant, simulate_excitation

    data = simulate_excitation(load_plant(ROOT / "models" / "plants" / "compliance.toml", control_rate_hz=100.0), n)
    return write_measured(tmp_path / "data.csv", data)


def _with_row(src: Path, dst: Path, row: str) -> Path:
    lines = src.read_text().splitlines()
    dst.write_text("\n".join(lines[:40] + [row] + lines[40:]) + "\n")
    return dst


@pytest.fixture(scope="module")
def sim_csv(tmp_path_factory):
    return _simulated(tmp_path_factory.mktemp("sim"))


def test_calibrate_refuses_a_tension_of_1e308_and_writes_nothing(tmp_path, sim_csv, capsys):
    head = sim_csv.read_text().splitlines()[0].split(",")
    row = sim_csv.read_text().splitlines()[40].split(",")
    row[head.index("T1_N")] = "1e308"
    bad = _with_row(sim_csv, tmp_path / "bad.csv", ",".join(row))
    out = tmp_path / "cal"
    rc = cli.main(["calibrate", str(bad), "--model", str(MODEL), "--out-dir", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists()
    assert "line 41, column T1_N" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    rc = cli.main(["predict", str(bad), "--model", str(MODEL), "--out", str(tmp_path / "p.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and not (tmp_path / "p.csv").exists() and "line 41, column T1_N" in err


@pytest.mark.parametrize("row, problem", [("0.1,0.2", "truncated"), ("", None)])
def test_predict_refuses_a_truncated_row(tmp_path, sim_csv, capsys, row, problem):
    bad = _with_row(sim_csv, tmp_path / "bad.csv", row)
    rc = cli.main(["predict", str(bad), "--model", str(MODEL), "--out", str(tmp_path / "p.csv")])
    err = capsys.readouterr().err
    if problem is None:  # a blank line is no row: fine
        assert rc == 0 and (tmp_path / "p.csv").exists()
    else:
        assert rc == 2 and problem in err and "line 41" in err and not (tmp_path / "p.csv").exists()


@pytest.mark.slow
def test_calibrate_failing_while_writing_leaves_nothing(tmp_path, sim_csv, capsys, monkeypatch):
    """A failure after the calibration, half-way through writing the report: no DIR, no temporary."""
    import tdscr_ctrl.calibration as calib
    from tdscr_ctrl.errors import TdscrError

    real = calib.write_report

    def failing_report(res, out_dir, *a, **k):
        (Path(out_dir) / "report.json").write_text("{half")
        raise TdscrError("the figure could not be drawn")

    monkeypatch.setattr(calib, "write_report", failing_report)
    out = tmp_path / "cal"
    rc = cli.main(["calibrate", str(sim_csv), "--model", str(MODEL), "--out-dir", str(out), "--quiet"])
    assert rc == 2 and "figure" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # no cal/, no .cal.*.partial
    monkeypatch.setattr(calib, "write_report", real)
    rc = cli.main(["calibrate", str(sim_csv), "--model", str(MODEL), "--out-dir", str(out), "--quiet"])
    assert rc == 0 and {"model.toml", "report.json", "report.md"} <= {p.name for p in out.iterdir()}
    assert [p.name for p in tmp_path.iterdir()] == ["cal"]
    import json

    assert json.loads((out / "report.json").read_text())["model"]["output"] == str(out / "model.toml")


@pytest.mark.parametrize("verb", ["calibrate", "predict"])
def test_a_non_utf8_description_is_refused_in_one_line(tmp_path, sim_csv, capsys, verb):
    bad = tmp_path / "model.toml"
    bad.write_bytes(MODEL.read_bytes().replace(b"# The two-segment", b"# The tw\xf6-segment", 1))
    out = ["--out-dir", str(tmp_path / "cal")] if verb == "calibrate" else ["--out", str(tmp_path / "p.csv")]
    rc = cli.main([verb, str(sim_csv), "--model", str(bad), *out, *(["--quiet"] if verb == "calibrate" else [])])
    err = capsys.readouterr().err
    assert rc == 2 and "line 1: not UTF-8" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.toml"]
