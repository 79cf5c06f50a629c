"""Read a tdscr recording back through rerun's own API (``rerun.chunk.RrdReader``, rerun 0.41).

:func:`read_run` returns a :class:`RunData`: one array per field of the loop's
StepRecords (N steps, in step order) plus the static data. A step is in the run when
its ``/loop`` row is (sink.py writes it after the step's data); rows of an unfinished
batch are ignored, and a row written twice (a batch re-sent after Ctrl-C) counts once.

An interrupted run (SIGKILL, power loss) leaves a file without rerun's footer, and
possibly with a half-written last message, which RrdReader refuses as a whole. Then the
complete messages are kept (the file's framing is walked: a 12-byte stream header, then
messages of a 16-byte header ``kind, length`` (u64 little-endian) and a payload) and
read through RrdReader from a temporary copy; ``RunData.notes`` says what was dropped.

:func:`measured_data` turns a run into CONVENTIONS measured data (encoders + camera).
"""

from __future__ import annotations

import json
import struct
import tempfile
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from . import schema as S  # noqa: F401  (package __init__ sets the analytics environment first)
from ..data import MeasuredData
from ..description import Description, parse_description
from ..errors import DataError
from ..signals import CameraSample, EncoderState, Estimate, Setpoint, SolverStats, StepRecord

_MAGIC = b"RRF2"
_STREAM_HEADER_BYTES = 12
_MESSAGE_HEADER_BYTES = 16
_MESSAGE_KINDS = (1, 2, 3)  # SetStoreInfo, ArrowMsg, BlueprintActivationCommand (0 = End, then the footer)


