"""Linearised model-predictive control of the tip in its bending plane: one QP per control step.

Data flow, one step (:meth:`MPC.step`)::

    encoder q, directions ──Linearisation (model.fk_warm -> model.jac_tau, CasADi)──> pose, J, T, dT/dq, bend, dbend/dq
    estimate (filter) + J + reference over the horizon + feed-forward ──build──> QP (P, q, A, l, u)
    QP ──PersistentOSQP (one osqp.OSQP, set up once, updated in place, warm-started)──> u_1 (the first move)
       └─ or qpsolvers (a new problem every call: the selectable alternative and the fallback)

Between steps (:meth:`MPC.prepare`, called by the loop after the send): the model evaluated at
the first-cell angles each linearizer carries, which the next step's re-linearisation (its
first of two evaluations) and a pending reversal's branches (their only one) would otherwise
evaluate inside the step; the same numbers either way.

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

import copy
import math
from collections import deque
import time
import warnings
from dataclasses import asdict, dataclass, replace
from functools import cached_property
from typing import Literal

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp
from numpy.linalg import _umath_linalg  # the LAPACK inverse behind np.linalg.inv (see _inverse)

from .arrays import max_abs, same
from .conventions import DEG_PER_RAD, MM_PER_M
from .errors import InputError, SolverError
from .input_limits import InputLimits  # (below mpc.py and trajopt/, which both use it)
from .ik.compiled import compile_function
from .model.catheter import CatheterModel
from .model.linearised import FLIP_NEWTON_STEPS, lin_at_tau
from .reversal_jump import ReversalJump

QPBackend = Literal["osqp", "qpsolvers"]
NU = 4  #: inputs q1_mm, q2_mm, rot_deg, ins_mm
NY = 3  #: outputs x_mm, z_mm, phi_deg (world plane)
INPUT_NAMES = ("q1_mm", "q2_mm", "rot_deg", "ins_mm")
INTERRUPTED = "interrupted"  #: a QP status: the solver caught a SIGINT (the run stops)
_OSQP_SOLVED, _OSQP_SIGINT = osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SIGINT
#: statuses of an OSQP solve stopped before its tolerances: under a time budget its iterate may be used
_OSQP_CUT = (osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED, osqp.SolverStatus.OSQP_MAX_ITER_REACHED,
             osqp.SolverStatus.OSQP_SOLVED_INACCURATE)  # (the last: stopped so, but within 10 x its tolerances)
OSQP_NO_TIME_LIMIT_S = 1e10  #: OSQP's own default time_limit (none)
MIN_QP_TIME_S = 5e-5  #: a budgeted QP gets at least this long (a few ADMM iterations from its warm start)
#: a budgeted step begins only with the time its work before the QP took at most over this many recent
#: steps (held ones count: a hold ages the memory, so that a slow step cannot hold the MPC for good)
PRE_QP_MEMORY = 8
#: a solved answer may exceed its constraints by answer_tol + this x OSQP's own residual tolerance
ANSWER_TOL_FACTOR = 10.0
FK_RESIDUAL_M = 1e-9  #: the tendon residual (m) a linearisation's first-cell angles must reach (model.fk's, from scratch)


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
    check_termination: int = 25  # OSQP checks convergence every this many ADMM iterations
    answer_tol: float = 1e-3  # a solved answer may exceed its constraints by this (mm, deg, N) + ANSWER_TOL_FACTOR x OSQP's tolerance
    answer_cost_tol: float = 1e-3  # ... and cost this much more than holding (x (1 + |hold cost|)), else it is not used
    compile: bool = True  # the linearisation as compiled C (cached; falls back to the CasADi VM)
    relin_error_mm: float = 5e-3  # linearise again when a standing one could mislead the prediction by more (mm; 0: every step)
    relin_max_mm: float = 0.02  # ... or the tendons moved more than this since it was taken
    relin_max_steps: int = 50  # ... or it is this many control steps old
    reweight_deg: float = 0.0  # contouring weights recomputed when a reference heading turned by more (0: every step)
    jump_share: float = 0.5  # share of a planned reversal's tip jump fed forward while the model has not flipped (reversal_jump.py; 0: off)
    play_blind: bool = True  # a tendon the filter holds in its drive's play moves the predicted tip by nothing and follows the plan's moves (docs/control.md)
    play_blind_max_s: float = 0.5  # ... for at most this long per stay in the play (then it is used as seen again)
    play_blind_error_mm: float = 0.15  # ... and only while the estimate is this close to the reference it tracks (across a path; a reversal's jump offset included)
    play_hold_progress: bool = True  # while a tendon the plan reversed stands blind in its play, the error along a path costs nothing (docs/control.md)
    play_crawl_mm_s: float = 1.0  # a tendon the plan reversed, held in its play by the filter but fed back, moves at most this fast or at the plan's pace (0: off; docs/control.md)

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
            "check_termination": isinstance(self.check_termination, int) and self.check_termination >= 1,
            "qpsolvers_max_iter": self.qpsolvers_max_iter >= 1,
            "answer_tol": self.answer_tol > 0,
            "answer_cost_tol": self.answer_cost_tol >= 0,
            "relin_error_mm": self.relin_error_mm >= 0,
            "relin_max_mm": self.relin_max_mm >= 0,
            "relin_max_steps": isinstance(self.relin_max_steps, int) and self.relin_max_steps >= 1,
            "reweight_deg": self.reweight_deg >= 0,
            "jump_share": 0.0 <= self.jump_share <= 1.0,
            "play_blind_max_s": self.play_blind_max_s >= 0,
            "play_blind_error_mm": self.play_blind_error_mm >= 0,
            "play_crawl_mm_s": self.play_crawl_mm_s >= 0,
        }
        for name, good in ok.items():
            if not good:
                raise InputError(f"MPCSettings.{name} = {getattr(self, name)!r} is not valid")

    def to_dict(self) -> dict:
        return asdict(self)


# ---- linearisation ------------------------------------------------------------------------
_J_UNITS = np.array([[1.0], [1.0], [DEG_PER_RAD / MM_PER_M]])  #: rows of d pose / d q from (m/m, rad/m) to (mm/mm, deg/mm)
_POSE_UNITS = np.array([MM_PER_M, MM_PER_M, DEG_PER_RAD])  #: pose from (m, m, rad) to (mm, mm, deg)


def _inverse(M: np.ndarray) -> np.ndarray | None:
    """``np.linalg.inv(M)`` (the same LAPACK routine, the same numbers) without its wrapper's
    checks, which cost more than the inversion of a 2x2 matrix; None where ``M`` is singular."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore", under="ignore"):
        inv = _umath_linalg.inv(M, signature="d->d")
    return inv if np.isfinite(inv).all() else None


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
    q_jac_mm: np.ndarray | None = None  # (2,) the reading at which J, dT_dq, dbend_dq are exact (the carried tau's)


