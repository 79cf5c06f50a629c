"""Offline trajectory optimisation: a task -> a time-stamped actuator trajectory the loop follows.

Data flow (:func:`plan_path`)::

    PathTask ──time law (speed, ramps)──> reference (x, z, heading) at the knots
       └─ IK at every knot (solve_ik, warm-started along the path) ──> q, ins: the warm start
    warm start ──┬─> linearise the model at every knot (mpc.Linearizer: model.jac_tau)  <──┐
                 └─> Opti + Ipopt: tip error, heading (soft), smoothness; position, rate,   │
                     acceleration, tension and bending limits ──> new plan ─── until the ──┘
                                                                   true model agrees
    plan ──exact model (model.tip_pose)──> planned tip, errors ──> Trajectory (+ approach, settle, hold)

Why sequential linearisation, not one Opti problem over the full model: the tip pose
goes through the 80-cell chain with the improved propagation (a Newton solve per cell),
whose exact Hessian costs ~3 ms per knot in CasADi (measured: 0.4 s per Ipopt iteration
for 118 knots, 20-50 s per plan; the SX-expanded problem takes 30 s to build). The
trajectory problem with the model linearised at the current plan is a convex QP over
the actuator trajectories that Opti + Ipopt solve in a fraction of a second; the
linearisation (exact Jacobians, the same ones the MPC uses) is refreshed at the new
plan until the true model's tip pose agrees with the linear prediction to
``agree_tol_mm`` (2-4 rounds from the IK warm start). A trust region keeps each round
where the linearisation holds. The returned errors are those of the true model.

The trajectory starts from the plant's rest state (straight catheter, all drives at 0):
an *approach* (minimum-jerk in actuator space at a fraction of the rate limits), a
*settle* dwell at the start of the path, the *follow* phase (the optimised knots) and a
final *hold*. Only the follow phase is scored by the loop.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import casadi as ca
import numpy as np

from .conventions import directions_from_sequence, planar_from_pose3d, pose3d_from_planar
from .errors import DataError, InputError, SolverError
from .model.catheter import CatheterModel

PHASES = ("approach", "settle", "follow", "hold")
DIRECTION_DEADBAND_MM = 1e-6  #: planned motion below this does not change a tendon's planned direction
REVERSAL_MIN_MOVE_MM = 0.005  #: a planned reversal moves the tendon back at least this much (> the loop's 1.5 um deadband)
APPROACH_OVERSHOOT_MM = 0.3  #: the approach ends moving the way the path starts: past the start by this, then back


@dataclass(frozen=True)
class TrajoptSettings:
    """Settings of the planner (mm, deg, s). Acceleration limits are not in the description:
    they are ASSUMED here (a small lead-screw servo), and so are the fractions of the rate limits."""

    knot_dt_s: float = 0.1
    weight_position: float = 1.0  # 1/mm^2
    weight_heading: float = 1e-4  # 1/deg^2: 1 deg counts as 0.01 mm (the heading is soft, the corridor is not)
    weight_tangential: float = 0.05  # 1/mm^2, paths only: error along the path tangent (weight_position: across it)
    weight_acceleration: float = 1e-6  # 1/(unit/s^2)^2 of q, rot, ins
    q_acc_mm_s2: float = 25.0  # ASSUMED
    rot_acc_deg_s2: float = 300.0  # ASSUMED
    ins_acc_mm_s2: float = 100.0  # ASSUMED
    rate_fraction: float = 0.9  # of the description's rate limits
    limit_margin: float = 0.95  # of the description's tendon stroke, bending and tension limits
    stroke_margin: float = 1.0  # mm (ins) / deg (rot) kept from the ends of the insertion and rotation strokes
    corner_blend_mm: float = 6.0  # the heading reference ramps over this length at a corner
    corner_slow_per_90deg: float = 0.5  # speed lowered by this fraction per 90 deg of corner (0: constant speed)
    corner_slow_width_mm: float = 6.0  # ... recovering over about this length of path either side
    ramp_s: float = 0.5  # speed ramps at the start and end of the path
    approach_rate_fraction: float = 0.4  # mean speed of the approach, as a fraction of the rates
    settle_s: float = 1.5  # dwell at the path's start before following (the filter converges)
    hold_s: float = 0.5  # dwell at the end
    trust_mm: float = 5.0  # trust region of one linearisation round (tendon mm; ins: 5 x)
    min_run_mm: float = 60.0  # a tendon keeps its direction for at least this much path (shorter runs are merged)
    reversal_window_mm: float = 30.0  # a reversal may move this far along the path to where its jump is smallest
    reversal_drop_mm: float = 1.0  # a reversal whose smallest jump across the path is larger is not made (tendon held)
    reversal_refine: bool = True  # place the reversals again at the optimised plan (and optimise again if one moves)
    max_rounds: int = 6
    agree_tol_mm: float = 1e-3  # stop when the true model agrees with the linear prediction
    ipopt_max_iter: int = 300
    ipopt_tol: float = 1e-8
    print_level: int = 0

    def __post_init__(self) -> None:
        for name in ("knot_dt_s", "weight_position", "q_acc_mm_s2", "rot_acc_deg_s2", "ins_acc_mm_s2",
                     "rate_fraction", "limit_margin", "trust_mm", "agree_tol_mm", "approach_rate_fraction"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"TrajoptSettings.{name} must be > 0, got {v!r}")
        if self.rate_fraction > 1 or self.limit_margin > 1 or self.approach_rate_fraction > 1:
            raise InputError("TrajoptSettings: fractions of limits must be <= 1")
        if self.max_rounds < 1:
            raise InputError("TrajoptSettings.max_rounds must be >= 1")

    def to_dict(self) -> dict:
        return asdict(self)


# ---- the trajectory ---------------------------------------------------------------------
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
        dirs = directions_from_sequence(np.vstack([np.zeros((1, 2)), u[:, :2]]), deadband_mm=DIRECTION_DEADBAND_MM)[1:]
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


def first_motion_directions(q_mm: np.ndarray, deadband_mm: float = 1e-6) -> np.ndarray:
    """Direction of each tendon's first motion along a sequence (N, 2) (+1 when it never moves)."""
    dq = np.diff(np.asarray(q_mm, dtype=float), axis=0)
    out = np.ones(dq.shape[1], dtype=int)
    for j in range(dq.shape[1]):
        moving = np.flatnonzero(np.abs(dq[:, j]) > deadband_mm)
        if moving.size:
            out[j] = 1 if dq[moving[0], j] > 0 else -1
    return out


def sequence_directions(q_mm: np.ndarray, initial: np.ndarray, deadband_mm: float = 1e-6) -> np.ndarray:
    """Directions along a sequence that starts moving with ``initial`` (rule 8 thereafter)."""
    return directions_from_sequence(q_mm, deadband_mm=deadband_mm, initial=np.asarray(initial, dtype=int))


