"""What every IK solver shares: the target as residual rows, the limits as a box, the result.

The IK works in the model's tendon-angle space ``tau`` (first-cell angles, rad; see
:class:`tdscr_ctrl.model.catheter.CatheterModel.chain`): for given tendon motion
directions ``s`` the pose, the tendon displacements ``q = D0 sum(phi)`` and the tensions
are explicit functions of ``tau``, so no inner root-finding is needed.

Residual rows (user units, "mm-equivalent"): ``r = A v - b`` with
``v = [x_m, y_m, phi_rad, q1_m, q2_m]``.

- Mode I (both segments): ``r = [x_mm - x_t, w (phi_deg - phi_t)]``.
- Mode II (distal only, proximal held): ``r = [W (q1_mm - q_held), w (phi_deg - phi_t)]``
  with a large ``W`` so that the proximal tendon stays at ``q_held``; the lateral
  position is then whatever it is, and reported.

``w`` = :data:`POSE_METRIC_MM_PER_DEG`; a target that cannot be met gives the closest
pose in the metric ``|r|``.

Limits (per segment, from the description): bending ``|theta_j| <= bending_limit_deg``,
tendon stroke ``limits.q_mm``, tension ``|T_j| <= limits.tension_N[j]``. Without a tip
load each is monotone in that segment's own ``tau_j``, so together they are a box
``lo <= tau <= hi`` per direction pattern, computed once by Newton on the model's own
outputs (:class:`LimitBox`). Every result is checked against the limits themselves.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import casadi as ca
import numpy as np

from ..conventions import DEG_PER_RAD, MM_PER_M, initial_direction
from ..errors import InputError
from .compiled import CompiledFunction
from .guess import first_cell_angles
from .result import IKResult
from .settings import HOLD_TOL_MM, MODES, POSE_METRIC_MM_PER_DEG, IKMode, IKSettings

HOLD_WEIGHT = 1e5  #: Mode II: weight of the held-tendon row (10 nm of q1 counts as 1 mm of x)
LIMIT_SLACK = 1e-9  #: relative slack of the final limit check (round-off of the box)
BOX_SHRINK = 1e-11  #: the box is shrunk by this relative amount so that results sit inside the limits
TAU_CAP = 1.0  #: rad of first-cell angle: a limit not reached below this does not bound tau
#: outputs of the limit terms: each limit's value and its derivative in the segment's own tau (diagonal)
LIMIT_TERMS = ("total_angle", "dtotal_dtau", "q", "dq_dtau", "tension", "dtension_dtau")


def _finite(name: str, v) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise InputError(f"IK target {name} must be a number, got {v!r}") from None
    if not np.isfinite(f):
        raise InputError(f"IK target {name} must be finite, got {f}")
    return f


@dataclass(frozen=True, eq=False)
class Problem:
    """One IK target: residual rows ``r = A v - b`` (2 x 5), per-row tolerances, directions."""

    mode: IKMode
    x_mm: float
    phi_deg: float
    q_held_mm: float | None
    A: np.ndarray
    b: np.ndarray
    tol: np.ndarray
    dirs: np.ndarray | None  # given directions (fixed), or None: consistent with sign(q)
    held_dir: int  # direction of the held proximal tendon (mode II)


def make_problem(model, x_mm, phi_deg, mode: IKMode, q_held_mm, dirs, settings: IKSettings) -> Problem:
    """Validate a target (NaN, mode, held tendon inside its limits) and write its residual rows."""
    if model.nseg != 2:
        raise InputError(f"IK needs a two-segment catheter; {model.desc.name} has {model.nseg} segment(s)")
    x = _finite("x_mm", x_mm)
    phi = _finite("phi_deg", phi_deg)
    if mode not in MODES:
        raise InputError(f"IK mode must be 'I' (both segments) or 'II' (distal only), got {mode!r}")
    d = None
    if dirs is not None:
        d = np.asarray(dirs, dtype=int).ravel()
        if d.shape != (2,) or not all(v in (-1, 1) for v in d.tolist()):  # (np.isin: ~50 us a call, per IK solve)
            raise InputError(f"dirs must be two motion directions, each +1 (pulled) or -1 (released), got {dirs!r}")
    A = np.zeros((2, 5))
    b = np.zeros(2)
    w = POSE_METRIC_MM_PER_DEG
    A[1, 2] = w * DEG_PER_RAD
    b[1] = w * phi
    tol = np.array([settings.pos_tol_mm, w * settings.ang_tol_deg])
    qh = None
    held_dir = 1
    if mode == "I":
        A[0, 0] = MM_PER_M
        b[0] = x
    else:
        if q_held_mm is None:
            raise InputError("mode II holds the proximal tendon: give q_held_mm")
        qh = _finite("q_held_mm", q_held_mm)
        lo, hi = model.desc.q_range_mm()
        if not (lo <= qh <= hi):
            raise InputError(
                f"held proximal tendon q_held_mm = {qh} mm is outside its limits "
                f"[{lo:.4g}, {hi:.4g}] mm (stroke and bending limit)"
            )
        A[0, 3] = HOLD_WEIGHT * MM_PER_M
        b[0] = HOLD_WEIGHT * qh
        tol[0] = HOLD_WEIGHT * HOLD_TOL_MM
        held_dir = int(d[0]) if d is not None else int(initial_direction(qh))
    return Problem(mode, x, phi, qh, A, b, tol, d, held_dir)


class LimitBox:
    """The limits of a description as a box on ``tau`` per direction pattern (cached), and their check."""

    def __init__(self, model):
        self.model = model
        desc = model.desc
        self.theta_max = np.radians(desc.bending_limit_deg)
        self.q_lo_m, self.q_hi_m = (v / MM_PER_M for v in desc.limits.q_mm)
        self.T_max = np.asarray(desc.limits.tension_N, dtype=float)
        tau, s, p = ca.SX.sym("tau", 2), ca.SX.sym("s", 2), ca.SX.sym("p", len(model.p_nominal))
        c = model.chain(tau=tau, s=s, p=p)  # outputs by name
        q, tension, total = c["q"], c["tension"], c["total_angle"]
        self._fn = CompiledFunction(ca.Function(  # the CasADi VM, read by name
            "limit_terms", [tau, s, p],
            [total, ca.diag(ca.jacobian(total, tau)), q, ca.diag(ca.jacobian(q, tau)), tension,
             ca.diag(ca.jacobian(tension, tau))], ["tau", "s", "p"], list(LIMIT_TERMS),
        ), None).outputs(*LIMIT_TERMS)
        self._cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def prepare(self, p) -> None:
        """Compute the boxes of all four direction patterns for ``p`` now (so that no solve pays for them)."""
        for s in ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)):
            self.box(s, p)

    def box(self, s, p) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of ``tau`` (rad) for directions ``s`` and parameters ``p``."""
        s = np.asarray(s, dtype=float)
        key = (tuple(s), np.asarray(p, dtype=float).tobytes())
        hit = self._cache.get(key)
        if hit is None:
            lo, hi = np.zeros(2), np.zeros(2)
            for j in range(2):
                hi[j] = self._edge(j, +1, s, p)
                lo[j] = -self._edge(j, -1, s, p)
            hit = self._cache[key] = (lo * (1 - BOX_SHRINK), hi * (1 - BOX_SHRINK))
        return hit

    def _terms(self, j: int, t: float, s, p):
        tau = np.zeros(2)
        tau[j] = t
        total, dtotal, q, dq, T, dT = (v[j] for v in self._fn(tau, s, p))  # in LIMIT_TERMS' order
        return float(total), float(dtotal), float(q), float(dq), float(T), float(dT)

    def _edge(self, j: int, sign: int, s, p) -> float:
        """Largest |tau_j| (rad) on side ``sign`` with every limit of segment j met."""
        q_lim = self.q_hi_m if sign > 0 else -self.q_lo_m  # stroke available on that side (m)
        if q_lim <= 0:
            return 0.0
        bounds = []
        # each limit g(tau) = value reached; solve sign*g(sign*t) = limit for t > 0
        for idx, limit in ((0, self.theta_max), (2, q_lim), (4, float(self.T_max[j]))):
            bounds.append(self._solve(j, sign, idx, limit, s, p))
        return min(bounds)

    def _solve(self, j, sign, idx, limit, s, p) -> float:
        """t > 0 where the monotone h(t) = sign * value(sign * t) reaches ``limit`` (safeguarded Newton)."""
        a, b, t = 0.0, None, limit / 40.0
        for _ in range(80):
            vals = self._terms(j, sign * t, s, p)
            g, dg = sign * vals[idx] - limit, vals[idx + 1]
            if abs(g) <= 1e-13 * limit:
                return t - 2.0 * g / dg if g > 0 else t  # a hair inside the limit
            if g > 0:
                b = t
            else:
                a = t
            tn = t - g / dg if dg > 0 else np.nan
            if b is None:
                if not np.isfinite(tn) or tn <= t:
                    tn = 2.0 * t
                if tn > TAU_CAP:
                    return TAU_CAP  # this limit is not reached on this side
            elif not (a < tn < b):
                tn = 0.5 * (a + b)
            t = tn
        return a

    def violations(self, total_rad, q_m, tension_N) -> list[str]:
        """Names of the limits a state breaks (beyond round-off)."""
        out = []
        tm = self.theta_max * (1 + LIMIT_SLACK)
        qlo = self.q_lo_m - abs(self.q_lo_m) * LIMIT_SLACK
        qhi = self.q_hi_m + abs(self.q_hi_m) * LIMIT_SLACK
        for j in range(2):
            if abs(float(total_rad[j])) > tm:
                out.append(f"bending_{j + 1}")
            if not qlo <= float(q_m[j]) <= qhi:
                out.append(f"stroke_{j + 1}")
            if abs(float(tension_N[j])) > self.T_max[j] * (1 + LIMIT_SLACK):
                out.append(f"tension_{j + 1}")
        return out


