"""Recorded runs: round trip, crash safety, inspect, CSV export, viewer, analytics off.

The crash tests run a child Python that logs a known record stream (``make_records``,
imported from this file) and is killed (SIGKILL) or interrupted (SIGINT) before it
closes the recorder; the parent reads the file back and compares with the same stream.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from tdscr_ctrl.conventions import wrap_deg
from tdscr_ctrl.data import read_measured
from tdscr_ctrl.errors import DataError
from tdscr_ctrl.signals import CameraSample, EncoderState, Estimate, Setpoint, SolverStats, StepRecord

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
PY = sys.executable


# --- a known record stream -----------------------------------------------------------
def make_records(n: int, seed: int = 0, start: int = 0) -> list[StepRecord]:
    """Deterministic StepRecords with every optional field sometimes absent, 0-2 camera
    samples per step, dropouts, rejections, clips, refusals, holds, a NaN reading, -0.0."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(start, start + n):
        t = 0.01 * k
        q = (float(np.sin(t) * 2.0), float(rng.normal()))
        if k == 5:
            q = (math.nan, q[1])  # a NaN encoder reading is data: it is recorded as it came
        enc = EncoderState(t + 1e-4 * rng.random(), q, float(rng.normal() * 30), float(rng.random()))
        cams = []
        for j in range(k % 3):  # 0, 1 or 2 samples arriving in this step
            valid = (k + j) % 7 != 0
            pose = tuple(rng.normal(size=3)) if valid else (math.nan,) * 3
            cams.append(CameraSample(t - 0.05 + 0.001 * j, t, *pose, valid=valid))
        est = None
        if k % 11 != 3:
            est = Estimate(t, rng.normal(size=3), rng.random(3), rng.normal(size=3), rng.normal(size=3),
                           sum(c.valid for c in cams), k % 2, sum(not c.valid for c in cams), k % 13 != 0)
        out.append(StepRecord(
            step=k, t_s=t, encoder=enc, sent=Setpoint((q[0] if k != 5 else 0.0, -0.0), 1.5, 0.25),
            requested=Setpoint((q[0], q[1] + 1.0), 0.0, 0.0) if k % 2 else None,
            safety_clipped=("q1_rate", "T2_tension") if k % 5 == 0 else (),
            safety_refused="non-finite setpoint" if k == 5 else "",
            camera=tuple(cams), estimate=est,
            reference=rng.normal(size=3) if k % 4 else None, truth=rng.normal(size=3),
            shape_mm=np.column_stack([rng.normal(size=81), np.linspace(0, 72.6, 81)]) if k % 6 else None,
            tension_N=rng.random(2) if k % 3 else None,
            tip_error_mm=float(rng.random()) if k % 4 else None,
            heading_error_deg=float(rng.normal()) if k % 4 else None,
            inside_corridor=bool(k % 3) if k % 4 else None,
            solver=SolverStats("solved" if k % 10 else "hold:qp_failed", int(k % 7), 1e-3 * rng.random(),
                               5e-4 * rng.random()) if k % 9 else None,
            camera_rejected_t_taken_s=(cams[0].t_taken_s,) if cams and k % 5 == 1 else (),
        ))
    return out


def _same(a, b, where: str, shape_tol: float = 0.0) -> None:
    """Field-by-field equality; floats bit for bit (NaN == NaN), shapes to ``shape_tol``."""
    if a is None or b is None:
        assert a is None and b is None, f"{where}: {a!r} vs {b!r}"
    elif dataclasses.is_dataclass(a):
        assert type(a) is type(b), where
        for f in dataclasses.fields(a):
            _same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}", shape_tol)
    elif isinstance(a, (tuple, list)) and not (a and isinstance(a[0], (float, int)) and not isinstance(a[0], bool)):
        assert len(a) == len(b), f"{where}: length {len(a)} vs {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{where}[{i}]", shape_tol)
    elif isinstance(a, (str, bool, np.bool_)):
        assert a == b and type(bool(a)) is type(bool(b)), f"{where}: {a!r} vs {b!r}"
    else:
        x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        assert x.shape == y.shape, f"{where}: shape {x.shape} vs {y.shape}"
        if shape_tol:
            assert np.allclose(x, y, atol=shape_tol, rtol=0), f"{where}: {np.max(np.abs(x - y))}"
        else:
            assert np.array_equal(x.view(np.uint64), y.view(np.uint64)), f"{where}: {a!r} vs {b!r}"


