"""The recording is the record: a short ``tdscr follow`` run recorded, then ``tdscr inspect``
reads the same task report, figures and verdict back from the .rrd alone; ``--strict`` exits 1
on a missed target (a task file with an impossible one)."""

from __future__ import annotations

import io
import json
import math
from contextlib import redirect_stdout

import pytest

from tdscr_ctrl.cli import main
from tdscr_ctrl.errors import InputError
from tdscr_ctrl.tasks.targets import parse_targets
from tdscr_ctrl.verdict import Score, TaskReport, check

#: a 6 mm straight insertion near the straight catheter's tip (the approach is short)
LINE_TASK = """
kind = "path"
name = "short_line"
corridor_width_mm = 3.0
speed_mm_s = 8.0
[start]
x_mm = 0.0
z_mm = 76.0
[[segment]]
type = "line"
length_mm = 6.0
heading_deg = 0.0
"""
IMPOSSIBLE = '\n[targets]\ncentre_max_mm = "< 0.000001"   # no real tip is this close\n'


def _run(argv) -> tuple[int, str]:
    out = io.StringIO()
    with redirect_stdout(out):
        rc = main(argv)
    return rc, out.getvalue()


@pytest.fixture(scope="module")
def followed(tmp_path_factory):
    """One short closed-loop run of a task whose centre-line target cannot be met: (exit code, follow's JSON, dir)."""
    d = tmp_path_factory.mktemp("verdict")
    task = d / "line.toml"
    task.write_text(LINE_TASK + IMPOSSIBLE)
    rc, out = _run(["follow", str(task), "--rate-hz", "100", "--logs", str(d / "logs"), "--json", "--strict",
                    "--quiet"])
    return rc, json.loads(out), d


def test_follow_strict_exits_1_and_names_the_missed_target(followed):
    rc, rep, _ = followed
    assert rc == 1
    assert rep["verdict"]["ok"] is False and rep["verdict"]["total"] == 2 and rep["verdict"]["met"] == 1
    by_key = {t["key"]: t for t in rep["targets"]}
    assert by_key["centre_max_mm"]["met"] is False and by_key["inside_pct"]["met"] is True  # the task's default
    centre = next(s for s in rep["scores"] if s["key"] == "centre_max_mm")
    assert centre["phase"] == "follow" and 0 < centre["value"] < 1.5  # inside the corridor, not on the line
    line = rep["verdict"]["line"]
    assert line.startswith("NOT MET: max distance to the centre line") and ">= 1e-06 mm" in line
    assert {"approach", "follow"} <= {p["name"] for p in rep["phases"]}


def test_inspect_json_gives_follows_report_from_the_recording_alone(followed):
    _, rep, _ = followed
    rc, out = _run(["inspect", rep["recording"], "--json"])
    assert rc == 0  # not --strict
    got = json.loads(out)
    want = {k: v for k, v in rep.items() if k != "recording"}
    assert got["report"] == want  # scores per phase, targets, verdict, lines: as follow printed them
    assert got["verdict"] == rep["verdict"]["line"]
    # the per-step streams over the follow phase agree with the report's follow-phase figures ...
    fol = next(p for p in got["phases"] if p["name"] == "follow")
    score = {s["key"]: s["value"] for s in rep["scores"]}
    assert math.isclose(fol["tip_error_mm"]["max"], score["centre_max_mm"], rel_tol=1e-12)
    assert math.isclose(fol["tip_error_mm"]["mae"], score["centre_mae_mm"], rel_tol=1e-9)
    assert math.isclose(fol["inside_corridor_pct"], score["inside_pct"], rel_tol=1e-12)
    assert fol["steps"] == score["samples"]
    # ... and the whole run (approach and settle included) is a different figure, said to be all steps
    assert sum(p["steps"] for p in got["phases"]) == got["steps"]
    assert got["tip_error_mm"]["max"] > fol["tip_error_mm"]["max"]


def test_inspect_text_prints_follows_lines_and_ends_with_the_verdict(followed):
    _, rep, _ = followed
    rc, out = _run(["inspect", rep["recording"], "--strict"])
    assert rc == 1
    lines = out.splitlines()
    assert lines[-1] == rep["verdict"]["line"]
    i = lines.index(rep["lines"][0])
    assert lines[i:i + len(rep["lines"])] == rep["lines"]
    assert any(ln.startswith("tracking over ALL") and "approach" in ln and "follow" in ln for ln in lines)


def test_a_recording_without_a_report_says_so_and_strict_does_not_fail(tmp_path, paper_desc):
    from test_recording import make_records

    from tdscr_ctrl.recording.sink import RunRecorder

    with RunRecorder("old", tmp_path) as rec:
        rec.log_static(paper_desc)
        for r in make_records(20):
            rec.log_step(r)
    rc, out = _run(["inspect", str(rec.path), "--strict"])
    assert rc == 0 and out.splitlines()[-1].startswith("targets: not recorded")


