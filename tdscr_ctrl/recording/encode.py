"""Batch encoding of a recording: StepRecords -> per-entity batches -> rerun rows.

The pure part of the sink (:mod:`.sink` holds the recorder's lifecycle: open, check,
buffer, flush, footer, close): :func:`step_batches` turns a list of step records into one
:class:`Batch` per entity (numpy only), :func:`loop_batch` adds each step's manifest
row, and three writers send them to a ``rerun.RecordingStream``: :func:`send_record_batches`
(every entity's columns on shared rows of one Arrow record batch, the default),
:func:`send_columns` (one ``send_columns`` call per entity) and :func:`log_rows` (one
``rr.log`` per entity and step). ``tdscr bench --only recording`` compares them.
Entity paths: schema.py and docs/recording.md.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from . import schema as S  # sets RERUN_ANALYTICS before rerun is imported (package __init__)
from ..conventions import pose3d_from_planar
from ..signals import StepRecord

import rerun as rr  # noqa: E402  (after the package set the analytics environment)


@dataclass
class Batch:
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


#: the optional fields of a StepRecord, each logged on the rows that have it (order: step_batches unpacks it)
_OPTIONAL_FIELDS = ("requested", "estimate", "reference", "truth", "tension_N", "tip_error_mm",
                    "heading_error_deg", "inside_corridor", "solver", "shape_mm")


def step_batches(recs: list[StepRecord], camera_index0: int, rejected_index0: int = 0) -> list[Batch]:
    """Turn a list of step records into per-entity batches (pure numpy, no rerun): one pass over the records."""
    n = len(recs)
    allrows = np.arange(n)
    enc, enc_t, sent = [], [], []
    present = {name: [] for name in _OPTIONAL_FIELDS}  # field -> the rows where the record has it
    saf = []
    cam_rows, cam = [], []
    for i, r in enumerate(recs):
        e = r.encoder
        enc.append((e.q_mm[0], e.q_mm[1], e.rot_deg, e.ins_mm))
        enc_t.append(e.t_s)
        s = r.sent
        sent.append((s.q_mm[0], s.q_mm[1], s.rot_deg, s.ins_mm))
        for name, rows_with in present.items():
            if getattr(r, name) is not None:
                rows_with.append(i)
        if r.safety_clipped or r.safety_refused:
            saf.append(i)
        for c in r.camera:
            cam_rows.append(i)
            cam.append((c.t_taken_s, c.t_arrival_s, c.x_mm, c.y_mm, c.phi_deg, c.valid))
    req, est, ref, tru, ten, tip, head, ins_c, sol, shp = present.values()
    enc = np.array(enc, float)
    rot, ins = enc[:, 2], enc[:, 3]
    out = [
        Batch(S.ENCODER, allrows, scalars=enc, any={"t_s": np.array(enc_t, float)}),
        Batch(S.SENT, allrows, scalars=np.array(sent, float)),
    ]
    if req:
        rows = np.array(req)
        out.append(Batch(S.REQUESTED, rows, scalars=np.array([recs[i].requested.as_array() for i in rows], float)))
    if saf:
        rows = np.array(saf)
        out.append(Batch(S.SAFETY, rows, any={
            "clipped": [json.dumps(list(recs[i].safety_clipped)) for i in rows],
            "refused": [str(recs[i].safety_refused) for i in rows]}))
        out.append(Batch(S.SAFETY_LOG, rows, text=[
            ("refused: " + recs[i].safety_refused) if recs[i].safety_refused
            else "clipped: " + ", ".join(recs[i].safety_clipped) for i in rows]))
    if cam:
        rows = np.asarray(cam_rows, dtype=np.int64)
        a = np.array([c[:5] for c in cam], float)
        valid = np.array([bool(c[5]) for c in cam], dtype=bool)
        out.append(Batch(
            S.CAMERA, rows, sim_time_s=a[:, 0], scalars=a[:, 2:5],
            any={"t_taken_s": a[:, 0], "t_arrival_s": a[:, 1], "valid": valid,
                 "index": np.arange(camera_index0, camera_index0 + len(cam), dtype=np.int64)},
        ))
        if valid.any():
            vr = rows[valid]
            out.append(Batch(S.TIP_3D["camera"], vr, sim_time_s=a[valid, 0],
                              points=_pose3d(a[valid, 2:5], rot[vr], ins[vr])))
    rej = [(i, t) for i, r in enumerate(recs) for t in r.camera_rejected_t_taken_s]
    if rej:
        rows = np.array([i for i, _ in rej], dtype=np.int64)
        tt = np.array([t for _, t in rej], float)
        out.append(Batch(S.CAMERA_REJECTED, rows, sim_time_s=tt, any={
            "t_taken_s": tt, "index": np.arange(rejected_index0, rejected_index0 + len(rej), dtype=np.int64)},
            text=[f"camera sample taken at {t:.4f} s rejected by the estimator" for t in tt]))
    if est:
        rows = np.array(est)
        ests = [recs[i].estimate for i in rows]
        pose = np.array([e.pose for e in ests], float).reshape(-1, 3)
        out.append(Batch(S.EST_POSE, rows, scalars=pose, any={
            "t_s": np.array([e.t_s for e in ests], float), "ok": np.array([bool(e.ok) for e in ests])}))
        out.append(Batch(S.EST_STD, rows, scalars=np.array([e.std for e in ests], float).reshape(-1, 3)))
        out.append(Batch(S.EST_MODEL, rows, scalars=np.array([e.model_pose for e in ests], float).reshape(-1, 3)))
        bias = np.array([np.asarray(e.bias, float).reshape(-1) for e in ests], float)
        if bias.shape[1]:
            out.append(Batch(S.EST_BIAS, rows, scalars=bias))
        out.append(Batch(S.EST_CAMERA, rows, scalars=np.array(
            [(e.camera_used, e.camera_rejected, e.camera_dropouts) for e in ests], float)))
        out.append(Batch(S.TIP_3D["estimate"], rows, points=_pose3d(pose, rot[rows], ins[rows])))
    for idx, path, get, width in (
        (ref, S.REFERENCE, lambda r: r.reference, 3), (tru, S.TRUTH, lambda r: r.truth, 3),
        (ten, S.TENSION, lambda r: r.tension_N, 2), (tip, S.TIP_ERROR, lambda r: r.tip_error_mm, 1),
        (head, S.HEADING_ERROR, lambda r: r.heading_error_deg, 1),
        (ins_c, S.INSIDE_CORRIDOR, lambda r: float(bool(r.inside_corridor)), 1),
    ):
        if idx:
            rows = np.array(idx)
            vals = np.array([get(recs[i]) for i in rows], float).reshape(len(rows), width)
            out.append(Batch(path, rows, scalars=vals))
            if path in (S.REFERENCE, S.TRUTH):
                key = "reference" if path == S.REFERENCE else "truth"
                out.append(Batch(S.TIP_3D[key], rows, points=_pose3d(vals, rot[rows], ins[rows])))
    if sol:
        rows = np.array(sol)
        sv = [recs[i].solver for i in rows]
        secs = np.array([(s.step_time_s, s.qp_time_s) for s in sv], float)
        out.append(Batch(S.SOLVER_TIME, rows, scalars=secs * 1e3,
                          any={"step_time_s": secs[:, 0], "qp_time_s": secs[:, 1]}))
        out.append(Batch(S.SOLVER_ITERATIONS, rows, scalars=np.array([[float(s.iterations)] for s in sv])))
        out.append(Batch(S.SOLVER_STATUS, rows, any={"status": [str(s.status) for s in sv]}))
        bad = [k for k, s in enumerate(sv) if s.status != "solved"]
        if bad:
            out.append(Batch(S.SOLVER_LOG, rows[bad], text=[f"solver: {sv[k].status}" for k in bad]))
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
        out.append(Batch(S.SHAPE_3D, rows, strips=strips))
    tim = [i for i, r in enumerate(recs) if r.timing is not None]
    if tim:  # the loop's stage times and deadline (rig/monitor.py)
        rows = np.array(tim)
        tv = np.array([tuple(recs[i].timing.stage_s) + (recs[i].timing.lateness_s,) for i in rows], float)
        out.append(Batch(S.TIMING, rows, scalars=tv * 1e3,
                          any={"missed": np.array([bool(recs[i].timing.missed) for i in rows]),
                               "camera_held": np.array([bool(recs[i].timing.camera_held) for i in rows])}))
    alarms = [(i, a) for i, r in enumerate(recs) for a in r.alarms]
    if alarms:
        out.append(Batch(S.ALARM_LOG, np.array([i for i, _ in alarms], dtype=np.int64), text=[a for _, a in alarms]))
    return out


def loop_batch(recs: list[StepRecord], batches: list[Batch], wall: np.ndarray) -> Batch:
    """The batch's /loop rows: exact t_s, wall time, and what each step has (the commit manifest)."""
    n = len(recs)
    present = np.zeros(n, dtype=np.int64)
    for b in batches:
        bit = _BIT.get(b.path)
        if bit is not None:
            present[b.rows] |= np.int64(1) << bit
    return Batch(S.LOOP, np.arange(n), any={
        "t_s": np.array([r.t_s for r in recs], float), "wall_time_s": wall, "present": present,
        "camera": np.array([len(r.camera) for r in recs], dtype=np.int64),
        "rejected": np.array([len(r.camera_rejected_t_taken_s) for r in recs], dtype=np.int64)})