def assert_records_equal(logged: StepRecord, back: StepRecord, where: str) -> None:
    for f in dataclasses.fields(StepRecord):
        tol = 1e-4 if f.name == "shape_mm" else 0.0  # the 3-D strip is float32 (for looking)
        _same(getattr(logged, f.name), getattr(back, f.name), f"{where}.{f.name}", tol)


def _settings():
    return {"variant": "improved", "camera_sigma": [0.1, 0.1, 0.5], "gate_probability": 0.9999, "adapt_updates": 30}


# --- round trip -----------------------------------------------------------------------
def test_file_name_is_utc_time_and_sanitised_task(tmp_path):
    from tdscr_ctrl.recording.sink import RunRecorder, run_file_name

    import datetime as dt

    when = dt.datetime(2026, 12, 12, 5, 15, 0, tzinfo=dt.timezone.utc)
    assert run_file_name("paper path", when) == "20261212T051500Z_paper_path.rrd"
    assert run_file_name("../../etc/pass wd!", when) == "20261212T051500Z_etc_pass_wd.rrd"
    assert run_file_name("///", when) == "20261212T051500Z_run.rrd"
    with RunRecorder("a/b", tmp_path / "logs") as r1, RunRecorder("a/b", tmp_path / "logs") as r2:
        assert r1.path.parent == tmp_path / "logs" and r1.path != r2.path  # same second: no overwrite
    with pytest.raises(DataError, match="exists already"):
        RunRecorder("x", path=r1.path)


@pytest.mark.parametrize("api", ["batch", "columns", "log"])
def test_round_trip_field_by_field(tmp_path, paper_desc, api):
    from tdscr_ctrl.description import description_to_toml
    from tdscr_ctrl.recording.read import read_run
    from tdscr_ctrl.recording.sink import RunRecorder

    n = 130 if api != "log" else 40
    recs = make_records(n, seed=3)
    path_mm = np.column_stack([np.linspace(0, 10, 7), np.linspace(60, 70, 7), np.linspace(0, 30, 7)])
    p = np.arange(5.0) * 1.25
    with RunRecorder("round trip", tmp_path, api=api, flush_steps=17) as rec:
        rec.log_static(paper_desc, task={"kind": "path", "name": "demo", "points": path_mm[:, :2]},
                       filter_settings=_settings(), controller_settings={"horizon": 10, "variant": "pcc"},
                       plant={"name": "default", "noise": (0.1, 0.5)}, reference_path_mm=path_mm, corridor_mm=1.5,
                       model_p=p, model_p_names=("a", "b", "c", "d", "e"), extra={"note": "x"})
        for r in recs:
            rec.log_step(r)
    run = read_run(rec.path)
    assert len(run) == n and run.end["status"] == "completed" and run.end["steps"] == n
    assert run.notes == ()
    for i, r in enumerate(recs):
        assert_records_equal(r, run.step_record(i), f"step {r.step}")
    # static data
    assert run.description_toml == description_to_toml(paper_desc)
    assert run.description() == dataclasses.replace(paper_desc, source=run.description().source)
    assert run.filter_settings == _settings()
    assert run.controller_settings == {"horizon": 10, "variant": "pcc"}
    assert run.plant == {"name": "default", "noise": [0.1, 0.5]}
    assert run.task["points"] == path_mm[:, :2].tolist()
    assert run.extra == {"note": "x"}
    assert np.array_equal(run.reference_path_mm, path_mm) and run.corridor_mm == 1.5
    assert np.array_equal(run.model_p, p) and run.model_p_names == ("a", "b", "c", "d", "e")
    assert run.task_name == "round trip" and run.run_info["flush_steps"] == 17
    # camera samples one by one, in order, with the rejection flags
    cams = [(r.step, c) for r in recs for c in r.camera]
    assert run.camera_step.tolist() == [s for s, _ in cams]
    rejected = {t for r in recs for t in r.camera_rejected_t_taken_s}
    assert run.camera_rejected_flag.tolist() == [c.t_taken_s in rejected for _, c in cams]
    # the 3-D shape is the bending-plane shape turned by the encoder's rot and moved by its ins
    i = next(i for i, r in enumerate(recs) if r.shape_mm is not None and abs(r.encoder.rot_deg) > 10)
    s3, r = run.shape_3d_mm[i], recs[i]
    rot = np.radians(r.encoder.rot_deg)
    assert np.allclose(s3[:, 0], r.shape_mm[:, 0] * np.cos(rot), atol=1e-4)
    assert np.allclose(s3[:, 1], r.shape_mm[:, 0] * np.sin(rot), atol=1e-4)
    assert np.allclose(s3[:, 2], r.shape_mm[:, 1] + r.encoder.ins_mm, atol=1e-4)


