"""The planned trajectory: the :class:`Trajectory` type and its CSV file.

``tdscr plan`` writes the file, ``tdscr follow --trajectory`` reads it back. Every planner
builds on this module; it imports none of them.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..conventions import PLAN_DEADBAND_MM, directions_from_sequence, pose3d_from_planar
from ..errors import DataError


PHASES = ("approach", "settle", "follow", "hold")




@dataclass(frozen=True, eq=False)
class Trajectory:
    """A time-stamped plan: inputs ``u`` (K, 4) = q1_mm, q2_mm, rot_deg, ins_mm and the tip
    reference ``ref`` (K, 3) = x_mm, z_mm, phi_deg in the world plane at that row's rot
    (z = y + ins), with its 3-D form ``position_mm`` (K, 3) and unit ``direction`` (K, 3).
    ``s_mm`` is the path arc length (NaN outside a path), ``phase`` a label per row,
    ``segment`` an index of the task's element being served (ring, branch; -1 none),
    ``dirs`` (K, 2) the planned motion direction of each tendon (+1 pulled, -1 released:
    that of its last motion, CONVENTIONS 8), which the MPC keeps (the model's friction
    makes a reversal move the tip: the controller must not reverse a tendon the plan does
    not reverse)."""

    name: str
    t_s: np.ndarray
    u: np.ndarray
    ref: np.ndarray
    position_mm: np.ndarray
    direction: np.ndarray
    s_mm: np.ndarray
    phase: tuple[str, ...]
    segment: np.ndarray
    dirs: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def sample(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """Reference (n, 3) and inputs (n, 4) at the times ``t_s`` (n,), linear between rows, held after the end."""
        t = np.clip(np.asarray(t_s, dtype=float), self.t_s[0], self.t_s[-1])
        ref = np.column_stack([np.interp(t, self.t_s, self.ref[:, j]) for j in range(3)])
        u = np.column_stack([np.interp(t, self.t_s, self.u[:, j]) for j in range(4)])
        return ref, u

    def dirs_at(self, t_s) -> np.ndarray:
        """Planned tendon directions (n, 2) at the times ``t_s``: those of the row in force."""
        idx = np.clip(np.searchsorted(self.t_s, np.asarray(t_s, dtype=float), side="right") - 1, 0, len(self.t_s) - 1)
        return self.dirs[idx]

    def index_at(self, t_s: float) -> int:
        """Row in force at ``t_s`` (the last row at or before it)."""
        return int(np.clip(np.searchsorted(self.t_s, t_s, side="right") - 1, 0, len(self.t_s) - 1))

    def phase_at(self, t_s: float) -> str:
        return self.phase[self.index_at(t_s)]

    def phases_at(self, t_s) -> list[str]:
        """The phase label of the row in force at each of the times ``t_s`` (n,)."""
        idx = np.clip(np.searchsorted(self.t_s, np.asarray(t_s, dtype=float), side="right") - 1, 0, len(self.t_s) - 1)
        return [self.phase[i] for i in np.atleast_1d(idx)]

    def s_at(self, t_s: float) -> float:
        return float(np.interp(t_s, self.t_s, self.s_mm))

    @classmethod
    def from_rows(cls, name: str, *, t_s, u, ref, phase, s_mm=None, segment=None, meta=None) -> "Trajectory":
        """A trajectory from its rows, starting from rest: ``t_s`` (K,) s, ``u`` (K, 4) q1_mm,
        q2_mm, rot_deg, ins_mm, ``ref`` (K, 3) x_mm, z_mm, phi_deg (world plane), ``phase`` (K,)
        labels; ``s_mm`` (default NaN: no path), ``segment`` (default -1). The 3-D reference
        follows from each row's rot (CONVENTIONS), the tendon directions from the order of the
        rows (rule 8, from the straight catheter)."""
        t, u, ref = (np.asarray(v, dtype=float) for v in (t_s, u, ref))
        pos, d = pose3d_from_planar(ref[:, 0], np.zeros(len(t)), ref[:, 2], u[:, 2], ref[:, 1])
        seg = np.full(len(t), -1, dtype=int) if segment is None else np.asarray(segment, dtype=int)
        s = np.full(len(t), np.nan) if s_mm is None else np.asarray(s_mm, dtype=float)
        dirs = directions_from_sequence(np.vstack([np.zeros((1, 2)), u[:, :2]]), deadband_mm=PLAN_DEADBAND_MM)[1:]
        return cls(name, t, u, ref, pos, d, s, tuple(phase), seg, dirs, dict(meta or {}))


_COLUMNS = ("t_s", "phase", "segment", "s_mm", "q1_mm", "q2_mm", "rot_deg", "ins_mm", "dir1", "dir2", "x_mm", "z_mm",
            "phi_deg", "X_mm", "Y_mm", "Z_mm", "dX", "dY", "dZ")


def write_trajectory(traj: Trajectory, path: str | Path) -> Path:
    """CSV: ``# key: value`` header lines (meta), then one row per knot (columns in _COLUMNS)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        f.write("# tdscr trajectory\n")
        f.write(f"# name: {traj.name}\n")
        for k, v in traj.meta.items():
            f.write(f"# {k}: {v}\n")
        w = csv.writer(f, lineterminator="\n")
        w.writerow(_COLUMNS)
        for i in range(len(traj.t_s)):
            w.writerow([f"{traj.t_s[i]:.6f}", traj.phase[i], int(traj.segment[i]), f"{traj.s_mm[i]:.6f}",
                        *(f"{v:.9f}" for v in traj.u[i]), int(traj.dirs[i, 0]), int(traj.dirs[i, 1]),
                        *(f"{v:.9f}" for v in traj.ref[i]),
                        *(f"{v:.9f}" for v in traj.position_mm[i]), *(f"{v:.12f}" for v in traj.direction[i])])
    return path


