"""The trajectory QP: the model linearised at every knot (mpc.Linearizer), one Opti + Ipopt problem
over the actuator trajectories, re-solved round by round until the true model agrees (:func:`optimise_knots`).
"""

from __future__ import annotations

import math
from typing import Callable

import casadi as ca
import numpy as np

from ..errors import SolverError
from ..model.catheter import CatheterModel
from ..mpc import Linearizer
from .moves import model_reference, rates_of
from .reversals import monotone_projection, reversal_moves
from .settings import TrajoptSettings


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
