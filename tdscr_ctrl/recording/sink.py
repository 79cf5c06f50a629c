"""The recording sink: StepRecords -> a rerun recording ``logs/<UTC time>_<task>.rrd``.

This module is the recorder's lifecycle (open the file, log the static data once, check
and buffer steps, flush, write the report and the end, close, also at exit); the batch
encoding and the writers are :mod:`.encode`. The loop hands every step to
:meth:`RunRecorder.log_step`, which checks and buffers it; every ``flush_steps`` steps
(default 50) or ``flush_interval_s`` of wall time (0.25 s), whichever comes first, the
batch is written as Arrow record batches (every entity's columns on shared rows, with
rerun's component types and descriptors in the field metadata;
``RecordingStream.send_record_batch``) and flushed to the file before ``log_step``
returns. Each step's ``/loop`` row carries a manifest (which entities it has, how many
camera samples and rejections) so read.py can tell a complete step from one cut off by
a crash. Entity paths: schema.py and docs/recording.md.

Why batches: a step touches ~25 entities; ``rr.log`` row by row costs about a
millisecond per step, a batch of 50 steps a few milliseconds in all (``tdscr bench
--only recording`` measures the chosen writer against ``send_columns`` per entity and
against ``rr.log``, both kept here as ``api="columns"`` / ``api="log"``). Crash safety:
a SIGKILL loses at most the unwritten batch (``flush_steps - 1`` steps, and no more
than ``flush_interval_s`` of a slower loop); Ctrl-C, an exception or ``sys.exit`` in a
``with`` block, and a normal interpreter exit with the recorder still open (``atexit``),
write everything and close the file (``/run/end`` says how the run ended). Not
thread-safe: one loop thread logs.
"""

from __future__ import annotations

import atexit
import datetime as _dt
import json
import math
import re
import sys
import time
import uuid
from dataclasses import asdict, is_dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Literal

import numpy as np

from . import schema as S  # sets RERUN_ANALYTICS before rerun is imported (package __init__)
from ..conventions import pose3d_from_planar
from ..description import Description, description_to_toml
from ..errors import DataError
from ..signals import StepRecord
from .encode import log_rows, loop_batch, send_columns, send_record_batches, step_batches

import rerun as rr  # noqa: E402  (after the package set the analytics environment)

DEFAULT_FLUSH_STEPS = 50  #: steps per written batch (tdscr bench --only recording: cost vs batch size)
DEFAULT_FLUSH_INTERVAL_S = 0.25  #: at most this much wall time between written batches
FLUSH_TIMEOUT_S = 10.0  #: a flush that takes longer than this raises DataError (disk stalled)
Api = Literal["batch", "columns", "log"]

#: recorders not yet closed; closed at interpreter exit (an uncaught Ctrl-C outside a ``with`` included)
_OPEN: set["RunRecorder"] = set()


@atexit.register
def _close_open_recorders() -> None:
    last = getattr(sys, "last_type", None)  # set when an uncaught exception ended the program
    why = f"interrupted: {last.__name__}" if last is not None else "interrupted: the process exited without close()"
    for r in list(_OPEN):
        r.close(why)


def _tdscr_version() -> str:
    try:
        return version("tdscr-ctrl")
    except PackageNotFoundError:
        return "unknown"


def run_file_name(task_name: str, when: _dt.datetime | None = None) -> str:
    """``<UTC time>_<task>.rrd`` with the task name reduced to ``[A-Za-z0-9_-]`` (at most 80 chars)."""
    when = when or _dt.datetime.now(_dt.timezone.utc)
    stamp = when.astimezone(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    name = re.sub(r"[^A-Za-z0-9_-]+", "_", str(task_name)).strip("_-")[:80] or "run"
    return f"{stamp}_{name}.rrd"


def _unique_path(logs_dir: Path, file_name: str) -> Path:
    path = logs_dir / file_name
    stem, k = path.stem, 2
    while path.exists():
        path = logs_dir / f"{stem}_{k}.rrd"
        k += 1
    return path


def _jsonable(v, where: str):
    if isinstance(v, dict):
        return {str(k): _jsonable(x, f"{where}.{k}") for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x, f"{where}[{i}]") for i, x in enumerate(v)]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist(), where)
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    if isinstance(v, Path):
        return str(v)
    if is_dataclass(v) and not isinstance(v, type):
        return _jsonable(asdict(v), where)
    raise DataError(f"recording: {where} is a {type(v).__name__}, which cannot be stored as JSON settings")