@dataclass(frozen=True)
class RawSolution:
    """What a solver returns for fixed directions (SI, model outputs at the final tau)."""

    tau: np.ndarray
    pose: np.ndarray  # x_m, y_m, phi_rad
    q: np.ndarray  # m
    tension: np.ndarray  # N
    total: np.ndarray  # rad
    iterations: int
    stop: str  # "converged" | "unreachable" (stationary: closest pose) | "max_iterations"


def _directions_of(q, mode: str, held_dir: int) -> tuple[float, float]:
    """Directions of tendons that reached ``q`` from the straight catheter (conventions.initial_direction)."""
    d = initial_direction(q)
    return (float(held_dir) if mode == "II" else float(d[0])), float(d[1])


def start_directions(problem: Problem, tau0) -> tuple[float, float]:
    """Directions to start from: the given ones, or those a tendon reaching sign(tau0) from straight has."""
    if problem.dirs is not None:
        return float(problem.dirs[0]), float(problem.dirs[1])
    return _directions_of(tau0, problem.mode, problem.held_dir)


def solve_with_directions(
    problem: Problem, tau0, solve_fixed: Callable[[np.ndarray, np.ndarray], RawSolution], s0=None
) -> tuple[RawSolution, np.ndarray, bool]:
    """Solve with fixed directions; without given ``dirs``, make them consistent with the solution.

    A tendon reaches its q from the straight catheter with direction sign(q)
    (conventions.initial_direction): if the solution's sign differs from the directions
    it was solved with, flip those and re-solve from it (at most 3 rounds).
    Returns (solution, directions, consistent).
    """
    s = start_directions(problem, tau0) if s0 is None else (float(s0[0]), float(s0[1]))
    sol = solve_fixed(np.array(s), np.asarray(tau0, dtype=float))
    if problem.dirs is not None:
        return sol, np.array(s), True
    iters = sol.iterations
    seen = {s}
    for _ in range(3):
        need = _directions_of(sol.q, problem.mode, problem.held_dir)
        if need == s:
            return _with_iterations(sol, iters), np.array(s), True
        if need in seen:
            break
        seen.add(need)
        s = need
        sol = solve_fixed(np.array(s), sol.tau)
        iters += sol.iterations
    need = _directions_of(sol.q, problem.mode, problem.held_dir)
    return _with_iterations(sol, iters), np.array(s), need == s


