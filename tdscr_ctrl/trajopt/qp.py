"""The trajectory QP: the model linearised at every knot (``lin_at_tau``, as the MPC does), one Opti + Ipopt problem
over the actuator trajectories, re-solved round by round until the true model agrees (:func:`optimise_knots`).
"""

from __future__ import annotations

import math
import weakref
from typing import Callable

import casadi as ca
import numpy as np

from ..conventions import DEG_PER_RAD, MM_PER_M
from ..errors import SolverError
from ..function_cache import key_of
from ..ik.compiled import compile_cached
from ..model.catheter import CatheterModel
from ..model.linearised import lin_at_tau
from .moves import rates_of
from .reversals import monotone_projection, reversal_moves
from .settings import TrajoptSettings
from .tip import ModelTip, one_per_model


def _problem(model: CatheterModel, K: int, dt_s: float, st: TrajoptSettings, rot_free: bool, contour: bool):
    """The Opti problem of K knots, built once per model and shape and re-solved with new parameters."""
    cache = _PROBLEMS.setdefault(model, {})
    key = (K, float(dt_s), st, bool(rot_free), bool(contour))
    if key not in cache:
        cache.clear()  # (one shape at a time: a plan re-solves the same problem; tasks of other sizes rebuild)
        cache[key] = _LinearisedProblem(model, K, dt_s, st, rot_free, contour=contour)
    return cache[key]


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
        # the position limits, the trust region and (rot not free) the held rotation are one box per input,
        # P_trust_lo/hi (solve: the intersection), one constraint row per variable
        qlo, qhi = (np.broadcast_to(np.asarray(v, dtype=float) * m, (2,)) for v in model.desc.q_range_mm())
        ilo, ihi = lim.ins_mm
        rlo, rhi = lim.rot_deg
        self.rot_free = rot_free
        self.box_lo = np.array([qlo[0], qlo[1], rlo + st.stroke_margin, ilo + st.stroke_margin])
        self.box_hi = np.array([qhi[0], qhi[1], rhi - st.stroke_margin, ihi - st.stroke_margin])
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
        # expand: the QP as SX (unexpanded, ~0.3 s less to build, but make demo's peak moved 0.318 -> 0.329 mm)
        o.solver("ipopt", {"print_time": False, "expand": True}, {
            "print_level": st.print_level, "max_iter": st.ipopt_max_iter, "tol": st.ipopt_tol,
            "sb": "yes", "mu_strategy": "adaptive",
            # a QP: its Hessian and constraint Jacobians do not depend on U (evaluated once per solve)
            "hessian_constant": "yes", "jac_c_constant": "yes", "jac_d_constant": "yes",
            # each round starts from the last round's multipliers (the problem changes little between rounds)
            "warm_start_init_point": "yes", "warm_start_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6,
            "mu_init": 1e-4,
        })
        self._lam: np.ndarray | None = None  # the last solve's constraint multipliers (None: start from zero)
        self.opti = o

    def forget_multipliers(self) -> None:
        self._lam = None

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
        o.set_value(self.P_start, start.reshape(4, 1))
        lo, hi = np.maximum(u0 - trust, self.box_lo), np.minimum(u0 + trust, self.box_hi)
        if not self.rot_free:
            lo[:, 2] = hi[:, 2] = rot
        o.set_value(self.P_trust_lo, lo.T)
        o.set_value(self.P_trust_hi, hi.T)
        o.set_value(self.P_w, weights.reshape(1, -1))
        o.set_initial(self.U, u0.T)
        o.set_initial(o.lam_g, self._lam if self._lam is not None else np.zeros(o.ng))
        try:
            sol = o.solve()
            status = "solved"
        except RuntimeError:
            sol = o.debug
            status = str(sol.stats().get("return_status", "failed"))
        stats = sol.stats()
        self._lam = np.asarray(sol.value(o.lam_g)).ravel() if status == "solved" else None
        U = np.asarray(sol.value(self.U)).reshape(4, self.K).T
        pred = np.asarray(sol.value(self.pred)).reshape(3, self.K).T
        return U, pred, status, int(stats.get("iter_count", 0))