@dataclass(frozen=True)
class RunData:
    """A recorded run: per-step arrays (length N, step order) and the run's static data.

    Optional per-step fields come with a ``has_*`` mask (absent values are NaN / None).
    Camera samples are one row each (length S), ``camera_step`` = the step they arrived
    in, in the order the loop handed them to the estimator. ``shape_3d_mm`` holds the
    logged 3-D line strips (float32, for looking). Units are in the names (mm, deg, s, N, ms).
    """

    path: Path
    step: np.ndarray
    t_s: np.ndarray
    wall_time_s: np.ndarray
    encoder_t_s: np.ndarray
    encoder: np.ndarray  # (N, 4) q1_mm, q2_mm, rot_deg, ins_mm
    sent: np.ndarray  # (N, 4)
    requested: np.ndarray  # (N, 4)
    has_requested: np.ndarray
    safety_clipped: tuple[tuple[str, ...], ...]
    safety_refused: tuple[str, ...]
    camera_step: np.ndarray  # (S,)
    camera_t_taken_s: np.ndarray
    camera_t_arrival_s: np.ndarray
    camera_pose: np.ndarray  # (S, 3) x_mm, y_mm, phi_deg (NaN for a dropout)
    camera_valid: np.ndarray
    camera_rejected_flag: np.ndarray  # (S,) the estimator rejected this sample (by t_taken)
    camera_rejected_t_taken_s: tuple[tuple[float, ...], ...]  # (N,) rejections reported in each step
    has_estimate: np.ndarray
    estimate_t_s: np.ndarray
    estimate_pose: np.ndarray  # (N, 3)
    estimate_std: np.ndarray
    estimate_model_pose: np.ndarray
    estimate_bias: np.ndarray  # (N, k)
    estimate_ok: np.ndarray
    camera_used: np.ndarray  # (N,) int, per step (0 without an estimate)
    camera_rejected: np.ndarray
    camera_dropouts: np.ndarray
    reference: np.ndarray  # (N, 3)
    has_reference: np.ndarray
    truth: np.ndarray
    has_truth: np.ndarray
    tension_N: np.ndarray  # (N, 2)
    has_tension: np.ndarray
    tip_error_mm: np.ndarray
    has_tip_error: np.ndarray
    heading_error_deg: np.ndarray
    has_heading_error: np.ndarray
    inside_corridor: np.ndarray  # (N,) bool (False where absent)
    has_inside_corridor: np.ndarray
    solver_status: tuple[str | None, ...]
    solver_iterations: np.ndarray  # (N,) int (0 without solver)
    solver_step_time_ms: np.ndarray
    solver_qp_time_ms: np.ndarray
    solver_step_time_s: np.ndarray  # exact (the _ms arrays are for plotting)
    solver_qp_time_s: np.ndarray
    has_solver: np.ndarray
    timing_ms: np.ndarray  # (N, 7) read, estimate, mpc, safety, send, record (the previous step's), lateness at send (wall-clock runs; NaN else)
    missed: np.ndarray  # (N,) bool: the step missed its deadline (wall-clock runs)
    has_timing: np.ndarray
    camera_held: np.ndarray  # (N,) bool: the step's camera frames waited for the next step's (real time; False else)
    shape_3d_mm: tuple[np.ndarray | None, ...]
    # static
    run_info: dict = field(default_factory=dict)  # /run: task_name, started_utc, versions, flush_steps, ...
    end: dict | None = None  # /run/end: status, steps, ended_utc; None: the process was killed before close
    description_toml: str | None = None
    task: dict | None = None
    filter_settings: dict | None = None
    controller_settings: dict | None = None
    plant: dict | None = None
    extra: dict | None = None
    report: dict | None = None  # /run/report: the task report (tdscr_ctrl.verdict.TaskReport.to_dict)
    reference_path_mm: np.ndarray | None = None
    corridor_mm: float | None = None
    model_p: np.ndarray | None = None
    model_p_names: tuple[str, ...] | None = None
    notes: tuple[str, ...] = ()

    def __len__(self) -> int:
        return int(self.step.size)

    @property
    def task_name(self) -> str:
        return str(self.run_info.get("task_name", ""))

    @property
    def status(self) -> str:
        """How the run ended: the recorder's status, or "killed" when it never closed the file."""
        return str(self.end["status"]) if self.end else "killed (no end marker: the process died before close)"

    def description(self) -> Description:
        if self.description_toml is None:
            raise DataError(f"{self.path}: the recording has no description (log_static was not called)")
        try:
            return parse_description(tomllib.loads(self.description_toml), f"{self.path}:/description")
        except tomllib.TOMLDecodeError as exc:
            raise DataError(f"{self.path}: the recorded description is not valid TOML: {exc}") from None

    # --- per-step views as the loop's signal types ---------------------------------------
    def encoder_state(self, i: int) -> EncoderState:
        e = self.encoder[i]
        return EncoderState(float(self.encoder_t_s[i]), (float(e[0]), float(e[1])), float(e[2]), float(e[3]))

    def camera_samples(self, i: int) -> tuple[CameraSample, ...]:
        """The camera samples that arrived in step ``i`` (index, not step number), in arrival order."""
        lo, hi = np.searchsorted(self.camera_step, self.step[i], "left"), np.searchsorted(self.camera_step, self.step[i], "right")
        return tuple(
            CameraSample(float(self.camera_t_taken_s[k]), float(self.camera_t_arrival_s[k]),
                         float(self.camera_pose[k, 0]), float(self.camera_pose[k, 1]), float(self.camera_pose[k, 2]),
                         bool(self.camera_valid[k]))
            for k in range(lo, hi)
        )

    def estimate(self, i: int) -> Estimate | None:
        if not self.has_estimate[i]:
            return None
        return Estimate(
            float(self.estimate_t_s[i]), self.estimate_pose[i].copy(), self.estimate_std[i].copy(),
            self.estimate_model_pose[i].copy(), self.estimate_bias[i].copy(),
            int(self.camera_used[i]), int(self.camera_rejected[i]), int(self.camera_dropouts[i]),
            bool(self.estimate_ok[i]),
        )

    def shape_planar_mm(self, i: int) -> np.ndarray | None:
        """The step's shape back in the bending plane (M, 2), from the float32 3-D strip (~1e-5 mm)."""
        s = self.shape_3d_mm[i]
        if s is None:
            return None
        r = np.radians(self.encoder[i, 2])
        s = s.astype(float)
        return np.column_stack([s[:, 0] * np.cos(r) + s[:, 1] * np.sin(r), s[:, 2] - self.encoder[i, 3]])

    def step_record(self, i: int, estimate: Estimate | None | str = "recorded") -> StepRecord:
        """Step ``i`` as the StepRecord the loop logged (shape from the float32 strip);
        ``estimate`` replaces the recorded estimate when given."""
        opt = lambda has, a: a[i].copy() if has[i] else None  # noqa: E731
        return StepRecord(
            step=int(self.step[i]), t_s=float(self.t_s[i]), encoder=self.encoder_state(i),
            sent=Setpoint.from_array(self.sent[i]),
            requested=Setpoint.from_array(self.requested[i]) if self.has_requested[i] else None,
            safety_clipped=self.safety_clipped[i], safety_refused=self.safety_refused[i],
            camera=self.camera_samples(i),
            estimate=self.estimate(i) if isinstance(estimate, str) else estimate,
            reference=opt(self.has_reference, self.reference), truth=opt(self.has_truth, self.truth),
            shape_mm=self.shape_planar_mm(i), tension_N=opt(self.has_tension, self.tension_N),
            tip_error_mm=float(self.tip_error_mm[i]) if self.has_tip_error[i] else None,
            heading_error_deg=float(self.heading_error_deg[i]) if self.has_heading_error[i] else None,
            inside_corridor=bool(self.inside_corridor[i]) if self.has_inside_corridor[i] else None,
            solver=SolverStats(str(self.solver_status[i]), int(self.solver_iterations[i]),
                               float(self.solver_step_time_s[i]), float(self.solver_qp_time_s[i]))
            if self.has_solver[i] else None,
            camera_rejected_t_taken_s=self.camera_rejected_t_taken_s[i],
        )


