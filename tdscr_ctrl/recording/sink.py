"""The recording sink: StepRecords -> a rerun recording ``logs/<UTC time>_<task>.rrd``.

The only module of the project that writes with rerun. The loop hands every step to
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
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pyarrow as pa

from . import schema as S  # sets RERUN_ANALYTICS before rerun is imported (package __init__)
from ..conventions import pose3d_from_planar
from ..description import Description, description_to_toml
from ..errors import DataError
from ..signals import StepRecord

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
    from importlib.metadata import PackageNotFoundError, version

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


@dataclass
class _Batch:
    """One entity's rows of a batch (``rows`` index into the batch's records, ascending)."""

    path: str
    rows: np.ndarray
    sim_time_s: np.ndarray | None = None  # per-row sim_time when it is not the step's (camera: t_taken)
    scalars: np.ndarray | None = None  # (n, k) float64
    any: dict = field(default_factory=dict)  # AnyValues, one value per row
    strips: np.ndarray | list | None = None  # (n, M, 3)
    points: np.ndarray | None = None  # (n, 3)
    text: list | None = None  # TextLog lines (level WARN)


def _pose3d(pose: np.ndarray, rot_deg: np.ndarray, ins_mm: np.ndarray) -> np.ndarray:
    pos, _ = pose3d_from_planar(pose[:, 0], pose[:, 1], pose[:, 2], rot_deg, ins_mm)
    return pos


def _batches(recs: list[StepRecord], camera_index0: int, rejected_index0: int = 0) -> list[_Batch]:
    """Turn a list of step records into per-entity batches (pure numpy, no rerun): one pass over the records."""
    n = len(recs)
    allrows = np.arange(n)
    enc, enc_t, sent = [], [], []
    req, saf, est, ref, tru, ten, tip, head, ins_c, sol, shp = ([] for _ in range(11))
    cam_rows, cam = [], []
    for i, r in enumerate(recs):
        e = r.encoder
        enc.append((e.q_mm[0], e.q_mm[1], e.rot_deg, e.ins_mm))
        enc_t.append(e.t_s)
        s = r.sent
        sent.append((s.q_mm[0], s.q_mm[1], s.rot_deg, s.ins_mm))
        if r.requested is not None:
            req.append(i)
        if r.safety_clipped or r.safety_refused:
            saf.append(i)
        if r.estimate is not None:
            est.append(i)
        if r.reference is not None:
            ref.append(i)
        if r.truth is not None:
            tru.append(i)
        if r.tension_N is not None:
            ten.append(i)
        if r.tip_error_mm is not None:
            tip.append(i)
        if r.heading_error_deg is not None:
            head.append(i)
        if r.inside_corridor is not None:
            ins_c.append(i)
        if r.solver is not None:
            sol.append(i)
        if r.shape_mm is not None:
            shp.append(i)
        for c in r.camera:
            cam_rows.append(i)
            cam.append((c.t_taken_s, c.t_arrival_s, c.x_mm, c.y_mm, c.phi_deg, c.valid))
    enc = np.array(enc, float)
    rot, ins = enc[:, 2], enc[:, 3]
    out = [
        _Batch(S.ENCODER, allrows, scalars=enc, any={"t_s": np.array(enc_t, float)}),
        _Batch(S.SENT, allrows, scalars=np.array(sent, float)),
    ]
    if req:
        rows = np.array(req)
        out.append(_Batch(S.REQUESTED, rows, scalars=np.array([recs[i].requested.as_array() for i in rows], float)))
    if saf:
        rows = np.array(saf)
        out.append(_Batch(S.SAFETY, rows, any={
            "clipped": [json.dumps(list(recs[i].safety_clipped)) for i in rows],
            "refused": [str(recs[i].safety_refused) for i in rows]}))
        out.append(_Batch(S.SAFETY_LOG, rows, text=[
            ("refused: " + recs[i].safety_refused) if recs[i].safety_refused
            else "clipped: " + ", ".join(recs[i].safety_clipped) for i in rows]))
    if cam:
        rows = np.asarray(cam_rows, dtype=np.int64)
        a = np.array([c[:5] for c in cam], float)
        valid = np.array([bool(c[5]) for c in cam], dtype=bool)
        out.append(_Batch(
            S.CAMERA, rows, sim_time_s=a[:, 0], scalars=a[:, 2:5],
            any={"t_taken_s": a[:, 0], "t_arrival_s": a[:, 1], "valid": valid,
                 "index": np.arange(camera_index0, camera_index0 + len(cam), dtype=np.int64)},
        ))
        if valid.any():
            vr = rows[valid]
            out.append(_Batch(S.TIP_3D["camera"], vr, sim_time_s=a[valid, 0],
                              points=_pose3d(a[valid, 2:5], rot[vr], ins[vr])))
    rej = [(i, t) for i, r in enumerate(recs) for t in r.camera_rejected_t_taken_s]
    if rej:
        rows = np.array([i for i, _ in rej], dtype=np.int64)
        tt = np.array([t for _, t in rej], float)
        out.append(_Batch(S.CAMERA_REJECTED, rows, sim_time_s=tt, any={
            "t_taken_s": tt, "index": np.arange(rejected_index0, rejected_index0 + len(rej), dtype=np.int64)},
            text=[f"camera sample taken at {t:.4f} s rejected by the estimator" for t in tt]))
    if est:
        rows = np.array(est)
        ests = [recs[i].estimate for i in rows]
        pose = np.array([e.pose for e in ests], float).reshape(-1, 3)
        out.append(_Batch(S.EST_POSE, rows, scalars=pose, any={
            "t_s": np.array([e.t_s for e in ests], float), "ok": np.array([bool(e.ok) for e in ests])}))
        out.append(_Batch(S.EST_STD, rows, scalars=np.array([e.std for e in ests], float).reshape(-1, 3)))
        out.append(_Batch(S.EST_MODEL, rows, scalars=np.array([e.model_pose for e in ests], float).reshape(-1, 3)))
        bias = np.array([np.asarray(e.bias, float).reshape(-1) for e in ests], float)
        if bias.shape[1]:
            out.append(_Batch(S.EST_BIAS, rows, scalars=bias))
        out.append(_Batch(S.EST_CAMERA, rows, scalars=np.array(
            [(e.camera_used, e.camera_rejected, e.camera_dropouts) for e in ests], float)))
        out.append(_Batch(S.TIP_3D["estimate"], rows, points=_pose3d(pose, rot[rows], ins[rows])))
    for idx, path, get, width in (
        (ref, S.REFERENCE, lambda r: r.reference, 3), (tru, S.TRUTH, lambda r: r.truth, 3),
        (ten, S.TENSION, lambda r: r.tension_N, 2), (tip, S.TIP_ERROR, lambda r: r.tip_error_mm, 1),
        (head, S.HEADING_ERROR, lambda r: r.heading_error_deg, 1),
        (ins_c, S.INSIDE_CORRIDOR, lambda r: float(bool(r.inside_corridor)), 1),
    ):
        if idx:
            rows = np.array(idx)
            vals = np.array([get(recs[i]) for i in rows], float).reshape(len(rows), width)
            out.append(_Batch(path, rows, scalars=vals))
            if path in (S.REFERENCE, S.TRUTH):
                key = "reference" if path == S.REFERENCE else "truth"
                out.append(_Batch(S.TIP_3D[key], rows, points=_pose3d(vals, rot[rows], ins[rows])))
    if sol:
        rows = np.array(sol)
        sv = [recs[i].solver for i in rows]
        secs = np.array([(s.step_time_s, s.qp_time_s) for s in sv], float)
        out.append(_Batch(S.SOLVER_TIME, rows, scalars=secs * 1e3,
                          any={"step_time_s": secs[:, 0], "qp_time_s": secs[:, 1]}))
        out.append(_Batch(S.SOLVER_ITERATIONS, rows, scalars=np.array([[float(s.iterations)] for s in sv])))
        out.append(_Batch(S.SOLVER_STATUS, rows, any={"status": [str(s.status) for s in sv]}))
        bad = [k for k, s in enumerate(sv) if s.status != "solved"]
        if bad:
            out.append(_Batch(S.SOLVER_LOG, rows[bad], text=[f"solver: {sv[k].status}" for k in bad]))
    if shp:
        rows = np.array(shp)
        shapes = [np.asarray(recs[i].shape_mm, float) for i in rows]
        if len({s.shape for s in shapes}) == 1:
            sh = np.stack(shapes)  # (n, M, 2)
            strips, _ = pose3d_from_planar(sh[..., 0], sh[..., 1], np.zeros(sh.shape[:2]),
                                           rot[rows][:, None], ins[rows][:, None])
        else:
            strips = [pose3d_from_planar(s[:, 0], s[:, 1], np.zeros(len(s)), rot[i], ins[i])[0]
                      for s, i in zip(shapes, rows)]
        out.append(_Batch(S.SHAPE_3D, rows, strips=strips))
    tim = [i for i, r in enumerate(recs) if r.timing is not None]
    if tim:  # the loop's stage times and deadline (rig/monitor.py)
        rows = np.array(tim)
        tv = np.array([tuple(recs[i].timing.stage_s) + (recs[i].timing.lateness_s,) for i in rows], float)
        out.append(_Batch(S.TIMING, rows, scalars=tv * 1e3,
                          any={"missed": np.array([bool(recs[i].timing.missed) for i in rows])}))
    alarms = [(i, a) for i, r in enumerate(recs) for a in r.alarms]
    if alarms:
        out.append(_Batch(S.ALARM_LOG, np.array([i for i, _ in alarms], dtype=np.int64), text=[a for _, a in alarms]))
    return out


def _loop_batch(recs: list[StepRecord], batches: list[_Batch], wall: np.ndarray) -> _Batch:
    """The batch's /loop rows: exact t_s, wall time, and what each step has (the commit manifest)."""
    n = len(recs)
    present = np.zeros(n, dtype=np.int64)
    for b in batches:
        bit = _BIT.get(b.path)
        if bit is not None:
            present[b.rows] |= np.int64(1) << bit
    return _Batch(S.LOOP, np.arange(n), any={
        "t_s": np.array([r.t_s for r in recs], float), "wall_time_s": wall, "present": present,
        "camera": np.array([len(r.camera) for r in recs], dtype=np.int64),
        "rejected": np.array([len(r.camera_rejected_t_taken_s) for r in recs], dtype=np.int64)})


