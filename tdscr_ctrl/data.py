"""Measured data files (CONVENTIONS "Measured data"): one CSV, one row per sample, time order.

Columns: ``t_s, q1_mm, q2_mm, x_mm, y_mm, phi_deg`` (required), ``rot_deg, ins_mm,
T1_N, T2_N`` (optional); header order free, extra columns ignored. Motion direction is
not a column: it follows from the row order. Reading checks units and order and
reports what it had to skip; it never silently drops or reinterprets data.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import DataError

REQUIRED = ("t_s", "q1_mm", "q2_mm", "x_mm", "y_mm", "phi_deg")
OPTIONAL = ("rot_deg", "ins_mm", "T1_N", "T2_N")
#: columns that say the file is in other units than the convention (-> clear error)
_WRONG_UNITS = {
    "t_ms": "t_s", "q1_m": "q1_mm", "q2_m": "q2_mm", "q1_um": "q1_mm", "q2_um": "q2_mm",
    "x_m": "x_mm", "y_m": "y_mm", "phi_rad": "phi_deg", "rot_rad": "rot_deg", "ins_m": "ins_mm",
}
MAX_ABS_Q_MM = 50.0  #: a tendon stroke beyond this is not mm of a catheter drive
MAX_ABS_XY_MM = 2000.0  #: a tip position beyond this is not mm of a catheter
MAX_ABS_T_N = 100.0  #: a tendon tension beyond this is not N of a catheter tendon
MAX_ABS_PHI_DEG = 720.0  #: a heading beyond two turns is not degrees of a tip
MAX_ABS_T_S = 1e8  #: a sample time beyond three years is not seconds of one run
MAX_ABS_ROT_INS = 1e5  #: rotation (deg) or insertion (mm) beyond this is no drive's reading
STROKE_MARGIN_MM = 0.05  #: a drive may overshoot its filed stroke a little (servo, quantisation)
TENSION_FACTOR = 10.0  #: tensions beyond this many times the rated tension are not physical
REACH_FACTOR = 2.0  #: tip positions beyond this many times (length + insertion) are not physical


@dataclass(frozen=True)
class MeasuredData:
    """Measured samples in time order (arrays of length N; optional columns may be None)."""

    t_s: np.ndarray
    q_mm: np.ndarray  # (N, 2)
    x_mm: np.ndarray
    y_mm: np.ndarray
    phi_deg: np.ndarray
    rot_deg: np.ndarray | None = None
    ins_mm: np.ndarray | None = None
    T_N: np.ndarray | None = None  # (N, 2)
    source: str = ""
    skipped_rows: int = 0  # rows with a NaN/empty value in a required column
    notes: tuple[str, ...] = field(default_factory=tuple)
    lines: np.ndarray | None = None  # line of the file each row came from (None: not from a file)

    def __len__(self) -> int:
        return int(self.t_s.size)

    def take(self, idx) -> "MeasuredData":
        """Rows ``idx`` (boolean mask or index array, kept in time order)."""
        sel = lambda a: None if a is None else a[idx]  # noqa: E731
        return MeasuredData(
            self.t_s[idx], self.q_mm[idx], self.x_mm[idx], self.y_mm[idx], self.phi_deg[idx],
            sel(self.rot_deg), sel(self.ins_mm), sel(self.T_N), self.source, self.skipped_rows, self.notes,
            sel(self.lines),
        )

    def pose(self) -> np.ndarray:
        return np.column_stack([self.x_mm, self.y_mm, self.phi_deg])


@dataclass(frozen=True)
class DataBounds:
    """What values a measured-data file may hold (beyond them a value is refused, not fitted).

    ``of(desc)`` takes them from a description: the stroke (``limits.q_mm``, widened by
    ``STROKE_MARGIN_MM`` for the drive's overshoot and encoder quantisation), tensions up
    to ``TENSION_FACTOR`` times the rated tension of each tendon, tip positions within
    ``REACH_FACTOR`` times the catheter's length plus its insertion stroke. Without a
    description, the unit-sanity bounds below.
    """

    q_mm: tuple[float, float] = (-MAX_ABS_Q_MM, MAX_ABS_Q_MM)
    tension_N: tuple[float, float] = (MAX_ABS_T_N, MAX_ABS_T_N)
    xy_mm: float = MAX_ABS_XY_MM
    phi_deg: float = MAX_ABS_PHI_DEG
    t_s: float = MAX_ABS_T_S
    source: str = "unit sanity"

    @classmethod
    def of(cls, desc) -> "DataBounds":
        lo, hi = desc.limits.q_mm
        T = tuple(desc.limits.tension_N) + (desc.limits.tension_N[-1],) * 2
        reach = sum(s.length_mm for s in desc.segments) + max(abs(v) for v in desc.limits.ins_mm)
        return cls(
            q_mm=(lo - STROKE_MARGIN_MM, hi + STROKE_MARGIN_MM),
            tension_N=(TENSION_FACTOR * T[0], TENSION_FACTOR * T[1]),
            xy_mm=min(REACH_FACTOR * reach, MAX_ABS_XY_MM),
            source=f"description {desc.name}",
        )


def _float(v: str) -> float:
    v = v.strip()
    if v == "" or v.lower() in ("nan", "na", "none", "null"):
        return math.nan
    return float(v)


def _decode(path: Path, raw: bytes) -> str:
    nul = raw.find(b"\x00")
    if nul >= 0:
        line = raw[:nul].count(b"\n") + 1
        raise DataError(f"{path}: line {line}: a NUL byte: a binary file, not a CSV")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise DataError(f"{path}: line {line}: not UTF-8 text (byte 0x{raw[exc.start]:02x}): a CSV in UTF-8 is expected") from None


def read_csv_text(path: str | Path) -> str:
    """The text of a CSV file, or a :class:`DataError` naming the file (and line) when it cannot be
    read, is binary or is not UTF-8 (the other CSV readers of the project use it)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DataError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return _decode(path, raw)


def read_measured(path: str | Path, *, keep_nan_pose: bool = False, bounds: DataBounds | None = None) -> MeasuredData:
    """Read and validate a measured-data CSV.

    Rows with a missing (empty or NaN) encoder or time value are skipped and counted.
    Rows whose camera pose is missing (a dropout) are skipped and counted unless
    ``keep_nan_pose`` (then the pose stays NaN, the encoders are used). Refused with a
    :class:`DataError` naming the file, the line, the column and the problem: a binary or
    non-UTF-8 file, a duplicated or missing column, a row with too few or too many fields,
    a value that is not a number, infinite, or beyond ``bounds`` (default: unit sanity;
    ``DataBounds.of(desc)`` for a catheter's stroke, tensions and reach).
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DataError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        rows = csv.reader(io.StringIO(_decode(path, raw), newline=""))
        header = [h.strip() for h in next(rows, [])]
        if not any(header):
            raise DataError(f"{path}: empty file, expected a header with {', '.join(REQUIRED)}")
        seen: dict[str, int] = {}
        for i, h in enumerate(header, 1):
            if h and h in seen:
                raise DataError(f"{path}: line 1: column '{h}' appears twice (fields {seen[h]} and {i})")
            seen[h] = i
        for wrong, right in _WRONG_UNITS.items():
            if wrong in header and right not in header:
                raise DataError(f"{path}: column '{wrong}' is in the wrong unit: the convention is '{right}'")
        missing = [c for c in REQUIRED if c not in header]
        if missing:
            raise DataError(f"{path}: missing column(s) {', '.join(missing)} (have: {', '.join(header)})")
        index = {c: header.index(c) for c in REQUIRED + OPTIONAL if c in header}
        cols: dict[str, list[float]] = {c: [] for c in index}
        lines: list[int] = []
        skipped = 0
        for fields in rows:
            lineno = rows.line_num
            if not fields or all(not f.strip() for f in fields):
                continue
            if len(fields) != len(header):
                short = [h for h in header[len(fields):] if h]
                what = (f"truncated: {len(fields)} of {len(header)} fields (no {', '.join(short)})"
                        if len(fields) < len(header) else f"{len(fields)} fields, the header has {len(header)}")
                raise DataError(f"{path}: line {lineno}: {what}")
            vals = {}
            for c, k in index.items():
                try:
                    vals[c] = _float(fields[k])
                except ValueError:
                    raise DataError(f"{path}: line {lineno}, column {c}: not a number: {fields[k].strip()!r}") from None
                if math.isinf(vals[c]):
                    raise DataError(f"{path}: line {lineno}, column {c}: {fields[k].strip()} is not a finite value"
                                    " (leave the cell empty for a missing one)")
            enc_bad = any(not math.isfinite(vals[c]) for c in ("t_s", "q1_mm", "q2_mm"))
            pose_bad = any(not math.isfinite(vals[c]) for c in ("x_mm", "y_mm", "phi_deg"))
            if enc_bad or (pose_bad and not keep_nan_pose):
                skipped += 1
                continue
            for c in cols:
                cols[c].append(vals[c])
            lines.append(lineno)
    except csv.Error as exc:
        raise DataError(f"{path}: line {rows.line_num}: not a CSV row: {exc}") from None
    arr = {c: np.asarray(v, dtype=float) for c, v in cols.items()}
    t = arr["t_s"]
    line_no = np.asarray(lines, dtype=int)
    if t.size == 0:
        raise DataError(f"{path}: no usable rows ({skipped} skipped for missing or NaN values)")
    if np.any(np.diff(t) < 0):
        i = int(np.argmax(np.diff(t) < 0))
        raise DataError(f"{path}: line {line_no[i + 1]}: rows are not in time order (t_s decreases after sample {i + 1})")
    q = np.column_stack([arr["q1_mm"], arr["q2_mm"]])
    finite_pose = np.isfinite(arr["x_mm"])
    if finite_pose.any() and np.nanmax(np.abs(arr["phi_deg"])) <= math.pi + 1e-9 and np.nanmax(np.abs(q)) > 1.0:
        notes = ("phi_deg never exceeds pi although the tendons move more than 1 mm: check it is in degrees",)
    else:
        notes = ()
    T = np.column_stack([arr["T1_N"], arr["T2_N"]]) if "T1_N" in arr and "T2_N" in arr else None
    if T is not None and np.isfinite(T).any() and not np.isfinite(T).all():
        i, j = np.argwhere(~np.isfinite(T))[0]
        raise DataError(f"{path}: line {line_no[i]}, column T{j + 1}_N: empty while other rows have tension readings"
                        " (a calibration would have to drop every tension): fill it or leave the row out")
    data = MeasuredData(
        t, q, arr["x_mm"], arr["y_mm"], arr["phi_deg"], arr.get("rot_deg"), arr.get("ins_mm"), T,
        str(path), skipped, notes, line_no,
    )
    check_bounds(data, bounds or DataBounds())
    return data


def check_bounds(data: MeasuredData, bounds: DataBounds) -> None:
    """Refuse the first value beyond ``bounds`` (NaN cells are missing values, not checked).

    The error names the file, the line (``data.lines``; else the sample), the column, the
    value and the bound with where it comes from.
    """
    src = data.source or "measured data"
    q_lo, q_hi = bounds.q_mm
    T_max = np.asarray(bounds.tension_N, dtype=float)
    checks = [
        ("t_s", data.t_s, lambda v: np.abs(v) > bounds.t_s, f"beyond {bounds.t_s:g} s"),
        ("q1_mm", data.q_mm[:, 0], lambda v: (v < q_lo) | (v > q_hi), f"outside the stroke [{q_lo:g}, {q_hi:g}] mm"),
        ("q2_mm", data.q_mm[:, 1], lambda v: (v < q_lo) | (v > q_hi), f"outside the stroke [{q_lo:g}, {q_hi:g}] mm"),
        ("x_mm", data.x_mm, lambda v: np.abs(v) > bounds.xy_mm, f"beyond the reach of {bounds.xy_mm:g} mm"),
        ("y_mm", data.y_mm, lambda v: np.abs(v) > bounds.xy_mm, f"beyond the reach of {bounds.xy_mm:g} mm"),
        ("phi_deg", data.phi_deg, lambda v: np.abs(v) > bounds.phi_deg, f"beyond +-{bounds.phi_deg:g} deg"),
    ]
    if data.T_N is not None:
        for j in range(data.T_N.shape[1]):
            checks.append((f"T{j + 1}_N", data.T_N[:, j], lambda v, m=T_max[min(j, T_max.size - 1)]: np.abs(v) > m,
                           f"beyond the physical tension bound of {T_max[min(j, T_max.size - 1)]:g} N"))
    for name, col in (("rot_deg", data.rot_deg), ("ins_mm", data.ins_mm)):
        if col is not None:
            checks.append((name, col, lambda v: np.abs(v) > MAX_ABS_ROT_INS, f"beyond {MAX_ABS_ROT_INS:g}"))
    for name, col, bad_of, why in checks:
        v = np.asarray(col, dtype=float)
        with np.errstate(invalid="ignore"):
            bad = np.isfinite(v) & bad_of(v)
        if bad.any():
            i = int(np.argmax(bad))
            where = f"line {data.lines[i]}" if data.lines is not None else f"sample {i + 1}"
            if name in ("q1_mm", "q2_mm") and abs(v[i]) > MAX_ABS_Q_MM:
                why += f": not mm of a catheter drive (um or counts?); the convention is {name} in mm"
            raise DataError(f"{src}: {where}, column {name}: {v[i]:.6g} is {why} ({bounds.source})")


def write_measured(path: str | Path, data: MeasuredData, float_format: str = "%.6f") -> Path:
    """Write measured data in the convention's format (NaN pose written as empty cells)."""
    path = Path(path)
    cols: dict[str, np.ndarray] = {
        "t_s": data.t_s, "q1_mm": data.q_mm[:, 0], "q2_mm": data.q_mm[:, 1],
        "x_mm": data.x_mm, "y_mm": data.y_mm, "phi_deg": data.phi_deg,
    }
    if data.rot_deg is not None:
        cols["rot_deg"] = data.rot_deg
    if data.ins_mm is not None:
        cols["ins_mm"] = data.ins_mm
    if data.T_N is not None:
        cols["T1_N"], cols["T2_N"] = data.T_N[:, 0], data.T_N[:, 1]
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(cols)
        for i in range(len(data.t_s)):
            w.writerow(["" if not np.isfinite(v[i]) else float_format % v[i] for v in cols.values()])
    return path