class Linearizer:
    """The model's Jacobians at the encoder reading, from ``model.jac_tau`` (CasADi, built once).

    ``dpose/dq = dpose/dtau (dq/dtau)^-1`` (implicit function theorem, as ``model.fk_jac``),
    and likewise for tension and bending. The loop moves little per control step, so the
    first-cell angles ``tau`` are carried from the last call and corrected by one Newton
    step on ``q(tau) = q_meas`` (the Jacobian ``dq/dtau`` is at hand): one evaluation of
    ``jac_tau`` per step. When the friction directions flipped, Newton from the carried ``tau``
    with the new directions (up to ``FLIP_NEWTON_STEPS``, to ``model.fk``'s accuracy); a
    :meth:`sibling` (a reversal branch) whose own start is stale or missing tries its parent's
    ``tau`` the same way. When those fail, when the reading jumped (more than ``newton_max_mm``
    from ``q(tau)``), or on the first call, ``model.fk`` solves for ``tau`` from scratch.
    """

    def __init__(self, model: CatheterModel, newton_max_mm: float = 0.05, compile: bool = True):
        if model.nseg != 2:
            raise InputError("the MPC is written for the two-segment catheter")
        self.model = model
        self.newton_max_mm = float(newton_max_mm)
        self.at_tau = lin_at_tau(model)  # (model/linearised.py: the planner evaluates the same Function)

        self._eval = compile_function(self.at_tau, purpose="the MPC linearisation", enabled=compile)
        self._outputs = self._eval.outputs("pose", "q", "dpose_dtau", "dq_dtau", "tension", "dT_dtau", "total",
                                           "dtotal_dtau")  # by name, resolved to positions once
        self._tau: np.ndarray | None = None
        self._s: np.ndarray | None = None
        self._ahead: tuple | None = None  # (tau, s, p, outputs, inverse, finite): evaluated at the carried tau ahead (prepare)
        self._used: tuple | None = None  # (outputs, inverse of dq/dtau, all finite) of the prepared evaluation in use
        self._seed_from: Linearizer | None = None  # a sibling's parent: its carried tau is a Newton start too
        self.full_calls = 0  # readings solved from scratch (model.fk)
        self.flip_calls = 0  # readings after a flip of the friction directions, tried by Newton first
        self.prepared = 0  # evaluations made ahead by prepare() and then used by a call

    @property
    def backend(self) -> str:
        """``c`` (compiled) or ``casadi`` (the CasADi VM)."""
        return self._eval.backend

    def sibling(self) -> "Linearizer":
        """A linearizer of the same model and the same (compiled) Function with its own Newton
        start: another branch of directions (reversal_jump.py), nothing built or compiled again."""
        twin = copy.copy(self)
        twin._tau = twin._s = twin._ahead = twin._used = None
        twin._seed_from = self  # (its first call, or one after a jump: Newton from this one's tau before fk)
        twin.full_calls = twin.prepared = twin.flip_calls = 0
        return twin

    def pose_sibling(self) -> "PoseLinearizer":
        """A :meth:`sibling` whose calls give the pose (and the carried ``tau``) only: the same
        evaluation and Newton step, none of the Jacobians' products (reversal_jump.py needs the
        branch's pose alone)."""
        twin = PoseLinearizer.__new__(PoseLinearizer)
        twin.__dict__.update(self.sibling().__dict__)
        return twin

    def prepare(self, p) -> None:
        """Evaluate the model now at the carried ``tau`` (directions and ``p`` as the next call's):
        the first evaluation of the next re-linearisation (:meth:`at_reading`), which does not
        depend on the reading. The next call with the same directions and ``p`` uses it instead of
        evaluating again (the same numbers: a copy of the same evaluation's outputs); any other
        call forgets it. A step that reuses a linearisation makes it, so that the step which
        linearises anew evaluates the model once instead of twice."""
        tau, s = self._tau, self._s
        if tau is None or s is None or (self._ahead is not None and self._ahead[0] is tau and self._ahead[2] is p):
            return
        try:
            out = [v.copy() for v in self._at(tau, s, p)]
        except Exception:  # (an evaluation error: the next call evaluates itself and says so)
            self._ahead = None
            return
        self._ahead = (tau, s, p, out, _inverse(out[3]), bool(np.isfinite(np.concatenate([v.ravel() for v in out])).all()))

    def _inverse_of(self, out) -> np.ndarray | None:
        """``_inverse(dq/dtau)`` of the evaluation ``out`` (made ahead with it by :meth:`prepare`)."""
        u = self._used
        return u[1] if (u is not None and u[0] is out) else _inverse(out[3])

    def _finite(self, out) -> bool:
        """Whether every output of the evaluation ``out`` is finite (found ahead by :meth:`prepare`)."""
        u = self._used
        return u[2] if (u is not None and u[0] is out) else bool(np.isfinite(np.concatenate([v.ravel() for v in out])).all())

    @property
    def evaluate(self):
        """The ``lin_at_tau`` Function as it is evaluated (compiled C or the CasADi VM):
        ``evaluate(tau, s, p)`` -> its outputs' nonzeros, column-major, in buffers reused by the next call."""
        return self._eval

    def _at(self, tau, s, p) -> list[np.ndarray]:
        """The model's outputs at ``tau``: the vectors as the evaluation's buffers (reused by its next
        call: nothing here keeps them, every value derived from them is a new array), the Jacobians
        (C-ordered copies, as every matrix product here is taken in that layout; ``dq_dtau`` a view:
        only inverted, through a copy)."""
        pose, q, Jp, Jq, T, dT, total, dtot = self._outputs(tau, s, p)
        f = lambda a, r, c: a.reshape((r, c), order="F").copy()  # noqa: E731  (buffers are reused)
        return [pose, q, f(Jp, 3, 2), Jq.reshape((2, 2), order="F"), T, f(dT, 2, 2), total, f(dtot, 2, 2)]

    def __call__(self, q_mm, dirs, p) -> Linearisation:
        q_m = np.asarray(q_mm, dtype=float) / MM_PER_M
        s = np.asarray(dirs, dtype=float)
        return self._linearisation(*self._evaluated(q_m, s, p, q_mm, dirs), q_m, s, q_mm, dirs)

    def at_reading(self, q_mm, dirs, p, tol_mm: float) -> Linearisation:
        """As a call, but with the Jacobians exact at the reading itself (within ``tol_mm``): when
        the carried ``tau``'s ``q(tau)`` is farther from ``q_mm``, ``tau`` is carried by the Newton
        step and the model evaluated there once more. The same as ``lin = self(q, s, p)`` and,
        if ``|q - lin.q_jac_mm| > tol_mm``, ``lin = self(q, s, p)`` again, without building the
        first linearisation (its finiteness is checked on the model's outputs it comes from)."""
        q_m = np.asarray(q_mm, dtype=float) / MM_PER_M
        s = np.asarray(dirs, dtype=float)
        out, dq, tau = self._evaluated(q_m, s, p, q_mm, dirs)
        if not max_abs(np.asarray(q_mm, dtype=float) - (q_m - dq) * MM_PER_M) > tol_mm:
            return self._linearisation(out, dq, tau, q_m, s, q_mm, dirs)
        inv = self._inverse_of(out)
        if inv is None:
            self.reset()
            raise SolverError(f"dq/dtau is singular at q = {q_mm} mm", problem=(q_mm, dirs))
        tau = tau + inv @ dq  # (the Newton step a call makes: its Linearisation.tau)
        if not (self._finite(out) and np.isfinite(tau).all()):
            self.reset()
            raise SolverError(f"the linearisation at q = {q_mm} mm is not finite", problem=(q_mm, dirs))
        self._tau, self._s = tau, s.copy()
        out = self._at(tau, s, p)  # (what the second call evaluates: the carried tau, these directions)
        dq = q_m - out[1]
        if not max_abs(dq) * MM_PER_M <= self.newton_max_mm:  # (a reading the Newton step cannot reach)
            return self(q_mm, dirs, p)
        return self._linearisation(out, dq, tau, q_m, s, q_mm, dirs)

    def _evaluated(self, q_m: np.ndarray, s: np.ndarray, p, q_mm, dirs) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
        """The model's outputs (:meth:`_at`) at the carried ``tau`` (solved from scratch on the first
        call or when the reading ``q_m`` (m) jumped), the residual ``q_m - q(tau)`` and that ``tau``."""
        last = self._s
        tau = self._tau if (self._tau is not None and last is not None and same(s, last)) else None
        out = None
        if tau is not None:
            ahead, self._ahead, self._used = self._ahead, None, None
            if ahead is not None and ahead[0] is tau and ahead[1] is last and ahead[2] is p:
                out = ahead[3]  # (prepare: evaluated at this tau, these directions and p)
                self._used = (out, ahead[4], ahead[5])
                self.prepared += 1
            else:
                out = self._at(tau, s, p)
            dq = q_m - out[1]
            if not max_abs(dq) * MM_PER_M <= self.newton_max_mm:
                out = None
        elif self._tau is not None and last is not None:  # the friction directions flipped: Newton from the
            self._ahead = self._used = None  # carried tau with the new ones (FLIP_NEWTON_STEPS), fk if it fails
            got = self._flip_newton(self._tau, q_m, s, p)
            if got is not None:
                return got
        seed = None if self._seed_from is None else self._seed_from._tau
        if out is None and seed is not None:  # a sibling (a reversal branch) first met, or after a jump: Newton
            got = self._flip_newton(seed, q_m, s, p)  # from its parent's tau (this step's reading, or near it)
            if got is not None:
                return got
        if out is None:
            self.full_calls += 1
            fk = self.model.fk(q=q_m, s=s, p=p)
            tau_f, res = fk["tau"], fk["q_residual"]
            tau = np.asarray(tau_f, dtype=float).ravel()
            if not (np.all(np.isfinite(tau)) and float(np.max(np.abs(np.asarray(res)))) < FK_RESIDUAL_M):
                self.reset()
                raise SolverError(f"the model cannot place q = {q_mm} mm (directions {dirs})",
                                  problem=(q_mm, dirs), answer=np.asarray(res))
            out = self._at(tau, s, p)
            dq = q_m - out[1]
        return out, dq, tau

    def _flip_newton(self, tau: np.ndarray, q_m: np.ndarray, s: np.ndarray, p):
        """(outputs, residual, tau) where Newton on ``q(tau) = q_m`` from ``tau`` (solved for other
        directions) reaches ``model.fk``'s own accuracy (FK_RESIDUAL_M) within FLIP_NEWTON_STEPS;
        None where it does not (the caller solves from scratch)."""
        self.flip_calls += 1
        for _ in range(FLIP_NEWTON_STEPS):
            out = self._at(tau, s, p)
            dq = q_m - out[1]
            if not np.isfinite(dq).all():
                return None
            if max_abs(dq) < FK_RESIDUAL_M:
                return out, dq, tau
            inv = _inverse(out[3])
            if inv is None:
                return None
            tau = tau + inv @ dq
        return None

    def _linearisation(self, out, dq, tau, q_m, s, q_mm, dirs) -> Linearisation:
        """The Linearisation from the model's outputs at ``tau`` (:meth:`_evaluated`), one Newton
        step to the reading; ``tau`` carried to the next call."""
        pose, _, Jp, Jq, T, dT, total, dtot = out
        inv = self._inverse_of(out)
        if inv is None:
            self.reset()
            raise SolverError(f"dq/dtau is singular at q = {q_mm} mm", problem=(q_mm, dirs))
        dtau = inv @ dq  # Newton step to the reading (first order in what follows)
        pose = pose.ravel() + Jp @ dtau
        J, JT, Jb = Jp @ inv, dT @ inv, dtot @ inv
        lin = Linearisation(
            pose * _POSE_UNITS,  # pose
            J * _J_UNITS,  # J
            T.ravel() + JT @ dq,  # tension_N
            JT / MM_PER_M,  # dT_dq
            (total.ravel() + Jb @ dq) * DEG_PER_RAD,  # bend_deg
            Jb * DEG_PER_RAD / MM_PER_M,  # dbend_dq
            tau + dtau,  # tau
            (q_m - dq) * MM_PER_M,  # q_jac_mm
        )
        if not np.isfinite(np.concatenate((lin.pose, lin.J.ravel(), lin.tension_N, lin.dT_dq.ravel(), lin.bend_deg,
                                           lin.dbend_dq.ravel(), lin.tau))).all():
            self.reset()
            raise SolverError(f"the linearisation at q = {q_mm} mm is not finite", problem=(q_mm, dirs))
        self._tau, self._s = lin.tau, s.copy()
        return lin

    def reset(self) -> None:
        self._tau = self._s = self._ahead = self._used = None