def read_trajectory(path: str | Path) -> Trajectory:
    """Read a file written by :func:`write_trajectory`; DataError names what is wrong."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise DataError(f"{path}: cannot read the trajectory: {exc.strerror or exc}") from None
    if not lines or lines[0].strip() != "# tdscr trajectory":
        raise DataError(f"{path}: not a tdscr trajectory file (first line must be '# tdscr trajectory')")
    meta, body = {}, []
    for line in lines[1:]:
        if line.startswith("#"):
            k, _, v = line[1:].partition(":")
            meta[k.strip()] = v.strip()
        elif line.strip():
            body.append(line)
    rows = list(csv.reader(body))
    if not rows or tuple(rows[0]) != _COLUMNS:
        raise DataError(f"{path}: header must be {','.join(_COLUMNS)}")
    data = rows[1:]
    if len(data) < 2:
        raise DataError(f"{path}: a trajectory needs at least two rows")
    try:
        num = np.array([[float(r[i]) for i in range(len(_COLUMNS)) if _COLUMNS[i] != "phase"] for r in data])
    except (ValueError, IndexError) as exc:
        raise DataError(f"{path}: bad number in the trajectory: {exc}") from None
    cols = [c for c in _COLUMNS if c != "phase"]
    get = lambda *names: num[:, [cols.index(n) for n in names]]  # noqa: E731
    t = num[:, 0]
    if not np.all(np.isfinite(get("t_s", "q1_mm", "q2_mm", "rot_deg", "ins_mm", "x_mm", "z_mm", "phi_deg"))):
        raise DataError(f"{path}: non-finite values in the trajectory")
    if np.any(np.diff(t) <= 0):
        raise DataError(f"{path}: t_s must increase from row to row")
    phases = tuple(r[1] for r in data)
    dirs = get("dir1", "dir2").astype(int)
    if not np.all(np.isin(dirs, (-1, 1))):
        raise DataError(f"{path}: dir1, dir2 must be +1 or -1")
    name = meta.pop("name", path.stem)
    return Trajectory(name, t, get("q1_mm", "q2_mm", "rot_deg", "ins_mm"), get("x_mm", "z_mm", "phi_deg"),
                      get("X_mm", "Y_mm", "Z_mm"), get("dX", "dY", "dZ"), num[:, cols.index("s_mm")], phases,
                      num[:, cols.index("segment")].astype(int), dirs, meta)


def make_trajectory(name, t, u, ref, s_mm, phase, segment=None, meta=None) -> Trajectory:
    """Positional form of :meth:`Trajectory.from_rows` (the planners' own)."""
    return Trajectory.from_rows(name, t_s=t, u=u, ref=ref, phase=phase, s_mm=s_mm, segment=segment, meta=meta)
