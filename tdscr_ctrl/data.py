"""Measured data files (CONVENTIONS "Measured data"): one CSV, one row per sample, time order.

Columns: ``t_s, q1_mm, q2_mm, x_mm, y_mm, phi_deg`` (required), ``rot_deg, ins_mm,
T1_N, T2_N`` (optional); header order free, extra columns ignored. Motion direction is
not a column: it follows from the row order. Reading checks units and order and
reports what it had to skip; it never silently drops or reinterprets data.
"""

from __future__ import annotations

import csv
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
MAX_ABS_Q_MM = 50.0  # a tendon stroke beyond this is not mm of a catheter drive
MAX_ABS_XY_MM = 2000.0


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

    def __len__(self) -> int:
        return int(self.t_s.size)

    def take(self, idx) -> "MeasuredData":
        """Rows ``idx`` (boolean mask or index array, kept in time order)."""
        sel = lambda a: None if a is None else a[idx]  # noqa: E731
        return MeasuredData(
            self.t_s[idx], self.q_mm[idx], self.x_mm[idx], self.y_mm[idx], self.phi_deg[idx],
            sel(self.rot_deg), sel(self.ins_mm), sel(self.T_N), self.source, self.skipped_rows, self.notes,
        )

    def pose(self) -> np.ndarray:
        return np.column_stack([self.x_mm, self.y_mm, self.phi_deg])


def _float(v: str) -> float:
    v = v.strip()
    if v == "" or v.lower() in ("nan", "na", "none", "null"):
        return math.nan
    return float(v)


def read_measured(path: str | Path, *, keep_nan_pose: bool = False) -> MeasuredData:
    """Read and validate a measured-data CSV.

    Rows with a missing or non-finite encoder or time value are skipped and counted.
    Rows whose camera pose is missing (a dropout) are skipped and counted unless
    ``keep_nan_pose`` (then the pose stays NaN, the encoders are used). Raises
    :class:`DataError` naming the file, the row or column, and the problem.
    """
    path = Path(path)
    try:
        f = open(path, newline="")
    except OSError as exc:
        raise DataError(f"{path}: cannot read: {exc.strerror or exc}") from None
    with f:
        reader = csv.DictReader(f)
        header = [h.strip() for h in (reader.fieldnames or [])]
        if not header:
            raise DataError(f"{path}: empty file, expected a header with {', '.join(REQUIRED)}")
        for wrong, right in _WRONG_UNITS.items():
            if wrong in header and right not in header:
                raise DataError(f"{path}: column '{wrong}' is in the wrong unit: the convention is '{right}'")
        missing = [c for c in REQUIRED if c not in header]
        if missing:
            raise DataError(f"{path}: missing column(s) {', '.join(missing)} (have: {', '.join(header)})")
        cols = {c: [] for c in REQUIRED + OPTIONAL if c in header}
        skipped = 0
        for lineno, row in enumerate(reader, start=2):
            row = {(k or "").strip(): v for k, v in row.items()}
            try:
                vals = {c: _float(row.get(c) or "") for c in cols}
            except ValueError as exc:
                raise DataError(f"{path}: line {lineno}: not a number: {exc}") from None
            enc_bad = any(not math.isfinite(vals[c]) for c in ("t_s", "q1_mm", "q2_mm"))
            pose_bad = any(not math.isfinite(vals[c]) for c in ("x_mm", "y_mm", "phi_deg"))
            if enc_bad or (pose_bad and not keep_nan_pose):
                skipped += 1
                continue
            for c in cols:
                cols[c].append(vals[c])
    arr = {c: np.asarray(v, dtype=float) for c, v in cols.items()}
    t = arr["t_s"]
    if t.size == 0:
        raise DataError(f"{path}: no usable rows ({skipped} skipped for missing or NaN values)")
    if np.any(np.diff(t) < 0):
        i = int(np.argmax(np.diff(t) < 0))
        raise DataError(f"{path}: rows are not in time order (t_s decreases after sample {i + 1})")
    q = np.column_stack([arr["q1_mm"], arr["q2_mm"]])
    if np.max(np.abs(q)) > MAX_ABS_Q_MM:
        raise DataError(
            f"{path}: tendon displacements up to {np.max(np.abs(q)):.4g} mm: not mm of a catheter drive "
            f"(um or counts?); the convention is q1_mm, q2_mm in mm"
        )
    finite_pose = np.isfinite(arr["x_mm"])
    if finite_pose.any() and np.nanmax(np.abs(np.r_[arr["x_mm"], arr["y_mm"]])) > MAX_ABS_XY_MM:
        raise DataError(f"{path}: tip positions beyond {MAX_ABS_XY_MM} mm: wrong unit? x_mm, y_mm are mm")
    if finite_pose.any() and np.nanmax(np.abs(arr["phi_deg"])) <= math.pi + 1e-9 and np.nanmax(np.abs(q)) > 1.0:
        notes = ("phi_deg never exceeds pi although the tendons move more than 1 mm: check it is in degrees",)
    else:
        notes = ()
    T = np.column_stack([arr["T1_N"], arr["T2_N"]]) if "T1_N" in arr and "T2_N" in arr else None
    return MeasuredData(
        t, q, arr["x_mm"], arr["y_mm"], arr["phi_deg"], arr.get("rot_deg"), arr.get("ins_mm"), T,
        str(path), skipped, notes,
    )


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