# ---- pieces shared by the planners ---------------------------------------------------------
def min_jerk(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """n+1 rows from a to b along the minimum-jerk profile 10 r^3 - 15 r^4 + 6 r^5."""
    r = np.linspace(0.0, 1.0, n + 1)[:, None]
    w = 10 * r**3 - 15 * r**4 + 6 * r**5
    return a + (b - a) * w


def move_duration_s(du: np.ndarray, rates: np.ndarray, fraction: float, minimum_s: float = 0.2) -> float:
    """Duration of a minimum-jerk move of ``du`` (4,) whose peak speed (1.875 x mean) stays within fraction x rates."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(rates > 0, 1.875 * np.abs(du) / (fraction * rates), 0.0)
    return max(minimum_s, float(np.max(t)))


def approach_via(model: CatheterModel, u_from: np.ndarray, u_to: np.ndarray, dirs_to, margin: float,
                 play_mm=None, dirs_from=None) -> np.ndarray | None:
    """The point a move from ``u_from`` to ``u_to`` (4,) must pass for each tendon to arrive
    with the direction ``dirs_to`` (2,) (CONVENTIONS 8: that of its last motion; an IK
    solution may need the other one, :func:`tdscr_ctrl.ik.solve_ik_any_directions`), or None
    if the straight move gives them (a tendon that does not move keeps ``dirs_from``, by default
    the straight catheter's at ``u_from``). A tendon whose move runs the other way goes past its
    target and comes back by ``play_mm`` (per tendon; default: the description's calibrated
    backlash, else :data:`tdscr_ctrl.estimation.REVERSAL_PLAY_MAX_MM`, the assumed bound on an
    unknown drive play, so that the friction really flips), or as much of it as lies inside
    ``margin`` of the stroke, bending and tension limits. Raises InputError if no room is left."""
    from .conventions import PULL, RELEASE, initial_direction
    from .errors import InputError
    from .estimation import REVERSAL_PLAY_MAX_MM
    from .model.effects import DriveEffects
    from .mpc import InputLimits

    u_from, u_to = np.asarray(u_from, dtype=float), np.asarray(u_to, dtype=float)
    want = np.asarray(dirs_to, dtype=float)
    step = u_to[:2] - u_from[:2]
    has = initial_direction(u_from[:2]) if dirs_from is None else np.asarray(dirs_from, dtype=float)
    comes = np.where(step > 0, PULL, np.where(step < 0, RELEASE, has))
    wrong = comes != want
    if not wrong.any():
        return None
    desc = model.desc
    if play_mm is None:
        b = DriveEffects.of(desc).backlash_mm
        play_mm = np.where(b > 0, b, REVERSAL_PLAY_MAX_MM)
    full = np.where(wrong, np.asarray(play_mm, dtype=float) + 2e-3, 0.0)  # (+ 2 encoder counts of deadband)
    lim = InputLimits.of(desc, margin)  # stroke and bending (q), tension and bending (model), scaled by the margin
    lo, hi = lim.lo[:2], lim.hi[:2]
    arrive = np.where(wrong, -want, want)  # the point past the target is reached moving the other way

    def point(f: float) -> np.ndarray:
        u = u_to.copy()
        u[:2] = u_to[:2] - want * full * f
        return u

    def inside(u: np.ndarray) -> bool:
        out = model.tip_pose(u[:2], arrive)
        return bool(np.all((u[:2] >= lo) & (u[:2] <= hi))
                    and np.all(np.abs(out["total_angle_deg"]) <= lim.bend_deg)
                    and np.all(np.abs(out["T_N"]) <= lim.tension_N))

    if inside(point(1.0)):
        return point(1.0)
    a, b = 0.0, 1.0  # the largest share of the play that fits: bisection
    for _ in range(14):
        c = 0.5 * (a + b)
        a, b = (c, b) if inside(point(c)) else (a, c)
    if np.any(full[wrong] * a <= 2e-3):
        raise InputError(f"cannot arrive at q = {u_to[:2]} mm with directions {want}: no room to go past it within "
                         f"{margin:.0%} of the limits")
    return point(a)


def model_reference(model: CatheterModel, u: np.ndarray, dirs: np.ndarray, p=None) -> np.ndarray:
    """The controller model's tip (K, 3) x_mm, z_mm = y + ins, phi_deg for inputs u (K, 4)."""
    out = model.tip_pose(u[:, :2], dirs, p)
    return np.column_stack([out["x_mm"], out["y_mm"] + u[:, 3], out["phi_deg"]])


def rates_of(model: CatheterModel) -> np.ndarray:
    lim = model.desc.limits
    return np.array([lim.q_rate_mm_s, lim.q_rate_mm_s, lim.rot_rate_deg_s, lim.ins_rate_mm_s])


# ---- path time law ------------------------------------------------------------------------
def _ramp_duration_s(length_mm: float, speed_mm_s: float, ramp_s: float) -> float:
    """Duration of each speed ramp (s): ``ramp_s``, or less on a path too short for two."""
    return min(ramp_s, length_mm / speed_mm_s)


def _ramp_acceleration(length_mm: float, speed_mm_s: float, ramp_s: float) -> float:
    """Acceleration of the speed ramps (mm/s^2; inf without ramps), shared by both time laws."""
    ramp = _ramp_duration_s(length_mm, speed_mm_s, ramp_s)
    return speed_mm_s / ramp if ramp > 0 else math.inf


def corner_time_law(length_mm: float, speed_mm_s: float, ramp_s: float, dt_s: float,
                    corners: list[tuple[float, float]], slow_fraction_per_90deg: float,
                    slow_width_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Knot times and arc lengths of :func:`path_time_law` with the speed lowered at each
    corner (arc length mm, heading jump deg): by ``slow_fraction_per_90deg`` x |jump| / 90 deg
    (at most 90 %) at the corner, recovering in a Gaussian of half-width ``slow_width_mm``.
    A tip turns fastest at a corner (the tendons move most per mm of path there), where the
    filter's model error changes fastest too."""
    if not corners or slow_fraction_per_90deg <= 0:
        return path_time_law(length_mm, speed_mm_s, ramp_s, dt_s)
    s = np.linspace(0.0, length_mm, max(2000, int(length_mm / 0.01)) + 1)
    a = _ramp_acceleration(length_mm, speed_mm_s, ramp_s)
    v = np.minimum(speed_mm_s, np.sqrt(2.0 * a * np.minimum(s, length_mm - s)))  # the ramps of path_time_law
    f = np.ones_like(s)
    for s_c, jump in corners:
        depth = min(0.9, slow_fraction_per_90deg * abs(jump) / 90.0)
        f = np.minimum(f, 1.0 - depth * np.exp(-(((s - s_c) / slow_width_mm) ** 2)))
    v = v * f
    vm = 0.5 * (v[1:] + v[:-1])
    dt_seg = np.diff(s) / np.maximum(vm, 1e-9)
    t = np.concatenate([[0.0], np.cumsum(dt_seg)])
    n = max(2, int(math.ceil(t[-1] / dt_s)))
    tk = np.linspace(0.0, t[-1], n + 1)
    return tk, np.clip(np.interp(tk, t, s), 0.0, length_mm)


def path_time_law(length_mm: float, speed_mm_s: float, ramp_s: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Knot times (from 0) and arc lengths: constant speed with linear speed ramps of ``ramp_s`` at both ends."""
    ramp = _ramp_duration_s(length_mm, speed_mm_s, ramp_s)
    T = length_mm / speed_mm_s + ramp  # each ramp costs half its duration at full speed
    n = max(2, int(math.ceil(T / dt_s)))
    t = np.linspace(0.0, T, n + 1)
    s = np.empty_like(t)
    a = _ramp_acceleration(length_mm, speed_mm_s, ramp_s)
    for i, ti in enumerate(t):
        if ti < ramp:
            s[i] = 0.5 * a * ti**2
        elif ti > T - ramp:
            s[i] = length_mm - 0.5 * a * (T - ti) ** 2
        else:
            s[i] = 0.5 * a * ramp**2 + speed_mm_s * (ti - ramp)
    return t, np.clip(s, 0.0, length_mm)


# ---- the optimisation ---------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PlanResult:
    """Result of a plan: the trajectory, how the solver did, and the true model's errors over the follow phase."""

    trajectory: Trajectory
    status: str
    rounds: int
    ipopt_iterations: int
    solve_time_s: float  # whole plan: IK warm start + optimisation + exact evaluation
    ik_time_s: float
    opt_time_s: float
    max_position_error_mm: float  # planned tip (true model) vs the reference point
    max_centre_distance_mm: float  # planned tip vs the path's centre line (path tasks)
    max_heading_error_deg: float
    rms_heading_error_deg: float
    ik_unreachable: int
    notes: tuple[str, ...] = ()
    task: object = None  # the task planned (tdscr_ctrl.api.plan sets it; the loop scores and follows by it)


class _LinearisedProblem:
    """The Opti problem of one linearisation round, built once for K knots and re-solved with new parameters."""

    def __init__(self, model: CatheterModel, K: int, dt_s: float, settings: TrajoptSettings, rot_free: bool,
                 contour: bool = False):
        self.K, st = K, settings
        lim = model.desc.limits
        m = st.limit_margin
        o = ca.Opti()
        U = o.variable(4, K)  # q1, q2, rot, ins
        self.U = U
        self.P_x0 = o.parameter(3, K)  # model pose (x, y, phi) at the linearisation point
        self.P_J = o.parameter(6, K)  # dpose/dq, column-major 3x2 per knot
        self.P_q0 = o.parameter(2, K)
        self.P_T0 = o.parameter(2, K)
        self.P_JT = o.parameter(4, K)
        self.P_b0 = o.parameter(2, K)
        self.P_Jb = o.parameter(4, K)
        self.P_ref = o.parameter(3, K)
        self.P_rot = o.parameter(1, K)
        self.P_start = o.parameter(4, 1)  # the knot before the first (at rest there)
        self.P_trust_lo = o.parameter(4, K)
        self.P_trust_hi = o.parameter(4, K)
        self.P_w = o.parameter(1, K)  # per-knot tracking weight (1; 0 to drop a knot)
        self.P_dir = o.parameter(2, K)  # planned direction of each tendon's move into knot k
        self.P_minmove = o.parameter(2, K)  # least move that way into knot k (a planned reversal must happen)
        self.P_tan = o.parameter(2, K)  # unit path tangent (x, z) at each knot (contouring)
        dq = U[:2, :] - self.P_q0
        x = self.P_x0[0, :] + self.P_J[0, :] * dq[0, :] + self.P_J[3, :] * dq[1, :]
        y = self.P_x0[1, :] + self.P_J[1, :] * dq[0, :] + self.P_J[4, :] * dq[1, :]
        phi = self.P_x0[2, :] + self.P_J[2, :] * dq[0, :] + self.P_J[5, :] * dq[1, :]
        z = y + U[3, :]
        self.pred = ca.vertcat(x, z, phi)
        e = self.pred - self.P_ref
        if contour:  # across the path: the corridor; along it: the time law, which may give a little
            e_t = self.P_tan[0, :] * e[0, :] + self.P_tan[1, :] * e[1, :]
            e_n = self.P_tan[1, :] * e[0, :] - self.P_tan[0, :] * e[1, :]
            cost = ca.sum2(self.P_w * (st.weight_position * e_n**2 + st.weight_tangential * e_t**2))
        else:
            cost = st.weight_position * ca.sum2(self.P_w * (e[0, :] ** 2 + e[1, :] ** 2))
        cost += st.weight_heading * ca.sum2(self.P_w * e[2, :] ** 2)
        Uext = ca.horzcat(self.P_start, self.P_start, U)  # at rest before the first knot
        acc = (Uext[:, 2:] - 2 * Uext[:, 1:-1] + Uext[:, :-2]) / dt_s**2
        cost += st.weight_acceleration * ca.sumsqr(acc)
        o.minimize(cost)
        qlo, qhi = (v * m for v in model.desc.q_range_mm())
        o.subject_to(o.bounded(qlo, U[:2, :], qhi))
        ilo, ihi = lim.ins_mm
        o.subject_to(o.bounded(ilo + st.stroke_margin, U[3, :], ihi - st.stroke_margin))
        if rot_free:
            rlo, rhi = lim.rot_deg
            o.subject_to(o.bounded(rlo + st.stroke_margin, U[2, :], rhi - st.stroke_margin))
        else:
            o.subject_to(U[2, :] == self.P_rot)
        rate = rates_of(model) * st.rate_fraction * dt_s
        accl = np.array([st.q_acc_mm_s2, st.q_acc_mm_s2, st.rot_acc_deg_s2, st.ins_acc_mm_s2])
        vel = Uext[:, 2:] - Uext[:, 1:-1]
        for i in range(4):
            if rot_free or i != 2:
                o.subject_to(o.bounded(-rate[i], vel[i, :], rate[i]))
                o.subject_to(o.bounded(-accl[i], acc[i, :], accl[i]))
        o.subject_to(ca.vec(self.P_dir * vel[:2, :] - self.P_minmove) >= 0)  # the tendons move only the planned way
        T = self.P_T0 + ca.vertcat(self.P_JT[0, :] * dq[0, :] + self.P_JT[2, :] * dq[1, :],
                                   self.P_JT[1, :] * dq[0, :] + self.P_JT[3, :] * dq[1, :])
        Tl = np.asarray(lim.tension_N[:2], dtype=float)[:, None] * m
        o.subject_to(o.bounded(-Tl, T, Tl))
        b = self.P_b0 + ca.vertcat(self.P_Jb[0, :] * dq[0, :] + self.P_Jb[2, :] * dq[1, :],
                                   self.P_Jb[1, :] * dq[0, :] + self.P_Jb[3, :] * dq[1, :])
        bl = math.radians(model.desc.bending_limit_deg) * m
        o.subject_to(o.bounded(-bl, b, bl))
        o.subject_to(o.bounded(self.P_trust_lo, U, self.P_trust_hi))
        o.solver("ipopt", {"print_time": False}, {
            "print_level": st.print_level, "max_iter": st.ipopt_max_iter, "tol": st.ipopt_tol,
            "sb": "yes", "mu_strategy": "adaptive",
        })
        self.opti = o

    def solve(self, lin: dict, ref: np.ndarray, rot: np.ndarray, u0: np.ndarray, start: np.ndarray,
              trust: np.ndarray, weights: np.ndarray, dirs: np.ndarray, tangent: np.ndarray | None = None):
        o = self.opti
        o.set_value(self.P_tan, np.zeros((2, self.K)) if tangent is None else np.asarray(tangent, dtype=float).T)
        o.set_value(self.P_dir, np.asarray(dirs, dtype=float).T)
        o.set_value(self.P_minmove, reversal_moves(dirs).T)
        o.set_value(self.P_x0, lin["pose"].T)
        o.set_value(self.P_J, np.stack([lin["J"][:, 0, 0], lin["J"][:, 1, 0], lin["J"][:, 2, 0],
                              lin["J"][:, 0, 1], lin["J"][:, 1, 1], lin["J"][:, 2, 1]]))
        o.set_value(self.P_q0, u0[:, :2].T)
        o.set_value(self.P_T0, lin["T"].T)
        o.set_value(self.P_JT, np.stack([lin["JT"][:, 0, 0], lin["JT"][:, 1, 0], lin["JT"][:, 0, 1], lin["JT"][:, 1, 1]]))
        o.set_value(self.P_b0, lin["b"].T)
        o.set_value(self.P_Jb, np.stack([lin["Jb"][:, 0, 0], lin["Jb"][:, 1, 0], lin["Jb"][:, 0, 1], lin["Jb"][:, 1, 1]]))
        o.set_value(self.P_ref, ref.T)
        o.set_value(self.P_rot, rot.reshape(1, -1))
        o.set_value(self.P_start, start.reshape(4, 1))
        o.set_value(self.P_trust_lo, (u0 - trust).T)
        o.set_value(self.P_trust_hi, (u0 + trust).T)
        o.set_value(self.P_w, weights.reshape(1, -1))
        o.set_initial(self.U, u0.T)
        try:
            sol = o.solve()
            status = "solved"
        except RuntimeError:
            sol = o.debug
            status = str(sol.stats().get("return_status", "failed"))
        stats = sol.stats()
        U = np.asarray(sol.value(self.U)).reshape(4, self.K).T
        pred = np.asarray(sol.value(self.pred)).reshape(3, self.K).T
        return U, pred, status, int(stats.get("iter_count", 0))


def reversal_moves(dirs: np.ndarray) -> np.ndarray:
    """(K, 2) least tendon move into each knot: REVERSAL_MIN_MOVE_MM where the planned direction
    changes (the model's friction flips only when the tendon really moves back, so a plan that
    reverses a tendon on paper but holds it would be scored with a direction it does not have),
    0 elsewhere."""
    d = np.asarray(dirs)
    out = np.zeros(d.shape)
    out[1:] = np.where(d[1:] != d[:-1], REVERSAL_MIN_MOVE_MM, 0.0)
    return out


def _linearise_all(lin_fn, u: np.ndarray, dirs: np.ndarray, p) -> dict:
    """Model linearisation (mpc.Linearizer, SI Jacobians converted) at every knot: SI angles (rad) for the planner."""
    K = len(u)
    out = {"pose": np.empty((K, 3)), "J": np.empty((K, 3, 2)), "T": np.empty((K, 2)), "JT": np.empty((K, 2, 2)),
           "b": np.empty((K, 2)), "Jb": np.empty((K, 2, 2))}
    lin_fn.reset()
    for k in range(K):
        L = lin_fn(u[k, :2], dirs[k], p)
        out["pose"][k] = L.pose
        out["J"][k] = L.J
        out["T"][k] = L.tension_N
        out["JT"][k] = L.dT_dq
        out["b"][k] = np.radians(L.bend_deg)
        out["Jb"][k] = np.radians(L.dbend_dq)
    return out


def direction_plan(dirs: np.ndarray, s_mm: np.ndarray, min_run_mm: float) -> np.ndarray:
    """The tendon directions the plan keeps: runs of one direction shorter than ``min_run_mm``
    of path (the IK flips back and forth where the friction gap makes neither direction
    consistent) are merged into the run before them."""
    out = np.asarray(dirs, dtype=int).copy()
    for j in range(out.shape[1]):
        changed = True
        while changed:
            changed = False
            d = out[:, j]
            starts = np.flatnonzero(np.concatenate([[True], d[1:] != d[:-1]]))
            ends = np.concatenate([starts[1:], [len(d)]])
            for a, b in zip(starts[1:], ends[1:]):  # the first run stays (it sets the approach)
                if s_mm[b - 1] - s_mm[a] < min_run_mm:
                    out[a:b, j] = out[a - 1, j]
                    changed = True
                    break
    return out


def reversal_jumps(model: CatheterModel, u: np.ndarray, dirs: np.ndarray, tendon: int, p=None) -> np.ndarray:
    """(K, 2) jump (x_mm, z_mm) of the model's tip if ``tendon`` (0-based) reversed at each knot:
    tip with that tendon's direction flipped minus tip as planned, at the same inputs (the
    friction of CONVENTIONS 8 flips at once, so this is what the tip does in no time)."""
    flipped = np.array(dirs, dtype=int)
    flipped[:, tendon] *= -1
    a = model_reference(model, u, dirs, p)
    b = model_reference(model, u, flipped, p)
    return b[:, :2] - a[:, :2]


def place_reversals(model: CatheterModel, u: np.ndarray, dirs: np.ndarray, s_mm: np.ndarray, tangent: np.ndarray,
                    window_mm: float, drop_mm: float = math.inf,
                    p=None) -> tuple[np.ndarray, list[tuple[int, float, float, float]]]:
    """Move each planned reversal within ``window_mm`` of path to the knot where the model's
    tip jump has the smallest component *across* the path (``tangent`` (K, 2) unit path
    tangents): a jump along the path only changes the progress, one across it leaves the
    corridor's centre. Reversals of one tendon keep their order. A reversal whose smallest
    jump across the path exceeds ``drop_mm`` is not made: the tendon keeps its direction (and
    the other inputs follow the path alone). Returns the new directions and, per reversal,
    (tendon, s before, s after (NaN: dropped), |jump across| there) in mm."""
    out = np.array(dirs, dtype=int)
    moved = []
    nrm = np.column_stack([tangent[:, 1], -tangent[:, 0]])
    for j in range(out.shape[1]):
        revs = list(np.flatnonzero(out[1:, j] != out[:-1, j]) + 1)
        for n, b in enumerate(revs):
            lo_k = revs[n - 1] + 1 if n > 0 else 1
            hi_k = revs[n + 1] - 1 if n + 1 < len(revs) else len(s_mm) - 1
            cand = np.flatnonzero((np.abs(s_mm - s_mm[b]) <= window_mm) & (np.arange(len(s_mm)) >= lo_k)
                                  & (np.arange(len(s_mm)) <= hi_k))
            if cand.size == 0 or out[b, j] == out[b - 1, j]:  # (no longer a reversal: an earlier one was dropped)
                continue
            d_new = out.copy()
            d_new[:, j] = out[b, j]  # the new direction at every candidate knot: the jump is new minus old
            jump = -reversal_jumps(model, u[cand], d_new[cand], j, p)
            across = np.abs(np.sum(jump * nrm[cand], axis=1))
            best = int(cand[np.argmin(across + 1e-9 * np.abs(cand - b))])
            new, old = out[b, j], out[b - 1, j]
            if across.min() > drop_mm:
                end = revs[n + 1] if n + 1 < len(revs) else len(s_mm)
                out[b:end, j] = old
                moved.append((j + 1, float(s_mm[b]), math.nan, float(across.min())))
                continue
            if best < b:
                out[best:b, j] = new
            elif best > b:
                out[b:best, j] = old
            revs[n] = best
            moved.append((j + 1, float(s_mm[b]), float(s_mm[best]), float(across.min())))
    return out, moved


def monotone_projection(q: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """The closest-by-running-extremum sequence that moves each tendon only in its planned direction."""
    out = np.asarray(q, dtype=float).copy()
    for k in range(1, len(out)):
        for j in range(out.shape[1]):
            if dirs[k, j] > 0:
                out[k, j] = max(out[k, j], out[k - 1, j])
            else:
                out[k, j] = min(out[k, j], out[k - 1, j])
    return out


def optimise_knots(model: CatheterModel, ref: np.ndarray, u_warm: np.ndarray, start_u: np.ndarray, dirs: np.ndarray,
                   *, dt_s: float, settings: TrajoptSettings, rot_free: bool = False, p=None,
                   tangent: np.ndarray | None = None, progress: Callable[[str], None] | None = None):
    """Sequentially linearised trajectory optimisation over K knots (module docstring).

    ``ref`` (K, 3) world-plane reference, ``u_warm`` (K, 4) warm start (rot column: the
    rotation to hold when not ``rot_free``), ``start_u`` (4,) the inputs at rest before the
    first knot, ``dirs`` (K, 2) the direction each tendon moves into each knot: the plan
    moves the tendons only that way, and the model is linearised with those directions.
    ``tangent`` (K, 2): unit path tangents (x, z) for contouring (``weight_tangential``
    along them, ``weight_position`` across); None weighs x and z alike.
    Returns (u (K, 4), status, rounds, ipopt iterations).
    """
    from .mpc import Linearizer

    st = settings
    K = len(ref)
    lin_fn = Linearizer(model, newton_max_mm=0.0, compile=False)  # exact: a full solve at every knot
    prob = _LinearisedProblem(model, K, dt_s, st, rot_free, contour=tangent is not None)
    u = u_warm.copy()
    u[:, :2] = monotone_projection(u[:, :2], dirs)
    trust = np.array([st.trust_mm, st.trust_mm, 360.0, 5.0 * st.trust_mm])
    status, rounds, iters = "not run", 0, 0
    pp = model.p_nominal if p is None else p
    for rounds in range(1, st.max_rounds + 1):
        lin = _linearise_all(lin_fn, u, dirs, pp)
        u_new, pred, status, it = prob.solve(lin, ref, u_warm[:, 2], u, start_u, trust, np.ones(K), dirs, tangent)
        iters += it
        if status != "solved":
            raise SolverError(f"trajectory optimisation: Ipopt did not solve round {rounds} ({status})",
                              problem=prob, answer=u_new)
        true = model_reference(model, u_new, dirs, p)
        gap = np.hypot(true[:, 0] - pred[:, 0], true[:, 1] - pred[:, 1]).max()
        step = np.abs(u_new - u).max(axis=0)  # per input: q1, q2 (mm), rot (deg), ins (mm)
        if progress:
            progress(f"  round {rounds}: Ipopt {it} iterations, model vs linear prediction {gap:.2g} mm, "
                     f"largest input change: tendons {step[:2].max():.4f} mm, rotation {step[2]:.3f} deg, "
                     f"insertion {step[3]:.4f} mm")
        u = u_new
        if gap <= st.agree_tol_mm:
            status = "converged"
            break
    else:
        status = f"stopped after {st.max_rounds} rounds"
    return u, status, rounds, iters


def ik_along(model: CatheterModel, x_mm: np.ndarray, phi_deg: np.ndarray, *, p=None):
    """In-plane IK at every point of a sequence, with the tendon directions the motion itself sets.

    The friction of the model makes the tip pose depend on each tendon's direction of
    motion (CONVENTIONS 8), so each point is solved with the directions in force
    (those of the last motion); where the solution moves a tendon against its assumed
    direction, that tendon reverses and the point is solved again with the new direction
    (a *reversal*: the model's tip jumps there unless the tendon travels the friction gap).
    Returns (q (N, 2), y (N,), dirs (N, 2), reversals [(index, tendon, gap_mm)], unreachable).
    """
    from .ik import solve_ik

    n = len(x_mm)
    q, y, dirs = np.zeros((n, 2)), np.zeros(n), np.zeros((n, 2), dtype=int)
    r0 = solve_ik(model, float(x_mm[0]), float(phi_deg[0]), p=p)
    r1 = solve_ik(model, float(x_mm[min(1, n - 1)]), float(phi_deg[min(1, n - 1)]), warm=r0, p=p)
    d = np.where(r1.q_mm - r0.q_mm < 0, -1, 1)
    r = solve_ik(model, float(x_mm[0]), float(phi_deg[0]), dirs=d, p=p)
    reversals, unreachable = [], 0
    q_prev = r.q_mm
    for k in range(n):
        if k > 0:
            r = solve_ik(model, float(x_mm[k]), float(phi_deg[k]), dirs=d, warm=r, p=p)
            dq = r.q_mm - q_prev
            bad = (np.abs(dq) > DIRECTION_DEADBAND_MM) & (np.sign(dq) != d)
            if bad.any():
                d2 = d.copy()
                d2[bad] *= -1
                r2 = solve_ik(model, float(x_mm[k]), float(phi_deg[k]), dirs=d2, warm=r, p=p)
                for j in np.flatnonzero(bad):
                    reversals.append((k, int(j) + 1, float(abs(r2.q_mm[j] - r.q_mm[j]))))
                r, d = r2, d2
        unreachable += 0 if r.reachable else 1
        q[k], y[k], dirs[k] = r.q_mm, r.y_mm, d
        q_prev = r.q_mm
    return q, y, dirs, reversals, unreachable


def plan_path(task, model: CatheterModel, settings: TrajoptSettings | None = None, *, p=None,
              progress: Callable[[str], None] | None = None) -> PlanResult:
    """Plan the following of a :class:`~tdscr_ctrl.tasks.path.PathTask` (module docstring)."""
    st = settings or TrajoptSettings()
    t_start = time.perf_counter()
    notes = []
    # 1. time law and reference at the knots
    t_f, s_f = corner_time_law(task.length_mm, task.speed_mm_s, st.ramp_s, st.knot_dt_s, task.corners(),
                               st.corner_slow_per_90deg, st.corner_slow_width_mm)
    x, z, tangent_deg = task.point_at(s_f)
    h = task.heading_reference(s_f, st.corner_blend_mm)
    ref = np.column_stack([x, z, h])
    K = len(t_f)
    # 2. IK warm start along the path, with the directions of the motion
    t0 = time.perf_counter()
    q_w, y_w, dirs_w, reversals, unreachable = ik_along(model, x, h, p=p)
    u_w = np.column_stack([q_w, np.zeros(K), z - y_w])
    ik_time = time.perf_counter() - t0
    if unreachable:
        notes.append(f"{unreachable} of {K} knots are beyond the model's reach (IK closest poses used)")
    if reversals:
        notes.append(f"the IK warm start reverses a tendon {len(reversals)} times (largest friction gap "
                     f"{max(g for _, _, g in reversals):.3f} mm)")
    if progress:
        progress(f"IK warm start: {K} knots in {ik_time:.2f} s ({unreachable} unreachable, {len(reversals)} reversals)")
    # 3. optimisation (the first knot starts at rest), keeping the planned tendon directions; each
    #    reversal placed where the model's tip jump is smallest across the path (at the warm start,
    #    then once more at the optimised plan when that moves it)
    t0 = time.perf_counter()
    tangent = np.column_stack([np.sin(np.radians(tangent_deg)), np.cos(np.radians(tangent_deg))])
    dirs = direction_plan(dirs_w, s_f, st.min_run_mm)
    u_p = u_w.copy()
    u_p[:, :2] = monotone_projection(u_w[:, :2], dirs)
    dirs, moved = place_reversals(model, u_p, dirs, s_f, tangent, st.reversal_window_mm, st.reversal_drop_mm, p)
    u, status, rounds, iters = optimise_knots(model, ref, u_w, u_w[0], dirs, dt_s=st.knot_dt_s, settings=st, p=p,
                                              tangent=tangent, progress=progress)
    dirs2, moved2 = dirs, moved
    if st.reversal_refine:
        dirs2, moved2 = place_reversals(model, u, dirs, s_f, tangent, st.reversal_window_mm / 3.0, st.reversal_drop_mm, p)
    if np.any(dirs2 != dirs):
        if progress:
            progress("  reversal moved at the optimised plan: optimising again")
        u, status, r2, it2 = optimise_knots(model, ref, u, u_w[0], dirs2, dt_s=st.knot_dt_s, settings=st, p=p,
                                            tangent=tangent, progress=progress)
        kept = [m for m in moved if not math.isnan(m[2])]
        if len(kept) == len(moved2):  # where each reversal the IK had ended up
            moved = [m for m in moved if math.isnan(m[2])] + [(b[0], a[1], b[2], b[3]) for a, b in zip(kept, moved2)]
        dirs, rounds, iters = dirs2, rounds + r2, iters + it2
    for j, s_a, s_b, jn in moved:
        if math.isnan(s_b):
            notes.append(f"tendon {j}: the IK's reversal at s = {s_a:.1f} mm is not made (its tip jump across the "
                         f"path is {jn:.3f} mm or more within {st.reversal_window_mm:g} mm); the tendon is held")
        else:
            notes.append(f"tendon {j} reverses at s = {s_b:.1f} mm (IK: {s_a:.1f} mm), where the model's tip jumps "
                         f"{jn:.3f} mm across the path")
    opt_time = time.perf_counter() - t0
    n_rev = int(np.sum(np.abs(np.diff(dirs, axis=0)) > 0))
    if n_rev:
        notes.append(f"the plan reverses a tendon {n_rev} times during the follow phase")
    # 4. approach from rest (straight catheter, drives at 0), settle, follow, hold
    traj = _assemble(task.name, model, u, dirs[0], ref, s_f, t_f, st, p)
    # 5. the true model's tip along the plan, with the directions of the planned motion itself
    fol = np.array([ph == "follow" for ph in traj.phase])
    tip = model_reference(model, traj.u[fol], traj.dirs[fol], p)
    pos_err = np.hypot(tip[:, 0] - ref[:, 0], tip[:, 1] - ref[:, 1])
    centre, _ = task.nearest(tip[:, :2])
    head_err = tip[:, 2] - ref[:, 2]
    total = time.perf_counter() - t_start
    meta = {
        "planner": "trajopt.plan_path (Opti + Ipopt, sequential linearisation)",
        "task": task.source, "model": model.desc.source or model.desc.name, "variant": model.variant,
        "status": status, "rounds": rounds, "ipopt_iterations": iters, "knot_dt_s": st.knot_dt_s,
        "solve_time_s": f"{total:.3f}", "tendon_reversals": n_rev,
        "max_centre_distance_mm": f"{centre.max():.6f}", "max_heading_error_deg": f"{np.abs(head_err).max():.4f}",
    }
    traj = replace(traj, meta=meta)
    return PlanResult(traj, status, rounds, iters, total, ik_time, opt_time, float(pos_err.max()),
                      float(centre.max()), float(np.abs(head_err).max()), float(np.sqrt(np.mean(head_err**2))),
                      unreachable, tuple(notes))


def approach(model: CatheterModel, u_start: np.ndarray, dirs_start: np.ndarray, st: TrajoptSettings,
             u_from: np.ndarray | None = None, p=None):
    """Inputs (n, 4) and model reference (n, 3) from rest (or ``u_from``) to ``u_start``, arriving
    with each tendon moving in ``dirs_start`` (past the start by APPROACH_OVERSHOOT_MM and back
    where the direct move would arrive the other way); minimum jerk, at a fraction of the rates."""
    u0 = np.zeros(4) if u_from is None else np.asarray(u_from, dtype=float)
    via = u_start.copy()
    for j in range(2):
        arrive = 1 if u_start[j] - u0[j] > 0 else -1
        if abs(u_start[j] - u0[j]) <= DIRECTION_DEADBAND_MM or arrive != dirs_start[j]:
            via[j] = u_start[j] - dirs_start[j] * APPROACH_OVERSHOOT_MM
    legs = [(u0, via), (via, u_start)] if np.any(via != u_start) else [(u0, u_start)]
    rows, times, t = [], [], 0.0
    for a, b in legs:
        T = move_duration_s(b - a, rates_of(model), st.approach_rate_fraction)
        n = max(2, int(math.ceil(T / st.knot_dt_s)))
        rows.append(min_jerk(a, b, n)[:-1])
        times.append(t + np.arange(n) * (T / n))
        t += T
    u = np.vstack(rows)
    dirs = directions_from_sequence(np.vstack([u0[None, :2], u[:, :2]]), deadband_mm=DIRECTION_DEADBAND_MM)[1:]
    return u, model_reference(model, u, dirs, p), np.concatenate(times), t


def _assemble(name: str, model: CatheterModel, u_f: np.ndarray, d0: np.ndarray, ref_f: np.ndarray,
              s_f: np.ndarray, t_f: np.ndarray, st: TrajoptSettings, p) -> Trajectory:
    """Approach (minimum jerk from rest) + settle + follow + hold, one Trajectory."""
    dt = st.knot_dt_s
    u_app, ref_app, t_app, T_app = approach(model, u_f[0], d0, st, p=p)
    n_app = len(t_app)
    n_set = max(1, int(round(st.settle_s / dt)))
    t_set = T_app + np.arange(n_set) * dt
    t_fol = T_app + n_set * dt + t_f
    n_hold = max(1, int(round(st.hold_s / dt)))
    t_hold = t_fol[-1] + dt * np.arange(1, n_hold + 1)
    t = np.concatenate([t_app, t_set, t_fol, t_hold])
    u = np.vstack([u_app, np.repeat(u_f[:1], n_set, 0), u_f, np.repeat(u_f[-1:], n_hold, 0)])
    ref = np.vstack([ref_app, np.repeat(ref_f[:1], n_set, 0), ref_f, np.repeat(ref_f[-1:], n_hold, 0)])
    s = np.concatenate([np.full(n_app, np.nan), np.zeros(n_set), s_f, np.full(n_hold, s_f[-1])])
    phase = ["approach"] * n_app + ["settle"] * n_set + ["follow"] * len(t_f) + ["hold"] * n_hold
    return make_trajectory(name, t, u, ref, s, phase)


@dataclass(frozen=True)
class WaypointLeg:
    """A straight run of 3-D tip targets (position mm, unit direction) the tip must pass in order.

    ``speed_mm_s`` along the run; ``segment`` the task element it serves (ring, branch);
    ``phase`` its label in the trajectory; ``dwell_s`` a pause at its last target.
    """

    positions_mm: np.ndarray  # (n, 3)
    directions: np.ndarray  # (n, 3)
    speed_mm_s: float
    segment: int
    phase: str
    dwell_s: float = 0.0


def line_targets(a_mm, b_mm, direction, step_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Targets every ``step_mm`` on the segment a -> b, all with the same approach direction."""
    a, b = np.asarray(a_mm, dtype=float), np.asarray(b_mm, dtype=float)
    n = max(1, int(math.ceil(np.linalg.norm(b - a) / step_mm)))
    pts = a + (b - a) * np.linspace(0.0, 1.0, n + 1)[:, None]
    d = np.asarray(direction, dtype=float)
    return pts, np.repeat((d / np.linalg.norm(d))[None, :], len(pts), 0)


def plan_waypoints(name: str, legs: list[WaypointLeg], model: CatheterModel, settings: TrajoptSettings | None = None,
                   *, p=None, progress: Callable[[str], None] | None = None, source: str = "") -> PlanResult:
    """3-D tasks: every target by the 3-D IK (solve_ik_3d: rotation, insertion, both segments);
    consecutive legs joined by minimum-jerk moves in actuator space, within the rate limits.

    Inside a leg the knots are the targets themselves, timed by the leg's speed and the
    rate limits; the reference there is the target expressed in the bending plane of the
    planned rotation; during a joining move it is the model's tip along the move.
    (The in-plane Opti problem of :func:`plan_path` is not used here: the targets are
    few and each is met exactly by the IK.)
    """
    from .ik import solve_ik_3d

    st = settings or TrajoptSettings()
    t_start = time.perf_counter()
    rates = rates_of(model)
    rows_u, rows_ref, rows_t, rows_phase, rows_seg = [], [], [], [], []
    notes, unreachable = [], 0
    rot_hint = 0.0
    t = 0.0
    u_last = np.zeros(4)
    worst_pos = worst_ang = 0.0
    ik_time = 0.0
    for leg in legs:
        t0 = time.perf_counter()
        us, refs = [], []
        for pos, d in zip(leg.positions_mm, leg.directions):
            r = solve_ik_3d(model, pos, d, rot_hint_deg=rot_hint, p=p)
            rot_hint = r.rot_deg
            if not r.reachable:
                unreachable += 1
            worst_pos = max(worst_pos, r.pos_error_mm)
            worst_ang = max(worst_ang, r.ang_error_deg)
            us.append([r.q_mm[0], r.q_mm[1], r.rot_deg, r.ins_mm])
            x, z, phi, _ = planar_from_pose3d(pos, d, r.rot_deg)
            refs.append([x, z, phi])
        ik_time += time.perf_counter() - t0
        us, refs = np.array(us), np.array(refs)
        # join: minimum-jerk move from where we are to the leg's first target
        T = move_duration_s(us[0] - u_last, rates, st.approach_rate_fraction)
        n = max(2, int(math.ceil(T / st.knot_dt_s)))
        mv = min_jerk(u_last, us[0], n)[1:-1] if rows_u else min_jerk(u_last, us[0], n)[:-1]
        if len(mv):
            dirs_mv = directions_from_sequence(np.vstack([u_last[None, :2], mv[:, :2]]), deadband_mm=1e-9)[1:]
            rows_u.append(mv)
            rows_ref.append(model_reference(model, mv, dirs_mv, p))
            k0 = 1 if rows_t else 0
            rows_t.append(t + (np.arange(len(mv)) + k0) * (T / n))
            rows_phase += ["transit"] * len(mv)
            rows_seg += [-1] * len(mv)
        t += T
        # the leg itself
        for k in range(len(us)):
            if k > 0:
                dist = float(np.linalg.norm(leg.positions_mm[k] - leg.positions_mm[k - 1]))
                t += max(dist / leg.speed_mm_s, float(np.max(np.abs(us[k] - us[k - 1]) / (st.rate_fraction * rates))))
            rows_u.append(us[k:k + 1])
            rows_ref.append(refs[k:k + 1])
            rows_t.append(np.array([t]))
            rows_phase.append(leg.phase)
            rows_seg.append(leg.segment)
        if leg.dwell_s > 0:
            n_d = max(1, int(round(leg.dwell_s / st.knot_dt_s)))
            rows_u.append(np.repeat(us[-1:], n_d, 0))
            rows_ref.append(np.repeat(refs[-1:], n_d, 0))
            rows_t.append(t + st.knot_dt_s * np.arange(1, n_d + 1))
            rows_phase += [leg.phase] * n_d
            rows_seg += [leg.segment] * n_d
            t += st.knot_dt_s * n_d
        u_last = us[-1]
    u = np.vstack(rows_u)
    ref = np.vstack(rows_ref)
    tt = np.concatenate(rows_t)
    keep = np.concatenate([[True], np.diff(tt) > 1e-9])
    traj = make_trajectory(name, tt[keep], u[keep], ref[keep], np.full(int(keep.sum()), np.nan),
                           [ph for ph, k in zip(rows_phase, keep) if k], np.asarray(rows_seg)[keep])
    if unreachable:
        notes.append(f"{unreachable} targets are beyond the model's reach (closest poses used; see the per-target report)")
    total = time.perf_counter() - t_start
    n_rev = int(np.sum(np.any(np.diff(traj.dirs, axis=0) != 0, axis=1)))
    traj = replace(traj, meta={"planner": "trajopt.plan_waypoints (solve_ik_3d + minimum-jerk joins)",
                               "task": source, "model": model.desc.source or model.desc.name,
                               "variant": model.variant, "status": "planned", "unreachable_targets": unreachable,
                               "tendon_reversals": n_rev, "solve_time_s": f"{total:.3f}"})
    if progress:
        progress(f"waypoints: {sum(len(l.positions_mm) for l in legs)} targets by 3-D IK in {ik_time:.2f} s "
                 f"({unreachable} unreachable); {traj.duration_s:.1f} s of motion")
    return PlanResult(traj, "planned" if not unreachable else "planned (some targets unreachable)", 0, 0, total,
                      ik_time, 0.0, worst_pos, float("nan"), worst_ang, float("nan"), unreachable, tuple(notes))


# ---- pose targets -------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PoseTarget:
    """One pose to go to and dwell at: inputs ``u`` (4,) q1_mm, q2_mm, rot_deg, ins_mm, the tip
    reference ``ref`` (3,) x_mm, z_mm, phi_deg (world plane) and the tendon directions ``dirs`` (2,)
    the inputs assume (an IK solution's)."""

    u: np.ndarray
    ref: np.ndarray
    dirs: np.ndarray

    @classmethod
    def of(cls, result, x_mm: float | None = None, phi_deg: float | None = None) -> "PoseTarget":
        """The target of an IK result (in-plane :class:`~tdscr_ctrl.ik.IKResult`, or 3-D
        :class:`~tdscr_ctrl.ik.IK3DResult`). In-plane: rot = ins = 0, reference at the result's
        achieved pose, with ``x_mm``/``phi_deg`` (the asked-for target) in its place when given
        (the axial position stays the model's)."""
        if hasattr(result, "rot_deg"):  # 3-D: the achieved pose in the bending plane of its rotation
            u = np.array([result.q_mm[0], result.q_mm[1], result.rot_deg, result.ins_mm], dtype=float)
            x, z, phi, _ = planar_from_pose3d(result.achieved_position_mm, result.achieved_direction, result.rot_deg)
            ref = np.array([x, z, phi], dtype=float)
        else:
            u = np.array([result.q_mm[0], result.q_mm[1], 0.0, 0.0], dtype=float)
            ref = np.array([result.x_mm, result.y_mm, result.phi_deg], dtype=float)
        if x_mm is not None:
            ref[0] = float(x_mm)
        if phi_deg is not None:
            ref[2] = float(phi_deg)
        return cls(u, ref, np.asarray(result.dirs, dtype=int))


def pose_trajectory(model: CatheterModel, targets, settle_s: float, st: TrajoptSettings, name: str = "pose_grid"):
    """One trajectory over all poses: from rest to each target, dwell ``settle_s``, back to rest.

    ``targets``: :class:`PoseTarget` or (u (4,), ref (3,), dirs (2,)) tuples. A target whose
    directions are not those of the straight move is reached by going past it and back
    (:func:`approach_via`). Phases ``pose<i> move``, ``move past``, ``move back``, ``dwell``,
    ``back``, then ``rest``; segment = the pose's index. Returns the trajectory and the
    (start, end) time of each dwell (s)."""
    rest = np.zeros(4)
    rows_u, rows_ref, rows_t, phases, segs, dwells = [], [], [], [], [], []
    t = 0.0
    rates = rates_of(model)
    dt = st.knot_dt_s
    for i, tg in enumerate(targets):
        u_t, ref_t, dirs_t = (tg.u, tg.ref, tg.dirs) if isinstance(tg, PoseTarget) else tg
        u_t, ref_t = np.asarray(u_t, dtype=float), np.asarray(ref_t, dtype=float)
        via = approach_via(model, rest, u_t, dirs_t, st.limit_margin)
        legs = [(rest, u_t, "move")] if via is None else [(rest, via, "move past"), (via, u_t, "move back")]
        for a, b, label in legs + [(u_t, u_t, "dwell"), (u_t, rest, "back")]:
            if label == "dwell":
                n = max(1, int(round(settle_s / dt)))
                dwells.append((t, t + n * dt))
                u = np.repeat(u_t[None, :], n, 0)
                ref = np.repeat(ref_t[None, :], n, 0)
                T = n * dt
            else:
                T = move_duration_s(b - a, rates, st.approach_rate_fraction)
                n = max(2, int(math.ceil(T / dt)))
                u = min_jerk(a, b, n)[:-1]
                d = directions_from_sequence(np.vstack([a[None, :2], u[:, :2]]), deadband_mm=1e-9)[1:]
                if label == "move back":  # a tendon that does not move here keeps the direction it came with
                    d = np.where(np.abs(b[:2] - a[:2]) > 0, d, np.asarray(dirs_t, dtype=int))
                ref = model_reference(model, u, d)
            rows_u.append(u)
            rows_ref.append(ref)
            rows_t.append(t + np.arange(len(u)) * (T / len(u)))
            phases += [f"pose{i + 1} {label}"] * len(u)
            segs += [i] * len(u)
            t += T
    rows_u.append(rest[None, :])
    rows_ref.append(model_reference(model, rest[None, :], np.ones((1, 2), dtype=int)))
    rows_t.append(np.array([t]))
    phases.append("rest")
    segs.append(-1)
    traj = Trajectory.from_rows(name, t_s=np.concatenate(rows_t), u=np.vstack(rows_u), ref=np.vstack(rows_ref),
                                phase=phases, segment=segs)
    return traj, dwells


def dwell_spans(trajectory: Trajectory) -> list[tuple[float, float]]:
    """(start, end) times (s) of the dwells of a :func:`pose_trajectory`, in pose order: from
    its first ``dwell`` row to the row after its last."""
    spans = []
    rows = [i for i, ph in enumerate(trajectory.phase) if ph.endswith(" dwell")]
    for i in rows:
        if spans and spans[-1][2] == i - 1 and trajectory.segment[i] == trajectory.segment[i - 1]:
            spans[-1][2] = i
        else:
            spans.append([i, i, i])
    t = trajectory.t_s
    return [(float(t[a]), float(t[min(b + 1, len(t) - 1)])) for a, _, b in spans]


def plan_poses(model: CatheterModel, targets, settings: TrajoptSettings | None = None, *, settle_s: float = 2.0,
               name: str = "poses", ik_results=(), ik_time_s: float = 0.0, source: str = "") -> PlanResult:
    """Plan a visit of pose targets (:func:`pose_trajectory`) as a :class:`PlanResult`; ``ik_results``
    (the IK behind the targets, if any) fill its errors and unreachable count."""
    t0 = time.perf_counter()
    st = settings or TrajoptSettings()
    if not (math.isfinite(settle_s) and settle_s > 0):
        raise InputError(f"settle_s must be > 0 s, got {settle_s!r}")
    targets = list(targets)
    if not targets:
        raise InputError("no pose targets to plan")
    traj, _ = pose_trajectory(model, targets, settle_s, st, name=name)
    bad = [r for r in ik_results if not r.reachable]
    notes = tuple(f"target {i + 1} is beyond the model's reach: the closest pose is used "
                  f"({r.pos_error_mm:.3f} mm, {r.ang_error_deg:.3f} deg off)"
                  for i, r in enumerate(ik_results) if not r.reachable)
    pos = max((r.pos_error_mm for r in ik_results), default=0.0)
    ang = max((r.ang_error_deg for r in ik_results), default=0.0)
    total = ik_time_s + time.perf_counter() - t0
    traj = replace(traj, meta={"planner": "trajopt.plan_poses (IK targets + minimum-jerk moves)", "task": source,
                               "model": model.desc.source or model.desc.name, "variant": model.variant,
                               "settle_s": settle_s, "unreachable_targets": len(bad), "solve_time_s": f"{total:.3f}"})
    return PlanResult(traj, "planned" if not bad else "planned (some targets unreachable)", 0, 0, total,
                      ik_time_s, 0.0, pos, float("nan"), ang, float("nan"), len(bad), notes)


def plan_task(task, model: CatheterModel, settings: TrajoptSettings | None = None, *, p=None,
              progress: Callable[[str], None] | None = None) -> PlanResult:
    """Plan any task kind: a path (:func:`plan_path`), rings or aortic-arch targets (their ``plan``)."""
    from .tasks.path import PathTask

    if isinstance(task, PathTask):
        return plan_path(task, model, settings, p=p, progress=progress)
    planner = getattr(task, "plan", None)
    if planner is None:
        raise InputError(f"no planner for tasks of kind {getattr(task, 'kind', type(task).__name__)!r}")
    return planner(model, settings or TrajoptSettings(), p=p, progress=progress)


# ---- plot ----------------------------------------------------------------------------------
def plot_plan(result: PlanResult, task, out_path: str | Path, model: CatheterModel | None = None) -> Path:
    """PNG: the path with its corridor and the planned tip; the inputs over time; errors along the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = result.trajectory
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.5))
    ax = axes[0]
    if hasattr(task, "corridor_polygon"):
        poly = task.corridor_polygon()
        ax.fill(poly[:, 0], poly[:, 1], color="0.85", label=f"corridor {task.corridor_width_mm:g} mm")
        c = task.centre_line()
        ax.plot(c[:, 0], c[:, 1], "k-", lw=0.8, label="centre line")
    fol = np.array([ph == "follow" for ph in tr.phase])
    ax.plot(tr.ref[fol, 0], tr.ref[fol, 1], "b.", ms=2, label="planned tip reference")
    ax.plot(tr.ref[~fol, 0], tr.ref[~fol, 1], ".", color="tab:orange", ms=2, label="approach / settle / hold")
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z = y + ins (mm)")
    ax.set_title(f"{tr.name}: plan ({result.status})")
    ax.legend(fontsize=8, loc="best")
    ax = axes[1]
    for j, lab in enumerate(("q1 (mm)", "q2 (mm)")):
        ax.plot(tr.t_s, tr.u[:, j], label=lab)
    ax.plot(tr.t_s, tr.u[:, 3] / 10.0, label="ins / 10 (mm)")
    ax.plot(tr.t_s, tr.u[:, 2] / 10.0, label="rot / 10 (deg)")
    ax.set_xlabel("t (s)")
    ax.set_title("planned inputs")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[2]
    ax.plot(tr.t_s, tr.ref[:, 2], label="heading reference (deg)")
    if model is not None:
        tip = model_reference(model, tr.u, tr.dirs)
        ax.plot(tr.t_s, tip[:, 2], "--", label="planned tip heading, model (deg)")
        if hasattr(task, "nearest"):
            d, _ = task.nearest(tip[fol, :2])
            ax2 = ax.twinx()
            ax2.plot(tr.t_s[fol], d, "r-", lw=0.7)
            ax2.set_ylabel("planned tip: distance to the centre line (mm)", color="r")
    ax.set_xlabel("t (s)")
    if math.isfinite(result.max_centre_distance_mm):
        what = f"max distance to the centre line {result.max_centre_distance_mm:.4f} mm"
    else:  # waypoint plans (rings, arch): no centre line
        what = f"max distance to the targets {result.max_position_error_mm:.3f} mm"
    ax.set_title(f"{what}, max heading error {result.max_heading_error_deg:.2f} deg", fontsize=9)
    ax.legend(fontsize=8, loc="lower left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, dpi=110)
    plt.close(fig)
    return out_path