_BIT = {path: i for i, path in enumerate(S.STEP_ENTITIES)}


# --- arrow encoding of a Batch (rerun's component types and descriptors, built with pyarrow) -------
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


def descriptor_columns(b: Batch) -> list[tuple[object, object, int]]:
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


def record_batch(batches: list[Batch], steps: np.ndarray, sim_time_s: np.ndarray):
    """One pyarrow RecordBatch holding every entity of ``batches`` on shared rows (nulls where absent)."""
    n = steps.size
    fields = list(_INDEX_FIELDS)
    arrays = [pa.array(steps, pa.int64()), pa.array(np.round(sim_time_s * 1e9).astype(np.int64), pa.duration("ns"))]
    for b in batches:
        for d, values, per_row in descriptor_columns(b):
            arr = _list_array(values, per_row, b.rows, n)
            fields.append(_field(b.path, d, arr.type))
            arrays.append(arr)
    return pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields))



def send_record_batches(rec, batches: list[Batch], steps: np.ndarray, t_s: np.ndarray) -> None:
    """api="batch": every per-step entity in one record batch, the camera samples in a second."""
    index = [S.TIMELINE_STEP, S.TIMELINE_SIM_TIME]
    rec.send_record_batch(record_batch([b for b in batches if b.sim_time_s is None], steps, t_s),
                                index=index)
    cam = next((b for b in batches if b.path == S.CAMERA), None)
    if cam is not None:  # one row per sample; the 3-D tip of the valid ones on the same rows
        k = np.arange(cam.rows.size)
        parts = [Batch(**{**cam.__dict__, "rows": k})]
        tip = next((b for b in batches if b.path == S.TIP_3D["camera"]), None)
        if tip is not None:
            parts.append(Batch(**{**tip.__dict__, "rows": k[np.asarray(cam.any["valid"], bool)]}))
        rec.send_record_batch(record_batch(parts, steps[cam.rows], cam.sim_time_s), index=index)
    rej = next((b for b in batches if b.path == S.CAMERA_REJECTED), None)
    if rej is not None:
        rec.send_record_batch(record_batch([Batch(**{**rej.__dict__, "rows": np.arange(rej.rows.size)})],
                                                  steps[rej.rows], rej.sim_time_s), index=index)

def send_columns(rec, b: Batch, steps: np.ndarray, t_s: np.ndarray) -> None:
    """api="columns": one send_columns call per entity."""
    sim = t_s[b.rows] if b.sim_time_s is None else b.sim_time_s
    index = [rr.TimeColumn(S.TIMELINE_STEP, sequence=steps[b.rows]), rr.TimeColumn(S.TIMELINE_SIM_TIME, duration=sim)]
    cols = [rr.ComponentColumn(d, ArrowBatch(values), lengths=np.full(b.rows.size, per_row))
            for d, values, per_row in descriptor_columns(b)]
    rec.send_columns(b.path, indexes=index, columns=cols, strict=True)

def log_rows(rec, batches: list[Batch], i: int, steps: np.ndarray, t_s: np.ndarray) -> None:
    """api="log": the row-by-row alternative (one rr.log per entity and step)."""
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


class ArrowBatch:
    """A ready pyarrow array as a rerun component batch (for rr.ComponentColumn)."""

    def __init__(self, array):
        self._array = array

    def as_arrow_array(self):
        return self._array