@dataclass(frozen=True)
class PoseAt:
    """The model's pose at a reading (x_mm, y_mm, phi_deg, base frame) and the first-cell angles
    ``tau`` (rad) carried to the next call: what a :class:`PoseLinearizer` call gives."""

    pose: np.ndarray
    tau: np.ndarray


class PoseLinearizer(Linearizer):
    """A :class:`Linearizer` (:meth:`Linearizer.pose_sibling`) whose calls return the pose only
    (:class:`PoseAt`): the same model evaluation and Newton step, so the same pose and carried
    ``tau`` as a :class:`Linearisation`'s, without the Jacobians' products. A call that is not
    finite raises :class:`SolverError` as a Linearizer's does (every output of the evaluation is
    checked: a finite evaluation with a finite inverse gives finite Jacobians)."""

    def _linearisation(self, out, dq, tau, q_m, s, q_mm, dirs) -> PoseAt:
        pose, _, Jp = out[:3]
        inv = self._inverse_of(out)
        if inv is None:
            self.reset()
            raise SolverError(f"dq/dtau is singular at q = {q_mm} mm", problem=(q_mm, dirs))
        dtau = inv @ dq  # (as Linearizer._linearisation)
        got = PoseAt((pose.ravel() + Jp @ dtau) * _POSE_UNITS, tau + dtau)
        if not (self._finite(out) and np.isfinite(got.pose).all() and np.isfinite(got.tau).all()):
            self.reset()
            raise SolverError(f"the linearisation at q = {q_mm} mm is not finite", problem=(q_mm, dirs))
        self._tau, self._s = got.tau, s.copy()
        return got


# ---- the QP ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class QPData:
    """One QP ``min 1/2 z'Pz + q'z  s.t.  l <= A z <= u`` (P upper-triangular).

    ``P_dense`` (n, n, upper part) and ``A_dense`` (m, n) are the dense matrices the MPC
    fills (small: n = 4 N); :attr:`P` and :attr:`A` are their CSC forms in the fixed
    pattern of ``structure`` (built on first use: the persistent OSQP problem reads the
    pattern's values straight from the dense arrays). ``row_kind`` names each constraint
    row (``bound``, ``rate``, ``tension``, ``bend``); ``n_steps`` x ``NU`` variables
    ordered step by step (q1, q2, rot, ins).
    """

    P_dense: np.ndarray
    q: np.ndarray
    A_dense: np.ndarray
    l: np.ndarray
    u: np.ndarray
    row_kind: tuple[str, ...]
    n_steps: int
    structure: "QPStructure"

    @cached_property
    def P(self) -> sp.csc_matrix:
        return self.structure.csc(self.P_dense, "P")

    @cached_property
    def A(self) -> sp.csc_matrix:
        return self.structure.csc(self.A_dense, "A")


class QPStructure:
    """The fixed sparsity of the MPC's QP and the index maps that fill it from dense blocks.

    Every entry that can ever be non-zero is in the pattern (explicit zeros included), so
    the persistent solver can be updated with ``Px``/``Ax`` in place, never set up again.
    ``A_base`` is the constant part of A (the bound and rate rows); ``diag_rows/diag_cols``
    index the N full 4x4 diagonal blocks of P, ``model_rows/model_cols`` the (q1, q2)
    entries of the tension and bending rows, both in (step, row, column) order.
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
        # constant part of A and the index maps of what changes
        A = np.zeros((r, n))
        for i in range(N):
            for a in range(NU):
                A[i * NU + a, NU * i + a] = 1.0
                A[n + i * NU + a, NU * i + a] = 1.0
                if i > 0:
                    A[n + i * NU + a, NU * (i - 1) + a] = -1.0
        self.A_base = A
        blk = np.arange(NU)
        self.diag_rows = (NU * np.arange(N)[:, None, None] + blk[None, :, None] + 0 * blk[None, None, :]).ravel()
        self.diag_cols = (NU * np.arange(N)[:, None, None] + 0 * blk[None, :, None] + blk[None, None, :]).ravel()
        two = np.arange(2)
        model_rows = np.concatenate([self.tension_rows, self.bend_rows]).reshape(2, N, 2)  # (kind, step, j)
        self.model_rows = np.broadcast_to(model_rows[..., None], (2, N, 2, 2)).ravel()
        self.model_cols = np.broadcast_to((NU * np.arange(N))[None, :, None, None] + two[None, None, None, :],
                                          (2, N, 2, 2)).ravel()
        # the same maps as flat positions (one-dimensional takes and puts: the same entries, cheaper)
        self.P_flat, self.A_flat = self.P_rows * n + self.P_cols, self.A_rows * n + self.A_cols
        self.diag_flat = self.diag_rows * n + self.diag_cols
        self.model_flat = self.model_rows * n + self.model_cols
        #: (kind, step, j, a) -> the entry (kind, j, a) of the (2, 2, 2) model-row Jacobians
        self.model_take = np.broadcast_to(np.arange(8).reshape(2, 1, 2, 2), (2, N, 2, 2)).ravel()
        self.upper = np.triu(np.ones((n, n), dtype=bool))  # P's upper part (OSQP's form)

    @staticmethod
    def _csc(rows, cols, shape) -> sp.csc_matrix:
        M = sp.csc_matrix((np.ones(len(rows)), (np.asarray(rows), np.asarray(cols))), shape=shape)
        M.sort_indices()
        return M

    @staticmethod
    def _index(M: sp.csc_matrix) -> tuple[np.ndarray, np.ndarray]:
        cols = np.repeat(np.arange(M.shape[1]), np.diff(M.indptr))
        return M.indices.copy(), cols

    def values(self, dense: np.ndarray, which: str) -> np.ndarray:
        """The pattern's values (CSC order) read from a dense matrix."""
        return dense.ravel().take(self.P_flat if which == "P" else self.A_flat)  # (dense[rows, cols])

    def csc(self, dense: np.ndarray, which: str) -> sp.csc_matrix:
        pat = self.P_pattern if which == "P" else self.A_pattern
        return sp.csc_matrix((self.values(dense, which), pat.indices.copy(), pat.indptr.copy()), shape=pat.shape)


@dataclass(frozen=True)
class QPAnswer:
    x: np.ndarray | None
    status: str  # "solved" or the solver's reason
    iterations: int
    qp_time_s: float
    backend: str
    iterate: np.ndarray | None = None  # a solve cut by its time limit (or iteration cap) under a budget: its last iterate
    y: np.ndarray | None = None  # the constraints' duals of a solved answer (OSQP: > 0 upper bound active, < 0 lower)


class PersistentOSQP:
    """One ``osqp.OSQP`` problem, set up once and then updated in place (``update(q, l, u, Px, Ax)``)
    and warm-started with the previous answer shifted by one step."""

    def __init__(self, structure: QPStructure, settings: MPCSettings):
        self._osqp = osqp
        self.structure = structure
        self.settings = settings
        self.solver: osqp.OSQP | None = None
        self._ext = None  # the solver's extension object (osqp.OSQP._solver), called directly
        self.setups = 0
        self.warm_starts = 0
        self.matrix_updates = 0  # calls that changed P or A (OSQP refactors its KKT matrix)
        self._x_prev: np.ndarray | None = None
        self._y_prev: np.ndarray | None = None
        self._P_last: np.ndarray | None = None
        self._A_last: np.ndarray | None = None
        self._time_limit_s = OSQP_NO_TIME_LIMIT_S  # the time_limit OSQP holds now
        self._osqp_settings = None  # the extension's settings object (update_settings)

    def _set_time_limit(self, t_s: float) -> None:
        if t_s == self._time_limit_s or self.solver is None:
            return
        if self._ext is not None:
            if self._osqp_settings is None:
                self._osqp_settings = self._ext.get_settings()
            self._osqp_settings.time_limit = t_s
            self._ext.update_settings(self._osqp_settings)
        else:
            self.solver.update_settings(time_limit=t_s)
        self._time_limit_s = t_s

    def _options(self) -> dict:
        s = self.settings
        return dict(verbose=False, eps_abs=s.eps_abs, eps_rel=s.eps_rel, max_iter=s.max_iter,
                    polishing=s.polishing, warm_starting=True, check_termination=s.check_termination)

    def solve(self, qp: QPData, P_dense: np.ndarray, A_dense: np.ndarray, time_limit_s: float | None = None) -> QPAnswer:
        """Update the problem in place and solve it, warm-started. ``P_dense``/``A_dense`` are
        passed to OSQP only when they are not the very arrays of the last call (the MPC
        reuses them while its linearisation and weights stand): OSQP then keeps its KKT
        factorisation and only ``q``, ``l``, ``u`` change.

        ``time_limit_s``: OSQP stops after this long (its ``time_limit``; None: no limit). A solve
        stopped by it, or by the iteration cap while a limit was given, is not solved: its last
        iterate comes back as ``QPAnswer.iterate`` and stays the next call's warm start (the
        next step goes on from it rather than from nothing)."""
        t0 = time.perf_counter()
        if self.solver is None:
            self.solver = self._osqp.OSQP()
            self.solver.setup(qp.P, qp.q, qp.A, qp.l, qp.u, **self._options())
            self.setups += 1
            self._ext = getattr(self.solver, "_solver", None)
        else:
            st = self.structure
            Px = Ax = None
            if P_dense is not self._P_last:
                Px = st.values(P_dense, "P")
                self.matrix_updates += 1
            if A_dense is not self._A_last:
                Ax = st.values(A_dense, "A")
                self.matrix_updates += Px is None
            ext = self._ext  # the extension's solver: osqp.OSQP.update less its bookkeeping for
            if ext is not None:  # derivatives (the bounds are finite: no clamping at OSQP's infinity)
                ext.update_data_vec(q=qp.q, l=qp.l, u=qp.u)
                if Px is not None or Ax is not None:
                    ext.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None)
            else:
                kw = {k: v for k, v in (("Px", Px), ("Ax", Ax)) if v is not None}
                self.solver.update(q=qp.q, l=qp.l, u=qp.u, **kw)
            if self._x_prev is not None:
                x = np.concatenate([self._x_prev[NU:], self._x_prev[-NU:]])  # shift by one step
                if ext is not None:
                    ext.warm_start(x, self._y_prev)
                else:
                    self.solver.warm_start(x=x, y=self._y_prev)
                self.warm_starts += 1
        self._P_last, self._A_last = P_dense, A_dense
        self._set_time_limit(OSQP_NO_TIME_LIMIT_S if time_limit_s is None
                             else max(MIN_QP_TIME_S, float(time_limit_s) - (time.perf_counter() - t0)))
        ext = self._ext
        if ext is not None:  # osqp.OSQP.solve less building a results namespace of every info field
            ext.solve()
            info, sol = ext.info, ext.solution
            status_val, iters = info.status_val, int(info.iter)
            x_sol = sol.x
            status = None  # (read below, only when not solved)
        else:
            res = self.solver.solve(raise_error=False)
            info, sol = res.info, res
            status_val, iters, status, x_sol = res.info.status_val, int(res.info.iter), res.info.status, res.x
        dt = time.perf_counter() - t0
        if status_val == _OSQP_SOLVED and np.isfinite(x_sol).all():
            self._x_prev, self._y_prev = np.array(x_sol), np.array(sol.y)
            return QPAnswer(self._x_prev.copy(), "solved", iters, dt, "osqp", y=self._y_prev)
        if time_limit_s is not None and status_val in _OSQP_CUT and np.isfinite(x_sol).all() \
                and np.isfinite(sol.y).all():
            self._x_prev, self._y_prev = np.array(x_sol), np.array(sol.y)
            why = {_OSQP_CUT[0]: "time limit", _OSQP_CUT[1]: "iteration cap"}.get(status_val, "limit (inaccurate)")
            return QPAnswer(None, f"cut by its {why}", iters, dt, "osqp", iterate=self._x_prev.copy(), y=self._y_prev)
        self._x_prev = self._y_prev = None
        if status_val == _OSQP_SIGINT:
            return QPAnswer(None, INTERRUPTED, iters, dt, "osqp")
        return QPAnswer(None, str(info.status if status is None else status), iters, dt, "osqp")

    def reset_warm_start(self) -> None:
        self._x_prev = self._y_prev = None


