"""The model's tip pose at an encoder reading, fast: Newton on ``q(tau) = q`` carried over the
control steps, one compiled evaluation of ``model.jac_tau`` per moving step.

The catheter moves a little per control step, so the first-cell angles ``tau`` of the last
step are a Newton start one step away from the solution. One Newton step from there (the
Jacobian ``dq/dtau`` is the last evaluation's) and one evaluation of the chain with its
Jacobians at the new ``tau`` leave a residual ``r = q - q(tau)`` quadratic in the step; the
pose is then corrected to first order, ``pose(tau) + dpose/dtau (dq/dtau)^-1 r``, whose error
is of the order ``|r|^3 / |r_prev|^2`` (the quadratic convergence measured on the step just
taken). The next step starts from there: a Newton iteration spread over the control steps.
A reading the carried ``tau`` does not reach within ``NEWTON_STEPS`` (``FLIP_NEWTON_STEPS`` when
the friction directions changed since it was taken) is solved from scratch (``model.fk``). Descriptions with a tip load (whose chain ``jac_tau`` does not hold) use the
model's ``fk_warm``/``fk`` instead.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from ..arrays import max_abs
from ..conventions import DEG_PER_RAD, MM_PER_M
from ..ik.compiled import compile_function
from ..model.catheter import CatheterModel
from ..model.linearised import FLIP_NEWTON_STEPS

#: Newton steps from the carried solution before a reading is solved from scratch
NEWTON_STEPS = 4
#: readings solved from scratch a PoseSolver keeps (keeping_cold: a real-time loop's first step)
KEPT_COLD_MAX = 8
#: the outputs of ``model.jac_tau`` used (by name)
JAC_OUTPUTS = ("pose", "q", "dpose_dtau", "dq_dtau")


@dataclass(frozen=True)
class PoseSolution:
    """The model at a tendon reading ``q_m`` (m) with directions ``s``: the pose (m, m, rad), its
    Jacobian ``dpose/dq`` (mm/mm, deg/mm), and the evaluation point it was corrected from
    (``tau``, ``q(tau)``, the Jacobians there) for the next reading's Newton start."""

    q_m: np.ndarray
    s: np.ndarray
    pose_si: np.ndarray  # (3,) corrected to q_m
    tau: np.ndarray
    q_tau: np.ndarray
    Jp: np.ndarray  # (3, nseg) dpose/dtau at tau
    Jq_inv: np.ndarray  # (nseg, nseg) (dq/dtau)^-1 at tau

    @property
    def pose(self) -> np.ndarray:
        """Pose in mm, mm, deg."""
        p = self.pose_si
        return np.array([p[0] * MM_PER_M, p[1] * MM_PER_M, p[2] * DEG_PER_RAD])

    def jacobian_mm(self) -> np.ndarray:
        """dpose/dq (mm/mm, deg/mm) at the evaluation point."""
        J = self.Jp @ self.Jq_inv
        J[2] *= DEG_PER_RAD / MM_PER_M
        return J


def _inverse2(a: float, b: float, c: float, d: float) -> np.ndarray:
    """Inverse of [[a, b], [c, d]] in closed form (NaN where singular)."""
    det = a * d - b * c
    if det == 0.0:
        return np.full((2, 2), np.nan)
    return np.array([[d, -b], [-c, a]]) / det


def _inverse(A: np.ndarray) -> np.ndarray:
    """Inverse of a small square matrix (closed form for 2x2; NaN where singular)."""
    if A.shape == (2, 2):
        return _inverse2(*A.ravel().tolist())
    try:
        return np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return np.full(A.shape, np.nan)


