"""``tdscr bench`` section "recording": what logging a step costs the loop, and why batches.

Every row is measured here on a realistic StepRecord stream (100 Hz loop, 30 Hz camera
with 50 ms latency and dropouts, estimate with bias, reference, truth, tension, errors,
solver stats and an 81-point shape): the chosen writer (``api="batch"``: one Arrow
record batch per ``flush_steps`` steps, flushed to the file), against a no-op
``log_step``, the same batches sent entity by entity with ``send_columns``
(``api="columns"``), and the row API, one ``rr.log`` per entity and step (``api="log"``).
Per-step figures are amortised (the total time of a run of ``log_step`` calls / steps);
the stall row is the single call that writes a batch. Also: close(), read_run, file size.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from ..recording.read import read_run
from ..recording.sink import DEFAULT_FLUSH_STEPS, RunRecorder
from ..signals import CameraSample, EncoderState, Estimate, Setpoint, SolverStats, StepRecord
from . import Row, time_calls, timing_row

SECTION = "recording"


def example_records(n: int, seed: int = 0, rate_hz: float = 100.0, camera_hz: float = 30.0,
                    latency_s: float = 0.05, shape_points: int = 81) -> list:
    """A deterministic, realistic stream of StepRecords (the shapes a real loop produces)."""

    rng = np.random.default_rng(seed)
    out, next_frame, frames = [], 0.0, []
    s = np.linspace(0.0, 1.0, shape_points)
    for k in range(n):
        t = k / rate_hz
        q = (2.0 * np.sin(0.5 * t), 1.5 * np.sin(0.3 * t))
        enc = EncoderState(t, (round(q[0], 3), round(q[1], 3)), 0.0, 0.0)
        while next_frame <= t - latency_s:  # frames taken at camera_hz, available latency_s later
            valid = rng.random() > 0.02
            pose = (10 * q[0] + rng.normal(0, 0.1), 70 - abs(q[1]) + rng.normal(0, 0.1), 20 * q[0] + rng.normal(0, 0.5))
            frames.append(CameraSample(next_frame, next_frame + latency_s, *(pose if valid else (np.nan,) * 3),
                                       valid=valid))
            next_frame += 1.0 / camera_hz
        cams, frames = tuple(frames), []
        pose = np.array([10 * q[0], 70 - abs(q[1]), 20 * q[0]])
        est = Estimate(t, pose + rng.normal(0, 0.05, 3), np.full(3, 0.1), pose, rng.normal(0, 0.01, 3),
                       sum(c.valid for c in cams), 0, sum(not c.valid for c in cams), True)
        shape = np.column_stack([pose[0] * s**2, 70 * s])
        out.append(StepRecord(
            step=k, t_s=t, encoder=enc, sent=Setpoint(q), requested=Setpoint(q), camera=cams, estimate=est,
            reference=pose + 0.1, truth=pose + rng.normal(0, 0.05, 3), shape_mm=shape, tension_N=np.array([0.5, 0.3]),
            tip_error_mm=float(rng.random()), heading_error_deg=float(rng.normal()), inside_corridor=True,
            solver=SolverStats("solved", 4, 1e-3, 4e-4),
        ))
    return out


def _run_cost(records, tmp: Path, **kw) -> tuple[float, np.ndarray, float, Path]:
    """(amortised s/step, per-call seconds, close seconds, file) of logging ``records``."""
    rec = RunRecorder("bench", tmp, **kw)
    calls = np.empty(len(records))
    t0 = time.perf_counter()
    for i, r in enumerate(records):
        a = time.perf_counter()
        rec.log_step(r)
        calls[i] = time.perf_counter() - a
    total = time.perf_counter() - t0
    c0 = time.perf_counter()
    rec.close()
    return total / len(records), calls, time.perf_counter() - c0, rec.path


def _cpu_per_step(records, tmp: Path, api: str) -> float:
    """CPU seconds per step of logging ``records`` and closing the recording: process CPU, every
    thread (rerun's encoder and writer too), so that machine load does not enter."""
    rec = RunRecorder("bench", tmp, api=api)
    c0 = time.process_time()
    for r in records:
        rec.log_step(r)
    rec.close()
    return (time.process_time() - c0) / len(records)


def run(quick: bool) -> list[Row]:
    n = 300 if quick else 2000
    reps = 3 if quick else 7
    records = example_records(n + 100)
    warm, records = records[:100], records[100:]
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="tdscr-bench-rec-") as tmpd:
        tmp = Path(tmpd)
        _run_cost(warm, tmp)  # imports, arrow type caches

        def noop(r) -> None:
            return None

        base = []
        for _ in range(reps):
            t0 = time.perf_counter()
            for r in records:
                noop(r)
            base.append((time.perf_counter() - t0) / n)
        base = np.array(base)
        rows.append(timing_row(SECTION, "log_step: no-op baseline (a Python call)", base, "us"))

        def amortised(label: str, reps_: int, records_=records, **kw):
            per, stall, close, path = [], [], [], None
            for _ in range(reps_):
                a, calls, c, path = _run_cost(records_, tmp, **kw)
                per.append(a)
                k = kw.get("flush_steps", DEFAULT_FLUSH_STEPS)
                stall.append(np.sort(calls)[-max(1, len(calls) // k):])  # the batch-writing calls
                close.append(c)
            return np.array(per), np.concatenate(stall), np.array(close), path

        chosen, stall, close, path = amortised("batch", reps, api="batch")
        alt_cols, _, _, _ = amortised("columns", max(2, reps // 2), api="columns")
        n_log = min(n, 300)
        alt_log, _, _, _ = amortised("log", 2, records_=records[:n_log], api="log", flush_steps=DEFAULT_FLUSH_STEPS)
        med = float(np.median(chosen))
        rows.append(timing_row(
            SECTION, f"log_step, chosen: record batch every {DEFAULT_FLUSH_STEPS} steps + flush", chosen, "us",
            ratio=float(np.median(alt_log)) / med, baseline="rr.log per entity and step",
            note="amortised per step"))
        rows.append(timing_row(SECTION, "  the call that writes a batch (stall)", stall, "ms"))
        rows.append(timing_row(SECTION, "alternative: send_columns per entity, same batches", alt_cols, "us",
                               note=f"amortised per step; {float(np.median(alt_cols)) / med:.2f} x the chosen cost"))
        rows.append(timing_row(SECTION, "alternative: rr.log per entity and step (row API)", alt_log, "us",
                               note=f"amortised, {n_log} steps; {float(np.median(alt_log)) / med:.0f} x the chosen cost"))
        cpu: dict[str, list[float]] = {"batch": [], "columns": []}
        for _ in range(max(2, reps // 2)):  # interleaved: both writers under the same load
            for api in cpu:
                cpu[api].append(_cpu_per_step(records, tmp, api))
        rows.append(timing_row(
            SECTION, "CPU per step (+ close), chosen: the record batch built with rerun's Arrow metadata keys",
            np.array(cpu["batch"]), "us", ratio=float(np.median(cpu["columns"]) / np.median(cpu["batch"])),
            baseline="rerun's public send_columns, same batches", note="process CPU, every thread"))
        rows.append(timing_row(SECTION, "CPU per step (+ close), rerun's public send_columns per entity",
                               np.array(cpu["columns"]), "us", note="process CPU, every thread"))
        for k in ((10, 100) if quick else (10, 25, 100, 200)):
            per, _, _, _ = amortised(f"batch{k}", max(2, reps // 2), api="batch", flush_steps=k)
            rows.append(timing_row(SECTION, f"  chosen writer with flush_steps={k}", per, "us",
                                   note=f"SIGKILL loses <= {k - 1} steps"))
        nf, _, _, _ = amortised("noflush", max(2, reps // 2), api="batch", flush_each_batch=False)
        rows.append(timing_row(SECTION, "  chosen writer without the flush per batch", nf, "us",
                               note="crash loss then also what rerun has not written yet"))
        rows.append(timing_row(SECTION, "close() (last batch, end marker, footer)", close, "ms"))
        size = path.stat().st_size
        rows.append(Row(SECTION, "file size per step", size / n, "B", n=n))
        rows.append(timing_row(SECTION, f"read_run of {n} steps", time_calls(lambda: read_run(path), 3, warmup=1), "ms"))
    return rows
