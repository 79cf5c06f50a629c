"""The fast IK solver for the control loop: one compiled call runs a whole bounded LM loop.

Design (why it is fast):

- It works in tendon-angle space ``tau`` (see :mod:`tdscr_ctrl.ik.problem`), where the
  pose, ``q`` and the tensions are one explicit pass of the model: no inner root-finding.
- Exact Jacobians: the model's ``jac_tau`` (CasADi AD) gives pose and q with their
  derivatives in one evaluation (~1.5 times a pose evaluation).
- The loop is one CasADi Function: an initial evaluation, then :data:`MAX_UNROLLED`
  conditional steps (``Function.conditional``: a finished loop skips the remaining
  steps entirely). Each step proposes a Levenberg-Marquardt step on the box
  ``lo <= tau <= hi`` (free step; else one coordinate fixed at its bound and the other
  re-optimised; the candidate with the least model cost), evaluates the model there,
  and accepts it if the residual decreased (else raises the damping). It stops when
  both residual rows are within tolerance, at a stationary point (closest pose of an
  unreachable target) or after ``max_iterations``.
- That Function is generated as C, compiled once with the machine's gcc (cached, see
  :mod:`tdscr_ctrl.ik.compiled`) and called through ctypes (~1 us overhead instead of
  ~14 us for a CasADi call). Without a compiler the same Function runs in the VM.
- Cold start: the paper's PCC guess (eq. 19, :mod:`tdscr_ctrl.ik.guess`) converted to
  first-cell angles with the model's capstan start (the tension decay along a segment),
  inside the same call. Warm start: the previous solution's ``tau`` (and directions); when
  the previous solution is far from the new target (> FAR_MM or FAR_DEG) the loop also
  evaluates the cold guess and starts from whichever is closer (one extra evaluation,
  skipped when tracking).
"""

from __future__ import annotations

import time
import weakref

import casadi as ca
import numpy as np

from ..conventions import MM_PER_M
from ..function_cache import key_of
from .compiled import compile_cached
from .guess import compiled_pcc_guess, pcc_guess_function
from .problem import LimitBox, Problem, RawSolution, assemble, cold_segment_angles, make_problem, solve_with_directions, warm_start, start_directions
from .result import IKResult
from .settings import MAX_UNROLLED, FastSettings, IKMode

LAM_MIN, LAM_MAX = 1e-10, 1e12  #: LM damping range (relative to diag J^T J)
STATIONARY_REL = 1e-10  #: accepted step lowering the cost by less than this (relative): stationary
FAR_MM, FAR_DEG = 2.0, 10.0  #: a warm start this far from the new target also tries the cold guess

# state vector layout
_TAU, _R, _J, _COST, _LAM, _RUN, _IT, _ST = slice(0, 2), slice(2, 4), slice(4, 8), 8, 9, 10, 11, 12
_POSE, _Q, _TEN, _TOT = slice(13, 16), slice(16, 18), slice(18, 20), slice(20, 22)
NSTATE = 22
_STOP = {1: "converged", 2: "unreachable", 3: "max_iterations", 0: "max_iterations"}


class _Layout:
    """Offsets of the parameter vector P = [s, p, A(2x5, column-major), b, lo, hi, tol, lam0, max_iter]."""

    def __init__(self, npar: int):
        o = 0
        self.s = slice(o, o + 2); o += 2
        self.p = slice(o, o + npar); o += npar
        self.A = slice(o, o + 10); o += 10
        self.b = slice(o, o + 2); o += 2
        self.lo = slice(o, o + 2); o += 2
        self.hi = slice(o, o + 2); o += 2
        self.tol = slice(o, o + 2); o += 2
        self.lam0 = o; o += 1
        self.max_iter = o; o += 1
        self.n = o
        # loop input u = [tau0 (2), cold, x_mm, phi_deg, mode2, q_held_mm, pick, P]
        self.u_head = 8
        self.nu = self.u_head + self.n


def _clip(v, lo, hi):
    return ca.fmin(ca.fmax(v, lo), hi)