class PoseSolver:
    """Tip pose of ``model`` (parameters ``p``) at tendon readings, warm-started (module docstring).

    ``tol_m``: the accepted error of the pose's tendon residual (m). ``compile``: the chain as
    compiled C (cached; the CasADi VM without a compiler or with TDSCR_NO_COMPILE).
    ``cold_solves`` counts the readings solved from scratch.
    """

    def __init__(self, model: CatheterModel, p: np.ndarray, tol_m: float, compile: bool = True):
        self.model, self.p, self.tol_m = model, p, float(tol_m)
        self._fn = None if model.has_tip_load else compile_function(
            model.jac_tau, purpose=f"the estimator's model ({model.desc.name}/{model.variant})", enabled=compile)
        self.cold_solves = 0
        f = model.jac_tau
        self._out = [f.index_out(name) for name in JAC_OUTPUTS]  # (the outputs by name)
        self._nz = {i: f.sparsity_out(i).get_triplet() for i in self._out}  # (rows, cols) of the nonzeros
        self._pos2: dict[int, tuple[int, ...]] = {}  # (flat 2x2 positions of the nonzeros, _entries2)
        self._fk_tau, self._fk_res = model.fk.index_out("tau"), model.fk.index_out("q_residual")
        self._kept: dict[bytes, np.ndarray | None] = {}  # first-cell angles solved from scratch (keeping_cold)
        self._keep = False

    @contextmanager
    def keeping_cold(self):
        """Inside: every reading solved from scratch is kept (its first-cell angles, by the exact
        ``q_m`` and ``s``), and a later cold solve of the same reading takes them instead of calling
        ``model.fk`` again: the same numbers, without the ~2 ms (a real-time loop's first step,
        solved before the clock: TipEstimator.warm_up)."""
        self._keep = True
        try:
            yield self
        finally:
            self._keep = False

    def _cold_tau(self, q_m: np.ndarray, s: np.ndarray) -> np.ndarray | None:
        """The first-cell angles of ``model.fk`` at (q_m, s) (None: not placed within tol_m)."""
        key = np.asarray(q_m, dtype=float).tobytes() + np.asarray(s, dtype=float).tobytes()
        if key in self._kept:
            tau = self._kept[key]
            return None if tau is None else tau.copy()
        out = self.model.fk(q_m, s, self.p)
        tau = np.asarray(out[self._fk_tau], dtype=float).ravel()
        if not np.all(np.isfinite(tau)) or not np.all(np.abs(np.asarray(out[self._fk_res])) <= self.tol_m):
            tau = None
        if self._keep and len(self._kept) < KEPT_COLD_MAX:
            self._kept[key] = None if tau is None else tau.copy()
        return tau

    def _dense(self, i: int, v: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """Output ``i`` of jac_tau as a dense array (the compiled call gives its nonzeros only)."""
        if v.size == shape[0] * shape[1]:
            return v.reshape(shape, order="F").copy()
        out = np.zeros(shape)
        rows, cols = self._nz[i]
        out[rows, cols] = v
        return out

    def _eval(self, tau: np.ndarray, s: np.ndarray, q_m: np.ndarray) -> tuple[PoseSolution, float]:
        out = self._fn(tau, s, self.p)  # (the output buffers are reused: copied below)
        n = q_m.size
        ip, iq, ijp, ijq = self._out
        if n != 2 or out[ijp].size != 6 or out[iq].size != 2 or out[ip].size != 3:
            pose, q = self._dense(ip, out[ip], (3, 1))[:, 0], self._dense(iq, out[iq], (n, 1))[:, 0]
            Jp, Jq = self._dense(ijp, out[ijp], (3, n)), self._dense(ijq, out[ijq], (n, n))
            Jqi = _inverse(Jq)
            r = q_m - q
            pose_c = pose + Jp @ (Jqi @ r)
            return PoseSolution(q_m, s, pose_c, tau, q, Jp, Jqi), float(np.abs(r).max())
        # two segments: the same numbers as above with fewer array calls (dq/dtau's entries as floats)
        q = out[iq].copy()
        Jp = out[ijp].reshape((3, 2), order="F").copy()
        Jqi = _inverse2(*self._entries2(ijq, out[ijq]))
        r = q_m - q
        pose_c = out[ip] + Jp @ (Jqi @ r)
        r0, r1 = r.tolist()
        a0, a1 = abs(r0), abs(r1)
        return PoseSolution(q_m, s, pose_c, tau, q, Jp, Jqi), (a0 if (a0 > a1 or a0 != a0) else a1)  # (np.max: NaN wins)

    def _entries2(self, i: int, v: np.ndarray) -> tuple[float, float, float, float]:
        """The entries (a, b, c, d) = ([0, 0], [0, 1], [1, 0], [1, 1]) of jac_tau's 2x2 output ``i`` from its nonzeros
        ``v`` (or all four entries, column-major: the CasADi VM's answer, as :meth:`_dense`)."""
        if v.size == 4:
            a, c, b, d = v.tolist()
            return a, b, c, d
        pos = self._pos2.get(i)
        if pos is None:
            rows, cols = self._nz[i]
            pos = self._pos2[i] = tuple(2 * r + c for r, c in zip(rows, cols))
        e = [0.0, 0.0, 0.0, 0.0]
        for k, x in zip(pos, v.tolist()):
            e[k] = x
        return e[0], e[1], e[2], e[3]

    def _converged(self, r: float, r_prev: float) -> bool:
        # the corrected pose's error ~ |r|^3 / |r_prev|^2 once in the quadratic regime
        return r <= self.tol_m or (r <= 0.1 * r_prev and r**3 <= self.tol_m * r_prev**2)

    def solve(self, q_m: np.ndarray, s: np.ndarray, warm: PoseSolution | None) -> PoseSolution | None:
        """The model at ``q_m`` (m), directions ``s``, Newton from ``warm`` (None: from scratch).
        None when the model cannot place the reading."""
        if self._fn is None:
            return self._solve_fk(q_m, s, warm)
        sol = None
        if warm is not None:
            tau, q_tau, Jqi = warm.tau, warm.q_tau, warm.Jq_inv
            steps = NEWTON_STEPS
            if not (warm.s.shape == s.shape and (warm.s == s).all()):  # other friction directions: the chain at
                sol, _ = self._eval(tau, s, q_m)  # the carried tau first
                steps = FLIP_NEWTON_STEPS
                tau, q_tau, Jqi = sol.tau, sol.q_tau, sol.Jq_inv
            r_prev = max_abs(q_m - q_tau)
            if r_prev <= self.tol_m and sol is not None:
                return sol if self._ok(sol) else None
            for _ in range(steps):
                tau = tau + Jqi @ (q_m - q_tau)
                sol, r = self._eval(tau, s, q_m)
                if not np.isfinite(sol.pose_si).all():
                    break
                if self._converged(r, r_prev):
                    return sol
                tau, q_tau, Jqi, r_prev = sol.tau, sol.q_tau, sol.Jq_inv, r
        self.cold_solves += 1
        tau = self._cold_tau(q_m, s)
        if tau is None:
            return None
        sol, _ = self._eval(tau, s, q_m)
        return sol if self._ok(sol) else None

    @staticmethod
    def _ok(sol: PoseSolution) -> bool:
        return bool(np.all(np.isfinite(sol.pose_si)) and np.all(np.isfinite(sol.tau)))

    def _solve_fk(self, q_m: np.ndarray, s: np.ndarray, warm: PoseSolution | None) -> PoseSolution | None:
        """With a tip load: the model's own warm-started inversion, cold when it does not converge."""
        out = None
        if warm is not None:
            out = self.model.fk_warm(q=q_m, s=s, p=self.p, tau_guess=warm.tau)
            if not np.all(np.abs(np.asarray(out["q_residual"])) <= self.tol_m):
                out = None
        if out is None:
            self.cold_solves += 1
            out = self.model.fk(q=q_m, s=s, p=self.p)
            if not np.all(np.abs(np.asarray(out["q_residual"])) <= self.tol_m):
                return None
        pose, tau = np.asarray(out["pose"]).ravel(), np.asarray(out["tau"]).ravel()
        jt = self.model.jac_tau(tau=tau, s=s, p=self.p)
        sol = PoseSolution(q_m, s, pose, tau, np.asarray(jt["q"]).ravel(), np.asarray(jt["dpose_dtau"]),
                           _inverse(np.asarray(jt["dq_dtau"])))
        return sol if self._ok(sol) else None
