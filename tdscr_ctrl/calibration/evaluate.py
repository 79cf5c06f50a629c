"""Predictions of the measured data and their Jacobians for any point of the parameter table.

One evaluator serves every candidate (for the rows' sampling, see ``sampling.py``): it composes the project's own physics, never a copy
of it: ``effects.drive_to_tendon`` (drift, backlash), ``directions_from_sequence`` (CONVENTIONS
rule 8), the symbolic chain of ``model/catheter.py`` (friction, compliance, coupling, tip
load as entries of ``p``) and ``effects.camera_from_base``. Its prediction is exactly
``effects.predict_measured`` of the description the values stand for (a test checks it).

Speed: the mechanical effects are all present in two "super models" built once per
process (one without and one with a tip load); a switched-off effect is its neutral value
in ``p``, which the chain reduces to the nominal model exactly. Poses come from an adaptive
iteration of one chain step (a Newton step of the tendon constraint and the chain at its
result; with a tip load also a pass of the load fixed point, started from the row's last
load angles), run only on the rows not yet solved: from the row's last solution when it
solved a nearby displacement, else from the capstan start (with a tip load: the unloaded
solution), and ``fk`` of the full model for a row neither solves. Jacobians with respect
to ``q`` and ``p``: without a tip load by the implicit function theorem at the converged
tendon angle, ``dpose/dp = d_p pose - d_tau pose (d_tau q)^-1 d_p q`` (exact); with one, the
derivatives of a few steps of the iteration from its solution (exact to the iteration's
contraction to that power; at zero load two passes of the chain are exact). Drive-side
parameters go through ``dpose/dq`` times one-sided finite differences of ``drive_to_tendon``
(a play operator is piecewise linear in its width); the camera's through central
differences of ``camera_from_base``.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..conventions import DEG_PER_RAD, EXACT_DEADBAND_MM, MM_PER_M, directions_from_sequence
from ..data import MeasuredData
from ..description import Description, description_to_toml
from ..model.catheter import CatheterModel, build_model, param_layout
from ..model.catheter import _build_chain as build_chain
from ..model.effects import backlash_sequence, camera_from_base, drive_to_tendon
from .candidates import library, param_table
from .sampling import Sampling, with_holds

#: directions follow the tendon sequence with the deadband predict_measured uses
DIRECTION_DEADBAND_MM = EXACT_DEADBAND_MM
DRIVE_CACHE = 32  #: drive sequences (tendon displacement and directions) kept per evaluator
WARM_MAX_STEP_M = 0.5e-3  #: Newton from a guess this close converges (measured: 0.3 mm yes, 1 mm no)
WARM_TOLERANCE_M = 1e-11  #: a row is solved when its q residual is at most this (m)
LOAD_TOLERANCE_RAD = 1e-10  #: ... and, with a tip load, its load angles change by at most this per pass (rad)
WARM_ITERATIONS = 4  #: chain steps from a row's last solution before it is started again cold (no tip load)
COLD_NEWTON = 3  #: Newton steps of the cold start from the capstan start (fk: 5), before the chain steps
COLD_ITERATIONS = 5  #: chain steps after the cold start before the full model's fk
LOAD_ITERATIONS = 40  #: chain steps of the load fixed point before the full tip-load model's fk
LOAD_TANGENT_PASSES = 3  #: passes of the load fixed point the tip-load Jacobian goes through
MAP_CACHE = 64  #: mapped Functions (one per row count) kept per super model
_POSE_SCALE = np.array([MM_PER_M, MM_PER_M, DEG_PER_RAD])  # m, m, rad -> mm, mm, deg


@dataclass(frozen=True)
class Prediction:
    """Predicted camera pose (n, 3) in mm/deg and tension (n, nseg) in N at ``rows``.

    ``J_pose`` (n, 3, k) and ``J_T`` (n, nseg, k) are the Jacobians with respect to the k
    parameters ``names`` (file units), or None when none were asked for.
    """

    rows: np.ndarray
    pose: np.ndarray
    T_N: np.ndarray
    q_tendon_mm: np.ndarray
    dirs: np.ndarray
    names: tuple[str, ...] = ()
    J_pose: np.ndarray | None = None
    J_T: np.ndarray | None = None


class SuperModel:
    """The chain of a description with every mechanical effect of the library, as Functions for
    an adaptive, warm-started inversion of the tendon constraint and its Jacobians.

    ``step(q, s, p, tau[, m]) -> (pose, tension, tau_next, q_residual[, m_next])``: the chain at the
    tendon angle ``tau`` (with a tip load: and the cells' load angles ``m``), its residual
    ``q(tau) - q`` and one Newton step of it (with a tip load, ``m_next``: the load angles the shape
    implies, one pass of the load fixed point). The evaluator calls it only on the rows that have
    not converged yet, so a row whose guess is already right costs one pass of the chain
    (``fk_warm``'s fixed Newton steps cost ~4). Without a tip load ``start`` is the capstan start of
    ``model/catheter.py``; with one the start is the unloaded solution and ``m = 0``.
    ``jac(tau, s, p[, m])``: the Jacobians by the implicit function theorem; with a tip load
    through ``LOAD_TANGENT_PASSES`` passes of the load fixed point from the converged ``m`` (exact
    at zero load, and to the fixed point's contraction to that power elsewhere).
    """

    def __init__(self, desc: Description, variant: str):
        self.desc, self.variant = desc, variant
        self.loaded = any(e.name == "tip_load" for e in desc.effects)
        self.layout = param_layout(desc)
        self.nseg, self.ncells = desc.n_segments, sum(seg.cells for seg in desc.segments)
        self._maps: dict[tuple[str, int], ca.Function] = {}
        self._funcs: dict[str, ca.Function] = {}

    @property
    def model(self) -> CatheterModel:
        """The project's full model of this description (its ``fk``: the last resort of a row)."""
        return build_model(self.desc, self.variant)

    def _symbols(self):
        npar = len(self.layout.names)
        return (ca.SX.sym("q", self.nseg), ca.SX.sym("tau", self.nseg), ca.SX.sym("s", self.nseg),
                ca.SX.sym("p", npar), ca.SX.sym("m", self.ncells))

    def _build(self, which: str) -> ca.Function:
        qc, ts, ss, pp, mm = self._symbols()
        if which == "step":
            m_in = mm if self.loaded else None
            c = build_chain(self.desc, self.variant, ts, ss, pp, m_in=m_in)
            nxt = ts - ca.solve(ca.jacobian(c.q, ts), c.q - qc)
            c = build_chain(self.desc, self.variant, nxt, ss, pp, m_in=m_in)
            ins, outs = [qc, ss, pp, ts], [c.pose, c.tension, nxt, c.q - qc]
            in_names, out_names = ["q", "s", "p", "tau"], list(STEP_OUTPUTS)
            if self.loaded:
                ins, outs = ins + [mm], outs + [c.m_next]
                in_names, out_names = in_names + ["m"], out_names + ["m_next"]
            # common subexpressions once: the same operations on the same values, fewer of them
            return ca.Function("chain_step", ins, ca.cse(outs), in_names, out_names, {"cse": True})
        if which == "start":  # the capstan start and COLD_NEWTON Newton steps (the steps above finish)
            c = build_chain(self.desc, self.variant, ts, ss, pp)
            q_of = ca.Function("q_of_tau", [ts, ss, pp], [c.q, ca.jacobian(c.q, ts)])
            t = self.model.capstan_start(qc, ss, pp, ca.DM([seg.cells for seg in self.desc.segments]))
            for _ in range(COLD_NEWTON):
                qv, J = q_of(t, ss, pp)
                t = t - ca.solve(J, qv - qc)
            return ca.Function("cold_start", [qc, ss, pp], ca.cse([t]), ["q", "s", "p"], ["tau"], {"cse": True})
        if which == "jac" and not self.loaded:
            c = build_chain(self.desc, self.variant, ts, ss, pp)
            # and d tau / d q, d tau / d p: the next solve of a row starts from the first-order prediction
            Binv = ca.inv(ca.jacobian(c.q, ts))
            outs = _ift(c.pose, c.q, c.tension, ts, pp) + [Binv, -ca.mtimes(Binv, ca.jacobian(c.q, pp))]
            return ca.Function("pose_jac", [ts, ss, pp], ca.cse(outs), ["tau", "s", "p"],
                               list(JAC_OUTPUTS + TAU_TANGENT_OUTPUTS), {"cse": True})
        if which == "jac":  # with a tip load: LOAD_TANGENT_PASSES steps of the iteration from its solution
            return self._load_jacobian(LOAD_TANGENT_PASSES)
        if which == "tangent":
            # At a zero tip load the load angles of every pass are 0 and their derivative with respect
            # to the load is the lever arms of the unloaded shape, so two passes of the chain (the load
            # angles its own shape implies, then the chain with them) have the exact first derivatives
            # of the converged fixed point; the screening of the search asks for the tip load's column
            # there only, at about the cost of the unloaded Jacobian.
            first = build_chain(self.desc, self.variant, ts, ss, pp, m_in=ca.SX.zeros(self.ncells))
            c = build_chain(self.desc, self.variant, ts, ss, pp, m_in=first.m_next)
            return ca.Function("pose_jac_zero_load", [ts, ss, pp], _ift(c.pose, c.q, c.tension, ts, pp),
                               ["tau", "s", "p"], list(JAC_OUTPUTS))
        raise KeyError(which)

    def _load_jacobian(self, steps: int) -> ca.Function:
        """``(tau, s, p, m, q) -> (d pose / d q, d pose / d p, d T / d q, d T / d p)`` at a solution
        ``(tau, m)`` of the tip-load iteration for ``q``: the derivatives of ``steps`` of its steps
        (a Newton step of the tendon constraint, then a pass of the load fixed point) started there.
        At the solution a Newton step's derivative is the implicit function theorem's (its matrix is
        held at the start: it multiplies a zero residual), so the derivatives are the solution's to
        the iteration's contraction to the power ``steps`` (exact at zero load from 2 steps on)."""
        qc, ts, ss, pp, mm = self._symbols()
        p_hold, m_hold = ca.SX.sym("p_hold", pp.numel()), ca.SX.sym("m_hold", self.ncells)
        held = build_chain(self.desc, self.variant, ts, ss, p_hold, m_in=m_hold)
        J_held = ca.Function("dq_dtau", [ts, ss, p_hold, m_hold], [ca.jacobian(held.q, ts)])(ts, ss, pp, mm)
        # the derivatives must not flow through the held matrix: it enters as an input of its own
        J = ca.SX.sym("J", self.nseg, self.nseg)
        t, m = ts, mm
        for k in range(steps):
            c = build_chain(self.desc, self.variant, t, ss, pp, m_in=m)
            t = t - ca.solve(J, c.q - qc)
            c = build_chain(self.desc, self.variant, t, ss, pp, m_in=m)
            m = c.m_next
        x = ca.vertcat(qc, pp)
        D = ca.jacobian(ca.vertcat(c.pose, c.tension), x)
        nq = self.nseg
        outs = [D[:3, :nq], D[:3, nq:], D[3:, :nq], D[3:, nq:]]
        f = ca.Function("load_steps_jac", [ts, ss, pp, mm, qc, J], outs)
        return ca.Function(f"pose_jac_load_{steps}", [ts, ss, pp, mm, qc], f(ts, ss, pp, mm, qc, J_held),
                           ["tau", "s", "p", "m", "q"], list(JAC_OUTPUTS))

    def function(self, which: str) -> ca.Function:
        f = self._funcs.get(which)
        if f is None:
            f = self._funcs[which] = self._build(which)
        return f

    def named(self, which: str, n: int, *args) -> dict[str, np.ndarray]:
        """The outputs of :meth:`mapped` ``(which, n)`` at ``args``, by name."""
        f = self.mapped(which, n)
        out = f(*args)
        if f.n_out() == 1:  # (a Function of one output answers it alone, not in a list)
            out = [out]
        return dict(zip(f.name_out(), (np.asarray(a) for a in out)))

    def mapped(self, which: str, n: int) -> ca.Function:
        f = self._maps.get((which, n))
        if f is None:
            if len(self._maps) > MAP_CACHE:
                self._maps.pop(next(iter(self._maps)))
            base = self.model.fk if which == "fk" else self.function(which)
            f = self._maps[(which, n)] = base.map(n, "serial")
        return f


#: the outputs of the built Functions, by name (SuperModel.named)
STEP_OUTPUTS = ("pose", "tension", "tau_next", "q_residual")  # + "m_next" with a tip load
JAC_OUTPUTS = ("dpose_dq", "dpose_dp", "dT_dq", "dT_dp")
TAU_TANGENT_OUTPUTS = ("dtau_dq", "dtau_dp")  # the unloaded Jacobian's: the next solve's first-order start


def _ift(pose, q, tension, ts, pp) -> list:
    """d pose / d q, d pose / d p, d T / d q, d T / d p at fixed q (implicit function theorem in tau)."""
    Binv = ca.inv(ca.jacobian(q, ts))
    Jq = ca.mtimes(ca.jacobian(pose, ts), Binv)
    Jp = ca.jacobian(pose, pp) - ca.mtimes(Jq, ca.jacobian(q, pp))
    JTq = ca.mtimes(ca.jacobian(tension, ts), Binv)
    JTp = ca.jacobian(tension, pp) - ca.mtimes(JTq, ca.jacobian(q, pp))
    return [Jq, Jp, JTq, JTp]


_SUPER: dict[tuple[str, str], SuperModel] = {}


def _built_once(cache: dict, build, desc: Description, variant: str):
    """``build(desc, variant)``, once per process and description content."""
    key = (description_to_toml(desc), variant)
    if key not in cache:
        cache[key] = build(desc, variant)
    return cache[key]


def super_model(desc: Description, variant: str) -> SuperModel:
    """The super model of a description's geometry (built once per process and content)."""
    return _built_once(_SUPER, SuperModel, desc, variant)


def _key(values: dict[str, float], rows: np.ndarray) -> tuple:
    return (tuple(values.values()), tuple(values), rows.tobytes())


class Evaluator:
    """Predicts what the camera (and tension sensors) of a description report on one data set.

    ``desc`` supplies geometry, nominal friction/stiffness and the variant; its own effects
    are not used here (they enter as values of the parameter table, see
    ``candidates.initial_values``). Super models are built on first use (seconds) and kept.
    ``excluded``: effect keys the search must not try (the data cannot identify them);
    ``fixed_drive``: effects applied on the drive side as they are (a tendon ``residual_map``).
    """

    def __init__(self, desc: Description, data: MeasuredData, variant: str = "improved",
                 sampling: Sampling = "stream", excluded: frozenset[str] = frozenset(),
                 fixed_drive: tuple = ()):
        self.desc = desc
        self.sampling = sampling
        self.variant = variant
        self.base = desc.with_effects(())
        self.nseg = desc.n_segments
        self.table = param_table(desc)
        self.library = library(desc)
        #: candidates the search may try: the library without the effects this data cannot identify
        self.candidates = tuple(c for c in self.library if c.key not in excluded)
        self.excluded = frozenset(excluded)
        self.fixed_drive = tuple(fixed_drive)  #: effects applied on the drive side, not fitted (a tendon residual_map)
        self.t_s = np.asarray(data.t_s, dtype=float)
        self.q_enc_mm = np.asarray(data.q_mm, dtype=float)[:, : self.nseg]
        self.measured = data.pose()
        self.T_measured = None if data.T_N is None else np.asarray(data.T_N, float)[:, : self.nseg]
        self.n_rows = self.t_s.size
        if sampling == "settled":
            self._drive_q, self._drive_t = with_holds(self.q_enc_mm, self.t_s)
            self._pick = slice(1, None, 2)
        else:
            self._drive_q, self._drive_t, self._pick = self.q_enc_mm, self.t_s, slice(None)
        self._drive = [c for c in self.library if c.where == "drive"]
        self._drive_names = tuple(n for c in self._drive for n in c.param_names)
        self._drive_cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        self._mech = [c for c in self.library if c.where == "mechanics"]
        self._camera = next((c for c in self.library if c.where == "camera"), None)
        self._tau: dict[bool, np.ndarray] = {}
        self._tau_q: dict[bool, np.ndarray] = {}  #: the tendon displacement (m) each stored tau solves
        self._m: np.ndarray | None = None  #: the load angles (rad) of the last tip-load solution of each row
        # d tau / d q and d tau / d p at each row's last unloaded solution, and the p it holds for
        npar = len(param_layout(self.super_description(False)).names)
        self._tau_dq = np.zeros((self.nseg, self.nseg, self.n_rows))
        self._tau_dp = np.zeros((self.nseg, npar, self.n_rows))
        self._tau_p = np.zeros((npar, self.n_rows))
        self._tangent_ok = np.zeros(self.n_rows, bool)  #: the tangent holds at the row's stored solution
        self._super: dict[bool, SuperModel] = {}
        self._last: tuple | None = None
        self._last_branch: tuple | None = None  #: the last state solved with friction directions given (a branch)
        self._branch_cache: dict[tuple, np.ndarray | None] = {}
        self.evaluations = 0
        self.jacobian_evaluations = 0

    # ---- the pieces -------------------------------------------------------------------
    def super_description(self, loaded: bool) -> Description:
        neutral = {n: s.neutral for n, s in self.table.items()}
        return self.base.with_effects(tuple(c.effect(neutral) for c in self._mech if loaded or c.name != "tip_load"))

    def mechanics(self, loaded: bool) -> SuperModel:
        sm = self._super.get(loaded)
        if sm is None:
            sm = self._super[loaded] = super_model(self.super_description(loaded), self.variant)
        return sm

    def needs_load(self, values: dict[str, float], names=()) -> bool:
        load = [n for c in self._mech if c.name == "tip_load" for n in c.param_names]
        return any(values[n] != self.table[n].neutral or n in names for n in load)

    def drive_description(self, values: dict[str, float]) -> Description:
        return self.base.with_effects(tuple(c.effect(values) for c in self._drive) + self.fixed_drive)

    def tendon_mm(self, values: dict[str, float], with_dirs: bool = False):
        """Tendon displacement at the catheter (N, nseg) through the drive effects of ``values``
        (and, with ``with_dirs``, the motion directions), for the data's sampling.

        The sequence depends on the drive parameters only (most fits move others): it is kept
        for the last ``DRIVE_CACHE`` sets of drive values (read-only arrays)."""
        key = tuple(values[n] for n in self._drive_names)
        hit = self._drive_cache.pop(key, None)
        if hit is None:
            q = drive_to_tendon(self.drive_description(values), self._drive_q, self._drive_t)
            dirs = directions_from_sequence(q, deadband_mm=DIRECTION_DEADBAND_MM)
            hit = (q[self._pick], dirs[self._pick])
            for a in hit:
                a.flags.writeable = False
            if len(self._drive_cache) >= DRIVE_CACHE:
                self._drive_cache.pop(next(iter(self._drive_cache)))
        self._drive_cache[key] = hit  # most recent last
        return hit if with_dirs else hit[0]

    def other_branch(self, values: dict[str, float], band_mm: float) -> np.ndarray | None:
        """The friction directions (N, nseg) of the other branch where a row's Coulomb direction depends on
        the play within ``band_mm`` (the row's drive reversal is within ``band_mm`` of the play of ``values``:
        whether the tendon moved back rests on the play's last micrometres), the row's own directions
        elsewhere; None when no row is so (or no tendon has a play). Kept with the drive sequences."""
        plays = [(c.param_names[0], c.segment - 1) for c in self._drive if c.name == "backlash"]
        key = tuple(values[n] for n in self._drive_names) + (band_mm,)
        if key in self._branch_cache:
            return self._branch_cache[key]
        dirs = self.tendon_mm(values, with_dirs=True)[1]
        cols = [(j, w) for n, j in plays if (w := values[n]) > 0.0]
        out = None
        if cols:
            # every tendon's drive sequence without its play, then the plays w -/+ band of those that have
            # one side by side: one pass of the play operator for all of them
            v = dict(values)
            for n, _ in plays:
                v[n] = 0.0
            free = drive_to_tendon(self.drive_description(v), self._drive_q, self._drive_t)
            widths = [x for _, w in cols for x in (max(w - band_mm, 0.0), w + band_mm)]
            q2 = backlash_sequence(free[:, [j for j, _ in cols for _ in (0, 1)]], np.array(widths))
            d2 = directions_from_sequence(q2, deadband_mm=DIRECTION_DEADBAND_MM)[self._pick]
            alt = dirs.copy()
            for c, (j, _) in enumerate(cols):
                for d in (d2[:, 2 * c], d2[:, 2 * c + 1]):
                    flip = (d != dirs[:, j]) & (alt[:, j] == dirs[:, j])
                    alt[flip, j] = d[flip]
            out = alt if np.any(alt != dirs) else None
        if out is not None:
            out.flags.writeable = False
        if len(self._branch_cache) >= DRIVE_CACHE:
            self._branch_cache.pop(next(iter(self._branch_cache)))
        self._branch_cache[key] = out
        return out

    def camera(self, values: dict[str, float]) -> tuple[float, ...]:
        return () if self._camera is None else tuple(values[n] for n in self._camera.param_names)

    def _iterate(self, sm: SuperModel, idx: np.ndarray, q_m, s, P, tau, m, pose, T, limit: int) -> np.ndarray:
        """Chain steps on the rows ``idx`` until each is solved (``WARM_TOLERANCE_M``, with a tip load
        also ``LOAD_TOLERANCE_RAD``), at most ``limit``; writes the solved rows' pose, tension, tau
        (and m) in place and returns the rows left unsolved."""
        for _ in range(limit):
            if idx.size == 0:
                break
            args = [q_m[:, idx], s[:, idx], P, tau[:, idx]] + ([m[:, idx]] if sm.loaded else [])
            out = sm.named("step", idx.size, *args)
            res = out["q_residual"]
            ok = np.all(np.isfinite(res) & (np.abs(res) <= WARM_TOLERANCE_M), axis=0)
            ok &= np.all(np.isfinite(out["pose"]), axis=0)
            if sm.loaded:
                ok &= np.all(np.abs(out["m_next"] - m[:, idx]) <= LOAD_TOLERANCE_RAD, axis=0)
            done, left = idx[ok], idx[~ok]
            pose[:, done], T[:, done] = out["pose"][:, ok], out["tension"][:, ok]
            tau[:, idx] = out["tau_next"]
            if sm.loaded:
                m[:, left] = out["m_next"][:, ~ok]
            idx = left
        return idx

    def _solve(self, sm: SuperModel, loaded: bool, rows, q_m, s, p, values):
        """Pose (3, n), tension (nseg, n), tau (nseg, n) of ``rows`` at tendon displacement ``q_m`` (m):
        from each row's last solution when it solved a displacement near this one, else cold (the
        capstan start; with a tip load the unloaded solution), and the full model's ``fk`` for a row
        neither solves."""
        n, nseg = rows.size, self.nseg
        P = p.reshape(-1, 1)
        tau_all = self._tau.setdefault(loaded, np.full((nseg, self.n_rows), np.nan))
        q_all = self._tau_q.setdefault(loaded, np.full((nseg, self.n_rows), np.nan))
        m = None
        if loaded:
            if self._m is None:
                self._m = np.zeros((sm.ncells, self.n_rows))
            m = self._m[:, rows]
        tau = tau_all[:, rows]
        pose, T = np.full((3, n), np.nan), np.full((nseg, n), np.nan)
        # a guess solved for a tendon displacement far from this one (a probe of a wide play or a
        # drift) would not converge in a few steps: those rows are started cold at once
        near = np.all(np.abs(q_all[:, rows] - q_m) <= WARM_MAX_STEP_M, axis=0)  # False where no guess
        if not loaded and self._tau_dq is not None:
            pred = np.flatnonzero(near & self._tangent_ok[rows])  # the first-order prediction from the last solution
            if pred.size:
                r = rows[pred]
                dq = q_m[:, pred] - q_all[:, r]
                dp = P - self._tau_p[:, r]
                tau[:, pred] += np.einsum("ijn,jn->in", self._tau_dq[:, :, r], dq) + np.einsum(
                    "ijn,jn->in", self._tau_dp[:, :, r], dp)
            self._tangent_ok[rows] = False  # the solutions of these rows are new
        left = self._iterate(sm, np.flatnonzero(near), q_m, s, P, tau, m, pose, T,
                             LOAD_ITERATIONS if loaded else WARM_ITERATIONS)
        cold = np.union1d(np.flatnonzero(~near), left)
        if cold.size:
            if loaded:
                unloaded = self.mechanics(False)
                p0 = np.array([values[nm] for nm in unloaded.layout.names])
                tau[:, cold] = self._solve(unloaded, False, rows[cold], q_m[:, cold], s[:, cold], p0, values)[2]
                m[:, cold] = 0.0
                limit = LOAD_ITERATIONS
            else:
                tau[:, cold] = sm.named("start", cold.size, q_m[:, cold], s[:, cold], P)["tau"]
                limit = COLD_ITERATIONS
            left = self._iterate(sm, cold, q_m, s, P, tau, m, pose, T, limit)
            if left.size:  # the project's full model, as it is (its own fixed steps)
                fk = sm.named("fk", left.size, q_m[:, left], s[:, left], P)
                pose[:, left], T[:, left], tau[:, left] = fk["pose"], fk["tension"], fk["tau"]
                if loaded:
                    m[:, left] = 0.0  # not known: the next solve of these rows starts the load from 0
        tau_all[:, rows] = tau
        q_all[:, rows] = q_m
        if loaded:
            self._m[:, rows] = m
        return pose, T, tau

    def _state(self, values: dict[str, float], rows: np.ndarray, loaded: bool, friction=None):
        key = (_key(values, rows), loaded, None if friction is None else friction.tobytes())
        last = self._last if friction is None else self._last_branch
        if last is not None and last[0] == key:
            return last[1]
        self.evaluations += 1
        sm = self.mechanics(loaded)
        q_t, dirs = self.tendon_mm(values, with_dirs=True)
        p = np.array([values[n] for n in sm.layout.names])
        q_m = q_t[rows].T / MM_PER_M
        s = (dirs[rows] if friction is None else friction).T.astype(float)
        pose_si, T, tau = self._solve(sm, loaded, rows, q_m, s, p, values)
        base = pose_si.T * _POSE_SCALE
        cam = self.camera(values)
        pose = np.column_stack(camera_from_base(base[:, 0], base[:, 1], base[:, 2], *cam))
        m = self._m[:, rows].copy() if loaded else None
        state = dict(values=dict(values), sm=sm, rows=rows, q_t=q_t, dirs=dirs, p=p, s=s, tau=tau, m=m, q_m=q_m, base=base, cam=cam,
                     pose=pose, T=T.T)
        if friction is None:
            self._last = (key, state)
        else:
            self._last_branch = (key, state)
        return state

    def _chain_jacobians(self, st: dict, n: int, tangent: bool = False):
        """d pose / d q (n, 3, nseg; mm or deg per mm), d pose / d p (n, 3, npar), and the same of the tension
        (``tangent``: at a zero tip load, in the tip-load model's parameters: its Jacobian at m = 0)."""
        sm: SuperModel = self.mechanics(True) if tangent else st["sm"]
        names = sm.layout.names
        nseg, npar = self.nseg, len(names)
        p = np.array([st["values"][nm] for nm in names]).reshape(-1, 1)
        args = [st["tau"], st["s"], p]
        if sm.loaded and not tangent:
            args += [st["m"], st["q_m"]]
        out = sm.named("tangent" if tangent else "jac", n, *args)
        Jq, Jp, JTq, JTp = (out[k] for k in JAC_OUTPUTS)
        if "dtau_dq" in out:  # the tangent of tau at this solution: the next solve's first-order prediction
            rows = st["rows"]
            self._tau_dq[:, :, rows] = out["dtau_dq"].reshape(nseg, n, nseg).transpose(0, 2, 1)
            self._tau_dp[:, :, rows] = out["dtau_dp"].reshape(nseg, n, npar).transpose(0, 2, 1)
            self._tau_p[:, rows] = p
            self._tau[False][:, rows], self._tau_q[False][:, rows] = st["tau"], st["q_m"]  # the solution it holds at
            self._tangent_ok[rows] = True
        # a mapped Function puts the per-row matrices side by side: (r, c*n) -> (n, r, c)
        Jq = Jq.reshape(3, n, nseg).transpose(1, 0, 2) * _POSE_SCALE[None, :, None] / MM_PER_M
        Jp = Jp.reshape(3, n, npar).transpose(1, 0, 2) * _POSE_SCALE[None, :, None]
        JTq = JTq.reshape(nseg, n, nseg).transpose(1, 0, 2) / MM_PER_M
        JTp = JTp.reshape(nseg, n, npar).transpose(1, 0, 2)
        return Jq, Jp, JTq, JTp

    @staticmethod
    def _camera_jacobian(base: np.ndarray, cam) -> np.ndarray:
        """d camera pose / d base pose (n, 3, 3), central differences of camera_from_base."""
        cam_of = lambda b, c: np.column_stack(camera_from_base(b[:, 0], b[:, 1], b[:, 2], *c))  # noqa: E731
        D = np.zeros((base.shape[0], 3, 3))
        for a in range(3):
            up, dn = base.copy(), base.copy()
            up[:, a] += 1e-6
            dn[:, a] -= 1e-6
            D[:, :, a] = (cam_of(up, cam) - cam_of(dn, cam)) / 2e-6
        return D

    def pose_q_jacobian(self, values: dict[str, float], rows=None) -> np.ndarray:
        """d camera pose / d tendon displacement at the catheter (n, 3, nseg): mm (or deg) per mm."""
        rows = np.arange(self.n_rows) if rows is None else np.asarray(rows)
        st = self._state(values, rows, self.needs_load(values))
        Jq = self._chain_jacobians(st, rows.size)[0]
        return np.einsum("nab,nbk->nak", self._camera_jacobian(st["base"], st["cam"]), Jq)

    # ---- prediction -------------------------------------------------------------------
    def predict(self, values: dict[str, float], rows=None, jac_names: tuple[str, ...] = (),
                friction: np.ndarray | None = None) -> Prediction:
        """Predicted camera pose at ``rows`` (all rows if None) and, for ``jac_names``, its Jacobian;
        ``friction`` (len(rows), nseg): the friction directions of the rows (e.g. :meth:`other_branch`'s)
        instead of their Coulomb directions (CONVENTIONS rule 8)."""
        rows = np.arange(self.n_rows) if rows is None else np.asarray(rows)
        loaded = self.needs_load(values)
        # a tip load's column at zero load: the unloaded solution and the zero-load tangent
        tangent = not loaded and self.needs_load(values, jac_names)
        st = self._state(values, rows, loaded, friction)
        q_t, base, cam = st["q_t"], st["base"], st["cam"]
        if not jac_names:
            return Prediction(rows, st["pose"], st["T"], q_t[rows], st["dirs"][rows])
        self.jacobian_evaluations += 1
        n, k, nseg = rows.size, len(jac_names), self.nseg
        layout = self.mechanics(True).layout if tangent else st["sm"].layout
        Jq, Jp, JTq, JTp = self._chain_jacobians(st, n, tangent)
        Jbase, JT, Jcam = np.zeros((n, 3, k)), np.zeros((n, nseg, k)), np.zeros((n, 3, k))
        cam_of = lambda b, c: np.column_stack(camera_from_base(b[:, 0], b[:, 1], b[:, 2], *c))  # noqa: E731
        for i, name in enumerate(jac_names):
            spec = self.table[name]
            if spec.where in ("nominal", "mechanics"):
                j = layout.index(name)
                Jbase[:, :, i], JT[:, :, i] = Jp[:, :, j], JTp[:, :, j]
            elif spec.where == "drive":
                h = 1e-4 * spec.typical  # forward: a play width stays >= 0
                hi = dict(values)
                hi[name] = values[name] + h
                dq = (self.tendon_mm(hi)[rows] - q_t[rows]) / h  # (n, nseg), mm per unit
                Jbase[:, :, i] = np.einsum("nij,nj->ni", Jq, dq)
                JT[:, :, i] = np.einsum("nij,nj->ni", JTq, dq)
            elif spec.where == "camera":
                a = self._camera.param_names.index(name)
                h = 1e-6 * spec.typical
                up, dn = list(cam), list(cam)
                up[a] += h
                dn[a] -= h
                Jcam[:, :, i] = (cam_of(base, up) - cam_of(base, dn)) / (2 * h)
        J_pose = np.einsum("nab,nbk->nak", self._camera_jacobian(base, cam), Jbase) + Jcam
        return Prediction(rows, st["pose"], st["T"], q_t[rows], st["dirs"][rows], tuple(jac_names), J_pose, JT)