def test_entity_paths_and_timelines_are_the_documented_ones(tmp_path, paper_desc):
    """docs/recording.md lists every entity path; the file has exactly those (+ rerun's own)."""
    from rerun.chunk import RrdReader

    from tdscr_ctrl.recording import schema as S
    from tdscr_ctrl.recording.sink import RunRecorder

    with RunRecorder("paths", tmp_path) as rec:
        rec.log_static(paper_desc, task={"k": 1}, filter_settings={"a": 1}, controller_settings={"b": 2},
                       plant={"c": 3}, reference_path_mm=np.zeros((3, 2)), corridor_mm=1.0, model_p=np.ones(2))
        for r in make_records(30):
            rec.log_step(r)
    found, timelines = set(), set()
    for ch in RrdReader(rec.path).stream():
        found.add(ch.entity_path)
        timelines.update(ch.timeline_names)
    doc = (ROOT / "docs" / "recording.md").read_text()
    ours = found - {"/__properties"}
    for ent in ours:
        assert f"`{ent}`" in doc, f"{ent} is not documented in docs/recording.md"
    assert f"`{S.REPORT}`" in doc  # written only by follow and poses, when the run has ended
    assert {S.ENCODER, S.CAMERA, S.CAMERA_REJECTED, S.SHAPE_3D, S.LOOP, S.DESCRIPTION} <= ours
    assert timelines == {S.TIMELINE_STEP, S.TIMELINE_SIM_TIME}


def test_bad_records_raise_and_lose_nothing(tmp_path):
    from tdscr_ctrl.recording.read import read_run
    from tdscr_ctrl.recording.sink import RunRecorder

    recs = make_records(20)
    with RunRecorder("bad", tmp_path, flush_steps=7) as rec:
        for r in recs[:10]:
            rec.log_step(r)
        with pytest.raises(DataError, match="steps must increase"):
            rec.log_step(recs[9])
        with pytest.raises(DataError, match="t_s"):
            rec.log_step(dataclasses.replace(recs[10], t_s=math.nan))
        with pytest.raises(DataError, match="reference needs 3"):
            rec.log_step(dataclasses.replace(recs[10], reference=np.zeros(2)))
        with pytest.raises(DataError, match="bias has"):
            rec.log_step(dataclasses.replace(recs[10], estimate=dataclasses.replace(recs[0].estimate, bias=np.zeros(5))))
        with pytest.raises(DataError, match="StepRecord"):
            rec.log_step({"step": 10})
        for r in recs[10:]:
            rec.log_step(r)
    run = read_run(rec.path)
    assert run.step.tolist() == list(range(20))
    for i, r in enumerate(recs):
        assert_records_equal(r, run.step_record(i), f"step {i}")
    with pytest.raises(DataError, match="closed"):
        rec.log_step(make_records(1, start=50)[0])


def test_log_static_twice_raises(tmp_path, paper_desc):
    from tdscr_ctrl.recording.sink import RunRecorder

    with RunRecorder("s", tmp_path) as rec:
        rec.log_static(paper_desc)
        with pytest.raises(DataError, match="twice"):
            rec.log_static(paper_desc)
    with RunRecorder("t", tmp_path) as rec2:
        with pytest.raises(DataError, match="JSON"):
            rec2.log_static(paper_desc, task={"x": object()})