# --- low level: chunks -> per-entity columns ---------------------------------------------
def _complete_prefix(path: Path) -> int | None:
    """Bytes of ``path`` that hold only complete messages, or None when it is not an RRD stream."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(_STREAM_HEADER_BYTES)
        if len(head) < _STREAM_HEADER_BYTES or head[:4] != _MAGIC:
            return None
        pos = _STREAM_HEADER_BYTES
        while pos + _MESSAGE_HEADER_BYTES <= size:
            f.seek(pos)
            kind, length = struct.unpack("<QQ", f.read(_MESSAGE_HEADER_BYTES))
            if kind not in _MESSAGE_KINDS or pos + _MESSAGE_HEADER_BYTES + length > size:
                break  # End marker (complete file) or a message cut off by the interruption
            pos += _MESSAGE_HEADER_BYTES + length
        return pos


def _record_batches(path: Path) -> tuple[list, list[str]]:
    """Every chunk of the first recording in ``path`` as (entity, is_static, pyarrow batch), plus notes."""
    from rerun.chunk import RrdReader  # rerun is imported only here, after the package set its environment

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reader = RrdReader(path)
        if not reader.recordings():
            raise DataError(f"{path}: the file holds no recording")
        out = [(ch.entity_path, ch.is_static, ch.to_record_batch()) for ch in reader.stream()]
    notes = []
    if any("no footer" in str(w.message) for w in caught):
        notes.append("the file has no footer: the recorder did not close it (the process was killed or crashed)")
    return out, notes


def _read_batches(path: Path) -> tuple[list, list[str]]:
    try:
        return _record_batches(path)
    except RuntimeError as exc:
        good = _complete_prefix(path)
        size = path.stat().st_size
        if good is None:
            raise DataError(f"{path}: not a rerun recording (.rrd): {exc}") from None
        if good >= size or good <= _STREAM_HEADER_BYTES:
            raise DataError(f"{path}: rerun cannot read the recording: {exc}") from None
        with tempfile.TemporaryDirectory(prefix="tdscr-rrd-") as tmp:
            cut = Path(tmp) / path.name
            with open(path, "rb") as src, open(cut, "wb") as dst:
                dst.write(src.read(good))
            batches, notes = _record_batches(cut)
        notes.append(f"the last {size - good} bytes are an incomplete message (the run was interrupted while "
                     f"writing); the {good} bytes before it were read")
        return batches, notes


def _list_rows(arr) -> list:
    """A pyarrow list column -> one Python value per row (None for a null row)."""
    return arr.to_pylist()


def _fixed_rows(arr, width: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A list<float64> column with the same length in every valid row -> (valid mask, (n, k) values, NaN rows where null)."""
    n = len(arr)
    valid = np.asarray(arr.is_valid().to_numpy(zero_copy_only=False), dtype=bool)
    offsets = np.asarray(arr.offsets.to_numpy(), dtype=np.int64)
    lengths = np.diff(offsets)
    values = np.asarray(arr.values.to_numpy(zero_copy_only=False), dtype=float)
    k = width if width is not None else (int(lengths[valid][0]) if valid.any() else 0)
    if (lengths[valid] != k).any():
        raise DataError(f"a column has rows of {sorted(set(lengths[valid].tolist()))} values where {k} were expected")
    out = np.full((n, k), np.nan)
    rows = np.flatnonzero(valid)
    out[rows] = values[offsets[rows][:, None] + np.arange(k)[None, :]]
    return valid, out