#: Newton iterations of the exact linearisation at one knot before a full solve of the model (model.fk)
EXACT_NEWTON_ITERS = 8
#: the first-cell angles have converged when a Newton step moves them less than this (rad): the step's
#: second-order error (~1e-14 m) is far below the model's own solve tolerance (model.fk: 1e-9)
EXACT_TAU_TOL_RAD = 1e-7

_LINEARISERS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_PROBLEMS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


class ExactLinearisation:
    """The model linearised exactly at every knot of a plan (planner units), the way
    mpc.Linearizer does it at one reading (its compiled ``jac_tau`` Function, the implicit
    function theorem), but solved to convergence: Newton on ``q(tau) = q`` from a warm start
    (the same knot's angles in the previous round, else the previous knot's) until a step is
    below EXACT_TAU_TOL_RAD, else a full solve (``model.fk``). The same answer as a full solve
    at every knot (what the planner did before) at a small fraction of its cost; the Jacobians
    of all knots are converted at once."""

    def __init__(self, model: CatheterModel):
        self.model = model
        # the MPC's lin_at_tau Function, compiled (cached C, found by the model's recipe: a later
        # process loads it without building the Function)
        self.evaluate = compile_cached(lambda: lin_at_tau(model), name="lin_at_tau",
                                       key=key_of("lin_at_tau", model.cache_key), purpose="the MPC linearisation")
        self._at = self.evaluate.outputs(  # one C call, the outputs by name (resolved once)
            "pose", "q", "dpose_dtau", "dq_dtau", "tension", "dT_dtau", "total", "dtotal_dtau")
        self._tau: np.ndarray | None = None  # (K, 2) the last call's angles, the next call's warm start
        self.full_solves = 0
        self.tip = ModelTip.of(model)

    @classmethod
    def of(cls, model: CatheterModel) -> "ExactLinearisation":
        """One per model (its compiled Function is loaded once per process)."""
        return one_per_model(_LINEARISERS, model, cls)

    def _solve_tau(self, q_m: np.ndarray, s: np.ndarray, p, tau0) -> tuple[np.ndarray, tuple]:
        tau = None if tau0 is None or not np.all(np.isfinite(tau0)) else np.array(tau0, dtype=float)
        qm0, qm1 = q_m.tolist()  # (Python floats: the same IEEE arithmetic as numpy's scalars, a fraction of the cost)
        for attempt in range(2):
            if tau is None:
                self.full_solves += 1
                _, _, tau, _, res = self.tip.solve(q_m, s, p)  # (model.fk, compiled)
                if not (np.all(np.isfinite(tau)) and float(np.max(np.abs(np.asarray(res)))) < 1e-9):
                    raise SolverError(f"trajectory optimisation: the model cannot place q = {q_m * MM_PER_M} mm",
                                      problem=(q_m, s), answer=np.asarray(res))
            for _ in range(EXACT_NEWTON_ITERS):
                out = self._at(tau, s, p)  # (buffers reused by the next call)
                q0, q1 = out[1].tolist()  # q
                j0, j1, j2, j3 = out[3].tolist()  # dq_dtau (column-major 2x2)
                dq0, dq1 = qm0 - q0, qm1 - q1
                det = j0 * j3 - j2 * j1
                if not (math.isfinite(det) and det != 0.0):
                    break
                d0, d1 = (j3 * dq0 - j2 * dq1) / det, (j0 * dq1 - j1 * dq0) / det
                if max(abs(d0), abs(d1)) <= EXACT_TAU_TOL_RAD:  # converged: the values at tau + d to first
                    pose, q, Jp, Jq_, T, dT, tot, dtot = (np.array(o, dtype=float) for o in out)  # order (O(d^2))
                    d = np.array([d0, d1])
                    pose += Jp.reshape((3, 2), order="F") @ d
                    T += dT.reshape((2, 2), order="F") @ d
                    tot += dtot.reshape((2, 2), order="F") @ d
                    return tau + d, (pose, q, Jp, Jq_, T, dT, tot, dtot)
                if not (math.isfinite(d0) and math.isfinite(d1)):
                    break
                tau = tau + np.array([d0, d1])
            tau = None  # no convergence from the warm start: a full solve
        raise SolverError(f"trajectory optimisation: no exact linearisation at q = {q_m * MM_PER_M} mm",
                          problem=(q_m, s))

    def reset(self) -> None:
        """Forget the warm start (the next call starts along its path from a full solve at the first knot)."""
        self._tau = None

    def __call__(self, u: np.ndarray, dirs: np.ndarray, p) -> dict:
        """pose (K, 3) mm, mm, deg; J (K, 3, 2) mm/mm, deg/mm; T (K, 2) N, JT (K, 2, 2) N/mm;
        b (K, 2) segment angles (rad), Jb (K, 2, 2) rad/mm at the inputs ``u`` (K, 4)."""
        K = len(u)
        warm = self._tau if self._tau is not None and len(self._tau) == K else None
        taus = np.empty((K, 2))
        pose, Jp, Jq, T, dT, tot, dtot = (np.empty((K, 3)), np.empty((K, 3, 2)), np.empty((K, 2, 2)),
                                          np.empty((K, 2)), np.empty((K, 2, 2)), np.empty((K, 2)), np.empty((K, 2, 2)))
        q_all = np.asarray(u, dtype=float)[:, :2] / MM_PER_M
        s_all = np.asarray(dirs, dtype=float)
        prev = None
        for k in range(K):
            t0 = warm[k] if warm is not None else prev
            taus[k], out = self._solve_tau(q_all[k], s_all[k], p, t0)
            prev = taus[k]
            pose[k], T[k], tot[k] = out[0], out[4], out[6]
            Jp[k] = out[2].reshape((3, 2), order="F")
            Jq[k] = out[3].reshape((2, 2), order="F")
            dT[k] = out[5].reshape((2, 2), order="F")
            dtot[k] = out[7].reshape((2, 2), order="F")
        self._tau = taus
        inv = np.linalg.inv(Jq)
        return {"pose": pose * np.array([MM_PER_M, MM_PER_M, DEG_PER_RAD]),
                "J": (Jp @ inv) * np.array([[1.0], [1.0], [DEG_PER_RAD / MM_PER_M]]),
                "T": T, "JT": (dT @ inv) / MM_PER_M, "b": tot, "Jb": (dtot @ inv) / MM_PER_M}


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
    st = settings
    K = len(ref)
    lin_all = ExactLinearisation.of(model)
    prob = _problem(model, K, dt_s, st, rot_free, tangent is not None)
    u = u_warm.copy()
    u[:, :2] = monotone_projection(u[:, :2], dirs)
    trust = np.array([st.trust_mm, st.trust_mm, 360.0, 5.0 * st.trust_mm])
    status, rounds, iters = "not run", 0, 0
    pp = model.p_nominal if p is None else p
    lin_all.reset()
    prob.forget_multipliers()  # (a plan starts cold: its result does not depend on the one before)
    lin = lin_all(u, dirs, pp)
    for rounds in range(1, st.max_rounds + 1):
        u_new, pred, status, it = prob.solve(lin, ref, u_warm[:, 2], u, start_u, trust, np.ones(K), dirs, tangent)
        iters += it
        if status != "solved":
            raise SolverError(f"trajectory optimisation: Ipopt did not solve round {rounds} ({status})",
                              problem=prob, answer=u_new)
        lin_new = lin_all(u_new, dirs, pp)  # the true model at the new plan, and the next round's linearisation
        true = np.column_stack([lin_new["pose"][:, 0], lin_new["pose"][:, 1] + u_new[:, 3], lin_new["pose"][:, 2]])
        gap = np.hypot(true[:, 0] - pred[:, 0], true[:, 1] - pred[:, 1]).max()
        step = np.abs(u_new - u).max(axis=0)  # per input: q1, q2 (mm), rot (deg), ins (mm)
        if progress:
            progress(f"  round {rounds}: Ipopt {it} iterations, model vs linear prediction {gap:.2g} mm, "
                     f"largest input change: tendons {step[:2].max():.4f} mm, rotation {step[2]:.3f} deg, "
                     f"insertion {step[3]:.4f} mm")
        u, lin = u_new, lin_new
        if gap <= st.agree_tol_mm:
            status = "converged"
            break
    else:
        status = f"stopped after {st.max_rounds} rounds"
    return u, status, rounds, iters