def test_not_a_recording_is_a_clear_error(tmp_path):
    from tdscr_ctrl.recording.read import read_run

    with pytest.raises(DataError, match="no such recording"):
        read_run(tmp_path / "missing.rrd")
    f = tmp_path / "data.csv"
    f.write_text("t_s,q1_mm\n0,1\n")
    with pytest.raises(DataError, match="not a rerun recording"):
        read_run(f)


# --- crash safety ----------------------------------------------------------------------
_CHILD = textwrap.dedent("""
    import os, signal, sys, time
    # Ctrl-C as in a terminal, whatever the test process left to its children (a worker that ran
    # other tests was seen to pass SIGINT on ignored or blocked: the child then never got it)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {{signal.SIGINT}})
    sys.path.insert(0, {tests!r})
    from test_recording import make_records
    from tdscr_ctrl.recording.sink import RunRecorder
    mode, n, k, logs = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    recs = make_records(n if mode != "loop" else 5000)
    rec = RunRecorder("crash", logs, flush_steps=k, flush_interval_s=1e9 if mode != "loop" else 0.25)
    print(rec.path, flush=True)
    def body():
        for i, r in enumerate(recs):
            rec.log_step(r)
            if mode == "loop":
                print(i + 1, flush=True)
                time.sleep(0.001)
    if mode == "kill":
        body()
        os.kill(os.getpid(), signal.SIGKILL)
    elif mode == "int_with":
        with rec:
            body()
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)
    elif mode == "int_plain":
        body()
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(5)
    elif mode == "loop":
        body()
""")