def test_verdict_line_and_round_trip():
    s = (Score("centre_max_mm", "max distance to the centre line", 0.596, "mm", "follow"),
         Score("inside_pct", "inside the corridor", 100.0, "%", "follow"))
    assert check(s, {"inside_pct": ">= 100", "centre_max_mm": "< 0.6"}).line() == "targets: 2 of 2 met"
    v = check(s, {"inside_pct": ">= 100", "centre_max_mm": "< 0.5"})
    assert v.line() == "NOT MET: max distance to the centre line 0.596 mm >= 0.500 mm (follow) (1 of 2 targets met)"
    assert not check((Score("x_mm", "x", float("nan"), "mm", "all"),), {"x_mm": "< 1"}).ok  # n/a is not met
    assert not check(s, {"missing_mm": "< 1"}).ok  # a target without its figure is not met
    rep = TaskReport({"kind": "path"}, (), s, v, ("deadline streak",), ("a line",))
    back = TaskReport.from_dict(json.loads(json.dumps(rep.to_dict())))
    assert back.to_dict() == rep.to_dict()
    assert back.format().splitlines() == ["a line", "alarms: 1", "  deadline streak", v.line()]


@pytest.mark.parametrize("bad", ["0.5", "< x", "== 1", 0.5])
def test_malformed_targets_are_refused(bad, tmp_path, capsys):
    with pytest.raises(InputError):
        parse_targets({"centre_max_mm": bad})
    task = tmp_path / "t.toml"
    task.write_text(LINE_TASK + f"\n[targets]\ncentre_max_mm = {json.dumps(bad)}\n")
    assert main(["follow", str(task), "--quiet", "--logs", str(tmp_path)]) == 2
    assert "[targets]" in capsys.readouterr().err


@pytest.mark.slow
def test_poses_writes_per_pose_errors_and_strict_fails_an_impossible_target(tmp_path):
    """Closed loop on two poses with a position target no tip meets: exit 1; inspect reads the same report."""
    task = tmp_path / "two.toml"
    task.write_text('kind = "pose_set"\nname = "two_poses"\n[grid]\nx_mm = [10.0]\nphi_deg = [0.0, 45.0]\n'
                    '[targets]\npos_mae_mm = "< 0.000001"\n')
    rc, out = _run(["poses", str(task), "--only", "closed", "--settle", "0.8", "--average", "0.3", "--rate-hz", "100",
                    "--logs", str(tmp_path / "logs"), "--json", "--strict", "--quiet"])
    assert rc == 1
    runs = json.loads(out)
    rep = runs["closed loop (MPC + filter), improved"]
    keys = {s["key"] for s in rep["scores"]}
    assert {"pose1_pos_err_mm", "pose2_ori_err_deg", "pos_mae_mm", "ori_mae_deg"} <= keys
    by_key = {t["key"]: t["met"] for t in rep["targets"]}
    assert by_key == {"pos_mae_mm": False, "ori_mae_deg": by_key["ori_mae_deg"]}  # the default orientation target
    rc, got = _run(["inspect", rep["recording"], "--json", "--strict"])
    assert rc == 1 and json.loads(got)["report"] == {k: v for k, v in rep.items() if k != "recording"}


@pytest.mark.slow
def test_follow_plot_of_a_rings_run_is_drawn_from_its_recording(tmp_path):
    from pathlib import Path

    rings = Path(__file__).resolve().parents[1] / "planners" / "rings.toml"
    png = tmp_path / "rings.png"
    rc, out = _run(["follow", str(rings), "--duration", "0.3", "--rate-hz", "100", "--plot", str(png),
                    "--logs", str(tmp_path / "logs"), "--quiet"])
    assert rc == 0  # a missed target without --strict
    assert f"plot: {png} (tip pose, errors and solver time over the run)" in out and png.stat().st_size > 10_000
    assert out.splitlines()[-1].startswith("NOT MET: rings passed 0 < 4")


@pytest.mark.slow
def test_plan_of_rings_prints_no_nan_and_says_why_a_figure_is_missing(tmp_path):
    from pathlib import Path

    rings = Path(__file__).resolve().parents[1] / "planners" / "rings.toml"
    rc, out = _run(["plan", str(rings), "--out", str(tmp_path / "rings.csv"), "--quiet"])
    assert rc == 0 and "nan" not in out.lower()
    assert "centre line n/a (the task has no path)" in out and "RMS n/a (waypoint plans" in out
    assert (tmp_path / "rings.png").stat().st_size > 10_000