_BIT = {path: i for i, path in enumerate(S.STEP_ENTITIES)}


# --- arrow encoding of a _Batch (rerun's component types and descriptors, built with pyarrow) -------
_D = {
    "scalars": rr.Scalars.descriptor_scalars(), "points": rr.Points3D.descriptor_positions(),
    "strips": rr.LineStrips3D.descriptor_strips(), "text": rr.TextLog.descriptor_text(),
    "level": rr.TextLog.descriptor_level(),
}
#: rerun's own Arrow types of a 3-D position and of a line strip (taken from rerun, not restated)
_VEC3 = rr.components.Position3DBatch(np.zeros((1, 3))).as_arrow_array().type
_STRIP = rr.components.LineStrip3DBatch([np.zeros((2, 3))]).as_arrow_array().type
#: rerun's Arrow metadata keys (see rerun.chunk.Chunk.from_record_batch): they say which
#: entity, archetype and component type a column of a record batch is
_META_KIND, _META_ENTITY, _META_ARCH, _META_COMP, _META_TYPE, _META_INDEX = (
    b"rerun:kind", b"rerun:entity_path", b"rerun:archetype", b"rerun:component", b"rerun:component_type",
    b"rerun:index_name")
_INDEX_FIELDS = [
    pa.field(S.TIMELINE_STEP, pa.int64(), metadata={_META_KIND: b"index", _META_INDEX: S.TIMELINE_STEP.encode()}),
    pa.field(S.TIMELINE_SIM_TIME, pa.duration("ns"),
             metadata={_META_KIND: b"index", _META_INDEX: S.TIMELINE_SIM_TIME.encode()}),
]
_FIELDS: dict = {}  # (entity, component, arrow type) -> pa.field with rerun's metadata
_OFFSETS: dict = {}  # (rows, values per row) -> pa int32 offsets