def _child(mode: str, n: int, k: int, logs: Path, **kw):
    env = {**os.environ, "RERUN_ANALYTICS": "false", "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([PY, "-c", _CHILD.format(tests=str(TESTS)), mode, str(n), str(k), str(logs)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, **kw)


def test_sigkill_before_close_leaves_every_written_batch(tmp_path):
    """SIGKILL right after logging: at most flush_steps - 1 steps (the unwritten batch) are lost."""
    from tdscr_ctrl.recording.read import read_run

    n, k = 137, 25
    p = _child("kill", n, k, tmp_path)
    out, err = p.communicate(timeout=60)
    assert p.returncode == -signal.SIGKILL, err
    run = read_run(out.splitlines()[0])
    assert run.end is None and "killed" in run.status
    assert len(run) == (n // k) * k  # exactly the written batches: 125 of 137
    assert n - len(run) <= k - 1
    recs = make_records(n)
    for i in range(len(run)):
        assert_records_equal(recs[i], run.step_record(i), f"step {i}")


@pytest.mark.parametrize("mode", ["int_with", "int_plain"])
def test_ctrl_c_before_close_keeps_every_step(tmp_path, mode):
    """Ctrl-C (SIGINT) inside a `with` block, or with no close() at all: nothing is lost."""
    from tdscr_ctrl.recording.read import read_run

    n, k = 61, 25
    p = _child(mode, n, k, tmp_path)
    out, err = p.communicate(timeout=60)
    assert p.returncode != 0 and "KeyboardInterrupt" in err
    run = read_run(out.splitlines()[0])
    assert len(run) == n and run.notes == ()
    assert run.status == "interrupted: KeyboardInterrupt"
    recs = make_records(n)
    for i in range(n):
        assert_records_equal(recs[i], run.step_record(i), f"step {i}")


def test_sigkill_at_a_random_moment_of_a_live_loop(tmp_path):
    """Killed while logging (a half-written last message is possible): the file reads, as a prefix."""
    from tdscr_ctrl.recording.read import read_run

    k = 25
    p = _child("loop", 0, k, tmp_path)
    path = p.stdout.readline().strip()
    last = 0
    while last < 300:
        last = int(p.stdout.readline())
    p.send_signal(signal.SIGKILL)
    p.communicate(timeout=30)
    run = read_run(path)
    assert run.step.tolist() == list(range(len(run)))
    assert len(run) >= last - k  # the unwritten batch at most (the child ran on a bit after `last`)
    recs = make_records(len(run))
    for i in range(len(run)):
        assert_records_equal(recs[i], run.step_record(i), f"step {i}")


def test_a_truncated_file_reads_as_its_complete_prefix(tmp_path):
    """Cut the file anywhere: read_run never fails past the header and reads steps 0..m-1."""
    from tdscr_ctrl.recording.read import read_run
    from tdscr_ctrl.recording.sink import RunRecorder

    recs = make_records(120)
    with RunRecorder("cut", tmp_path, flush_steps=10) as rec:
        for r in recs:
            rec.log_step(r)
    data = rec.path.read_bytes()
    counts = []
    for frac in np.linspace(0.15, 0.995, 9):
        cut = tmp_path / f"cut_{frac:.3f}.rrd"
        cut.write_bytes(data[: int(len(data) * frac)])
        run = read_run(cut)
        assert run.step.tolist() == list(range(len(run)))
        for i in (0, len(run) - 1):
            if len(run):
                assert_records_equal(recs[i], run.step_record(i), f"cut {frac}: step {i}")
        counts.append(len(run))
    assert counts == sorted(counts) and counts[-1] >= 100  # longer prefix, more steps


# --- inspect and export ----------------------------------------------------------------
def test_inspect_summary_numbers_come_from_the_logged_values(tmp_path):
    from tdscr_ctrl.recording.inspect import summarize
    from tdscr_ctrl.recording.read import read_run
    from tdscr_ctrl.recording.sink import RunRecorder

    recs = make_records(150, seed=5)
    with RunRecorder("summary", tmp_path) as rec:
        rec.log_static(__import__("tdscr_ctrl.description", fromlist=["x"]).load_description(ROOT / "models" / "paper_prototype.toml"),
                       corridor_mm=2.0, reference_path_mm=np.zeros((2, 2)))
        for r in recs:
            rec.log_step(r)
    s = summarize(read_run(rec.path))
    tip = np.array([r.tip_error_mm for r in recs if r.tip_error_mm is not None])
    head = np.abs([r.heading_error_deg for r in recs if r.heading_error_deg is not None])
    assert s.tip_error_mm.mae == pytest.approx(np.mean(np.abs(tip)), rel=1e-12)
    assert s.tip_error_mm.max == np.max(tip) and s.tip_error_mm.p95 == pytest.approx(np.percentile(tip, 95), rel=1e-12)
    assert s.heading_error_deg.mae == pytest.approx(np.mean(head), rel=1e-12)
    assert s.heading_error_deg.p95 == pytest.approx(np.percentile(head, 95), rel=1e-12)
    inside = [r.inside_corridor for r in recs if r.inside_corridor is not None]
    assert s.inside_corridor_pct == pytest.approx(100.0 * np.mean(inside), rel=1e-12) and s.corridor_mm == 2.0
    sol = [r.solver for r in recs if r.solver is not None]
    assert s.solver_steps == len(sol)
    assert s.solver_step_ms[0] == pytest.approx(np.median([x.step_time_s * 1e3 for x in sol]), rel=1e-12)
    assert s.solver_qp_ms[1] == pytest.approx(np.percentile([x.qp_time_s * 1e3 for x in sol], 95), rel=1e-12)
    assert s.holds == sum(x.status.startswith("hold") for x in sol)
    assert s.solver_status == {st: sum(x.status == st for x in sol) for st in {x.status for x in sol}}
    cams = [c for r in recs for c in r.camera]
    assert (s.camera_samples, s.camera_dropouts) == (len(cams), sum(not c.valid for c in cams))
    ests = [r.estimate for r in recs if r.estimate is not None]
    assert s.camera_rejected == sum(e.camera_rejected for e in ests) and s.camera_used == sum(e.camera_used for e in ests)
    assert s.estimate_not_ok == sum(not e.ok for e in ests)
    d = np.array([r.estimate.pose - r.truth for r in recs if r.estimate is not None])
    assert s.estimate_error_mm.mae == pytest.approx(np.mean(np.hypot(d[:, 0], d[:, 1])), rel=1e-12)
    assert s.estimate_heading_error_deg.max == pytest.approx(np.max(np.abs(wrap_deg(d[:, 2]))), rel=1e-12)
    assert s.safety_clipped_steps == sum(bool(r.safety_clipped) for r in recs)
    assert s.safety_clipped["q1_rate"] == sum("q1_rate" in r.safety_clipped for r in recs)
    assert s.safety_refused == {"non-finite setpoint": 1}
    assert s.steps == 150 and s.duration_s == pytest.approx(recs[-1].t_s - recs[0].t_s)
    text = s.format()
    assert f"MAE {s.tip_error_mm.mae:.3f} mm" in text and "holds: " in text


def test_csv_export_is_measured_data(tmp_path):
    """The run as CONVENTIONS measured data: data.read_measured reads it, values as logged."""
    from tdscr_ctrl.recording.inspect import export_csv
    from tdscr_ctrl.recording.read import measured_data, read_run
    from tdscr_ctrl.recording.sink import RunRecorder

    recs = [r for r in make_records(200, seed=7) if r.step != 5]  # (step 5 has the NaN encoder reading)
    with RunRecorder("csv", tmp_path) as rec:
        for r in recs:
            rec.log_step(r)
    run = read_run(rec.path)
    md = measured_data(run)
    out = export_csv(run, tmp_path / "out.csv")
    back = read_measured(out)
    cams = sorted((c for r in recs for c in r.camera), key=lambda c: c.t_taken_s)
    encs = [r.encoder for r in recs]
    expect = []
    for c in cams:
        before = [e for e in encs if e.t_s <= c.t_taken_s]
        if before and c.valid:
            expect.append((c.t_taken_s, before[-1].q_mm, c.x_mm, c.y_mm, c.phi_deg, before[-1].rot_deg))
    assert len(back) == len(expect) and back.skipped_rows == sum(1 for c in cams if not c.valid and any(
        e.t_s <= c.t_taken_s for e in encs))
    got = np.column_stack([back.t_s, back.q_mm, back.x_mm, back.y_mm, back.phi_deg, back.rot_deg])
    want = np.array([(t, q[0], q[1], x, y, p, r) for t, q, x, y, p, r in expect])
    assert np.allclose(got, want, rtol=1e-10, atol=1e-10)
    assert len(md) == len(back) + back.skipped_rows
    with pytest.raises(DataError, match="no camera samples"):
        with RunRecorder("nocam", tmp_path) as r2:
            r2.log_step(dataclasses.replace(recs[0], camera=()))
        measured_data(r2.path)


# --- CLI, viewer, analytics ------------------------------------------------------------
def _small_run(tmp_path, paper_desc) -> Path:
    from tdscr_ctrl.recording.sink import RunRecorder

    with RunRecorder("cli", tmp_path) as rec:
        rec.log_static(paper_desc, corridor_mm=1.0)
        for r in make_records(40):
            rec.log_step(r)
    return rec.path


def test_inspect_command_prints_summary_and_writes_csv_and_plot(tmp_path, paper_desc, capsys):
    from tdscr_ctrl.cli import main

    path = _small_run(tmp_path, paper_desc)
    assert main(["inspect", str(path), "--out", str(tmp_path / "m.csv"), "--plot", str(tmp_path / "p.png")]) == 0
    out = capsys.readouterr().out
    assert "tip error" in out and "inside corridor" in out and "dropouts" in out
    assert len(read_measured(tmp_path / "m.csv")) > 0 and (tmp_path / "p.png").stat().st_size > 10_000
    assert main(["inspect", str(tmp_path / "m.csv")]) == 2  # not a recording: a clear error, exit 2


def test_view_without_display_says_how_and_exits_2(tmp_path, paper_desc, capsys, monkeypatch):
    from tdscr_ctrl.cli import main

    path = _small_run(tmp_path, paper_desc)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if sys.platform.startswith("linux"):
        assert main(["view", str(path)]) == 2
        out = capsys.readouterr().out
        assert "no display" in out and f"rerun {path.name}" in out
    assert main(["view", str(tmp_path / "nope.rrd")]) == 2


def _fresh_home(tmp_path) -> dict:
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("XDG_") and k not in ("CI", "FORCE_RERUN_ANALYTICS")}
    env.update(HOME=str(home), PYTHONPATH=str(ROOT))
    return env


def _rerun_files(home: Path) -> list[Path]:
    return sorted(p for p in home.rglob("*") if "rerun" in str(p.relative_to(home)).lower() and p.is_file()
                  and "tdscr-ctrl" not in str(p))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="XDG paths")
