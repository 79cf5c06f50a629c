"""IK as a nonlinear program: CasADi ``nlpsol('ipopt')`` with the limits as constraints.

Variables: the first-cell angles ``tau`` (2). Objective: ``|A v(tau) - b|^2`` (the
residual rows of :mod:`tdscr_ctrl.ik.problem`, mm-equivalent), zero at a reachable
target and the closest pose otherwise. Constraints (from the description): each
segment's bending angle within +-bending_limit_deg, each tendon's q within its stroke,
each tension within +-tension_N; in mode II the held tendon's q as an equality.
The tendon motion directions ``s`` and the model parameters ``p`` are parameters of
the NLP, so one solver object serves every target.
"""

from __future__ import annotations

import weakref

import casadi as ca
import numpy as np

from ..conventions import MM_PER_M
from .compiled import CompiledFunction
from .guess import compiled_pcc_guess
from .problem import LimitBox, Problem, RawSolution, solve_from_start
from .result import IKResult
from .settings import IKMode, IpoptSettings


TIP_OUTPUTS = ("pose", "q", "tension", "total_angle")  #: the model's chain outputs a solution reports


class IpoptIK:
    """The IK NLP of one model, built once (one nlpsol per settings)."""

    def __init__(self, model, settings: IpoptSettings | None = None):
        self.model = model
        self.settings = settings or IpoptSettings()
        self.limits = LimitBox(model)
        self.limits.prepare(model.p_nominal)
        npar = len(model.p_nominal)
        tau = ca.SX.sym("tau", 2)
        P = ca.SX.sym("P", 2 + npar + 10 + 2)
        s, p, A, b = P[0:2], P[2:2 + npar], ca.reshape(P[2 + npar:12 + npar], 2, 5), P[12 + npar:]
        c = model.chain(tau=tau, s=s, p=p)  # outputs by name
        pose, q, tension, total = (c[n] for n in TIP_OUTPUTS)
        r = ca.mtimes(A, ca.vertcat(pose, q)) - b
        self._nlp = {"x": tau, "p": P, "f": ca.dot(r, r), "g": ca.vertcat(total, q, tension)}
        self._out = CompiledFunction(  # the tip outputs at the solution, by name (the CasADi VM)
            ca.Function("ipopt_tip", [tau, s, p], [pose, q, tension, total], ["tau", "s", "p"], list(TIP_OUTPUTS)),
            None).outputs(*TIP_OUTPUTS)
        self._solvers: dict[IpoptSettings, ca.Function] = {}
        desc = model.desc
        self.guess = compiled_pcc_guess(desc).outputs("theta")
        self._cells = np.array([seg.cells for seg in desc.segments], dtype=float)
        tm = np.radians(desc.bending_limit_deg)
        (qlo, qhi), T = desc.limits.q_mm, desc.limits.tension_N
        self._lbg = np.array([-tm, -tm, qlo / MM_PER_M, qlo / MM_PER_M, -T[0], -T[1]])
        self._ubg = np.array([tm, tm, qhi / MM_PER_M, qhi / MM_PER_M, T[0], T[1]])
        self._solver(self.settings)  # build the NLP solver now, not in the first solve

    def _solver(self, st: IpoptSettings) -> ca.Function:
        f = self._solvers.get(st)
        if f is None:
            opts = {
                "ipopt.tol": st.tol,
                "ipopt.acceptable_tol": 1e-10,
                "ipopt.max_iter": st.max_iterations,
                "ipopt.print_level": st.print_level,
                "ipopt.sb": "yes",
                "ipopt.bound_relax_factor": 0.0,  # the limits are hard: no relaxed bounds
                "print_time": False,
            }
            f = self._solvers[st] = ca.nlpsol("ik_ipopt", "ipopt", self._nlp, opts)
        return f

    def solve(self, x_mm, phi_deg, *, warm=None, dirs=None, mode: IKMode = "I", q_held_mm=None, p=None,
              settings: IpoptSettings | None = None) -> IKResult:
        return solve_from_start(self, x_mm, phi_deg, warm, dirs, mode, q_held_mm, p, settings, self._nlp_solve, "ipopt")

    def _nlp_solve(self, prob: Problem, s, p, tau0, st: IpoptSettings) -> RawSolution:
        lo, hi = self.limits.box(s, p)
        A, b = prob.A, prob.b
        lbg, ubg = self._lbg.copy(), self._ubg.copy()
        if prob.mode == "II":  # the held tendon is an equality constraint, not an objective row
            lbg[2] = ubg[2] = prob.q_held_mm / MM_PER_M
            A, b = A.copy(), b.copy()
            A[0], b[0] = 0.0, 0.0
        P = np.concatenate([s, p, A.ravel(order="F"), b])
        solver = self._solver(st)
        out = solver(x0=np.clip(tau0, lo, hi), p=P, lbx=lo, ubx=hi, lbg=lbg, ubg=ubg)
        stats = solver.stats()
        tau = np.asarray(out["x"]).ravel()
        pose, q, tension, total = self._out(tau, s, p)
        ok = stats.get("success", False)
        rs = stats.get("return_status", "")
        stop = "converged" if ok else ("max_iterations" if "Maximum" in rs else "unreachable")
        return RawSolution(tau, pose, q, tension, total, int(stats.get("iter_count", 0)), stop)


_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def ipopt_ik(model) -> IpoptIK:
    f = _CACHE.get(model)
    if f is None:
        f = _CACHE[model] = IpoptIK(model)
    return f
