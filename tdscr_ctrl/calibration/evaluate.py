"""Predictions of the measured data and their Jacobians for any point of the parameter table.

One evaluator serves every candidate (for the rows' sampling, see ``sampling.py``): it composes the project's own physics, never a copy
of it: ``effects.drive_to_tendon`` (drift, backlash), ``directions_from_sequence`` (CONVENTIONS
rule 8), the symbolic chain of ``model/catheter.py`` (friction, compliance, coupling, tip
load as entries of ``p``) and ``effects.camera_from_base``. Its prediction is exactly
``effects.predict_measured`` of the description the values stand for (a test checks it).

Speed: the mechanical effects are all present in two "super models" built once per
process (one without and one with a tip load, which is several times slower); a
switched-off effect is its neutral value in ``p``, which the chain reduces to the nominal
model exactly. Poses come from warm-started Newton steps (``fk_warm``, from the last
solution of the same row, checked, cold ``fk`` where it did not converge). Jacobians with
respect to ``q`` and ``p`` come from one CasADi Function per super model through the
implicit function theorem at the converged tendon angle,
``dpose/dp = d_p pose - d_tau pose (d_tau q)^-1 d_p q`` (exact without a tip load; with
one, the chain's own load fixed point at that tendon angle, which agrees with ``fk`` to
the fixed point's convergence). Drive-side parameters go through ``dpose/dq`` times
one-sided finite differences of ``drive_to_tendon`` (a play operator is piecewise linear
in its width); the camera's through central differences of ``camera_from_base``.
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
from ..model.effects import camera_from_base, drive_to_tendon
from .candidates import library, param_table
from .sampling import Sampling, with_holds

#: directions follow the tendon sequence with the deadband predict_measured uses
DIRECTION_DEADBAND_MM = EXACT_DEADBAND_MM
DRIVE_CACHE = 32  #: drive sequences (tendon displacement and directions) kept per evaluator
WARM_MAX_STEP_M = 0.5e-3  #: fk_warm from a guess this close converges (measured: 0.3 mm yes, 1 mm no)
WARM_TOLERANCE_M = 1e-11  #: a warm-started row whose q residual is above this is solved cold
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
    """A built model with every mechanical effect of the library, and its mapped Functions."""

    def __init__(self, desc: Description, variant: str):
        self.model: CatheterModel = build_model(desc, variant)
        m = self.model
        nseg, npar = m.nseg, len(m.layout.names)
        ts, ss, pp = ca.SX.sym("tau", nseg), ca.SX.sym("s", nseg), ca.SX.sym("p", npar)
        out = m.chain(tau=ts, s=ss, p=pp)
        outs = _ift(out["pose"], out["q"], out["tension"], ts, pp)
        # common subexpressions once (bitwise the same outputs, ~1.5x faster); not for the
        # tip-load model, whose graph of load passes takes minutes to factor
        cse = not m.has_tip_load
        self.jac = ca.Function("pose_jac", [ts, ss, pp], ca.cse(outs) if cse else outs, {"cse": cse})
        self.warm = _with_cse(m.fk_warm) if cse else m.fk_warm
        self.cold = _with_cse(m.fk) if cse else m.fk
        self._maps: dict[tuple[str, int], ca.Function] = {}

    def mapped(self, which: str, n: int) -> ca.Function:
        f = self._maps.get((which, n))
        if f is None:
            f = self._maps[(which, n)] = {"cold": self.cold, "warm": self.warm, "jac": self.jac}[which].map(n, "serial")
        return f


def _with_cse(f: ca.Function) -> ca.Function:
    """``f`` with its common subexpressions evaluated once: the same operations on the same
    values (outputs bitwise equal), ~1.3-1.9x fewer instructions for the model's chain."""
    ins = [ca.SX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    return ca.Function(f.name(), ins, ca.cse(f.call(ins)), f.name_in(), f.name_out(), {"cse": True})


class ZeroLoadTangent:
    """Jacobians of the tip-load super model's chain at a zero tip load, without building it.

    At ``F = 0`` the load angles of every fixed-point pass are 0 and their derivative with
    respect to ``F`` is the lever arms of the unloaded shape, so two passes of the chain
    (``model/catheter.py``: the load angles its own shape implies, then the chain with
    them) have the exact first derivatives of the converged fixed point with respect to
    every parameter and the tendon angle. The screening of the effect search asks for the
    tip load's column at the unloaded point only: this gives it at about the cost of the
    unloaded Jacobian instead of the tip-load model's.
    """

    def __init__(self, desc: Description, variant: str):
        self.layout = param_layout(desc)
        nseg, npar, ncells = desc.n_segments, len(self.layout.names), sum(s.cells for s in desc.segments)
        ts, ss, pp = ca.SX.sym("tau", nseg), ca.SX.sym("s", nseg), ca.SX.sym("p", npar)
        first = build_chain(desc, variant, ts, ss, pp, m_in=ca.SX.zeros(ncells))
        c = build_chain(desc, variant, ts, ss, pp, m_in=first.m_next)
        # (no common-subexpression pass: it would cost more than the few calls of a search save)
        self.jac = ca.Function("pose_jac_zero_load", [ts, ss, pp], _ift(c.pose, c.q, c.tension, ts, pp))
        self._maps: dict[int, ca.Function] = {}

    def mapped(self, n: int) -> ca.Function:
        f = self._maps.get(n)
        if f is None:
            f = self._maps[n] = self.jac.map(n, "serial")
        return f


def _ift(pose, q, tension, ts, pp) -> list:
    """d pose / d q, d pose / d p, d T / d q, d T / d p at fixed q (implicit function theorem in tau)."""
    Binv = ca.inv(ca.jacobian(q, ts))
    Jq = ca.mtimes(ca.jacobian(pose, ts), Binv)
    Jp = ca.jacobian(pose, pp) - ca.mtimes(Jq, ca.jacobian(q, pp))
    JTq = ca.mtimes(ca.jacobian(tension, ts), Binv)
    JTp = ca.jacobian(tension, pp) - ca.mtimes(JTq, ca.jacobian(q, pp))
    return [Jq, Jp, JTq, JTp]


_SUPER: dict[tuple[str, str], SuperModel] = {}
_TANGENT: dict[tuple[str, str], ZeroLoadTangent] = {}


def _built_once(cache: dict, build, desc: Description, variant: str):
    """``build(desc, variant)``, once per process and description content."""
    key = (description_to_toml(desc), variant)
    if key not in cache:
        cache[key] = build(desc, variant)
    return cache[key]


def zero_load_tangent(desc: Description, variant: str) -> ZeroLoadTangent:
    """The zero-load Jacobians of a tip-load super description (built once per process and content)."""
    return _built_once(_TANGENT, ZeroLoadTangent, desc, variant)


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
        self._last: tuple | None = None
        self.evaluations = 0
        self.jacobian_evaluations = 0

    # ---- the pieces -------------------------------------------------------------------
    def super_description(self, loaded: bool) -> Description:
        neutral = {n: s.neutral for n, s in self.table.items()}
        return self.base.with_effects(tuple(c.effect(neutral) for c in self._mech if loaded or c.name != "tip_load"))

    def mechanics(self, loaded: bool) -> SuperModel:
        return super_model(self.super_description(loaded), self.variant)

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

    def camera(self, values: dict[str, float]) -> tuple[float, ...]:
        return () if self._camera is None else tuple(values[n] for n in self._camera.param_names)

    def _solve(self, sm: SuperModel, loaded: bool, rows, q_m, s, p):
        n = rows.size
        P = p.reshape(-1, 1)
        tau_all = self._tau.setdefault(loaded, np.full((self.nseg, self.n_rows), np.nan))
        q_all = self._tau_q.setdefault(loaded, np.full((self.nseg, self.n_rows), np.nan))
        guess = tau_all[:, rows]
        nseg = self.nseg
        # a guess solved for a tendon displacement far from this one (a probe of a wide play or a
        # drift) would not converge in fk_warm's steps: those rows are solved cold at once
        near = np.all(np.abs(q_all[:, rows] - q_m) <= WARM_MAX_STEP_M, axis=0)  # False where no guess
        if near.all():
            pose, T, tau, _, res = (np.asarray(a) for a in sm.mapped("warm", n)(q_m, s, P, guess))
            bad = np.any(~np.isfinite(res) | (np.abs(res) > WARM_TOLERANCE_M), axis=0)
        else:
            bad = ~near
            pose, T, tau = np.empty((3, n)), np.empty((nseg, n)), np.empty((nseg, n))
            if near.any():
                w = np.flatnonzero(near)
                pw, Tw, tw, _, rw = (np.asarray(a) for a in sm.mapped("warm", w.size)(q_m[:, w], s[:, w], P, guess[:, w]))
                pose[:, w], T[:, w], tau[:, w] = pw, Tw, tw
                bad[w] = np.any(~np.isfinite(rw) | (np.abs(rw) > WARM_TOLERANCE_M), axis=0)
        if bad.any():
            idx = np.flatnonzero(bad)
            pc, Tc, tc, _, _ = sm.mapped("cold", idx.size)(q_m[:, idx], s[:, idx], P)
            pose[:, idx], T[:, idx], tau[:, idx] = np.asarray(pc), np.asarray(Tc), np.asarray(tc)
        tau_all[:, rows] = tau
        q_all[:, rows] = q_m
        return pose, T, tau

    def _state(self, values: dict[str, float], rows: np.ndarray, loaded: bool):
        key = (_key(values, rows), loaded)
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        self.evaluations += 1
        sm = self.mechanics(loaded)
        q_t, dirs = self.tendon_mm(values, with_dirs=True)
        p = np.array([values[n] for n in sm.model.layout.names])
        q_m = q_t[rows].T / MM_PER_M
        s = dirs[rows].T.astype(float)
        pose_si, T, tau = self._solve(sm, loaded, rows, q_m, s, p)
        base = pose_si.T * _POSE_SCALE
        cam = self.camera(values)
        pose = np.column_stack(camera_from_base(base[:, 0], base[:, 1], base[:, 2], *cam))
        state = dict(values=dict(values), sm=sm, q_t=q_t, dirs=dirs, p=p, s=s, tau=tau, base=base, cam=cam, pose=pose, T=T.T)
        self._last = (key, state)
        return state

    def _chain_jacobians(self, st: dict, n: int, tangent: ZeroLoadTangent | None = None):
        """d pose / d q (n, 3, nseg; mm or deg per mm), d pose / d p (n, 3, npar), and the same of the tension
        (``tangent``: at a zero tip load, in the tip-load model's parameters)."""
        if tangent is None:
            sm: SuperModel = st["sm"]
            names, f = sm.model.layout.names, sm.mapped("jac", n)
        else:
            names, f = tangent.layout.names, tangent.mapped(n)
        nseg, npar = self.nseg, len(names)
        p = np.array([st["values"][nm] for nm in names])
        Jq, Jp, JTq, JTp = (np.asarray(a) for a in f(st["tau"], st["s"], p.reshape(-1, 1)))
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
    def predict(self, values: dict[str, float], rows=None, jac_names: tuple[str, ...] = ()) -> Prediction:
        """Predicted camera pose at ``rows`` (all rows if None) and, for ``jac_names``, its Jacobian."""
        rows = np.arange(self.n_rows) if rows is None else np.asarray(rows)
        loaded = self.needs_load(values)
        # a tip load's column at zero load: the unloaded solution and the zero-load tangent
        tangent = not loaded and self.needs_load(values, jac_names)
        st = self._state(values, rows, loaded)
        q_t, base, cam = st["q_t"], st["base"], st["cam"]
        if not jac_names:
            return Prediction(rows, st["pose"], st["T"], q_t[rows], st["dirs"][rows])
        self.jacobian_evaluations += 1
        n, k, nseg = rows.size, len(jac_names), self.nseg
        if tangent:
            tg = zero_load_tangent(self.super_description(True), self.variant)
            layout = tg.layout
            Jq, Jp, JTq, JTp = self._chain_jacobians(st, n, tg)
        else:
            layout = st["sm"].model.layout
            Jq, Jp, JTq, JTp = self._chain_jacobians(st, n)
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