def _blueprint():
    """The viewer's default layout: 3-D catheter and events on the left, time series on the right."""
    import rerun.blueprint as rrb

    ts = lambda name, *contents: rrb.TimeSeriesView(name=name, origin="/", contents=list(contents))  # noqa: E731
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Vertical(
            rrb.Spatial3DView(name="catheter (3-D)", origin=S.WORLD),
            rrb.Tabs(rrb.TextLogView(name="events", origin="/log"),
                     rrb.TextDocumentView(name="description", origin=S.DESCRIPTION)),
            row_shares=[3, 1],
        ),
        rrb.Vertical(
            ts("tip pose: reference, truth, estimate, camera", S.REFERENCE, S.TRUTH, S.EST_POSE, S.CAMERA),
            ts("errors", "/error/**"),
            rrb.Tabs(
                ts("drives: encoders and commands", S.ENCODER, "/command/**"),
                ts("filter", S.EST_STD, S.EST_BIAS, S.EST_MODEL, S.EST_CAMERA),
                ts("solver and tension", "/solver/**", S.TENSION),
            ),
        ),
        column_shares=[2, 3],
    ))


def _n(v) -> int:
    return v.size if isinstance(v, np.ndarray) else int(np.size(v))


def _check(rec: StepRecord, last_step: int | None, bias_size: int | None) -> None:
    """Cheap checks of one record (what would make the recording unreadable raises here)."""
    if not isinstance(rec, StepRecord):
        raise DataError(f"recording: log_step needs a StepRecord, got {type(rec).__name__}")
    if isinstance(rec.step, bool) or not isinstance(rec.step, (int, np.integer)):
        raise DataError(f"recording: step must be a whole number, got {rec.step!r}")
    if last_step is not None and rec.step <= last_step:
        raise DataError(f"recording: steps must increase: step {rec.step} after step {last_step}")
    if not math.isfinite(rec.t_s):
        raise DataError(f"recording: step {rec.step}: t_s is {rec.t_s} (the sim_time timeline needs a finite time)")
    for name in ("reference", "truth"):
        v = getattr(rec, name)
        if v is not None and _n(v) != 3:
            raise DataError(f"recording: step {rec.step}: {name} needs 3 values (x_mm, y_mm, phi_deg), got {_n(v)}")
    if rec.tension_N is not None and _n(rec.tension_N) != 2:
        raise DataError(f"recording: step {rec.step}: tension_N needs 2 values, got {_n(rec.tension_N)}")
    if rec.shape_mm is not None and (np.ndim(rec.shape_mm) != 2 or np.shape(rec.shape_mm)[1] != 2):
        raise DataError(f"recording: step {rec.step}: shape_mm must be (M, 2), got shape {np.shape(rec.shape_mm)}")
    e = rec.estimate
    if e is not None:
        for name in ("pose", "std", "model_pose"):
            if _n(getattr(e, name)) != 3:
                raise DataError(f"recording: step {rec.step}: estimate.{name} needs 3 values")
        if bias_size is not None and _n(e.bias) != bias_size:
            raise DataError(f"recording: step {rec.step}: estimate.bias has {_n(e.bias)} values, "
                            f"earlier steps had {bias_size}")
    for c in rec.camera:
        if not (math.isfinite(c.t_taken_s) and math.isfinite(c.t_arrival_s)):
            raise DataError(f"recording: step {rec.step}: a camera sample has a non-finite time")
    if any(not math.isfinite(t) for t in rec.camera_rejected_t_taken_s):
        raise DataError(f"recording: step {rec.step}: a rejected camera sample has a non-finite t_taken_s")