def _with_iterations(sol: RawSolution, iters: int) -> RawSolution:
    if sol.iterations == iters:
        return sol
    return RawSolution(sol.tau, sol.pose, sol.q, sol.tension, sol.total, iters, sol.stop)


def assemble(problem: Problem, sol: RawSolution, s, consistent: bool, limits: LimitBox,
             settings: IKSettings, solver: str, t0: float) -> IKResult:
    """Turn a raw solution into an :class:`IKResult`: errors, limits, reachability, status."""
    x_mm = float(sol.pose[0]) * MM_PER_M
    y_mm = float(sol.pose[1]) * MM_PER_M
    phi_deg = float(sol.pose[2]) * DEG_PER_RAD
    q_mm = sol.q * MM_PER_M
    pos_err = abs(x_mm - problem.x_mm)
    ang_err = abs(phi_deg - problem.phi_deg)
    if problem.mode == "I":
        met = pos_err <= settings.pos_tol_mm and ang_err <= settings.ang_tol_deg
    else:
        met = ang_err <= settings.ang_tol_deg and abs(float(q_mm[0]) - problem.q_held_mm) <= HOLD_TOL_MM
    broken = limits.violations(sol.total, sol.q, sol.tension)
    if broken:
        status = "limit_violated:" + ",".join(broken)
    elif met:
        status = "converged" if consistent else "direction_inconsistent"
    else:
        status = sol.stop if sol.stop != "converged" else "unreachable"
        if not consistent:
            status += "+direction_inconsistent"
    return IKResult(
        q_mm=q_mm,
        dirs=np.array(s, dtype=int),
        tau=sol.tau,
        achieved=np.array([x_mm, y_mm, phi_deg]),
        pos_error_mm=pos_err,
        ang_error_deg=ang_err,
        reachable=bool(met and consistent and not broken),
        status=status,
        iterations=int(sol.iterations),
        solve_time_s=time.perf_counter() - t0,
        solver=solver,
        target=np.array([problem.x_mm, problem.phi_deg]),
        mode=problem.mode,
        tension_N=sol.tension,
        total_angle_deg=sol.total * DEG_PER_RAD,
    )