def build_loop(model) -> ca.Function:
    """The whole IK loop as one MX Function ``fastik(u) -> state`` (see :class:`_Layout`)."""
    L = _Layout(len(model.p_nominal))
    P = ca.SX.sym("P", L.n)
    s, p = P[L.s], P[L.p]
    A = ca.reshape(P[L.A], 2, 5)
    b, lo, hi, tol = P[L.b], P[L.lo], P[L.hi], P[L.tol]

    # --- one model evaluation: residual rows and their Jacobian --------------------------
    tau = ca.SX.sym("tau", 2)
    j = model.jac_tau(tau=tau, s=s, p=p)  # outputs by name
    pose, q, Jp, Jq, total, tension = (j[k] for k in ("pose", "q", "dpose_dtau", "dq_dtau", "total_angle", "tension"))
    r = ca.mtimes(A, ca.vertcat(pose, q)) - b
    Jr = ca.mtimes(A, ca.vertcat(Jp, Jq))
    ev = ca.Function("fastik_eval", [tau, P],
                     [ca.vertcat(r, ca.vec(Jr), ca.dot(r, r), pose, q, tension, total)], {"cse": True})

    # --- state after an evaluation ---------------------------------------------------------
    X = ca.SX.sym("X", NSTATE)
    E = ca.SX.sym("E", 16)  # r(2) Jr(4) cost pose(3) q(2) tension(2) total(2)
    t = ca.SX.sym("t", 2)

    def from_eval(tt, e, lam, iters, status):
        return ca.vertcat(tt, e[0:7], lam, status == 0, iters, status, e[7:16])

    e_r = E[0:2]
    conv_e = ca.logic_and(ca.fabs(e_r[0]) <= tol[0], ca.fabs(e_r[1]) <= tol[1])
    st0 = ca.if_else(conv_e, 1, 0)
    init_state = ca.Function("fastik_init_state", [t, P, E], [from_eval(t, E, P[L.lam0], 0, st0)])

    # --- LM proposal on the box -----------------------------------------------------------
    tau_k, r_k, J_k, lam = X[_TAU], X[_R], ca.reshape(X[_J], 2, 2), X[_LAM]
    H = ca.mtimes(J_k.T, J_k)
    g = ca.mtimes(J_k.T, r_k)
    dvec = ca.diag(H) + 1e-12 * (H[0, 0] + H[1, 1]) + 1e-300
    M = H + lam * ca.diag(dvec)
    det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    d = -ca.vertcat(M[1, 1] * g[0] - M[0, 1] * g[1], -M[1, 0] * g[0] + M[0, 0] * g[1]) / det

    def model_cost(tt):
        dd = tt - tau_k
        rr = r_k + ca.mtimes(J_k, dd)
        return ca.dot(rr, rr) + lam * ca.dot(dvec, dd * dd)

    cands = [_clip(tau_k + d, lo, hi)]
    for i in range(2):
        o = 1 - i
        ti = _clip(tau_k[i] + d[i], lo[i], hi[i])
        di = ti - tau_k[i]
        do = -(g[o] + H[o, i] * di) / M[o, o]
        to = _clip(tau_k[o] + do, lo[o], hi[o])
        cands.append(ca.vertcat(ti, to) if i == 0 else ca.vertcat(to, ti))
    best, best_c = cands[0], model_cost(cands[0])
    for c in cands[1:]:
        mc = model_cost(c)
        better = mc < best_c
        best = ca.if_else(better, c, best)
        best_c = ca.if_else(better, mc, best_c)
    propose = ca.Function("fastik_propose", [X, P], [best])

    # --- accept / reject -------------------------------------------------------------------
    cost_k, cost_t = X[_COST], E[6]
    accept = cost_t < cost_k
    iters = X[_IT] + 1
    lam_acc = ca.fmax(lam * 0.2, LAM_MIN)
    lam_rej = ca.fmax(lam * 10.0, 1e-3)
    stationary = ca.logic_or(
        ca.logic_and(accept, cost_k - cost_t <= STATIONARY_REL * cost_k),
        ca.logic_or(ca.logic_and(ca.logic_not(accept), lam_rej > LAM_MAX),
                    ca.logic_and(accept, ca.mmax(ca.fabs(t - tau_k)) <= 1e-15)),
    )
    status = ca.if_else(ca.logic_and(accept, conv_e), 1,
                        ca.if_else(stationary, 2, ca.if_else(iters >= P[L.max_iter], 3, 0)))
    acc_state = from_eval(t, E, lam_acc, iters, status)
    rej_state = ca.vertcat(X[0:9], lam_rej, status == 0, iters, status, X[13:NSTATE])
    update = ca.Function("fastik_update", [X, P, t, E], [ca.if_else(accept, acc_state, rej_state)])

    # --- cold start: PCC guess (eq. 19) -> first-cell angles through the capstan start ---------
    desc = model.desc
    xs, phis, m2, qh = (ca.SX.sym(n) for n in ("x_mm", "phi_deg", "mode2", "q_held_mm"))
    tmax = float(np.radians(desc.bending_limit_deg))
    L1, L2 = (seg.length_mm for seg in desc.segments)
    theta_pcc = pcc_guess_function()(x_mm=xs, phi_deg=phis, theta_max_rad=tmax, L1_mm=L1, L2_mm=L2)["theta"]
    th1_hold = qh / desc.D0_mm
    theta_hold = ca.vertcat(th1_hold, phis * np.pi / 180.0 - th1_hold)
    theta = ca.if_else(m2, theta_hold, theta_pcc)
    n_cells = ca.DM([seg.cells for seg in desc.segments])
    tau_cold = model.capstan_start(theta * desc.D0_mm / MM_PER_M, s, p, n_cells)
    cold = ca.Function("fastik_cold", [xs, phis, m2, qh, P], [_clip(tau_cold, lo, hi)])

    # --- the loop ----------------------------------------------------------------------------
    XM, PM = ca.MX.sym("X", NSTATE), ca.MX.sym("P", L.n)
    tm = propose(XM, PM)
    step = ca.Function("fastik_step", [XM, PM], [update(XM, PM, tm, ev(tm, PM))])
    keep = ca.Function("fastik_keep", [XM, PM], [XM])
    maybe = ca.Function.conditional("fastik_maybe", [keep], step)  # index 0 (done) -> keep, else step

    # a warm start far from the target ("pick"): also evaluate the cold guess, start from the better
    uh, PA = ca.MX.sym("head", 4), ca.MX.sym("P", L.n)
    tc = cold(uh[0], uh[1], uh[2], uh[3], PA)
    xc = init_state(tc, PA, ev(tc, PA))
    alt = ca.Function("fastik_alt", [XM, uh, PA], [ca.if_else(xc[_COST] < XM[_COST], xc, XM)])

    u = ca.MX.sym("u", L.nu)
    Pu = u[L.u_head:]
    tau_in = _clip(u[0:2], Pu[L.lo], Pu[L.hi])
    tau0 = ca.if_else(u[2], cold(u[3], u[4], u[5], u[6], Pu), tau_in, True)
    state = init_state(tau0, Pu, ev(tau0, Pu))
    state = ca.if_else(u[7], alt(state, u[3:7], Pu), state, True)
    for _ in range(MAX_UNROLLED):
        state = maybe(state[_RUN], state, Pu)
    return ca.Function("fastik", [u], [state], ["u"], ["state"])