class RunRecorder:
    """Write one run to ``logs/<UTC time>_<task>.rrd`` (a context manager).

    ``task_name`` names the file (sanitised); ``logs_dir`` is created if needed; ``path``
    overrides the automatic name (it must not exist). ``flush_steps`` /
    ``flush_interval_s`` bound what a SIGKILL can lose (module docstring);
    ``flush_each_batch=False`` skips the wait for the file after each batch (then a crash
    can also lose what rerun had not written yet). ``api`` picks the writer: "batch"
    (Arrow record batches, the default), "columns" (``send_columns`` per entity) or "log"
    (``rr.log`` per entity and step) -- the same entity layout; the last two are the
    slower alternatives ``tdscr bench`` measures.
    """

    def __init__(
        self,
        task_name: str,
        logs_dir: str | Path = "logs",
        *,
        application_id: str = "tdscr-ctrl",
        path: str | Path | None = None,
        flush_steps: int = DEFAULT_FLUSH_STEPS,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        api: Api = "batch",
        flush_each_batch: bool = True,
    ):
        if flush_steps < 1 or not flush_interval_s > 0:
            raise DataError(f"recording: flush_steps must be >= 1 and flush_interval_s > 0, "
                            f"got {flush_steps}, {flush_interval_s}")
        if api not in ("batch", "columns", "log"):
            raise DataError(f"recording: api must be 'batch', 'columns' or 'log', got {api!r}")
        self.task_name = str(task_name)
        now = _dt.datetime.now(_dt.timezone.utc)
        if path is None:
            logs = Path(logs_dir)
            logs.mkdir(parents=True, exist_ok=True)
            self.path = _unique_path(logs, run_file_name(task_name, now))
        else:
            self.path = Path(path)
            if self.path.exists():
                raise DataError(f"recording: {self.path} exists already; choose another file (nothing was overwritten)")
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_steps, self.flush_interval_s, self.api = int(flush_steps), float(flush_interval_s), api
        self.flush_each_batch = bool(flush_each_batch)
        self.steps_logged = 0
        self._pending: list[StepRecord] = []
        self._wall: list[float] = []
        self._last_step: int | None = None
        self._bias_size: int | None = None
        self._camera_index = 0
        self._rejected_index = 0
        self._static_done = False
        self._closed = False
        self._last_write = time.perf_counter()
        self._rec = rr.RecordingStream(
            application_id, recording_id=uuid.uuid4(), send_properties=True,
            batcher_config=rr.ChunkBatcherConfig(flush_tick=0.05),
        )
        self._rec.save(self.path, default_blueprint=_blueprint())
        self._rec.send_recording_name(self.task_name)
        self._log_static(S.RUN, rr.AnyValues(
            task_name=self.task_name, started_utc=now.isoformat(), application_id=application_id,
            tdscr_version=_tdscr_version(), rerun_version=rr.__version__, flush_steps=self.flush_steps, api=api,
        ))
        self._log_static(S.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP)
        for ent, names in S.SERIES.items():
            self._log_static(ent, rr.SeriesLines(names=list(names)))
        self._flush()
        _OPEN.add(self)

    # --- public -------------------------------------------------------------------------
    def log_static(
        self,
        description: Description,
        *,
        task: dict | None = None,
        filter_settings: dict | None = None,
        controller_settings: dict | None = None,
        plant: dict | None = None,
        reference_path_mm: np.ndarray | None = None,
        corridor_mm: float | None = None,
        model_p: np.ndarray | None = None,
        model_p_names: tuple[str, ...] | None = None,
        extra: dict | None = None,
    ) -> None:
        """Log the run's static data once: the description (as TOML), settings, reference path.

        ``reference_path_mm`` is (N, 2) ``x_mm, y_mm`` or (N, 3) with ``phi_deg``, base
        frame; ``corridor_mm`` the corridor half-width. ``model_p`` is the parameter vector
        the estimator's model used when it is not the description's nominal one (replay
        needs it); ``extra`` any further JSON-able facts (e.g. ``replay_of``).
        """
        self._need_open()
        if self._static_done:
            raise DataError("recording: log_static was called twice; the static data are logged once per run")
        if not isinstance(description, Description):
            raise DataError(f"recording: log_static needs a Description, got {type(description).__name__}")
        self._log_static(S.DESCRIPTION, rr.TextDocument(description_to_toml(description), media_type="text/plain"))
        given = {"task": task, "filter_settings": filter_settings,
                 "controller_settings": controller_settings, "plant": plant}
        for key, value in given.items():
            if value is not None:
                text = json.dumps(_jsonable(value, key), indent=1, sort_keys=True)
                self._log_static(S.SETTINGS[key], rr.TextDocument(text, media_type="text/plain"))
        if extra is not None:
            self._log_static("/settings/extra", rr.TextDocument(
                json.dumps(_jsonable(extra, "extra"), indent=1, sort_keys=True), media_type="text/plain"))
        if model_p is not None:
            p = np.asarray(model_p, float).reshape(-1)
            kw = {"p": p}
            if model_p_names is not None:
                if len(model_p_names) != p.size:
                    raise DataError(f"recording: {p.size} model parameters but {len(model_p_names)} names")
                kw["names"] = [str(x) for x in model_p_names]
            self._log_static(S.MODEL_P, rr.AnyValues(**kw))
        if reference_path_mm is not None:
            path = np.asarray(reference_path_mm, float)
            if path.ndim != 2 or path.shape[1] not in (2, 3) or path.shape[0] < 1:
                raise DataError(f"recording: reference_path_mm must be (N, 2) or (N, 3), got shape {path.shape}")
            pts, _ = pose3d_from_planar(path[:, 0], path[:, 1], np.zeros(len(path)), 0.0, 0.0)
            kw = {"path_mm": path.reshape(-1), "columns": path.shape[1]}
            if corridor_mm is not None:
                kw["corridor_mm"] = float(corridor_mm)
            self._log_static(S.REFERENCE_PATH, rr.LineStrips3D([pts]), rr.AnyValues(**kw))
        elif corridor_mm is not None:
            self._log_static(S.REFERENCE_PATH, rr.AnyValues(corridor_mm=float(corridor_mm)))
        self._static_done = True
        self._flush()

    def log_report(self, report: dict) -> None:
        """Log the run's task report (JSON; tdscr_ctrl.verdict.TaskReport.to_dict) once the run has ended."""
        self._need_open()
        self._write_pending()
        text = json.dumps(_jsonable(report, "report"), indent=1, sort_keys=True)
        self._log_static(S.REPORT, rr.TextDocument(text, media_type="text/plain"))
        self._flush()

    def log_step(self, rec: StepRecord) -> None:
        """Buffer one step; every ``flush_steps`` steps (or ``flush_interval_s``) write and flush the batch."""
        self._need_open()
        _check(rec, self._last_step, self._bias_size)
        if rec.estimate is not None and self._bias_size is None:
            self._bias_size = int(np.size(rec.estimate.bias))
        self._last_step = int(rec.step)
        self._pending.append(rec)
        self._wall.append(time.time())
        if len(self._pending) >= self.flush_steps or time.perf_counter() - self._last_write >= self.flush_interval_s:
            self._write_pending()

    def close(self, status: str = "completed") -> None:
        """Write what is buffered, mark how the run ended, and finish the file (idempotent)."""
        if self._closed:
            return
        try:
            self._write_pending()
        finally:
            self._closed = True
            try:
                self._log_static(S.RUN_END, rr.AnyValues(
                    status=str(status), steps=int(self.steps_logged),
                    ended_utc=_dt.datetime.now(_dt.timezone.utc).isoformat()))
                self._flush()
            finally:
                self._rec.disconnect()  # writes the footer and closes the file
                _OPEN.discard(self)

    def __enter__(self) -> "RunRecorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            status = "completed"
        elif issubclass(exc_type, KeyboardInterrupt):
            status = "interrupted: KeyboardInterrupt"
        elif issubclass(exc_type, SystemExit):
            status = f"interrupted: SystemExit({exc.code!r})"
        else:
            status = f"error: {exc_type.__name__}: {exc}"
        self.close(status)
        return False

    @property
    def closed(self) -> bool:
        return self._closed

    # --- internals ------------------------------------------------------------------------
    def _need_open(self) -> None:
        if self._closed:
            raise DataError(f"recording: {self.path} is closed")

    def _log_static(self, path: str, *archetypes) -> None:
        self._rec.log(path, *archetypes, static=True, strict=True)

    def _flush(self) -> None:
        try:
            self._rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except Exception as exc:  # rerun raises its own error types on a timed-out flush
            raise DataError(f"recording: writing {self.path} did not finish within {FLUSH_TIMEOUT_S} s: {exc}") from exc

    def _write_pending(self) -> None:
        if not self._pending:
            return
        # the batch stays pending until it is written: an interrupt in the middle (Ctrl-C)
        # leaves it for close() to write again (read.py keeps one copy of a row)
        recs, wall = self._pending, np.asarray(self._wall, float)
        steps = np.fromiter((r.step for r in recs), np.int64, len(recs))
        t_s = np.fromiter((r.t_s for r in recs), float, len(recs))
        batches = step_batches(recs, self._camera_index, self._rejected_index)
        batches.append(loop_batch(recs, batches, wall))
        try:
            if self.api == "batch":
                send_record_batches(self._rec, batches, steps, t_s)
            elif self.api == "columns":
                for b in batches:
                    send_columns(self._rec, b, steps, t_s)
            else:
                for i in range(len(recs)):
                    log_rows(self._rec, batches, i, steps, t_s)
        except DataError:
            raise
        except Exception as exc:
            raise DataError(f"recording: writing steps {steps[0]}..{steps[-1]} to {self.path} failed: {exc}") from exc
        if self.flush_each_batch:
            self._flush()  # the batch is in the file (the OS's page cache) before log_step returns
        self._pending, self._wall = [], []
        self._camera_index += sum(len(r.camera) for r in recs)
        self._rejected_index += sum(len(r.camera_rejected_t_taken_s) for r in recs)
        self.steps_logged += len(recs)
        self._last_write = time.perf_counter()