def test_recording_reading_and_commands_write_no_rerun_analytics(tmp_path):
    """In a fresh HOME, record, read, inspect and replay-compare a run: no rerun analytics file appears."""
    env = _fresh_home(tmp_path)
    code = textwrap.dedent(f"""
        import os, sys
        sys.path.insert(0, {str(TESTS)!r})
        from test_recording import make_records
        from tdscr_ctrl.recording.sink import RunRecorder
        from tdscr_ctrl.recording.read import read_run
        from tdscr_ctrl.cli import main
        assert os.environ["RERUN_ANALYTICS"] == "false"
        with RunRecorder("a", {str(tmp_path / 'logs')!r}) as rec:
            for r in make_records(60):
                rec.log_step(r)
        assert len(read_run(rec.path)) == 60
        assert main(["inspect", str(rec.path)]) == 0
    """)
    env.pop("RERUN_ANALYTICS", None)  # the package itself must set it
    p = subprocess.run([PY, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert _rerun_files(Path(env["HOME"])) == []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="XDG paths")
def test_the_viewer_runs_with_analytics_off(tmp_path):
    """The environment tdscr view starts `rerun` in: rerun itself reports analytics disabled,
    and no analytics file is written in a fresh HOME."""
    from tdscr_ctrl.recording.viewer import rerun_executable, viewer_env

    env = viewer_env(_fresh_home(tmp_path))
    home = Path(env["HOME"])
    cfg = json.loads((Path(env["XDG_CONFIG_HOME"]) / "rerun" / "analytics.json").read_text())
    assert cfg["analytics_enabled"] is False
    p = subprocess.run([str(rerun_executable()), "analytics", "config"], env=env, capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout[p.stdout.index("{"):])["analytics_enabled"] is False
    assert _rerun_files(home) == []
    assert not list(home.rglob("analytics/*.json"))  # no session file anywhere, private dir included


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="XDG paths, a shell stub")
def test_view_with_a_display_starts_the_viewer_detached_with_analytics_off(tmp_path, paper_desc, monkeypatch, capsys):
    """With a display, `tdscr view` starts the rerun executable on the file and returns at once.
    (A stub executable stands in for the viewer and writes down how it was started.)"""
    from tdscr_ctrl.cli import main

    path = _small_run(tmp_path, paper_desc)
    seen = tmp_path / "seen.txt"
    stub = tmp_path / "rerun"
    stub.write_text(f'#!/bin/sh\necho "$@" > {seen}.tmp\necho "$XDG_CONFIG_HOME" >> {seen}.tmp\n'
                    f'echo "${{FORCE_RERUN_ANALYTICS:-unset}}" >> {seen}.tmp\nmv {seen}.tmp {seen}\n')
    stub.chmod(0o755)
    env = _fresh_home(tmp_path)
    for k in [k for k in os.environ if k.startswith("XDG_")]:
        monkeypatch.delenv(k)
    monkeypatch.setenv("HOME", env["HOME"])
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setenv("RERUN_CLI_PATH", str(stub))
    monkeypatch.setenv("FORCE_RERUN_ANALYTICS", "true")
    assert main(["view", str(path)]) == 0
    assert "opened" in capsys.readouterr().out
    import time

    for _ in range(100):
        if seen.exists():
            break
        time.sleep(0.05)
    args, xdg, force = seen.read_text().splitlines()
    assert args == str(path)
    assert json.loads((Path(xdg) / "rerun" / "analytics.json").read_text())["analytics_enabled"] is False
    assert force == "unset"