class FastIK:
    """Fast IK of one model, built (and compiled) once, reused in loops.

    ``FastIK(model).solve(x_mm, phi_deg, warm=prev_result_or_tau, dirs=None, mode="I",
    q_held_mm=None) -> IKResult``. ``warm`` is a previous :class:`IKResult` (its ``tau``
    and, if ``dirs`` is None, its directions are the start) or a ``tau`` array (rad).
    One object holds one input buffer: use one per thread.
    """

    def __init__(self, model, settings: FastSettings | None = None):
        self.model = model
        self.settings = settings or FastSettings()
        self.limits = LimitBox(model)
        self.limits.prepare(model.p_nominal)
        self.layout = _Layout(len(model.p_nominal))
        self.loop = compile_cached(lambda: build_loop(model), name="fastik", key=key_of("fastik", model.cache_key),
                                   purpose=f"fast IK of {model.desc.name}/{model.variant}", enabled=self.settings.compile)
        self.backend = self.loop.backend
        self._u = np.zeros(self.layout.nu)
        self._b0 = self.layout.u_head + self.layout.b.start
        self._templates: dict[tuple, np.ndarray] = {}
        self._p_nominal = model.p_nominal
        #: the PCC guess alone (its signs give the directions of a cold start)
        self._pcc_fn = compiled_pcc_guess(model.desc, enabled=self.settings.compile).outputs("theta")

    def solve(self, x_mm, phi_deg, warm=None, dirs=None, mode: IKMode = "I", q_held_mm=None, p=None,
              settings: FastSettings | None = None) -> IKResult:
        """Solve one target (mm, deg); see :func:`tdscr_ctrl.ik.solve_ik` for the arguments."""
        t0 = time.perf_counter()
        st = settings or self.settings
        prob = make_problem(self.model, x_mm, phi_deg, mode, q_held_mm, dirs, st)
        if p is None:
            pp, pkey = self._p_nominal, None
        else:
            pp = np.asarray(p, dtype=float)
            pkey = pp.tobytes()
        s0, pick = None, False
        if warm is None:
            tau0, cold = np.zeros(2), True
            s0 = self._cold_directions(prob)
        else:
            (tau0, s0), cold = warm_start(prob, warm), False
            if isinstance(warm, IKResult):
                # far from the previous solution: the cold guess may be the better start (the loop keeps the better)
                pick = (abs(warm.achieved[0] - prob.x_mm) > FAR_MM or abs(warm.achieved[2] - prob.phi_deg) > FAR_DEG
                        or warm.mode != prob.mode)
                if pick and prob.dirs is None:
                    s0 = np.array(self._cold_directions(prob), dtype=float)
                    if prob.mode == "II":
                        s0[0] = prob.held_dir

        first = True

        def run(s, tau_start):  # the first solve starts as asked; direction re-solves start from the last one
            nonlocal first
            use_cold, use_pick, first = cold and first, pick and first, False
            return self._run(prob, (float(s[0]), float(s[1])), pp, pkey, tau_start, use_cold, use_pick, st)

        sol, s, ok = solve_with_directions(prob, tau0, run, s0=s0)
        return assemble(prob, sol, s, ok, self.limits, st, "fast", t0)

    def _cold_directions(self, prob: Problem) -> np.ndarray:
        """Directions of a cold start: those of the PCC guess (sign of its segment angles)."""
        if prob.dirs is not None:
            return prob.dirs.astype(float)
        return start_directions(prob, cold_segment_angles(prob, self.model.desc.D0_mm, self._pcc))

    def _pcc(self, x_mm, phi_deg) -> np.ndarray:
        return np.array(self._pcc_fn(x_mm, phi_deg)[0])

    def _template(self, prob: Problem, s, p, pkey, st: FastSettings) -> np.ndarray:
        """The loop input without the target-specific head and b (cached per directions, p, mode, settings)."""
        key = (s[0], s[1], pkey, prob.mode, st, prob.tol[0], prob.tol[1])
        u = self._templates.get(key)
        if u is None:
            L, h = self.layout, self.layout.u_head
            lo, hi = self.limits.box(s, p)
            u = np.zeros(L.nu)
            u[h + L.s.start:h + L.s.stop] = s
            u[h + L.p.start:h + L.p.stop] = p
            u[h + L.A.start:h + L.A.stop] = prob.A.ravel(order="F")
            u[h + L.lo.start:h + L.lo.stop] = lo
            u[h + L.hi.start:h + L.hi.stop] = hi
            u[h + L.tol.start:h + L.tol.stop] = prob.tol
            u[h + L.lam0] = st.initial_damping
            u[h + L.max_iter] = st.max_iterations
            if len(self._templates) > 256:
                self._templates.clear()
            self._templates[key] = u
        return u

    def _run(self, prob: Problem, s, p, pkey, tau0, cold: bool, pick: bool, st: FastSettings) -> RawSolution:
        u = self._u
        u[:] = self._template(prob, s, p, pkey, st)
        u[0] = tau0[0]
        u[1] = tau0[1]
        u[2] = 1.0 if cold else 0.0
        u[3] = prob.x_mm
        u[4] = prob.phi_deg
        u[5] = 1.0 if prob.mode == "II" else 0.0
        u[6] = prob.q_held_mm if prob.q_held_mm is not None else 0.0
        u[7] = 1.0 if pick else 0.0
        b0 = self._b0
        u[b0] = prob.b[0]
        u[b0 + 1] = prob.b[1]
        x = self.loop.call_vector(u).copy()
        return RawSolution(tau=x[_TAU], pose=x[_POSE], q=x[_Q], tension=x[_TEN], total=x[_TOT],
                           iterations=int(x[_IT]), stop=_STOP[int(x[_ST])])


_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def fast_ik(model) -> FastIK:
    """The (cached) :class:`FastIK` of a model: built and compiled once per model object."""
    f = _CACHE.get(model)
    if f is None:
        f = _CACHE[model] = FastIK(model)
    return f
