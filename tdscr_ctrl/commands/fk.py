"""``tdscr fk --model MODEL --in FILE.csv --out OUT.csv``: forward kinematics on a CSV of tendon inputs.

Input columns ``q1_mm, q2_mm, dir1, dir2`` (as in shared/reference/*.csv; other columns are
kept). Output: the same rows and columns plus ``x_mm, y_mm, phi_deg, T1_N, T2_N`` (replaced
when the input already has them), computed by the model under displacement control.
"""

from __future__ import annotations

import csv
import io
import sys
from pathlib import Path

import numpy as np

from ..data import read_csv_text
from ..description import load_description
from ..errors import DataError, InputError
from ..model import build_model
from ..outputs import staged_file
from ._options import model_path

IN_COLUMNS = ("q1_mm", "q2_mm", "dir1", "dir2")
OUT_COLUMNS = ("x_mm", "y_mm", "phi_deg", "T1_N", "T2_N")


def read_inputs(path: Path, q_range_mm: tuple[float, float]):
    """Rows (as dicts, column order) and the (N, 2) q_mm and dirs arrays; a DataError naming the file,
    the line and the column on anything unusable (a q outside ``q_range_mm``, the catheter's stroke)."""


    reader = csv.reader(io.StringIO(read_csv_text(path), newline=""))
    try:
        header = [h.strip() for h in next(reader, [])]
        for i, h in enumerate(header):
            if h and h in header[:i]:
                raise DataError(f"{path}: line 1: column '{h}' appears twice")
        missing = [c for c in IN_COLUMNS if c not in header]
        if missing:
            raise DataError(f"{path}: missing column(s) {', '.join(missing)} (need {', '.join(IN_COLUMNS)}; "
                            f"found {', '.join(header) or 'no header'})")
        rows, lines = [], []
        for fields in reader:
            if not any(f.strip() for f in fields):
                continue
            if len(fields) != len(header):
                raise DataError(f"{path}: line {reader.line_num}: {len(fields)} fields, the header has {len(header)}")
            rows.append(dict(zip(header, fields)))
            lines.append(reader.line_num)
    except csv.Error as exc:
        raise DataError(f"{path}: line {reader.line_num}: not a CSV row: {exc}") from None
    if not rows:
        raise DataError(f"{path}: no data rows")
    lo, hi = q_range_mm
    q = np.empty((len(rows), 2))
    d = np.empty((len(rows), 2), dtype=int)
    for i, (r, line) in enumerate(zip(rows, lines)):
        for j, c in enumerate(("q1_mm", "q2_mm")):
            try:
                v = float(r[c])
            except ValueError:
                raise DataError(f"{path}: line {line}, column {c}: {r[c]!r} is not a number") from None
            if not np.isfinite(v):
                raise DataError(f"{path}: line {line}, column {c}: {r[c]} is not finite")
            if not lo <= v <= hi:
                raise DataError(f"{path}: line {line}, column {c}: {v:g} mm is outside the stroke [{lo:g}, {hi:g}] mm")
            q[i, j] = v
        for j, c in enumerate(("dir1", "dir2")):
            try:
                v = float(r[c])
            except ValueError:
                raise DataError(f"{path}: line {line}, column {c}: {r[c]!r} is not a number") from None
            if v not in (-1.0, 1.0):
                raise DataError(f"{path}: line {line}, column {c}: {r[c]!r} must be +1 (pulled) or -1 (released)")
            d[i, j] = int(v)
    return header, rows, q, d


def run(args) -> int:
    out = Path(args.out)
    if not out.parent.exists():
        raise InputError(f"--out: the directory {out.parent} does not exist")

    desc = load_description(model_path(args))
    header, rows, q, d = read_inputs(Path(args.inp), desc.limits.q_mm)
    model = build_model(desc, args.variant)
    if model.nseg != 2:
        raise InputError(f"{desc.name} has {model.nseg} segment(s); tdscr fk takes two-segment catheters")
    res = model.tip_pose(q, d)
    worst = float(np.max(np.abs(res["q_residual_mm"])))
    if worst > 1e-9:
        print(f"tdscr fk: warning: displacement inversion residual up to {worst:.2e} mm", file=sys.stderr)
    qb = desc.q_bend_limit_mm()
    beyond = int(np.sum(np.any(np.abs(q) > qb + 1e-12, axis=1)))
    if beyond:
        print(f"tdscr fk: warning: {beyond} row(s) bend a segment beyond its {desc.bending_limit_deg:g} deg limit "
              f"(|q| > {qb:.4f} mm); computed anyway", file=sys.stderr)
    cols = header + [c for c in OUT_COLUMNS if c not in header]
    values = {"x_mm": res["x_mm"], "y_mm": res["y_mm"], "phi_deg": res["phi_deg"],
              "T1_N": res["T_N"][:, 0], "T2_N": res["T_N"][:, 1]}
    with staged_file(out) as tmp, open(tmp, "w", newline="") as f:  # OUT.csv appears only when complete
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        for i, r in enumerate(rows):
            row = dict(r)
            for c, v in values.items():
                row[c] = f"{float(v[i]):.9f}"
            w.writerow(row)
    print(f"tdscr fk: {len(rows)} rows, model {desc.name} ({args.variant}) -> {out}")
    return 0