def solve_with_qpsolvers(qp: QPData, settings: MPCSettings, initvals=None) -> QPAnswer:
    """The same QP through qpsolvers (``G z <= h`` form): a new problem is set up on every call."""
    import qpsolvers  # ~0.2 s after scipy: only this alternative backend (and the fallback) uses it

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
def path_axes(heading_deg) -> tuple[np.ndarray, np.ndarray]:
    """The direction ``t = (sin phi, cos phi)`` of a reference heading ``phi`` (deg; a number or
    an (N,) array) in the world plane's (x, z), and its normal ``n = (cos phi, -sin phi)``:
    arrays of shape (2,) or (N, 2). A position error ``e`` is ``e.t`` along the path (progress)
    and ``e.n`` across it (towards the corridor's edge): the contouring split of
    :meth:`MPC.tracking_weights` and :meth:`MPC.tracking_error_mm`."""
    a = np.radians(heading_deg)
    sin, cos = np.sin(a), np.cos(a)
    t, n = np.empty(np.shape(a) + (2,)), np.empty(np.shape(a) + (2,))
    t[..., 0], t[..., 1], n[..., 0] = sin, cos, cos
    n[..., 1] = -sin
    return t, n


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
    budget_hold: bool = False  # held because the step's time budget ran out (real time): the reference waits

    @property
    def held(self) -> bool:
        return self.status != "solved"


class RelinearisePolicy:
    """When the MPC must linearise the model again, with a bound on what a standing
    linearisation costs the prediction.

    The prediction over the horizon is ``y_i = y_est + G (u_i - u_meas)``. With the
    Jacobian taken at ``q_lin`` instead of the reading ``q``, the predicted position is
    off by ``|J(q) - J(q_lin)| |u_i - u_meas| <= kappa d travel`` (mm), where
    ``d = |q - q_lin|_inf``, ``travel`` the largest tendon move of the last plan over the
    horizon (the rate limit's bound before a plan exists) and ``kappa`` the Jacobian's rate
    of change (mm/mm per mm, row-sum norm of the position rows), measured between the
    linearisations themselves (the largest of the last ``KAPPA_MEMORY``; ``KAPPA_START``
    before the first measurement). The standing linearisation is used while that bound
    is within ``relin_error_mm``, the directions are the same, ``d`` is within
    ``relin_max_mm`` and it is younger than ``relin_max_steps`` steps; else the model is
    linearised again. ``relin_error_mm = 0`` linearises at every step.
    """

    KAPPA_START = 100.0  #: mm/mm^2 before a measurement (the paper prototype measures 19 median, 43 max on its path)
    KAPPA_MEMORY = 8
    MIN_MEASURE_MM = 1e-4  #: moves shorter than this do not measure kappa (round-off)

    def __init__(self, settings: MPCSettings, travel_bound_mm: np.ndarray):
        self.settings = settings
        self.travel_bound_mm = float(np.max(travel_bound_mm))
        self.kappas: list[float] = []
        self.reset()

    def reset(self) -> None:
        self.base: Linearisation | None = None
        self.q_mm: np.ndarray | None = None  # where the base's Jacobians are exact
        self.q_read_mm: np.ndarray | None = None  # the reading its values are at
        self.dirs: np.ndarray | None = None
        self.age = 0
        self.travel_mm = self.travel_bound_mm

    @property
    def kappa(self) -> float:
        return max(self.kappas) if self.kappas else self.KAPPA_START

    def bound_mm(self, q_mm: np.ndarray) -> float:
        """The bound on the extra prediction error of the standing linearisation at ``q_mm``."""
        d = float(np.max(np.abs(q_mm - self.q_mm)))
        return self.kappa * d * self.travel_mm

    def may_reuse(self, q_mm: np.ndarray, dirs: np.ndarray) -> bool:
        st = self.settings
        if self.base is None or st.relin_error_mm <= 0 or not same(dirs, self.dirs):
            return False
        self.age += 1
        d = max_abs(q_mm - self.q_mm)
        return (self.age < st.relin_max_steps and d <= st.relin_max_mm
                and self.kappa * d * self.travel_mm <= st.relin_error_mm)

    def linearised(self, q_mm: np.ndarray, dirs: np.ndarray, lin: Linearisation, q_read_mm=None) -> None:
        """A new linearisation, its Jacobians exact at ``q_mm`` (its values at the reading
        ``q_read_mm``, default ``q_mm``): measure kappa against the last one (same directions)."""
        self.q_read_mm = np.array(q_mm if q_read_mm is None else q_read_mm, dtype=float)
        if self.base is not None and same(dirs, self.dirs):
            d = max_abs(q_mm - self.q_mm)
            if d >= self.MIN_MEASURE_MM:
                (a0, a1), (a2, a3) = lin.J[:2].tolist()  # (np.abs(dJ).sum(axis=1).max() in floats: the same
                (b0, b1), (b2, b3) = self.base.J[:2].tolist()  # sums; a linearisation's J is finite)
                k = max(abs(a0 - b0) + abs(a1 - b1), abs(a2 - b2) + abs(a3 - b3)) / d
                self.kappas = (self.kappas + [k])[-self.KAPPA_MEMORY:]
        self.base, self.q_mm, self.dirs, self.age = lin, np.array(q_mm, dtype=float), np.array(dirs, dtype=float), 0

    def planned(self, moves_mm: np.ndarray) -> None:
        """The tendon moves (N, 2) of the plan just made, from the reading: the next bound's travel."""
        self.travel_mm = max(max_abs(moves_mm), 1e-6)