class _Entity:
    """The temporal rows of one entity: step per row and the pyarrow columns, all chunks concatenated."""

    def __init__(self):
        self.parts: list = []

    def add(self, batch) -> None:
        if S.TIMELINE_STEP in batch.schema.names:
            self.parts.append(batch)

    def steps(self, name: str) -> np.ndarray:
        """Steps of the rows that hold component ``name``."""
        out = [b.column(S.TIMELINE_STEP).to_numpy()[np.asarray(b.column(name).is_valid().to_numpy(zero_copy_only=False), bool)]
               for b in self.parts if name in b.schema.names]
        return np.concatenate(out).astype(np.int64) if out else np.zeros(0, np.int64)

    def columns(self, *names: str) -> tuple[np.ndarray, dict]:
        """(steps, {name: [values per row]}) over rows where every named component is present."""
        steps, cols = [], {n: [] for n in names}
        for b in self.parts:
            if not all(n in b.schema.names for n in names):
                continue
            st = b.column(S.TIMELINE_STEP).to_numpy()
            ok = np.ones(len(st), dtype=bool)
            vals = {}
            for n in names:
                c = b.column(n)
                ok &= np.asarray(c.is_valid().to_numpy(zero_copy_only=False), dtype=bool)
                vals[n] = c
            if ok.all():
                steps.append(st)
                for n in names:
                    cols[n].append(vals[n])
                continue
            idx = np.flatnonzero(ok)
            steps.append(st[idx])
            for n in names:
                cols[n].append(vals[n].take(idx))
        if not steps:
            return np.zeros(0, np.int64), {n: None for n in names}
        return np.concatenate(steps).astype(np.int64), {n: pa.concat_arrays(v) for n, v in cols.items()}


def _count_per(keys: np.ndarray, at: np.ndarray) -> np.ndarray:
    """How many of ``keys`` equal each value of ``at``."""
    k = np.sort(keys)
    return np.searchsorted(k, at, "right") - np.searchsorted(k, at, "left")


#: the component that marks an entity's row (Scalars unless listed)
_MAIN = {S.SAFETY: "clipped", S.SOLVER_STATUS: "status", S.SHAPE_3D: "LineStrips3D:strips"}


def _last_per_key(keys: np.ndarray) -> np.ndarray:
    """Indices of the last occurrence of each key, ordered by key."""
    if keys.size == 0:
        return np.zeros(0, np.int64)
    rev = keys[::-1]
    _, first_in_rev = np.unique(rev, return_index=True)
    return (keys.size - 1 - first_in_rev).astype(np.int64)


def _scalar(v):
    """A static AnyValues cell ([x] or [x, y, ...]) -> x or the list."""
    if isinstance(v, list) and len(v) == 1:
        return v[0]
    return v