def cold_segment_angles(prob: "Problem", D0_mm: float, pcc_theta: Callable[[float, float], object]) -> np.ndarray:
    """Segment bending angles (rad) a cold solve starts from: mode I the PCC guess
    ``pcc_theta(x_mm, phi_deg)`` (eq. 19); mode II the held proximal angle q_held / D0
    (eq. 18) with the rest of the heading on the distal segment."""
    if prob.mode == "II":
        th1 = prob.q_held_mm / D0_mm
        return np.array([th1, np.radians(prob.phi_deg) - th1])
    return np.asarray(pcc_theta(prob.x_mm, prob.phi_deg), dtype=float).ravel()


def warm_start(prob: "Problem", warm) -> tuple[np.ndarray, np.ndarray | None]:
    """(tau0, directions or None) from a warm start: an IKResult (its directions unless the
    problem fixes them; mode II keeps the held tendon's) or two finite first-cell angles (rad)."""
    if isinstance(warm, IKResult):
        s0 = None
        if prob.dirs is None:
            s0 = np.asarray(warm.dirs, dtype=float).copy()
            if prob.mode == "II":
                s0[0] = prob.held_dir
        return np.asarray(warm.tau, dtype=float), s0
    tau0 = np.asarray(warm, dtype=float).ravel()
    if tau0.shape != (2,) or not np.all(np.isfinite(tau0)):
        raise InputError(f"warm start must be an IKResult or two finite first-cell angles (rad), got {warm!r}")
    return tau0, None


def solve_from_start(solver, x_mm, phi_deg, warm, dirs, mode, q_held_mm, p, settings, inner, name: str) -> IKResult:
    """The shared body of the ``paper`` and ``ipopt`` solvers' ``solve``: build the problem, start
    cold from the PCC guess (:func:`cold_segment_angles`) or from ``warm``, run ``inner(prob, s,
    p, tau0, settings)`` for consistent tendon directions, and assemble the result.

    ``solver`` provides ``model``, ``settings``, ``guess`` (eq. 19: ``(x_mm, phi_deg) -> (theta,)``, the
    compiled guess's output by name), ``_cells`` and ``limits``.
    """
    t0 = time.perf_counter()
    st = settings or solver.settings
    prob = make_problem(solver.model, x_mm, phi_deg, mode, q_held_mm, dirs, st)
    pp = solver.model.p_nominal if p is None else np.asarray(p, dtype=float)
    if warm is None:
        theta = cold_segment_angles(prob, solver.model.desc.D0_mm, lambda x, ph: solver.guess(x, ph)[0])
        tau0, s0 = first_cell_angles(theta, solver._cells), None
    else:
        tau0, s0 = warm_start(prob, warm)
    sol, s, ok = solve_with_directions(prob, tau0, lambda s, t: inner(prob, s, pp, t, st), s0=s0)
    return assemble(prob, sol, s, ok, solver.limits, st, name, t0)