class MPC:
    """Linearised MPC of the tip (module docstring). ``model`` is the controller's model.

    Build once (CasADi Functions and the QP structure), then call :meth:`step` every
    control period. :attr:`last_qp` is the last QP built (for inspection and tests),
    :attr:`osqp` the persistent solver (its ``setups``/``warm_starts`` counters).

    The model is linearised again only when the stale linearisation's extra prediction
    error could exceed ``relin_error_mm`` (:class:`RelinearisePolicy`); between times the
    Jacobians stand, the tensions and bending angles are carried to the reading to first
    order, and P and A are the same arrays, so OSQP keeps its factorisation.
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
        self._branches: list[PoseLinearizer] = []  # the reversal branches' linearizers (prepare)
        self.jump = ReversalJump(self._branch, self.p, self.settings.jump_share)
        self.structure = QPStructure(self.settings.horizon)
        self.osqp = PersistentOSQP(self.structure, self.settings)
        N = self.settings.horizon
        self.dt_steps = np.array([self.dt_s] + [self.settings.step_s] * (N - 1))
        self.horizon_s = np.cumsum(self.dt_steps)  # time of each step from now
        s = self.settings
        wz = s.weight_position if s.weight_axial is None else s.weight_axial
        wy = np.array([s.weight_position, wz, s.weight_heading])
        self._step_factor = np.where(np.arange(N) == N - 1, s.terminal_factor, 1.0)  # tracking weight per step
        self._Wy = np.array([np.diag(wy * f) for f in self._step_factor])  # (N, 3, 3)
        self._wf = np.array([s.weight_feedforward[0], s.weight_feedforward[0], s.weight_feedforward[1],
                             s.weight_feedforward[2]])
        self._Wf = np.diag(self._wf)
        wr = np.array([s.weight_rate[0], s.weight_rate[0], s.weight_rate[1], s.weight_rate[2]])
        self._wd = wr[None, :] / self.dt_steps[:, None] ** 2  # (N, 4): the rate weight of each move
        self._Wd = [np.diag(w) for w in self._wd]
        # the constant part of P (full, both triangles): feed-forward and rate terms
        Pc = np.zeros((NU * N, NU * N))
        for i in range(N):
            sl = slice(NU * i, NU * i + NU)
            Pc[sl, sl] = self._Wf + self._Wd[i] + (self._Wd[i + 1] if i + 1 < N else 0.0)
            if i + 1 < N:
                nxt = slice(NU * (i + 1), NU * (i + 1) + NU)
                Pc[sl, nxt] = Pc[nxt, sl] = -self._Wd[i + 1]
        self._P_const = Pc
        self._step_move = self.limits.rate[None, :] * self.dt_steps[:, None]  # (N, 4) rate x dt, this step's (_crawl)
        self._step_move_full = self._step_move  # ... the catheter's rate limit
        self._wf_t = np.tile(self._wf, N)
        self._model_limit = np.array([self.limits.tension_N, [self.limits.bend_deg] * 2])  # (kind, j)
        self._model_floor = -self._model_limit
        self._step_factor3 = self._step_factor[:, None, None]
        self._bound_rows = slice(0, NU * N)
        self._rate_rows = slice(NU * N, 2 * NU * N)
        self._model_rows = slice(2 * NU * N, self.structure.m)
        self.relin = RelinearisePolicy(self.settings, self.limits.rate[:2] * float(self.horizon_s[-1]))
        self._cache_P: tuple | None = None  # (J, weights, P, P full)
        self._cache_A: tuple | None = None  # (dT_dq, dbend_dq, A)
        self._cache_W: tuple | None = None  # (reference headings, weights)
        self._cache_W_held: tuple | None = None  # the same, with progress along the path held (play_hold_progress)
        self._cache_play: tuple | None = None  # (J, tendons in play, J with their columns zero)
        self._first_box: tuple | None = None  # (the last QP built, its input box): _first_move_box
        self._planned: tuple | None = None  # (the plan Z, the reading) of the last solved step: _hand_planned
        self._bounds: tuple | None = None  # (step moves, planned directions' bytes, lo, hi): _step_bounds_into
        self._play_steps = np.zeros(2, dtype=int)  # control steps each tendon has sat in its play so far
        self._play_released = np.zeros(2, dtype=bool)  # used as seen again for the rest of this stay (the error grew)
        self._play_any = False  # whether _play_steps / _play_released may hold anything but zeros
        self.last_qp: QPData | None = None
        self.last_lin: Linearisation | None = None
        # steps, solved, holds, qpsolvers fallbacks, model linearisations, QPs whose P was built anew (a new
        # linearisation or new tracking weights: OSQP refactors), pinned QPs solved again unpinned, steps on
        # the plan's inputs through a planned reversal (loop.through_planned_reversal)
        # (and, under a real-time budget, QPs cut by their time limit whose iterate was used)
        self.counts = {"steps": 0, "solved": 0, "hold": 0, "fallback": 0, "linearisations": 0, "P_builds": 0,
                       "unpinned": 0, "feedforward": 0, "cut": 0}
        self.hold_reasons: dict[str, int] = {}
        self._pre_qp_s: deque = deque(maxlen=PRE_QP_MEMORY)  # budgeted steps' work before the QP (s)

    def _branch(self) -> "PoseLinearizer":
        """A linearizer of its own for a reversal branch (reversal_jump.py needs its pose only)."""
        twin = self.lin.pose_sibling()
        self._branches.append(twin)
        return twin

    # ---- public ------------------------------------------------------------------------
    def warm_up(self, *, to_world, u_meas, dirs, u_prev, ref_y, ref_u, ref_dirs=None,
                model_dirs=None) -> ControlStep | None:
        """One step on the state before a run (its answer is not sent), for the first-call costs a
        real-time loop's first step would pay: the model solved from scratch at the reading (its
        linearisation then stands for the first step), the QP set up and factorised, and its answer
        the first step's warm start. The estimate is the model's pose at the reading
        (``to_world(base-frame pose) -> world plane``); ``model_dirs`` the filter's model's directions
        it will start with (the encoders' from rest: the planned reversal's branches are then
        linearised here too, 0.6 ms of the first step otherwise). The counters are left as they
        were; a reading the model cannot place warms nothing (None). Other arguments as :meth:`step`."""
        counts, reasons = dict(self.counts), dict(self.hold_reasons)
        try:
            u_meas = np.asarray(u_meas, dtype=float)
            if not np.isfinite(u_meas).all():
                return None
            try:
                lin = self.linearise(u_meas[:2], dirs)
            except SolverError:
                return None
            return self.step(y_est=to_world(lin.pose), u_meas=u_meas, dirs=dirs, u_prev=u_prev, ref_y=ref_y,
                             ref_u=ref_u, ref_dirs=ref_dirs, model_dirs=model_dirs)
        finally:
            self.counts, self.hold_reasons = counts, reasons
            self._planned = None  # (the plan's moves bound no re-linearisation: the run's first step makes its own)

    def prepare(self) -> None:
        """The next step's model evaluations that do not depend on its reading, made now: to be
        called between control steps (after the command is sent, before the next reading; the
        loop does it in the period's remaining time). Each linearizer evaluates the model at the
        first-cell angles it carries (:meth:`Linearizer.prepare`): the MPC's own (the first of the
        two evaluations of its next re-linearisation) and, while a planned reversal is pending,
        each reversal branch's (its only evaluation of the next step). The next step uses them
        where its directions are the same (the same numbers as evaluating then); an evaluation
        already made for the same angles is not made again. Optional: a step works the same
        without it."""
        self._hand_planned()
        self.lin.prepare(self.p)
        for twin in self._branches:
            twin.prepare(self.p)

    def _hand_planned(self) -> None:
        """The last solved plan's tendon moves to the re-linearisation policy (its next bound's travel),
        after that step: in :meth:`prepare`, else at the next linearisation (the same numbers)."""
        pl, self._planned = self._planned, None
        if pl is not None:
            Z, u_meas = pl
            self.relin.planned(Z[:, :2] - u_meas[:2])

    def step(self, *, y_est, u_meas, dirs, u_prev, ref_y, ref_u, ref_dirs=None, model_dirs=None,
             in_play=None, budget_s: float | None = None) -> ControlStep:
        """One control step: the setpoint to send now.

        ``y_est`` (3,) estimated tip in the world plane (x_mm, z_mm, phi_deg); ``u_meas``
        (4,) encoder readings; ``dirs`` (2,) tendon motion directions; ``u_prev`` (4,) the
        last command sent; ``ref_y`` (N, 3) reference poses and ``ref_u`` (N, 4) planned
        inputs at the times :attr:`horizon_s` (+ ``lead_s``) ahead; ``ref_dirs`` (N, 2) the
        planned tendon directions there (with ``keep_directions``, a tendon moves only
        that way: the model's friction makes every reversal move the tip, so the
        controller reverses a tendon only where the plan does). ``model_dirs`` (2,): the
        friction directions of the estimator's model (``TipEstimator.model_directions``);
        where the plan's differ, the planned reversal's tip jump is fed forward
        (reversal_jump.py, ``jump_share``). ``in_play`` (2,) bool: the tendons the estimator
        holds in an unknown drive play (``TipEstimator.in_play``; with ``play_blind`` they move
        the predicted tip by nothing there). Never raises on bad data or solver trouble: it
        holds ``u_prev`` and says why in ``status``.

        ``budget_s``: the wall-clock time this step may take from now (a real-time loop: its
        deadline less the send's reserve; None: no limit, simulated time). With less time left
        than its work before the QP took at most over the last PRE_QP_MEMORY budgeted steps (8; a
        held step counts as none), the
        step holds at once (``hold:deadline: no time left for the MPC``: the last command, on
        time: a late step's answer would be late too); one whose linearisation or reversal branches
        left less than MIN_QP_TIME_S holds there (``hold:deadline: the work before the QP used the
        budget``); else the QP gets
        what the linearisation left (OSQP's ``time_limit``), and a QP cut by it is answered by
        its last iterate when that passes :meth:`check_answer` (``counts["cut"]``; else a hold),
        never by the qpsolvers fallback (a cold start does not fit in a period).
        """
        t0 = time.perf_counter()
        self.counts["steps"] += 1
        u_prev = np.asarray(u_prev, dtype=float)
        end = None if budget_s is None else t0 + float(budget_s)  # (perf_counter)
        if end is not None and not budget_s > self._pre_qp_need_s():
            self._pre_qp_s.append(0.0)  # (a held step ages the memory)
            return self._hold(u_prev, "deadline: no time left for the MPC", t0, reset=False)
        try:
            y_est, u_meas = np.asarray(y_est, dtype=float), np.asarray(u_meas, dtype=float)
            ref_y, ref_u = np.asarray(ref_y, dtype=float), np.asarray(ref_u, dtype=float)
            N = self.settings.horizon
            if y_est.shape != (3,) or u_meas.shape != (4,) or ref_y.shape != (N, 3) or ref_u.shape != (N, 4):
                return self._hold(u_prev, "bad input shapes", t0)
            if not np.isfinite(np.concatenate([u_prev, y_est, u_meas, ref_y.ravel(), ref_u.ravel()])).all():
                if not np.all(np.isfinite(u_prev)):
                    return self._hold(u_prev, "non-finite last command", t0)
                for name, v in (("estimate", y_est), ("encoders", u_meas), ("reference", ref_y),
                                ("feed-forward", ref_u)):
                    if not np.all(np.isfinite(v)):
                        return self._hold(u_prev, f"non-finite {name}", t0)
            try:
                lin = self.linearise(u_meas[:2], dirs)
            except SolverError as exc:
                return self._hold(u_prev, f"linearisation: {exc}", t0)
            if self._spent(end):
                return self._hold_spent(u_prev, t0)
            d = self.jump.offsets(u_meas[:2], model_dirs, ref_dirs)
            if self._spent(end):
                return self._hold_spent(u_prev, t0)
            if d is not None:  # the planned reversal's jump: track r_i - d_i (y_i + d_i on r_i)
                ref_y = ref_y - d  # (before the plays: their error is against the reference tracked)
            if in_play is None or not np.asarray(in_play).any():  # (the usual case: what the two below give then)
                blind = self._no_play()
                self._step_move = self._step_move_full
            else:
                if self.settings.play_blind:
                    blind = self.blind_tendons(in_play, self.tracking_error_mm(y_est, ref_y[0]))
                else:  # (no tendon blind: the error decides nothing)
                    blind = self.blind_tendons(in_play)
                self._crawl(in_play, blind, ref_u, model_dirs, ref_dirs)
            pinned = None
            if blind.any():
                lin = self._in_play(lin, blind)
                pinned = (blind, self.play_inputs(u_prev, ref_u, ref_dirs))
            self.last_lin = lin
            held = bool(d is not None and blind.any() and self.settings.play_hold_progress)
            qp, P, A = self.build_qp(lin, y_est, u_meas, u_prev, ref_y, ref_u, ref_dirs, pinned=pinned,
                                     hold_progress=held)
            self.last_qp = qp
            if end is not None:  # (the work before the QP: what the next budgeted step must find time for)
                self._pre_qp_s.append(time.perf_counter() - t0)
            ans = self._solve_by(qp, P, A, end)
            qp_time = ans.qp_time_s
            if ans.x is None and pinned is not None and ans.status != INTERRUPTED and ans.iterate is None:
                # the plan's moves of a tendon in its play do not fit (a model limit, say): free it for this step
                self.counts["unpinned"] += 1
                qp, P, A = self.build_qp(lin, y_est, u_meas, u_prev, ref_y, ref_u, ref_dirs)  # (fed back: progress counts)
                self.last_qp = qp
                ans = self._solve_by(qp, P, A, end)
                qp_time += ans.qp_time_s
            if ans.status == INTERRUPTED:
                return self._hold(u_prev, INTERRUPTED, t0, qp_time=qp_time, iterations=ans.iterations,
                                  backend=ans.backend, kind="stop")
            cut = ans.status if (ans.x is None and ans.iterate is not None) else ""  # cut by the step's budget:
            if cut:  # its iterate is the answer, if it passes the check below (else a hold that keeps the warm start)
                ans = QPAnswer(ans.iterate, "solved", ans.iterations, qp_time, ans.backend, y=ans.y)
            if ans.x is None and self.settings.backend == "osqp" and self.settings.fallback and end is None:
                self.counts["fallback"] += 1
                fb = self.solve_fallback(qp)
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
            if wrong and cut:
                return self._hold(u_prev, f"QP {cut}: {wrong}", t0, qp_time=qp_time, iterations=ans.iterations,
                                  backend=ans.backend, reset=False)
            if wrong:
                return self._hold(u_prev, wrong, t0, qp_time=qp_time, iterations=ans.iterations, backend=ans.backend)
            if cut:
                self.counts["cut"] += 1
            lo1, hi1 = self._first_move_box(qp, u_prev, ref_dirs)  # (u_prev + the first move's bounds, in the box)
            u_cmd = self.on_active_bounds(np.minimum(np.maximum(ans.x[:NU], lo1), hi1), ans.y, lo1, hi1, qp, ans.x,
                                          still=(ref_u == ref_u[0]).all(axis=0), u_prev=u_prev)
            Z = ans.x.reshape(N, NU)
            G = self._cache_P[4] if self._cache_P is not None and self._cache_P[0] is lin.J else self._G(lin)
            pred = y_est + (Z - u_meas) @ G.T + (0.0 if d is None else d)
            self._planned = (Z, u_meas)  # the plan's tendon moves: the next step's bound (RelinearisePolicy.planned)
            self.counts["solved"] += 1
            return ControlStep(u_cmd, "solved", ans.iterations, time.perf_counter() - t0, qp_time, ans.backend, pred)
        except Exception as exc:  # never let the hot loop die: anything unforeseen is a hold
            return self._hold(u_prev, f"unexpected {type(exc).__name__}: {exc}", t0)

    def blind_tendons(self, in_play, error_mm: float = 0.0) -> np.ndarray:
        """(2,) bool: the tendons the prediction treats as sitting in their drive's play this step
        (``play_blind``): those the estimator holds there (``in_play``), each for at most
        ``play_blind_max_s`` per stay (a bound: a play the filter never sees crossed cannot
        keep a tendon out of the feedback for longer), and only until the tracking error
        ``error_mm`` (:meth:`tracking_error_mm`) exceeds ``play_blind_error_mm``: the tip moving
        off while a drive is taken to sit in its play says it has none (or has left it before
        the filter could tell), and that tendon is fed back again for the rest of the stay."""
        if not self.settings.play_blind or in_play is None:
            self._play_steps[:] = 0
            self._play_released[:] = False
            return np.zeros(2, dtype=bool)
        now = np.asarray(in_play, dtype=bool).reshape(-1)[:2]
        if not now.any():  # (the stays end)
            self._play_steps[:] = 0
            self._play_released[:] = False
            return np.zeros(2, dtype=bool)
        self._play_steps = np.where(now, self._play_steps + 1, 0)
        self._play_any = True  # (the stays' counts to be cleared when they end: _no_play)
        blind = now & (self._play_steps * self.dt_s <= self.settings.play_blind_max_s)
        self._play_released = now & (self._play_released | (blind & (error_mm > self.settings.play_blind_error_mm)))
        return blind & ~self._play_released

    def _no_play(self) -> np.ndarray:
        """:meth:`blind_tendons` when no tendon is in its play: every stay ends, none is blind."""
        if self._play_any:
            self._play_steps[:] = 0
            self._play_released[:] = False
            self._play_any = False
        return np.zeros(2, dtype=bool)

    def _crawl(self, in_play, blind, ref_u, model_dirs=None, ref_dirs=None) -> None:
        """This step's rate limit (``_step_move``): a tendon the plan has reversed and the filter
        holds in its play (its model's friction not flipped yet: ``model_dirs`` differ from the
        plan's ``ref_dirs`` now), fed back (not ``blind``), moves at most ``play_crawl_mm_s``, or
        the plan's own pace over the horizon (``ref_u``) where that is faster. Where it leaves the
        play the tip jumps by an amount the model does not know; not faster than that, the tendon
        has not gone far past the jump when the camera (30 Hz, 50 ms late) shows it and the filter
        makes the flip."""
        v = self.settings.play_crawl_mm_s
        crawl = None
        if v > 0 and in_play is not None and model_dirs is not None and ref_dirs is not None:
            reversed_ = np.asarray(model_dirs, dtype=float)[:2] != np.asarray(ref_dirs, dtype=float)[0, :2]
            crawl = np.asarray(in_play, dtype=bool).reshape(-1)[:2] & ~blind & reversed_
        if crawl is None or not crawl.any():
            self._step_move = self._step_move_full
            return
        ref = np.asarray(ref_u, dtype=float)[:, :2]
        pace = np.abs(np.diff(ref, axis=0)).max(axis=0) / self.settings.step_s if len(ref) > 1 else np.zeros(2)
        rate = np.maximum(v, pace[crawl])  # (tendons crawling,) mm/s
        m = self._step_move_full.copy()
        m[:, :2][:, crawl] = np.minimum(m[:, :2][:, crawl], rate[None, :] * self.dt_steps[:, None])
        self._step_move = m

    def tracking_error_mm(self, y_est, ref_y0) -> float:
        """The estimate's distance from the reference (mm): across the reference heading's
        direction when following a path (``weight_tangential``: an error along it is progress),
        else in the plane."""
        e = np.asarray(y_est, dtype=float)[:2] - np.asarray(ref_y0, dtype=float)[:2]
        if self.settings.weight_tangential is None:
            return float(np.hypot(e[0], e[1]))
        n = path_axes(float(ref_y0[2]))[1]
        return abs(float(e[0] * n[0] + e[1] * n[1]))

    def play_inputs(self, u_prev, ref_u, ref_dirs) -> np.ndarray:
        """(N, 2) tendon inputs that make the plan's moves from the last command ``u_prev``: what a
        tendon in its play is given over the horizon (the tip does not respond to it there, so
        feedback cannot steer it; following the plan's increments from where it is carries it
        across the play at the plan's pace without a pull back to the plan's absolute input, which
        ``keep_directions`` could not follow). The first move is the plan's over this control
        period; moves against the planned direction are dropped (``keep_directions``), every move
        within the rate limit, the result inside the input box."""
        N = self.settings.horizon
        ref = np.asarray(ref_u, dtype=float)[:, :2]
        inc = np.diff(ref, axis=0)  # the plan's moves over steps 1 .. N-1 (step_s each)
        first = inc[:1] * (self.dt_s / self.settings.step_s) if N > 1 else np.zeros((1, 2))
        moves = np.vstack([first, inc])
        slo, shi = self.all_step_bounds(ref_dirs)  # the rate limit, one-sided when keeping directions
        moves = np.clip(moves, slo[:, :2], shi[:, :2])
        lo, hi = self.box(u_prev)
        return np.clip(np.asarray(u_prev, dtype=float)[:2] + np.cumsum(moves, axis=0), lo[:2], hi[:2])

    def _in_play(self, lin: Linearisation, in_play: np.ndarray) -> Linearisation:
        """The linearisation with the tendons ``in_play`` (the filter holds them in an unknown
        drive play: the encoders turned, its model's friction has not flipped) moving the tip by
        nothing: the estimate does not respond to them there, and a prediction that
        says they do makes the controller push them on (past what it can take back while keeping
        directions); they make the plan's moves (:meth:`play_inputs`) until the filter makes the
        flip. The same object for the same linearisation and tendons (P stays cached)."""
        if not in_play.any():
            return lin
        c = self._cache_play
        if c is not None and c[0] is lin.J and np.array_equal(c[1], in_play):
            return replace(lin, J=c[2])
        J = lin.J.copy()
        J[:, in_play] = 0.0
        self._cache_play = (lin.J, in_play.copy(), J)
        return replace(lin, J=J)

    def linearise(self, q_mm, dirs) -> Linearisation:
        """The linearisation at the tendon reading ``q_mm`` (2,): the model's anew when
        :attr:`relin` says the standing one could mislead the prediction by more than
        ``relin_error_mm``, else the standing Jacobians with the values carried to ``q_mm``."""
        q = np.asarray(q_mm, dtype=float)
        s = np.asarray(dirs, dtype=float)
        self._hand_planned()
        base = self.relin.base
        if base is not None and self.relin.may_reuse(q, s):
            dq = q - self.relin.q_read_mm  # the values are the model's at the base's reading
            return Linearisation(base.pose + base.J @ dq, base.J, base.tension_N + base.dT_dq @ dq, base.dT_dq,
                                 base.bend_deg + base.dbend_dq @ dq, base.dbend_dq, base.tau, base.q_jac_mm)
        # the Jacobians at the reading itself (a call's are at its carried tau)
        lin = self.lin.at_reading(q, s, self.p, self.relin.MIN_MEASURE_MM)
        self.counts["linearisations"] += 1
        self.relin.linearised(lin.q_jac_mm, s, lin, q_read_mm=q)
        return lin

    def reset(self) -> None:
        """Forget warm starts (after a pause or a jump of the state)."""
        self.lin.reset()
        self.jump.reset()
        self._play_steps[:] = 0
        self._play_released[:] = False
        self._step_move = self._step_move_full  # (no crawl carried over: the next step sets its own)
        self._planned = None
        self.relin.reset()
        self.osqp.reset_warm_start()

    # ---- QP ----------------------------------------------------------------------------
    def box(self, u_prev) -> tuple[np.ndarray, np.ndarray]:
        """The input box: the margin-scaled limits, widened to hold a last command outside them
        (after start-up at a stroke end, say: it may stay or move in, never further out)."""
        return np.minimum(self.limits.lo, u_prev), np.maximum(self.limits.hi, u_prev)

    def step_bounds(self, u_prev, ref_dirs, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the move u_i - u_{i-1}: the rate limit, one-sided for the tendons when keeping directions."""
        hi = self._step_move[i].copy()
        lo = -hi
        if self.settings.keep_directions and ref_dirs is not None:
            d = np.asarray(ref_dirs[i], dtype=float)
            lo[:2][d > 0] = 0.0
            hi[:2][d < 0] = 0.0
        return lo, hi

    def all_step_bounds(self, ref_dirs) -> tuple[np.ndarray, np.ndarray]:
        """(N, 4) bounds of every move of the horizon (:meth:`step_bounds`); new arrays."""
        N = self.settings.horizon
        lo, hi = np.empty((N, NU)), np.empty((N, NU))
        self._step_bounds_into(lo, hi, ref_dirs)
        return lo, hi

    def _step_bounds_into(self, lo: np.ndarray, hi: np.ndarray, ref_dirs) -> None:
        """:meth:`all_step_bounds` written into the (N, 4) arrays ``lo``, ``hi`` (e.g. views of the QP's bounds)."""
        keep = self.settings.keep_directions and ref_dirs is not None
        key = np.asarray(ref_dirs, dtype=float).tobytes() if keep else b""
        c = self._bounds
        if c is not None and c[0] is self._step_move and c[1] == key and c[2].shape == lo.shape:
            lo[:], hi[:] = c[2], c[3]  # (the same rate limits and planned directions as the last call)
            return
        hi[:] = self._step_move
        np.negative(self._step_move, out=lo)
        if keep:
            d = np.asarray(ref_dirs, dtype=float)
            lo[:, :2][d > 0] = 0.0
            hi[:, :2][d < 0] = 0.0
        self._bounds = (self._step_move, key, lo.copy(), hi.copy())

    def first_move_box(self, u_prev, ref_dirs) -> tuple[np.ndarray, np.ndarray]:
        """Where the first move may go: the input box intersected with its step bounds."""
        box_lo, box_hi = self.box(u_prev)
        lo, hi = self.step_bounds(u_prev, ref_dirs, 0)
        lo1 = np.minimum(np.maximum(u_prev + lo, box_lo), box_hi)
        hi1 = np.minimum(np.maximum(u_prev + hi, box_lo), box_hi)
        return lo1, hi1

    @staticmethod
    def _G(lin: Linearisation) -> np.ndarray:
        G = np.zeros((NY, NU))
        G[:, :2] = lin.J
        G[1, 3] = 1.0  # z = y + ins
        return G

    def build_qp(self, lin: Linearisation, y_est, u_meas, u_prev, ref_y, ref_u, ref_dirs=None, *, pinned=None,
                 hold_progress: bool = False):
        """The QP of one step (module docstring) and its dense P (upper) and A for in-place updates.
        ``pinned``: (mask (2,) bool, inputs (N, 2)): the masked tendons' inputs are fixed to those
        (their box rows lo = hi; :meth:`play_inputs`). ``hold_progress``: the error along a path
        weighs nothing this step (``MPCSettings.play_hold_progress``; :meth:`_weights`).

        P depends only on the Jacobian and the tracking weights, A only on the model rows'
        Jacobians: while those are the same objects as at the last call, the same P and A
        arrays are returned (the persistent solver then keeps its factorisation)."""
        st, N, n = self.structure, self.settings.horizon, self.structure.n
        ref = ref_y.copy()
        h = ref[:, 2]
        h[:] = y_est[2] + ((h - y_est[2] + 180.0) % 360.0 - 180.0)  # unwrap headings
        Wy = self._weights(ref, hold_progress)
        c = self._cache_P
        if c is not None and c[0] is lin.J and c[1] is Wy:
            P, GW, G = c[2], c[3], c[4]
        else:
            G = self._G(lin)
            GW = np.matmul(G.T[None, :, :], Wy)  # (N, 4, 3): G' Wy_i
            Pf = self._P_const.copy()
            Pf.ravel()[st.diag_flat] += np.matmul(GW, G).ravel()  # (Pf[diag_rows, diag_cols] += ...)
            P2 = 2.0 * Pf  # x2 for the 1/2 z'Pz convention: the objective's full matrix
            P = np.where(st.upper, P2, 0.0)  # the upper part (OSQP's form)
            self._cache_P = (lin.J, Wy, P, GW, G, P2)
            self.counts["P_builds"] += 1
        e0 = y_est - G @ u_meas  # y_i = G u_i + e0
        qv = np.matmul(GW, (e0 - ref)[:, :, None]).ravel() - self._wf_t * ref_u.ravel()
        qv[:NU] -= self._wd[0] * u_prev
        qv *= 2.0
        # constraints
        c = self._cache_A
        if c is not None and c[0] is lin.dT_dq and c[1] is lin.dbend_dq:
            A, jac = c[2], c[3]
        else:
            A = st.A_base.copy()
            jac = np.array([lin.dT_dq, lin.dbend_dq])  # (kind, j, a)
            A.ravel()[st.model_flat] = jac.ravel().take(st.model_take)  # (each step's model rows: jac)
            self._cache_A = (lin.dT_dq, lin.dbend_dq, A, jac)
        lo, hi = np.empty(st.m), np.empty(st.m)
        box1 = np.minimum(self.limits.lo, u_prev), np.maximum(self.limits.hi, u_prev)  # the box (self.box)
        lo[:n].reshape(N, NU)[:], hi[:n].reshape(N, NU)[:] = box1
        if pinned is not None:
            mask, u_pin = pinned
            for box in (lo, hi):
                box[:n].reshape(N, NU)[:, :2][:, mask] = np.asarray(u_pin)[:, mask]
        self._step_bounds_into(lo[n:2 * n].reshape(N, NU), hi[n:2 * n].reshape(N, NU), ref_dirs)
        lo[n:n + NU] += u_prev
        hi[n:n + NU] += u_prev
        value = np.array([lin.tension_N, lin.bend_deg])  # (kind, j) at the reading
        c0 = value - jac @ u_meas[:2]  # value(q) ~ c0 + jac q
        top = np.maximum(self._model_limit, value)  # already beyond a limit: do not get worse
        bot = np.minimum(self._model_floor, value)
        lo[2 * n:].reshape(2, N, 2)[:] = (bot - c0)[:, None, :]
        hi[2 * n:].reshape(2, N, 2)[:] = (top - c0)[:, None, :]
        qp = QPData(P, qv, A, lo, hi, st.row_kind, N, st)
        self._first_box = (qp, box1)
        return qp, P, A

    def on_active_bounds(self, u_cmd: np.ndarray, y: np.ndarray | None, lo1: np.ndarray, hi1: np.ndarray,
                         qp: QPData, x: np.ndarray, still: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """A tendon the plan holds still over the horizon (``still``, (4,) bool: a pose's dwell) kept
        exactly on its zero-move bound (``keep_directions``: the first move's bound ``lo1`` or ``hi1`` is
        the last command ``u_prev``) where the QP's duals ``y`` say that bound is active (beyond
        ``ANSWER_TOL_FACTOR x eps_abs``) and the answer ``x`` lies within the solver's own residual
        tolerance of it (:meth:`_residual_tol`). ADMM ends anywhere within its tolerance of
        an active bound, inside it too: with one-sided moves (``keep_directions``) a tendon that should
        stand then creeps the allowed way by up to that much a step (up to ~0.1 um at 250 Hz: 2-6 um over
        a pose's 2 s dwell, 0.05-0.15 mm of tip). Where the plan moves the input its answer is used as
        it is: the tolerance (~1-2 um on this QP's scale) is then of the order of a step's planned move,
        and putting the paper path's tendons on their bounds as they slow for a reversal held them
        until the reversal (peaks 0.54-0.65 mm on seeds 1-20 against 0.22-0.34). No duals (a
        qpsolvers answer): as it is."""
        still = still & (np.arange(NU) < 2)  # (the tendons: the inputs whose moves are one-sided)
        if y is None or not still.any():
            return u_cmd
        n, dual = self.structure.n, ANSWER_TOL_FACTOR * self.settings.eps_abs
        y_rate, y_box = y[n:n + NU], y[:NU]  # the first move's rate rows and its box rows
        lower = ((y_rate < -dual) | (y_box < -dual)) & still & (lo1 == u_prev)
        upper = ((y_rate > dual) | (y_box > dual)) & still & (hi1 == u_prev)
        if not (lower.any() or upper.any()):
            return u_cmd
        tol = self._residual_tol(qp, qp.A_dense @ x)
        low, high = lower & (u_cmd - lo1 <= tol), upper & (hi1 - u_cmd <= tol)
        return np.where(low, lo1, np.where(high, hi1, u_cmd))

    def _first_move_box(self, qp: QPData, u_prev, ref_dirs) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`first_move_box` of the step whose QP ``qp`` is (its box and first rate rows: the same numbers)."""
        c = self._first_box
        if c is None or c[0] is not qp:
            return self.first_move_box(u_prev, ref_dirs)
        (box_lo, box_hi), n = c[1], self.structure.n
        return (np.minimum(np.maximum(qp.l[n:n + NU], box_lo), box_hi),
                np.minimum(np.maximum(qp.u[n:n + NU], box_lo), box_hi))

    def _weights(self, ref_y: np.ndarray, hold_progress: bool = False) -> np.ndarray:
        """The tracking weights of this step: :meth:`tracking_weights`, kept (the same array)
        while no reference heading has turned by more than ``reweight_deg`` since they were
        computed (a weight turned by 1 deg moves 3 % of the along/across split). ``hold_progress``:
        with nothing along the path (kept apart from the usual ones)."""
        if self.settings.weight_tangential is None:
            return self._Wy
        c = self._cache_W_held if hold_progress else self._cache_W
        h = ref_y[:, 2]
        if c is not None and ((h == c[0]).all() or  # (the same headings: no turn)
                              float(np.abs((h - c[0] + 180.0) % 360.0 - 180.0).max()) <= self.settings.reweight_deg):
            return c[1]
        W = self.tracking_weights(ref_y, 0.0 if hold_progress else None)
        if hold_progress:
            self._cache_W_held = (h.copy(), W)
        else:
            self._cache_W = (h.copy(), W)
        return W

    def tracking_weights(self, ref_y: np.ndarray, weight_tangential: float | None = None) -> np.ndarray:
        """The 3x3 tracking weight of each horizon step, (N, 3, 3). With ``weight_tangential`` (contouring),
        the position block is ``w_n n n' + w_t t t'`` with ``t = (sin phi_ref, cos phi_ref)`` the
        reference heading's direction in (x, z) and ``n`` its normal: an error *along* the path
        (the tip ahead of or behind the time-indexed reference, e.g. after a friction jump) costs
        little, an error *across* it (out of the corridor) the full position weight."""
        wt = self.settings.weight_tangential
        if wt is None:
            return self._Wy
        if weight_tangential is not None:
            wt = weight_tangential
        t, nrm = path_axes(np.asarray(ref_y[:, 2], dtype=float))  # (N, 2) each
        out = self._Wy.copy()
        out[:, :2, :2] = self._step_factor3 * (self.settings.weight_position * nrm[:, :, None] * nrm[:, None, :]
                                               + wt * t[:, :, None] * t[:, None, :])
        return out

    def check_answer(self, qp: QPData, P: np.ndarray, x, u_prev) -> str:
        """Why the solver's answer ``x`` must not be used ("" when it may): non-finite, outside the
        QP's own constraints by more than ``answer_tol``, or costlier under the linearised
        prediction than holding ``u_prev`` over the horizon (when holding is feasible)."""
        x = np.asarray(x, dtype=float)
        if x.shape != (self.structure.n,) or not np.isfinite(x).all():
            return "answer non-finite"
        A = qp.A_dense
        Ax = A @ x
        tol = self.settings.answer_tol + ANSWER_TOL_FACTOR * self._residual_tol(qp, Ax)
        over = np.maximum(qp.l - Ax, Ax - qp.u)
        if (over > tol).any():
            i = int(np.argmax(over))
            return f"answer outside the {qp.row_kind[i]} constraints"
        hold = np.empty(qp.n_steps * NU)
        hold.reshape(qp.n_steps, NU)[:] = u_prev
        Ah = A @ hold
        if (Ah >= qp.l - tol).all() and (Ah <= qp.u + tol).all():
            c = self._cache_P
            Pf = c[5] if (c is not None and c[2] is P) else P + np.triu(P, k=1).T  # P is the upper part
            c_x = 0.5 * x @ Pf @ x + qp.q @ x  # the objective is 1/2 z'Pf z + q'z
            c_h = 0.5 * hold @ Pf @ hold + qp.q @ hold
            if c_x > c_h + self.settings.answer_cost_tol * (1.0 + abs(c_h)):
                return "answer worse than holding"
        return ""

    def _pre_qp_need_s(self) -> float:
        """The time a budgeted step needs to be worth beginning: the longest of its work before the QP
        (linearisation, reversal branches, building the QP) over the last PRE_QP_MEMORY budgeted steps
        (a held one counts as 0), plus MIN_QP_TIME_S; 0 before any (a step begun without time to finish
        is late, not better)."""
        q = self._pre_qp_s
        return (max(q) + MIN_QP_TIME_S) if q and max(q) > 0.0 else 0.0

    @staticmethod
    def _spent(end: float | None) -> bool:
        """A budgeted step whose work so far left less than MIN_QP_TIME_S before ``end`` (perf_counter s)."""
        return end is not None and time.perf_counter() > end - MIN_QP_TIME_S

    def _hold_spent(self, u_prev, t0: float) -> ControlStep:
        """The hold of a budgeted step whose work before the QP (the linearisation, the reversal
        branches) used its budget: what is left would only make it later. That work is remembered
        (PRE_QP_MEMORY) and its state kept (a linearisation is the next step's to reuse)."""
        self._pre_qp_s.append(time.perf_counter() - t0)
        return self._hold(u_prev, "deadline: the work before the QP used the budget", t0, reset=False)

    def _solve_by(self, qp: QPData, P: np.ndarray, A: np.ndarray, end: float | None) -> QPAnswer:
        """:meth:`solve`, bounded to finish by ``end`` (perf_counter s; None: unbounded, called with three
        arguments as a seam that wraps it may take)."""
        return self.solve(qp, P, A) if end is None else self.solve(qp, P, A, end - time.perf_counter())

    def _residual_tol(self, qp: QPData, Ax: np.ndarray) -> float:
        """OSQP's own primal residual test of an answer whose constraint values are ``Ax``:
        ``eps_abs + eps_rel x max(|Ax|, |l|, |u|)`` (inf-norms, over the finite bounds)."""
        scale = float(np.abs(np.concatenate((Ax, qp.l, qp.u))).max())  # max(|Ax|, |l|, |u|) where all are finite
        if not math.isfinite(scale):  # (the MPC's own bounds are finite)
            b = np.concatenate([qp.l, qp.u])
            fin = np.isfinite(b)
            b_max = float(np.abs(b[fin]).max()) if fin.any() else 0.0
            scale = max(float(np.abs(Ax).max()), b_max)
        st = self.settings
        return st.eps_abs + st.eps_rel * scale

    def solve(self, qp: QPData, P: np.ndarray, A: np.ndarray, time_limit_s: float | None = None) -> QPAnswer:
        """The QP through the chosen backend (the seam a fault injection wraps: plant/faults.py);
        ``time_limit_s`` bounds the persistent OSQP problem's solve (qpsolvers: not bounded)."""
        return self._solve(qp, P, A, time_limit_s)

    def solve_fallback(self, qp: QPData) -> QPAnswer:
        """The same QP through qpsolvers once, after the persistent problem failed (a seam, as :meth:`solve`)."""
        return solve_with_qpsolvers(qp, self.settings)

    def _solve(self, qp: QPData, P: np.ndarray, A: np.ndarray, time_limit_s: float | None = None) -> QPAnswer:
        if self.settings.backend == "osqp":  # (no limit: the three-argument call a test double of osqp.solve takes)
            return self.osqp.solve(qp, P, A) if time_limit_s is None else self.osqp.solve(qp, P, A, time_limit_s)
        return solve_with_qpsolvers(qp, self.settings)

    def hold(self, u_prev, reason: str) -> ControlStep:
        """A hold decided outside the MPC (e.g. the estimate is not usable): the last command again."""
        return self._hold(u_prev, reason, time.perf_counter())

    def _hold(self, u_prev, reason: str, t0: float, *, qp_time: float = 0.0, iterations: int = 0,
              backend: str = "", kind: str = "hold", reset: bool = True) -> ControlStep:
        """``reset``: forget the QP's warm start (not for a hold of the step's budget: the next step
        goes on from the iterate it stands on; ``ControlStep.budget_hold`` says so)."""
        self.counts["hold"] += 1
        key = reason.split(":")[0] if reason.startswith(("linearisation", "QP cut")) else reason
        self.hold_reasons[key] = self.hold_reasons.get(key, 0) + 1
        if reset:
            self.osqp.reset_warm_start()
        return ControlStep(np.asarray(u_prev, dtype=float).copy(), f"{kind}:{reason}", iterations,
                           time.perf_counter() - t0, qp_time, backend, None, budget_hold=not reset)