def read_run(path: str | Path) -> RunData:
    """Read a tdscr recording (.rrd) back into a :class:`RunData` (raises DataError naming the problem)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such recording")
    batches, notes = _read_batches(path)
    static: dict[str, dict] = {}
    ents: dict[str, _Entity] = {}
    for ent, is_static, b in batches:
        if is_static:
            d = static.setdefault(ent, {})
            for name in b.schema.names:
                if name.startswith("rerun.") or name in (S.TIMELINE_STEP, S.TIMELINE_SIM_TIME):
                    continue
                col = b.column(name)
                for v in reversed(col.to_pylist()):
                    if v is not None:
                        d[name] = v
                        break
        else:
            ents.setdefault(ent, _Entity()).add(b)
    get = lambda ent: ents.get(ent, _Entity())  # noqa: E731

    # the run's steps: the committed /loop rows whose manifest (present bits, camera count) is satisfied
    st, c = get(S.LOOP).columns("t_s", "wall_time_s", "present", "camera", "rejected")
    keep = _last_per_key(st)
    step = st[keep]
    if step.size:
        t_s = _fixed_rows(c["t_s"], 1)[1][keep, 0]
        wall = _fixed_rows(c["wall_time_s"], 1)[1][keep, 0]
        present = np.asarray(c["present"].values.to_numpy(), dtype=np.int64)[keep]
        n_cam = np.asarray(c["camera"].values.to_numpy(), dtype=np.int64)[keep]
        n_rej = np.asarray(c["rejected"].values.to_numpy(), dtype=np.int64)[keep]
        have = np.zeros(step.size, dtype=np.int64)
        for bit, ent in enumerate(S.STEP_ENTITIES):
            es = get(ent).steps(_MAIN.get(ent, S.SCALARS))
            have[np.isin(step, es)] |= np.int64(1) << bit
        cs, cc = get(S.CAMERA).columns("index")
        if cs.size:
            cidx = _fixed_rows(cc["index"], 1)[1][:, 0].astype(np.int64)
            cs = cs[_last_per_key(cidx)]
        rs, rc = get(S.CAMERA_REJECTED).columns("index")
        if rs.size:
            rs = rs[_last_per_key(_fixed_rows(rc["index"], 1)[1][:, 0].astype(np.int64))]
        complete = ((present & ~have) == 0) & (_count_per(cs, step) == n_cam) & (_count_per(rs, step) == n_rej)
        if not complete.all():
            # an interruption while a batch was being written: the run ends before its first incomplete step
            first = int(np.argmin(complete))
            notes.append(f"the run was interrupted while steps {step[first]}..{step[-1]} were being written: "
                         f"{int((~complete).sum())} of them are incomplete; the run is read up to step {step[first] - 1}")
            step, t_s, wall = step[:first], t_s[:first], wall[:first]
    else:
        t_s = wall = np.zeros(0)
    N = step.size
    if N == 0 and S.RUN not in static:
        raise DataError(f"{path}: not a tdscr recording (no /run or /loop entity)")

    def place(ent: str, *names: str, width: dict | None = None):
        """Per-step columns of ``ent`` aligned to the run's steps: (mask, {name: (N, k) or list})."""
        es, cols = get(ent).columns(*names)
        mask = np.zeros(N, dtype=bool)
        pos = np.full(es.size, -1)
        if es.size and N:
            j = np.clip(np.searchsorted(step, es), 0, N - 1)
            pos = np.where(step[j] == es, j, -1)
        sel = np.flatnonzero(pos >= 0)
        last = sel[_last_per_key(es[sel])] if sel.size else sel
        mask[pos[last]] = True
        out = {}
        for n in names:
            if cols[n] is None:
                out[n] = None
                continue
            w = (width or {}).get(n)
            if w == "list":
                rows = _list_rows(cols[n])
                full = [None] * N
                for k in last:
                    full[pos[k]] = rows[k]
                out[n] = full
            else:
                _, vals = _fixed_rows(cols[n], w)
                full = np.full((N, vals.shape[1]), np.nan)
                full[pos[last]] = vals[last]
                out[n] = full
        return mask, out

    def vec(ent: str, k: int):
        mask, o = place(ent, S.SCALARS)
        v = o[S.SCALARS]
        return mask, (v if v is not None else np.full((N, k), np.nan))

    m_enc, o = place(S.ENCODER, S.SCALARS, "t_s")
    if N and not m_enc.all():
        raise DataError(f"{path}: {int((~m_enc).sum())} committed steps have no encoder row: the file is damaged")
    encoder = o[S.SCALARS] if o[S.SCALARS] is not None else np.zeros((0, 4))
    encoder_t = o["t_s"][:, 0] if o["t_s"] is not None else np.zeros(0)
    m_sent, sent = vec(S.SENT, 4)
    m_req, requested = vec(S.REQUESTED, 4)
    _, o = place(S.SAFETY, "clipped", width={"clipped": "list"})
    clipped = tuple(tuple(json.loads(_scalar(v))) if v else () for v in (o["clipped"] or [None] * N))
    _, o = place(S.SAFETY, "refused", width={"refused": "list"})  # (rr.log drops an empty string)
    refused = tuple(str(_scalar(v)) if v else "" for v in (o["refused"] or [None] * N))

    # camera samples (dedup by their running index, keep those of committed steps)
    cs, cc = get(S.CAMERA).columns(S.SCALARS, "t_taken_s", "t_arrival_s", "valid", "index")
    if cs.size:
        idx = _fixed_rows(cc["index"], 1)[1][:, 0].astype(np.int64)
        keepc = _last_per_key(idx)
        keepc = keepc[np.isin(cs[keepc], step)]
        cam_step = cs[keepc]
        cam_pose = _fixed_rows(cc[S.SCALARS], 3)[1][keepc]
        cam_taken = _fixed_rows(cc["t_taken_s"], 1)[1][keepc, 0]
        cam_arr = _fixed_rows(cc["t_arrival_s"], 1)[1][keepc, 0]
        cam_valid = np.array([bool(_scalar(v)) for v in _list_rows(cc["valid"])], dtype=bool)[keepc]
        order = np.argsort(cam_step, kind="stable")  # index order within a step = the order handed to the estimator
        cam_step, cam_pose, cam_taken, cam_arr, cam_valid = (a[order] for a in (cam_step, cam_pose, cam_taken, cam_arr, cam_valid))
    else:
        cam_step, cam_taken, cam_arr = np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
        cam_pose, cam_valid = np.zeros((0, 3)), np.zeros(0, dtype=bool)

    rs, rc = get(S.CAMERA_REJECTED).columns("t_taken_s", "index")
    rejected_per_step: list = [()] * N
    if rs.size and N:
        ridx = _fixed_rows(rc["index"], 1)[1][:, 0].astype(np.int64)
        keepr = _last_per_key(ridx)  # ordered by index = the order the loop logged them
        rt = _fixed_rows(rc["t_taken_s"], 1)[1][keepr, 0]
        rsteps = rs[keepr]
        j = np.clip(np.searchsorted(step, rsteps), 0, N - 1)
        lists: dict[int, list] = {}
        for jj, st_, t in zip(j, rsteps, rt):
            if step[jj] == st_:
                lists.setdefault(int(jj), []).append(float(t))
        for jj, v in lists.items():
            rejected_per_step[jj] = tuple(v)
    all_rejected = {t for v in rejected_per_step for t in v}
    cam_rejected = np.array([t in all_rejected for t in cam_taken], dtype=bool)

    m_est, o = place(S.EST_POSE, S.SCALARS, "t_s", "ok", width={"ok": "list"})
    est_pose = o[S.SCALARS] if o[S.SCALARS] is not None else np.full((N, 3), np.nan)
    est_t = o["t_s"][:, 0] if o["t_s"] is not None else np.full(N, np.nan)
    est_ok = np.array([bool(_scalar(v)) if v is not None else False for v in (o["ok"] or [None] * N)], dtype=bool)
    _, est_std = vec(S.EST_STD, 3)
    _, est_model = vec(S.EST_MODEL, 3)
    m_bias, o = place(S.EST_BIAS, S.SCALARS)
    est_bias = o[S.SCALARS] if o[S.SCALARS] is not None else np.zeros((N, 0))
    _, counts = vec(S.EST_CAMERA, 3)
    counts = np.where(np.isfinite(counts), counts, 0).astype(np.int64)
    m_ref, reference = vec(S.REFERENCE, 3)
    m_truth, truth = vec(S.TRUTH, 3)
    m_ten, tension = vec(S.TENSION, 2)
    m_tip, tip = vec(S.TIP_ERROR, 1)
    m_head, head = vec(S.HEADING_ERROR, 1)
    m_in, inside = vec(S.INSIDE_CORRIDOR, 1)
    m_sol, o = place(S.SOLVER_TIME, S.SCALARS, "step_time_s", "qp_time_s")
    stime = o[S.SCALARS] if o[S.SCALARS] is not None else np.full((N, 2), np.nan)
    ssec = (np.column_stack([o["step_time_s"][:, 0], o["qp_time_s"][:, 0]]) if o["step_time_s"] is not None
            else np.full((N, 2), np.nan))
    _, iters = vec(S.SOLVER_ITERATIONS, 1)
    _, o = place(S.SOLVER_STATUS, "status", width={"status": "list"})
    status = tuple(str(_scalar(v)) if v is not None else None for v in (o["status"] or [None] * N))
    m_tim, o = place(S.TIMING, S.SCALARS, "missed", "camera_held", width={"missed": "list", "camera_held": "list"})
    timing = o[S.SCALARS] if o[S.SCALARS] is not None else np.full((N, 7), np.nan)
    missed = np.array([bool(_scalar(v)) if v is not None else False for v in (o["missed"] or [None] * N)], dtype=bool)
    held = np.array([bool(_scalar(v)) if v is not None else False for v in (o["camera_held"] or [None] * N)], dtype=bool)

    # 3-D shapes: list<list<fixed_size_list<float32, 3>>> (one strip per row)
    shapes: list = [None] * N
    ss, sc = get(S.SHAPE_3D).columns("LineStrips3D:strips")
    if ss.size and N:
        arr = sc["LineStrips3D:strips"]
        row_off = np.asarray(arr.offsets.to_numpy(), dtype=np.int64)  # row -> strips
        strips = arr.values
        strip_off = np.asarray(strips.offsets.to_numpy(), dtype=np.int64)  # strip -> points
        xyz = np.asarray(strips.values.values.to_numpy(zero_copy_only=False), dtype=np.float32).reshape(-1, 3)
        for k in _last_per_key(ss):
            j = np.searchsorted(step, ss[k])
            if j < N and step[j] == ss[k] and row_off[k + 1] > row_off[k]:
                first = row_off[k]
                shapes[j] = xyz[strip_off[first]:strip_off[first + 1]].copy()

    # static data
    def settings(key: str) -> dict | None:
        text = static.get(S.SETTINGS[key] if key in S.SETTINGS else key, {}).get(S.TEXT)
        return None if text is None else json.loads(_scalar(text))

    ref_static = static.get(S.REFERENCE_PATH, {})
    ref_path = None
    if "path_mm" in ref_static:
        ncol = int(_scalar(ref_static.get("columns", [2])))
        ref_path = np.asarray(ref_static["path_mm"], float).reshape(-1, ncol)
    corridor = _scalar(ref_static["corridor_mm"]) if "corridor_mm" in ref_static else None
    mp = static.get(S.MODEL_P, {})
    desc_text = static.get(S.DESCRIPTION, {}).get(S.TEXT)
    run_info = {k: _scalar(v) for k, v in static.get(S.RUN, {}).items()}
    end = {k: _scalar(v) for k, v in static[S.RUN_END].items()} if S.RUN_END in static else None
    if end is None and N:
        notes.append("no /run/end marker: the run did not end through close() (killed or crashed); "
                     f"{N} steps were complete")
    if not m_sent.all() and N:
        raise DataError(f"{path}: {int((~m_sent).sum())} committed steps have no sent command: the file is damaged")

    return RunData(
        path=path, step=step, t_s=t_s, wall_time_s=wall, encoder_t_s=encoder_t, encoder=encoder, sent=sent,
        requested=requested, has_requested=m_req, safety_clipped=clipped, safety_refused=refused,
        camera_step=cam_step, camera_t_taken_s=cam_taken, camera_t_arrival_s=cam_arr, camera_pose=cam_pose,
        camera_valid=cam_valid, camera_rejected_flag=cam_rejected, camera_rejected_t_taken_s=tuple(rejected_per_step),
        has_estimate=m_est, estimate_t_s=est_t, estimate_pose=est_pose,
        estimate_std=est_std, estimate_model_pose=est_model, estimate_bias=est_bias, estimate_ok=est_ok,
        camera_used=counts[:, 0], camera_rejected=counts[:, 1], camera_dropouts=counts[:, 2],
        reference=reference, has_reference=m_ref, truth=truth, has_truth=m_truth, tension_N=tension,
        has_tension=m_ten, tip_error_mm=tip[:, 0], has_tip_error=m_tip, heading_error_deg=head[:, 0],
        has_heading_error=m_head, inside_corridor=(inside[:, 0] == 1.0) & m_in, has_inside_corridor=m_in,
        solver_status=status, solver_iterations=np.where(m_sol, np.nan_to_num(iters[:, 0]), 0).astype(np.int64),
        solver_step_time_ms=stime[:, 0], solver_qp_time_ms=stime[:, 1], solver_step_time_s=ssec[:, 0],
        solver_qp_time_s=ssec[:, 1], has_solver=m_sol,
        timing_ms=timing, missed=missed, has_timing=m_tim, camera_held=held,
        shape_3d_mm=tuple(shapes), run_info=run_info, end=end, description_toml=None if desc_text is None else _scalar(desc_text),
        task=settings("task"), filter_settings=settings("filter_settings"),
        controller_settings=settings("controller_settings"), plant=settings("plant"), extra=settings("/settings/extra"),
        report=settings(S.REPORT),
        reference_path_mm=ref_path, corridor_mm=None if corridor is None else float(corridor),
        model_p=np.asarray(mp["p"], float) if "p" in mp else None,
        model_p_names=tuple(mp["names"]) if "names" in mp else None, notes=tuple(notes),
    )