def _vec3_array(xyz: np.ndarray):
    flat = pa.array(np.ascontiguousarray(xyz, dtype=np.float32).reshape(-1), pa.float32())
    return pa.FixedSizeListArray.from_arrays(flat, type=_VEC3)


def _strips_array(strips):
    """Line strips (one per row) -> rerun's LineStrip3D Arrow values (one strip per row)."""
    pts = [np.asarray(s, dtype=np.float32).reshape(-1, 3) for s in strips]
    lengths = np.array([len(p) for p in pts], dtype=np.int32)
    offsets = np.zeros(len(pts) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    return pa.ListArray.from_arrays(pa.array(offsets), _vec3_array(np.concatenate(pts)), type=_STRIP)


def _descriptor_columns(b: _Batch) -> list[tuple[object, object, int]]:
    """[(rerun ComponentDescriptor, pyarrow values of all rows, values per row)] of one batch."""
    out = []
    if b.scalars is not None:
        out.append((_D["scalars"], pa.array(np.ascontiguousarray(b.scalars, dtype=float).reshape(-1), pa.float64()),
                    b.scalars.shape[1]))
    for key, v in b.any.items():
        out.append((rr.ComponentDescriptor(key), pa.array(v), 1))
    if b.points is not None:
        out.append((_D["points"], _vec3_array(b.points), 1))
    if b.strips is not None:
        out.append((_D["strips"], _strips_array(b.strips), 1))
    if b.text is not None:
        out.append((_D["text"], pa.array(b.text, pa.string()), 1))
        out.append((_D["level"], pa.array(["WARN"] * len(b.text), pa.string()), 1))
    return out


def _list_array(values, per_row: int, rows: np.ndarray, n_total: int):
    """A list column of ``n_total`` rows: rows ``rows`` hold ``per_row`` values each, the others are null."""
    if rows.size == n_total:
        off = _OFFSETS.get((n_total, per_row))
        if off is None:
            off = _OFFSETS[(n_total, per_row)] = pa.array(np.arange(0, (n_total + 1) * per_row, per_row, dtype=np.int32))
        return pa.ListArray.from_arrays(off, values)
    lengths = np.zeros(n_total, dtype=np.int32)
    lengths[rows] = per_row
    offsets = np.zeros(n_total + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    null = np.ones(n_total + 1, dtype=bool)  # a null offset = a null row (the last offset is never null)
    null[rows] = False
    null[-1] = False
    return pa.ListArray.from_arrays(pa.array(offsets, mask=null), values)


def _field(path: str, d, arrow_type):
    key = (path, d.component, arrow_type)
    f = _FIELDS.get(key)
    if f is None:
        meta = {_META_KIND: b"data", _META_ENTITY: path.encode(), _META_COMP: d.component.encode()}
        if d.archetype:
            meta[_META_ARCH] = d.archetype.encode()
        if d.component_type:
            meta[_META_TYPE] = d.component_type.encode()
        f = _FIELDS[key] = pa.field(f"{path}:{d.component}", arrow_type, metadata=meta)
    return f


def _record_batch(batches: list[_Batch], steps: np.ndarray, sim_time_s: np.ndarray):
    """One pyarrow RecordBatch holding every entity of ``batches`` on shared rows (nulls where absent)."""
    n = steps.size
    fields = list(_INDEX_FIELDS)
    arrays = [pa.array(steps, pa.int64()), pa.array(np.round(sim_time_s * 1e9).astype(np.int64), pa.duration("ns"))]
    for b in batches:
        for d, values, per_row in _descriptor_columns(b):
            arr = _list_array(values, per_row, b.rows, n)
            fields.append(_field(b.path, d, arr.type))
            arrays.append(arr)
    return pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields))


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
        batches = _batches(recs, self._camera_index, self._rejected_index)
        batches.append(_loop_batch(recs, batches, wall))
        try:
            if self.api == "batch":
                self._send_record_batches(batches, steps, t_s)
            elif self.api == "columns":
                for b in batches:
                    self._send_columns(b, steps, t_s)
            else:
                for i in range(len(recs)):
                    self._log_rows(batches, i, steps, t_s)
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

    def _send_record_batches(self, batches: list[_Batch], steps: np.ndarray, t_s: np.ndarray) -> None:
        """api="batch": every per-step entity in one record batch, the camera samples in a second."""
        index = [S.TIMELINE_STEP, S.TIMELINE_SIM_TIME]
        self._rec.send_record_batch(_record_batch([b for b in batches if b.sim_time_s is None], steps, t_s),
                                    index=index)
        cam = next((b for b in batches if b.path == S.CAMERA), None)
        if cam is not None:  # one row per sample; the 3-D tip of the valid ones on the same rows
            k = np.arange(cam.rows.size)
            parts = [_Batch(**{**cam.__dict__, "rows": k})]
            tip = next((b for b in batches if b.path == S.TIP_3D["camera"]), None)
            if tip is not None:
                parts.append(_Batch(**{**tip.__dict__, "rows": k[np.asarray(cam.any["valid"], bool)]}))
            self._rec.send_record_batch(_record_batch(parts, steps[cam.rows], cam.sim_time_s), index=index)
        rej = next((b for b in batches if b.path == S.CAMERA_REJECTED), None)
        if rej is not None:
            self._rec.send_record_batch(_record_batch([_Batch(**{**rej.__dict__, "rows": np.arange(rej.rows.size)})],
                                                      steps[rej.rows], rej.sim_time_s), index=index)

    def _send_columns(self, b: _Batch, steps: np.ndarray, t_s: np.ndarray) -> None:
        """api="columns": one send_columns call per entity."""
        sim = t_s[b.rows] if b.sim_time_s is None else b.sim_time_s
        index = [rr.TimeColumn(S.TIMELINE_STEP, sequence=steps[b.rows]), rr.TimeColumn(S.TIMELINE_SIM_TIME, duration=sim)]
        cols = [rr.ComponentColumn(d, _Arrow(values), lengths=np.full(b.rows.size, per_row))
                for d, values, per_row in _descriptor_columns(b)]
        self._rec.send_columns(b.path, indexes=index, columns=cols, strict=True)

    def _log_rows(self, batches: list[_Batch], i: int, steps: np.ndarray, t_s: np.ndarray) -> None:
        """api="log": the row-by-row alternative (one rr.log per entity and step)."""
        rec = self._rec
        for b in batches:
            for j in np.flatnonzero(b.rows == i):
                rec.set_time(S.TIMELINE_STEP, sequence=int(steps[i]))
                rec.set_time(S.TIMELINE_SIM_TIME, duration=float(t_s[i] if b.sim_time_s is None else b.sim_time_s[j]))
                parts = []
                if b.scalars is not None:
                    parts.append(rr.Scalars(b.scalars[j]))
                if b.any:
                    parts.append(rr.AnyValues(**{k: v[j] for k, v in b.any.items()}))
                if b.strips is not None:
                    parts.append(rr.LineStrips3D([b.strips[j]]))
                if b.points is not None:
                    parts.append(rr.Points3D([b.points[j]]))
                if b.text is not None:
                    parts.append(rr.TextLog(b.text[j], level="WARN"))
                rec.log(b.path, *parts, strict=True)


class _Arrow:
    """A ready pyarrow array as a rerun component batch (for rr.ComponentColumn)."""

    def __init__(self, array):
        self._array = array

    def as_arrow_array(self):
        return self._array
