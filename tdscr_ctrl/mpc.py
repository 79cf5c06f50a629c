"""Linearised model-predictive control of the tip in its bending plane: one QP per control step.

Data flow, one step (:meth:`MPC.step`)::

    encoder q, directions ──Linearisation (model.fk_warm -> model.jac_tau, CasADi)──> pose, J, T, dT/dq, bend, dbend/dq
    estimate (filter) + J + reference over the horizon + feed-forward ──build──> QP (P, q, A, l, u)
    QP ──PersistentOSQP (one osqp.OSQP, set up once, updated in place, warm-started)──> u_1 (the first move)
       └─ or qpsolvers (a new problem every call: the selectable alternative and the fallback)

Inputs ``u = (q1_mm, q2_mm, rot_deg, ins_mm)``; outputs the tip pose in the *world plane*
at the current rotation, ``y = (x_mm, z_mm, phi_deg)`` with ``z = y_base + ins``
(CONVENTIONS). The model gives ``dy/dq``; ``dz/dins = 1``; the in-plane pose does not
depend on ``rot``, which follows its feed-forward (a rotation changes *which* plane the
reference is projected into: the loop does that before calling the MPC).

Prediction over the horizon (variables ``z = [u_1, ..., u_N]``, the setpoints at
``t + h_i``, ``h_1`` = one control period, then ``step_s`` apart)::

    y_i = y_est + G (u_i - u_meas)                      (G: the 3x4 Jacobian at the encoders)
    cost = sum_i |y_i - r_i|^2_Wy + |u_i - uff_i|^2_Wf + |(u_i - u_{i-1}) / dt_i|^2_Wd,  u_0 = last command
    lo <= u_i <= hi                                     (stroke, bending q = D0 theta_max, rot, ins)
    |u_i - u_{i-1}| <= rate * dt_i                      (rate limits)
    T_lo <= T + dT/dq (q_i - q_meas) <= T_hi            (tendon tensions, linearised)
    |theta + dtheta/dq (q_i - q_meas)| <= theta_max     (segment bending through the model)

``y_est`` is the filter's estimate, so the model's error (the filter's bias) is carried
as a constant offset over the horizon (offset-free tracking). Every limit is the
description's, times ``limit_margin`` (the controller stays inside the safety layer's
limits rather than relying on its clipping). A state that already violates a model limit
may only move towards it. The first move is clipped into the first step's box before it
is returned, so even an inaccurate QP answer cannot leave the limits.

Failures never raise from :meth:`MPC.step`: a non-finite input, a linearisation that
does not converge, or a QP that is not solved (infeasible, iteration limit) give a
*hold* (the last command again) with ``status = "hold:<reason>"``.

Every answer a solver calls solved is checked before it is used (:meth:`MPC.check_answer`):
it must be finite (``hold:answer non-finite``), inside the QP's own constraints, i.e.
the input box, the rate limits and the linearised tension and bending limits, within
``answer_tol`` plus ``ANSWER_TOL_FACTOR`` x OSQP's own residual tolerance
(``hold:answer outside the <kind> constraints``), and its cost under the
linearised prediction must not exceed that of holding the last command when holding
is feasible (``hold:answer worse than holding``): a solver that answers wrong is caught
here, not by the safety layer. OSQP's ``interrupted`` status (it caught a SIGINT) is a
*stop* (``status = "stop:interrupted"``), never a fallback: the loop ends the run.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import asdict, dataclass
from typing import Literal

import casadi as ca
import numpy as np
import scipy.sparse as sp

from .conventions import DEG_PER_RAD, MM_PER_M
from .description import Description
from .errors import InputError, SolverError
from .model.catheter import CatheterModel

QPBackend = Literal["osqp", "qpsolvers"]
NU = 4  #: inputs q1_mm, q2_mm, rot_deg, ins_mm
NY = 3  #: outputs x_mm, z_mm, phi_deg (world plane)
INPUT_NAMES = ("q1_mm", "q2_mm", "rot_deg", "ins_mm")
INTERRUPTED = "interrupted"  #: a QP status: the solver caught a SIGINT (the run stops)
#: a solved answer may exceed its constraints by answer_tol + this x OSQP's own residual tolerance
ANSWER_TOL_FACTOR = 10.0


@dataclass(frozen=True)
class MPCSettings:
    """Typed settings of the MPC (user units: mm, deg, s). Weights are per unit squared.

    ``weight_position`` (1/mm^2) and ``weight_heading`` (1/deg^2) weigh the tip error;
    the default heading weight makes 1 deg count as 0.1 mm (the heading is a soft
    objective next to the position). ``weight_feedforward`` (q, rot, ins) pulls the
    inputs towards the planned ones (weak for q and ins; rot has no other term).
    ``weight_rate`` (q, rot, ins; 1/(unit/s)^2) damps the moves. ``terminal_factor``
    multiplies the tracking weight of the last step.
    """

    horizon: int = 8
    step_s: float = 0.025
    weight_position: float = 1.0
    weight_heading: float = 0.01
    weight_axial: float | None = None  # weight of z (1/mm^2); None: as weight_position (0: z free)
    weight_tangential: float | None = None  # contouring: weight (1/mm^2) of the error along the reference
    #   heading's tangent (weight_position then weighs the normal error); None: x and z weighed as they are
    weight_feedforward: tuple[float, float, float] = (1e-3, 1.0, 1e-3)
    weight_rate: tuple[float, float, float] = (2e-5, 1e-6, 2e-6)
    terminal_factor: float = 2.0
    limit_margin: float = 0.97  # fraction of the tendon stroke, bending, tension and rate limits used
    stroke_margin: float = 0.5  # mm (ins) / deg (rot) kept from the ends of the insertion and rotation strokes
    lead_s: float = 0.02  # the reference is taken this much ahead (the servo's lag)
    keep_directions: bool = True  # never move a tendon against its planned direction (friction hysteresis)
    backend: QPBackend = "osqp"
    fallback: bool = True  # when the persistent OSQP problem fails, try qpsolvers once
    qpsolvers_solver: str = "osqp"
    eps_abs: float = 1e-5  # OSQP tolerances (the QP is in mm/deg: 10 nm)
    eps_rel: float = 1e-5
    max_iter: int = 1000
    qpsolvers_max_iter: int = 20000  # a cold start (qpsolvers: a new problem each call) needs far more ADMM iterations
    polishing: bool = False
    answer_tol: float = 1e-3  # a solved answer may exceed its constraints by this (mm, deg, N) + ANSWER_TOL_FACTOR x OSQP's tolerance
    answer_cost_tol: float = 1e-3  # ... and cost this much more than holding (x (1 + |hold cost|)), else it is not used
    compile: bool = True  # the linearisation as compiled C (cached; falls back to the CasADi VM)

    def __post_init__(self) -> None:
        ok = {
            "horizon": isinstance(self.horizon, int) and 1 <= self.horizon <= 200,
            "step_s": self.step_s > 0,
            "weight_position": self.weight_position > 0,
            "weight_heading": self.weight_heading >= 0,
            "weight_axial": self.weight_axial is None or self.weight_axial >= 0,
            "weight_tangential": self.weight_tangential is None or self.weight_tangential >= 0,
            "weight_feedforward": len(self.weight_feedforward) == 3 and min(self.weight_feedforward) >= 0,
            "weight_rate": len(self.weight_rate) == 3 and min(self.weight_rate) >= 0,
            "terminal_factor": self.terminal_factor > 0,
            "limit_margin": 0 < self.limit_margin <= 1,
            "lead_s": self.lead_s >= 0,
            "backend": self.backend in ("osqp", "qpsolvers"),
            "eps_abs": self.eps_abs > 0,
            "eps_rel": self.eps_rel >= 0,
            "max_iter": self.max_iter >= 1,
            "qpsolvers_max_iter": self.qpsolvers_max_iter >= 1,
            "answer_tol": self.answer_tol > 0,
            "answer_cost_tol": self.answer_cost_tol >= 0,
        }
        for name, good in ok.items():
            if not good:
                raise InputError(f"MPCSettings.{name} = {getattr(self, name)!r} is not valid")

    def to_dict(self) -> dict:
        return asdict(self)


# ---- linearisation ------------------------------------------------------------------------
@dataclass(frozen=True)
class Linearisation:
    """The model at the encoder reading, in user units.

    ``pose`` (3,) x_mm, y_mm, phi_deg (base frame); ``J`` (3, 2) d pose / d q (mm/mm,
    deg/mm); ``tension_N`` (2,), ``dT_dq`` (2, 2) N/mm; ``bend_deg`` (2,) segment bending
    angles, ``dbend_dq`` (2, 2) deg/mm; ``tau`` (2,) first-cell angles (rad, warm start
    of the next call).
    """

    pose: np.ndarray
    J: np.ndarray
    tension_N: np.ndarray
    dT_dq: np.ndarray
    bend_deg: np.ndarray
    dbend_dq: np.ndarray
    tau: np.ndarray


class Linearizer:
    """The model's Jacobians at the encoder reading, from ``model.jac_tau`` (CasADi, built once).

    ``dpose/dq = dpose/dtau (dq/dtau)^-1`` (implicit function theorem, as ``model.fk_jac``),
    and likewise for tension and bending. The loop moves little per control step, so the
    first-cell angles ``tau`` are carried from the last call and corrected by one Newton
    step on ``q(tau) = q_meas`` (the Jacobian ``dq/dtau`` is at hand): one evaluation of
    ``jac_tau`` per step. When the reading jumped (more than ``newton_max_mm`` from
    ``q(tau)``), or on the first call, ``model.fk`` solves for ``tau`` from scratch.
    """

    def __init__(self, model: CatheterModel, newton_max_mm: float = 0.05, compile: bool = True):
        if model.nseg != 2:
            raise InputError("the MPC is written for the two-segment catheter")
        self.model = model
        self.newton_max_mm = float(newton_max_mm)
        npar = len(model.layout.names)
        ts, s, p = ca.SX.sym("tau", 2), ca.SX.sym("s", 2), ca.SX.sym("p", npar)
        pose, q, Jp, Jq, total, T = model.jac_tau(ts, s, p)
        self.at_tau = ca.Function(
            "lin_at_tau", [ts, s, p],
            [ca.densify(v) for v in (pose, q, Jp, Jq, T, ca.jacobian(T, ts), total, ca.jacobian(total, ts))],
            ["tau", "s", "p"], ["pose", "q", "dpose_dtau", "dq_dtau", "tension", "dT_dtau", "total", "dtotal_dtau"],
        )
        from .ik.compiled import compile_function  # generated C, cached; the CasADi VM without a compiler

        self._eval = compile_function(self.at_tau, purpose="the MPC linearisation", enabled=compile)
        self._tau: np.ndarray | None = None
        self._s: np.ndarray | None = None
        self.full_calls = 0

    @property
    def backend(self) -> str:
        """``c`` (compiled) or ``casadi`` (the CasADi VM)."""
        return self._eval.backend

    def _at(self, tau, s, p) -> list[np.ndarray]:
        pose, q, Jp, Jq, T, dT, total, dtot = self._eval(tau, s, p)
        f = lambda a, r, c: a.reshape((r, c), order="F").copy()  # noqa: E731  (buffers are reused)
        return [pose.copy(), q.copy(), f(Jp, 3, 2), f(Jq, 2, 2), T.copy(), f(dT, 2, 2), total.copy(), f(dtot, 2, 2)]

    def __call__(self, q_mm, dirs, p) -> Linearisation:
        q_m = np.asarray(q_mm, dtype=float) / MM_PER_M
        s = np.asarray(dirs, dtype=float)
        tau = self._tau if (self._tau is not None and self._s is not None and np.array_equal(s, self._s)) else None
        out = None
        if tau is not None:
            out = self._at(tau, s, p)
            dq = q_m - out[1]
            if not float(np.max(np.abs(dq))) * MM_PER_M <= self.newton_max_mm:
                out = None
        if out is None:
            self.full_calls += 1
            _, _, tau_f, _, res = self.model.fk(q_m, s, p)
            tau = np.asarray(tau_f, dtype=float).ravel()
            if not (np.all(np.isfinite(tau)) and float(np.max(np.abs(np.asarray(res)))) < 1e-9):
                self.reset()
                raise SolverError(f"the model cannot place q = {q_mm} mm (directions {dirs})",
                                  problem=(q_mm, dirs), answer=np.asarray(res))
            out = self._at(tau, s, p)
            dq = q_m - out[1]
        pose, _, Jp, Jq, T, dT, total, dtot = out
        try:
            inv = np.linalg.inv(Jq)
        except np.linalg.LinAlgError:
            self.reset()
            raise SolverError(f"dq/dtau is singular at q = {q_mm} mm", problem=(q_mm, dirs)) from None
        dtau = inv @ dq  # Newton step to the reading (first order in what follows)
        pose = pose.ravel() + Jp @ dtau
        J, JT, Jb = Jp @ inv, dT @ inv, dtot @ inv
        lin = Linearisation(
            pose=np.array([pose[0] * MM_PER_M, pose[1] * MM_PER_M, pose[2] * DEG_PER_RAD]),
            J=J * np.array([[1.0], [1.0], [DEG_PER_RAD / MM_PER_M]]),
            tension_N=T.ravel() + JT @ dq,
            dT_dq=JT / MM_PER_M,
            bend_deg=(total.ravel() + Jb @ dq) * DEG_PER_RAD,
            dbend_dq=Jb * DEG_PER_RAD / MM_PER_M,
            tau=tau + dtau,
        )
        if not all(np.all(np.isfinite(v)) for v in (lin.pose, lin.J, lin.tension_N, lin.dT_dq, lin.bend_deg,
                                                     lin.dbend_dq, lin.tau)):
            self.reset()
            raise SolverError(f"the linearisation at q = {q_mm} mm is not finite", problem=(q_mm, dirs))
        self._tau, self._s = lin.tau, s.copy()
        return lin

    def reset(self) -> None:
        self._tau = self._s = None


# ---- the QP ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class QPData:
    """One QP ``min 1/2 z'Pz + q'z  s.t.  l <= A z <= u`` (P upper-triangular CSC).

    ``row_kind`` names each constraint row (``bound``, ``rate``, ``tension``, ``bend``);
    ``n_steps`` x ``NU`` variables ordered step by step (q1, q2, rot, ins).
    """

    P: sp.csc_matrix
    q: np.ndarray
    A: sp.csc_matrix
    l: np.ndarray
    u: np.ndarray
    row_kind: tuple[str, ...]
    n_steps: int


class QPStructure:
    """The fixed sparsity of the MPC's QP and the index maps that fill it from dense blocks.

    Every entry that can ever be non-zero is in the pattern (explicit zeros included), so
    the persistent solver can be updated with ``Px``/``Ax`` in place, never set up again.
    """

    def __init__(self, n_steps: int):
        N = n_steps
        n = NU * N
        self.N, self.n = N, n
        # P: block tridiagonal (full 4x4 diagonal blocks, diagonal off-diagonal blocks), upper part
        rows, cols = [], []
        for i in range(N):
            for a in range(NU):
                for b in range(a, NU):
                    rows.append(NU * i + a)
                    cols.append(NU * i + b)
            if i > 0:
                for a in range(NU):
                    rows.append(NU * (i - 1) + a)
                    cols.append(NU * i + a)
        self.P_pattern = self._csc(rows, cols, (n, n))
        # A: bound rows (identity), rate rows (u_i - u_{i-1}), tension rows, bend rows (q columns)
        rows, cols, kinds = [], [], []
        r = 0
        for i in range(N):
            for a in range(NU):
                rows.append(r)
                cols.append(NU * i + a)
                kinds.append("bound")
                r += 1
        for i in range(N):
            for a in range(NU):
                rows.append(r)
                cols.append(NU * i + a)
                if i > 0:
                    rows.append(r)
                    cols.append(NU * (i - 1) + a)
                kinds.append("rate")
                r += 1
        for kind in ("tension", "bend"):
            for i in range(N):
                for j in range(2):
                    for a in range(2):
                        rows.append(r)
                        cols.append(NU * i + a)
                    kinds.append(kind)
                    r += 1
        self.m = r
        self.row_kind = tuple(kinds)
        self.A_pattern = self._csc(rows, cols, (r, n))
        self.P_rows, self.P_cols = self._index(self.P_pattern)
        self.A_rows, self.A_cols = self._index(self.A_pattern)
        self.rate_rows = np.array([k == "rate" for k in kinds])
        self.tension_rows = np.flatnonzero([k == "tension" for k in kinds])
        self.bend_rows = np.flatnonzero([k == "bend" for k in kinds])

    @staticmethod
    def _csc(rows, cols, shape) -> sp.csc_matrix:
        M = sp.csc_matrix((np.ones(len(rows)), (np.asarray(rows), np.asarray(cols))), shape=shape)
        M.sort_indices()
        return M

    @staticmethod
    def _index(M: sp.csc_matrix) -> tuple[np.ndarray, np.ndarray]:
        cols = np.repeat(np.arange(M.shape[1]), np.diff(M.indptr))
        return M.indices.copy(), cols

    def csc(self, dense: np.ndarray, which: str) -> sp.csc_matrix:
        pat = self.P_pattern if which == "P" else self.A_pattern
        r, c = (self.P_rows, self.P_cols) if which == "P" else (self.A_rows, self.A_cols)
        return sp.csc_matrix((dense[r, c], pat.indices.copy(), pat.indptr.copy()), shape=pat.shape)


@dataclass(frozen=True)
class QPAnswer:
    x: np.ndarray | None
    status: str  # "solved" or the solver's reason
    iterations: int
    qp_time_s: float
    backend: str


class PersistentOSQP:
    """One ``osqp.OSQP`` problem, set up once and then updated in place (``update(q, l, u, Px, Ax)``)
    and warm-started with the previous answer shifted by one step."""

    def __init__(self, structure: QPStructure, settings: MPCSettings):
        import osqp

        self._osqp = osqp
        self.structure = structure
        self.settings = settings
        self.solver: osqp.OSQP | None = None
        self.setups = 0
        self.warm_starts = 0
        self._x_prev: np.ndarray | None = None
        self._y_prev: np.ndarray | None = None

    def _options(self) -> dict:
        s = self.settings
        return dict(verbose=False, eps_abs=s.eps_abs, eps_rel=s.eps_rel, max_iter=s.max_iter,
                    polishing=s.polishing, warm_starting=True)

    def solve(self, qp: QPData, P_dense: np.ndarray, A_dense: np.ndarray) -> QPAnswer:
        st = self.structure
        t0 = time.perf_counter()
        if self.solver is None:
            self.solver = self._osqp.OSQP()
            self.solver.setup(qp.P, qp.q, qp.A, qp.l, qp.u, **self._options())
            self.setups += 1
        else:
            self.solver.update(q=qp.q, l=qp.l, u=qp.u, Px=P_dense[st.P_rows, st.P_cols],
                               Ax=A_dense[st.A_rows, st.A_cols])
            if self._x_prev is not None:
                x = np.concatenate([self._x_prev[NU:], self._x_prev[-NU:]])  # shift by one step
                self.solver.warm_start(x=x, y=self._y_prev)
                self.warm_starts += 1
        res = self.solver.solve(raise_error=False)
        dt = time.perf_counter() - t0
        ok = res.info.status_val == self._osqp.SolverStatus.OSQP_SOLVED
        if ok and np.all(np.isfinite(res.x)):
            self._x_prev, self._y_prev = np.array(res.x), np.array(res.y)
            return QPAnswer(np.array(res.x), "solved", int(res.info.iter), dt, "osqp")
        self._x_prev = self._y_prev = None
        if res.info.status_val == self._osqp.SolverStatus.OSQP_SIGINT:
            return QPAnswer(None, INTERRUPTED, int(res.info.iter), dt, "osqp")
        return QPAnswer(None, str(res.info.status), int(res.info.iter), dt, "osqp")

    def reset_warm_start(self) -> None:
        self._x_prev = self._y_prev = None


def solve_with_qpsolvers(qp: QPData, settings: MPCSettings, initvals=None) -> QPAnswer:
    """The same QP through qpsolvers (``G z <= h`` form): a new problem is set up on every call."""
    import qpsolvers

    t0 = time.perf_counter()
    P_full = (qp.P + sp.triu(qp.P, k=1).T).tocsc()
    A = qp.A
    fin_u, fin_l = np.isfinite(qp.u), np.isfinite(qp.l)
    G = sp.vstack([A[fin_u], -A[fin_l]]).tocsc()
    h = np.concatenate([qp.u[fin_u], -qp.l[fin_l]])
    problem = qpsolvers.Problem(P_full, qp.q, G, h)
    kw = {}
    if settings.qpsolvers_solver == "osqp":
        kw = dict(eps_abs=settings.eps_abs, eps_rel=settings.eps_rel, max_iter=settings.qpsolvers_max_iter,
                  polishing=settings.polishing)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            sol = qpsolvers.solve_problem(problem, solver=settings.qpsolvers_solver, initvals=initvals, **kw)
        except Exception as exc:  # a solver's own error: reported as a status, the loop holds
            return QPAnswer(None, f"qpsolvers error: {exc}", 0, time.perf_counter() - t0,
                            f"qpsolvers:{settings.qpsolvers_solver}")
    dt = time.perf_counter() - t0
    it = 0
    info = sol.extras.get("info") if isinstance(sol.extras, dict) else None
    if info is not None and hasattr(info, "iter"):
        it = int(info.iter)
    if sol.found and sol.x is not None and np.all(np.isfinite(sol.x)):
        return QPAnswer(np.asarray(sol.x, dtype=float), "solved", it, dt, f"qpsolvers:{settings.qpsolvers_solver}")
    return QPAnswer(None, "not solved", it, dt, f"qpsolvers:{settings.qpsolvers_solver}")


# ---- the controller -------------------------------------------------------------------------
@dataclass(frozen=True)
class ControlStep:
    """What one MPC step decided: the command ``u`` (q1_mm, q2_mm, rot_deg, ins_mm) and how."""

    u: np.ndarray
    status: str  # "solved" or "hold:<reason>"
    iterations: int
    step_time_s: float  # linearisation + QP (+ fallback)
    qp_time_s: float  # the QP solver's own share
    backend: str = ""
    predicted: np.ndarray | None = None  # (N, 3) predicted world-plane poses over the horizon

    @property
    def held(self) -> bool:
        return self.status != "solved"


@dataclass(frozen=True)
class InputLimits:
    """Box, rate and model limits the MPC enforces (already scaled by the margin)."""

    lo: np.ndarray  # (4,)
    hi: np.ndarray  # (4,)
    rate: np.ndarray  # (4,) per second
    tension_N: np.ndarray  # (2,) |T_j| <= this
    bend_deg: float

    @classmethod
    def of(cls, desc: Description, margin: float, stroke_margin: float = 0.5) -> "InputLimits":
        lim = desc.limits
        qlo, qhi = (v * margin for v in desc.q_range_mm())

        def shrink(lo, hi):
            c, h = 0.5 * (lo + hi), max(0.0, 0.5 * (hi - lo) - stroke_margin)
            return c - h, c + h

        rlo, rhi = shrink(*lim.rot_deg)
        ilo, ihi = shrink(*lim.ins_mm)
        return cls(
            lo=np.array([qlo, qlo, rlo, ilo]),
            hi=np.array([qhi, qhi, rhi, ihi]),
            rate=np.array([lim.q_rate_mm_s, lim.q_rate_mm_s, lim.rot_rate_deg_s, lim.ins_rate_mm_s]) * margin,
            tension_N=np.asarray(lim.tension_N[:2], dtype=float) * margin,
            bend_deg=desc.bending_limit_deg * margin,
        )


class MPC:
    """Linearised MPC of the tip (module docstring). ``model`` is the controller's model.

    Build once (CasADi Functions and the QP structure), then call :meth:`step` every
    control period. :attr:`last_qp` is the last QP built (for inspection and tests),
    :attr:`osqp` the persistent solver (its ``setups``/``warm_starts`` counters).
    """

    def __init__(self, model: CatheterModel, settings: MPCSettings | None = None, *, control_rate_hz: float,
                 p: np.ndarray | None = None):
        if not (math.isfinite(control_rate_hz) and control_rate_hz > 0):
            raise InputError(f"control_rate_hz must be a positive number, got {control_rate_hz!r}")
        self.model = model
        self.settings = settings or MPCSettings()
        self.dt_s = 1.0 / float(control_rate_hz)
        self.p = model.p_nominal if p is None else np.asarray(p, dtype=float)
        self.limits = InputLimits.of(model.desc, self.settings.limit_margin, self.settings.stroke_margin)
        self.lin = Linearizer(model, compile=self.settings.compile)
        self.structure = QPStructure(self.settings.horizon)
        self.osqp = PersistentOSQP(self.structure, self.settings)
        N = self.settings.horizon
        self.dt_steps = np.array([self.dt_s] + [self.settings.step_s] * (N - 1))
        self.horizon_s = np.cumsum(self.dt_steps)  # time of each step from now
        s = self.settings
        wz = s.weight_position if s.weight_axial is None else s.weight_axial
        wy = np.array([s.weight_position, wz, s.weight_heading])
        self._step_factor = np.where(np.arange(N) == N - 1, s.terminal_factor, 1.0)  # tracking weight per step
        self._Wy = [np.diag(wy * f) for f in self._step_factor]
        wf = np.array([s.weight_feedforward[0], s.weight_feedforward[0], s.weight_feedforward[1], s.weight_feedforward[2]])
        self._Wf = np.diag(wf)
        wr = np.array([s.weight_rate[0], s.weight_rate[0], s.weight_rate[1], s.weight_rate[2]])
        self._Wd = [np.diag(wr / dt**2) for dt in self.dt_steps]
        self.last_qp: QPData | None = None
        self.last_lin: Linearisation | None = None
        self.counts = {"steps": 0, "solved": 0, "hold": 0, "fallback": 0}
        self.hold_reasons: dict[str, int] = {}

    # ---- public ------------------------------------------------------------------------
    def step(self, *, y_est, u_meas, dirs, u_prev, ref_y, ref_u, ref_dirs=None) -> ControlStep:
        """One control step: the setpoint to send now.

        ``y_est`` (3,) estimated tip in the world plane (x_mm, z_mm, phi_deg); ``u_meas``
        (4,) encoder readings; ``dirs`` (2,) tendon motion directions; ``u_prev`` (4,) the
        last command sent; ``ref_y`` (N, 3) reference poses and ``ref_u`` (N, 4) planned
        inputs at the times :attr:`horizon_s` (+ ``lead_s``) ahead; ``ref_dirs`` (N, 2) the
        planned tendon directions there (with ``keep_directions``, a tendon moves only
        that way: the model's friction makes every reversal move the tip, so the
        controller reverses a tendon only where the plan does). Never raises on bad
        data or solver trouble: it holds ``u_prev`` and says why in ``status``.
        """
        t0 = time.perf_counter()
        self.counts["steps"] += 1
        u_prev = np.asarray(u_prev, dtype=float)
        try:
            y_est, u_meas, ref_y, ref_u = (np.asarray(v, dtype=float) for v in (y_est, u_meas, ref_y, ref_u))
            N = self.settings.horizon
            if y_est.shape != (3,) or u_meas.shape != (4,) or ref_y.shape != (N, 3) or ref_u.shape != (N, 4):
                return self._hold(u_prev, "bad input shapes", t0)
            if not np.all(np.isfinite(u_prev)):
                return self._hold(u_prev, "non-finite last command", t0)
            for name, v in (("estimate", y_est), ("encoders", u_meas), ("reference", ref_y), ("feed-forward", ref_u)):
                if not np.all(np.isfinite(v)):
                    return self._hold(u_prev, f"non-finite {name}", t0)
            try:
                lin = self.lin(u_meas[:2], dirs, self.p)
            except SolverError as exc:
                return self._hold(u_prev, f"linearisation: {exc}", t0)
            self.last_lin = lin
            qp, P, A = self.build_qp(lin, y_est, u_meas, u_prev, ref_y, ref_u, ref_dirs)
            self.last_qp = qp
            ans = self.solve(qp, P, A)
            qp_time = ans.qp_time_s
            if ans.status == INTERRUPTED:
                return self._hold(u_prev, INTERRUPTED, t0, qp_time=qp_time, iterations=ans.iterations,
                                  backend=ans.backend, kind="stop")
            if ans.x is None and self.settings.backend == "osqp" and self.settings.fallback:
                self.counts["fallback"] += 1
                fb = solve_with_qpsolvers(qp, self.settings)
                qp_time += fb.qp_time_s
                if fb.x is not None:
                    ans = QPAnswer(fb.x, "solved", ans.iterations + fb.iterations, qp_time, f"osqp->{fb.backend}")
                else:
                    ans = QPAnswer(None, f"{ans.status}; fallback {fb.status}", ans.iterations + fb.iterations,
                                   qp_time, f"osqp->{fb.backend}")
            if ans.x is None:
                return self._hold(u_prev, f"QP {ans.status}", t0, qp_time=qp_time, iterations=ans.iterations,
                                  backend=ans.backend)
            wrong = self.check_answer(qp, P, ans.x, u_prev)
            if wrong:
                return self._hold(u_prev, wrong, t0, qp_time=qp_time, iterations=ans.iterations, backend=ans.backend)
            lo1, hi1 = self.first_move_box(u_prev, ref_dirs)
            u_cmd = np.clip(ans.x[:NU], lo1, hi1)
            Z = ans.x.reshape(N, NU)
            G = self._G(lin)
            pred = y_est + (Z - u_meas) @ G.T
            self.counts["solved"] += 1
            return ControlStep(u_cmd, "solved", ans.iterations, time.perf_counter() - t0, qp_time, ans.backend, pred)
        except Exception as exc:  # never let the hot loop die: anything unforeseen is a hold
            return self._hold(u_prev, f"unexpected {type(exc).__name__}: {exc}", t0)

    def reset(self) -> None:
        """Forget warm starts (after a pause or a jump of the state)."""
        self.lin.reset()
        self.osqp.reset_warm_start()

    # ---- QP ----------------------------------------------------------------------------
    def box(self, u_prev) -> tuple[np.ndarray, np.ndarray]:
        """The input box: the margin-scaled limits, widened to hold a last command outside them
        (after start-up at a stroke end, say: it may stay or move in, never further out)."""
        return np.minimum(self.limits.lo, u_prev), np.maximum(self.limits.hi, u_prev)

    def step_bounds(self, u_prev, ref_dirs, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the move u_i - u_{i-1}: the rate limit, one-sided for the tendons when keeping directions."""
        step = self.limits.rate * self.dt_steps[i]
        lo, hi = -step.copy(), step.copy()
        if self.settings.keep_directions and ref_dirs is not None:
            d = np.asarray(ref_dirs[i], dtype=float)
            lo[:2] = np.where(d > 0, 0.0, lo[:2])
            hi[:2] = np.where(d < 0, 0.0, hi[:2])
        return lo, hi

    def first_move_box(self, u_prev, ref_dirs) -> tuple[np.ndarray, np.ndarray]:
        """Where the first move may go: the input box intersected with its step bounds."""
        box_lo, box_hi = self.box(u_prev)
        lo, hi = self.step_bounds(u_prev, ref_dirs, 0)
        lo1 = np.clip(u_prev + lo, box_lo, box_hi)
        hi1 = np.clip(u_prev + hi, box_lo, box_hi)
        return lo1, hi1

    @staticmethod
    def _G(lin: Linearisation) -> np.ndarray:
        G = np.zeros((NY, NU))
        G[:, :2] = lin.J
        G[1, 3] = 1.0  # z = y + ins
        return G

    def build_qp(self, lin: Linearisation, y_est, u_meas, u_prev, ref_y, ref_u, ref_dirs=None):
        """The QP of one step (module docstring) and its dense P (upper) and A for in-place updates."""
        st, N, L = self.structure, self.settings.horizon, self.limits
        G = self._G(lin)
        ref = ref_y.copy()
        ref[:, 2] = y_est[2] + ((ref[:, 2] - y_est[2] + 180.0) % 360.0 - 180.0)  # unwrap headings
        e0 = y_est - G @ u_meas  # y_i = G u_i + e0
        n = st.n
        P = np.zeros((n, n))
        qv = np.zeros(n)
        Wy = self.tracking_weights(ref)
        for i in range(N):
            sl = slice(NU * i, NU * i + NU)
            GW = G.T @ Wy[i]
            H = GW @ G + self._Wf + self._Wd[i]
            if i + 1 < N:
                H = H + self._Wd[i + 1]
                nxt = slice(NU * (i + 1), NU * (i + 1) + NU)
                P[sl, nxt] = -self._Wd[i + 1]
            P[sl, sl] = H
            qv[sl] = GW @ (e0 - ref[i]) - self._Wf @ ref_u[i]
        qv[:NU] -= self._Wd[0] @ u_prev
        P = 2.0 * np.triu(P)  # the upper part (OSQP's form), x2 for the 1/2 z'Pz convention
        qv *= 2.0
        # constraints
        A = np.zeros((st.m, n))
        lo, hi = np.empty(st.m), np.empty(st.m)
        box_lo, box_hi = self.box(u_prev)
        r = 0
        for i in range(N):
            for a in range(NU):
                A[r, NU * i + a] = 1.0
                lo[r], hi[r] = box_lo[a], box_hi[a]
                r += 1
        for i in range(N):
            slo, shi = self.step_bounds(u_prev, ref_dirs, i)
            for a in range(NU):
                A[r, NU * i + a] = 1.0
                if i == 0:
                    lo[r], hi[r] = u_prev[a] + slo[a], u_prev[a] + shi[a]
                else:
                    A[r, NU * (i - 1) + a] = -1.0
                    lo[r], hi[r] = slo[a], shi[a]
                r += 1
        qm = u_meas[:2]
        for value, jac, limit in ((lin.tension_N, lin.dT_dq, L.tension_N),
                                  (lin.bend_deg, lin.dbend_dq, np.array([L.bend_deg, L.bend_deg]))):
            c0 = value - jac @ qm  # value(q) ~ c0 + jac q
            top = np.maximum(limit, value)  # already beyond a limit: do not get worse
            bot = np.minimum(-limit, value)
            for i in range(N):
                for j in range(2):
                    A[r, NU * i : NU * i + 2] = jac[j]
                    lo[r], hi[r] = bot[j] - c0[j], top[j] - c0[j]
                    r += 1
        qp = QPData(st.csc(P, "P"), qv, st.csc(A, "A"), lo, hi, st.row_kind, N)
        return qp, P, A

    def tracking_weights(self, ref_y: np.ndarray) -> list[np.ndarray]:
        """The 3x3 tracking weight of each horizon step. With ``weight_tangential`` (contouring),
        the position block is ``w_n n n' + w_t t t'`` with ``t = (sin phi_ref, cos phi_ref)`` the
        reference heading's direction in (x, z) and ``n`` its normal: an error *along* the path
        (the tip ahead of or behind the time-indexed reference, e.g. after a friction jump) costs
        little, an error *across* it (out of the corridor) the full position weight."""
        wt = self.settings.weight_tangential
        if wt is None:
            return self._Wy
        out = []
        for i, (W, f) in enumerate(zip(self._Wy, self._step_factor)):
            a = math.radians(float(ref_y[i, 2]))
            t = np.array([math.sin(a), math.cos(a)])
            nrm = np.array([t[1], -t[0]])
            Wi = W.copy()
            Wi[:2, :2] = f * (self.settings.weight_position * np.outer(nrm, nrm) + wt * np.outer(t, t))
            out.append(Wi)
        return out

    def check_answer(self, qp: QPData, P: np.ndarray, x, u_prev) -> str:
        """Why the solver's answer ``x`` must not be used ("" when it may): non-finite, outside the
        QP's own constraints by more than ``answer_tol``, or costlier under the linearised
        prediction than holding ``u_prev`` over the horizon (when holding is feasible)."""
        x = np.asarray(x, dtype=float)
        if x.shape != (self.structure.n,) or not np.all(np.isfinite(x)):
            return "answer non-finite"
        Ax = qp.A @ x
        bounds = np.concatenate([qp.l[np.isfinite(qp.l)], qp.u[np.isfinite(qp.u)]])
        scale = max(float(np.max(np.abs(Ax))), float(np.max(np.abs(bounds))) if bounds.size else 0.0)
        st = self.settings  # OSQP's own residual test is eps_abs + eps_rel x this scale (inf-norms)
        tol = st.answer_tol + ANSWER_TOL_FACTOR * (st.eps_abs + st.eps_rel * scale)
        over = np.maximum(qp.l - Ax, Ax - qp.u)
        if np.any(over > tol):
            i = int(np.argmax(over))
            return f"answer outside the {qp.row_kind[i]} constraints"
        hold = np.tile(np.asarray(u_prev, dtype=float), qp.n_steps)
        Ah = qp.A @ hold
        if np.all(Ah >= qp.l - tol) and np.all(Ah <= qp.u + tol):
            Pf = P + np.triu(P, k=1).T  # P is the upper part; the objective is 1/2 z'Pf z + q'z
            c_x = 0.5 * x @ Pf @ x + qp.q @ x
            c_h = 0.5 * hold @ Pf @ hold + qp.q @ hold
            if c_x > c_h + self.settings.answer_cost_tol * (1.0 + abs(c_h)):
                return "answer worse than holding"
        return ""

    def solve(self, qp: QPData, P: np.ndarray, A: np.ndarray) -> QPAnswer:
        """The QP through the chosen backend (the seam a fault injection wraps: plant/faults.py)."""
        return self._solve(qp, P, A)

    def _solve(self, qp: QPData, P: np.ndarray, A: np.ndarray) -> QPAnswer:
        if self.settings.backend == "osqp":
            return self.osqp.solve(qp, P, A)
        return solve_with_qpsolvers(qp, self.settings)

    def hold(self, u_prev, reason: str) -> ControlStep:
        """A hold decided outside the MPC (e.g. the estimate is not usable): the last command again."""
        return self._hold(u_prev, reason, time.perf_counter())

    def _hold(self, u_prev, reason: str, t0: float, *, qp_time: float = 0.0, iterations: int = 0,
              backend: str = "", kind: str = "hold") -> ControlStep:
        self.counts["hold"] += 1
        key = reason.split(":")[0] if reason.startswith("linearisation") else reason
        self.hold_reasons[key] = self.hold_reasons.get(key, 0) + 1
        self.osqp.reset_warm_start()
        return ControlStep(np.asarray(u_prev, dtype=float).copy(), f"{kind}:{reason}", iterations,
                           time.perf_counter() - t0, qp_time, backend, None)