def measured_data(run: RunData | str | Path) -> MeasuredData:
    """The run as CONVENTIONS measured data: one row per camera sample, in order of ``t_taken``.

    Each sample is paired with the last encoder reading taken at or before the picture
    (``encoder_t_s <= t_taken_s``): the encoders as they stood when the picture was taken.
    Dropouts become rows with an empty pose (data.read_measured skips and counts them);
    samples taken before the first encoder reading are left out (noted).
    """
    run = run if isinstance(run, RunData) else read_run(run)
    if run.camera_step.size == 0:
        raise DataError(f"{run.path}: the run has no camera samples, so there are no measured poses to export")
    order = np.argsort(run.camera_t_taken_s, kind="stable")
    taken = run.camera_t_taken_s[order]
    enc_order = np.argsort(run.encoder_t_s, kind="stable")
    enc_t = run.encoder_t_s[enc_order]
    j = np.searchsorted(enc_t, taken, side="right") - 1
    ok = j >= 0
    notes = ["camera samples paired with the last encoder reading at or before t_taken"]
    if (~ok).any():
        notes.append(f"{int((~ok).sum())} camera samples taken before the first encoder reading were left out")
    order, j = order[ok], enc_order[j[ok]]
    pose = run.camera_pose[order].copy()
    pose[~run.camera_valid[order]] = np.nan
    n_drop = int((~run.camera_valid[order]).sum())
    if n_drop:
        notes.append(f"{n_drop} dropout frames written with an empty pose")
    if (~run.camera_valid[order]).all():
        notes.append("every camera frame is a dropout")
    return MeasuredData(
        t_s=run.camera_t_taken_s[order], q_mm=run.encoder[j, :2].copy(), x_mm=pose[:, 0], y_mm=pose[:, 1],
        phi_deg=pose[:, 2], rot_deg=run.encoder[j, 2].copy(), ins_mm=run.encoder[j, 3].copy(),
        source=str(run.path), notes=tuple(notes),
    )

