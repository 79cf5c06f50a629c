"""The symbolic catheter: cell-by-cell kinetostatics of both segments as CasADi Functions.

The chain is written explicitly in the per-segment *tendon angle* ``tau_j = k_j T_j``
(k_j = D0 l0_j / EI_j): the first-cell bending angle the paper iterates on (eq. 19-21).
From ``tau`` everything follows in one pass: the tension of every cell (propagation
variant), every cell angle, the spring-axis points, the tip pose, and the tendon
displacement ``q_j = D0 sum_i phi_i`` (eq. 18) plus the effects that act on it.

Displacement control (the catheter's normal mode) inverts ``q(tau) = q_cmd`` with a
fixed number of Newton steps, unrolled in the expression graph (``FK_NEWTON_ITERATIONS``;
quadratic convergence, checked by tests to reach < 1e-12 m). Force control uses
``tau = k T`` directly. Every physical and effect parameter is an input ``p`` so that
solvers differentiate and calibration refits the same graph.

Parameters (``p``) are in file units: ``mu_j``, ``EI_j_Nm2``, then the parameters of the
mechanical effects of the description (see :func:`param_layout`).
Inputs and outputs of the Functions are SI: m, rad, N.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Literal

import casadi as ca
import numpy as np

from ..conventions import MM_PER_M, m_to_mm, mm_to_m, rad_to_deg
from .. import function_cache
from ..description import Description, Effect, MODEL_VARIANTS, description_to_toml
from ..errors import InputError
from . import param_names
from .geometry import chain_step_cs
from .propagation import improved_ratio, simplified_ratio

Variant = Literal["improved", "simplified", "pcc"]
VARIANTS: tuple[Variant, ...] = MODEL_VARIANTS  # type: ignore[assignment]

#: Effects that change the mechanics (the rest act on the drive or on the camera).
MECHANICAL_EFFECTS = ("compliance", "coupling", "tip_load")
FK_NEWTON_ITERATIONS = 5  #: unrolled Newton steps of q(tau) = q_cmd from the capstan start (tests: < 1e-12 m)
TIP_LOAD_FIXED_POINT = 8  #: shape <-> load-moment passes with a tip load (5 mN: ~1e-7 mm; 20 mN: ~1e-3 mm)
FK_WARM_ITERATIONS = 3  #: Newton steps of fk_warm from a nearby tau
CSE = False  #: common-subexpression elimination when building Functions
#: Output names of the model's Functions, in their order (read results by these names, e.g.
#: ``model.fk(q=q, s=s, p=p)["tau"]``, or unpack all of them in this order)
CHAIN_OUTPUTS = ("pose", "q", "tension", "points", "phis", "total_angle")
FK_OUTPUTS = ("pose", "tension", "tau", "total_angle", "q_residual")
#: The model's Functions (attributes of CatheterModel, each built or loaded on first use)
FUNCTIONS = ("chain", "fk", "jac_tau", "fk_jac", "fk_warm", "shape", "fk_tension")


@dataclass(frozen=True)
class ParamLayout:
    """Names, nominal values and file units of the entries of the parameter vector ``p``."""

    names: tuple[str, ...]
    nominal: np.ndarray

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no parameter {name!r}; the model has {', '.join(self.names)}") from None


def effect_param_name(effect: Effect, key: str) -> str:
    return param_names.effect(effect.key(), key)


def param_layout(desc: Description) -> ParamLayout:
    names, vals = [], []
    for j, s in enumerate(desc.segments, start=1):
        names.append(param_names.mu(j))
        vals.append(s.mu)
    for j, s in enumerate(desc.segments, start=1):
        names.append(param_names.EI(j))
        vals.append(s.EI_Nm2)
    for e in desc.effects:
        if e.name in MECHANICAL_EFFECTS:
            for k, v in e.params.items():
                names.append(effect_param_name(e, k))
                vals.append(v)
    return ParamLayout(tuple(names), np.asarray(vals, dtype=float))


@dataclass(frozen=True)
class ChainSymbols:
    """Symbolic outputs of one pass of the chain (SI)."""

    pose: ca.SX  # (3,) x_m, y_m, phi_rad
    q: ca.SX  # (nseg,) tendon displacement that produces this shape (m)
    tension: ca.SX  # (nseg,) entry (base) tension of each segment (N)
    points: ca.SX  # (2, ncells+1) spring-axis points from the base to the tip (m)
    phis: ca.SX  # (ncells,) cell angles (rad)
    total_angle: ca.SX  # (nseg,) bending angle of each segment (rad)
    m_next: ca.SX  # (ncells,) load part of the cell angles implied by this shape (tip load; else 0)


def _segment_taus(tau1, s, mu, n, variant: Variant, m):
    """Tendon angles of the n cells of a segment, given the first and the load angles m."""
    taus = [tau1]
    for i in range(n - 1):
        if variant == "improved":
            r = improved_ratio(taus[-1], m[i], m[i + 1], s, mu)
        elif variant == "simplified":
            r = simplified_ratio(taus[-1] + m[i], s, mu)
        else:
            r = 1.0
        taus.append(taus[-1] * r)
    return taus


def _build_chain(desc: Description, variant: Variant, tau, s, p, m_in=None) -> ChainSymbols:
    """One symbolic pass of the chain.

    Without a tip load the pass is explicit in ``tau``. With one, the cell angles carry a
    load part ``m`` (rad) that depends on the shape: given ``m_in`` (SX, ncells) the pass
    uses it and reports in ``m_next`` the load angles its own shape implies; without
    ``m_in`` it iterates that fixed point TIP_LOAD_FIXED_POINT times from m = 0.
    """
    layout = param_layout(desc)
    P = lambda name: p[layout.index(name)]  # noqa: E731
    D0 = desc.D0_mm / MM_PER_M
    offset = 0.0 if variant == "pcc" else D0 / 2.0
    nseg = desc.n_segments
    l0 = [seg.l0_mm / MM_PER_M for seg in desc.segments]
    n = [seg.cells for seg in desc.segments]
    EI = [P(param_names.EI(j)) for j in range(1, nseg + 1)]
    mu = [0.0 if variant == "pcc" else P(param_names.mu(j)) for j in range(1, nseg + 1)]
    k = [D0 * l0[j] / EI[j] for j in range(nseg)]
    load = next((e for e in desc.effects if e.name == "tip_load"), None)
    if m_in is not None:
        m, passes = [[m_in[sum(n[:j]) + i] for i in range(n[j])] for j in range(nseg)], 1
    else:
        m, passes = [[0.0] * n[j] for j in range(nseg)], (TIP_LOAD_FIXED_POINT if load is not None else 1)

    for _ in range(passes):
        phis, pts, totals = [], [(0.0, 0.0)], []
        x = y = 0.0
        cth, sth = 1.0, 0.0  # cos and sin of the heading theta
        for j in range(nseg):
            taus = _segment_taus(tau[j], s[j], mu[j], n[j], variant, m[j])
            seg_phis = [taus[i] + m[j][i] for i in range(n[j])]
            for phi in seg_phis:
                x, y, cth, sth = chain_step_cs(x, y, cth, sth, phi, l0[j], offset)
                pts.append((x, y))
            phis.append(seg_phis)
            totals.append(ca.sum1(ca.vertcat(*seg_phis)))
        m_next = [[0.0] * n[j] for j in range(nseg)]
        if load is not None:
            fx = P(effect_param_name(load, "fx_N"))
            fy = P(effect_param_name(load, "fy_N"))
            xt, yt = pts[-1]
            idx = 0
            for j in range(nseg):
                for i in range(n[j]):
                    xb, yb = pts[idx]  # cell base
                    moment = (yt - yb) * fx - (xt - xb) * fy  # clockwise-positive (N m)
                    m_next[j][i] = moment * l0[j] / EI[j]
                    idx += 1
        if m_in is None:
            m = m_next

    tension = [tau[j] / k[j] for j in range(nseg)]
    q = [D0 * totals[j] for j in range(nseg)]
    for e in desc.effects:
        if e.name == "compliance":
            j = e.segment - 1
            q[j] = q[j] + P(effect_param_name(e, "mm_per_N")) / MM_PER_M * tension[j]
        elif e.name == "coupling":
            q[0] = q[0] - P(effect_param_name(e, "mm_per_N")) / MM_PER_M * tension[1]
    all_phis = [phi for seg_phis in phis for phi in seg_phis]
    xs = ca.horzcat(*[ca.vertcat(px, py) for px, py in pts])
    theta = sum(totals[1:], totals[0])
    return ChainSymbols(
        pose=ca.vertcat(x, y, theta),
        q=ca.vertcat(*q),
        tension=ca.vertcat(*tension),
        points=xs,
        phis=ca.vertcat(*all_phis),
        total_angle=ca.vertcat(*totals),
        m_next=ca.vertcat(*[v for seg in m_next for v in seg]),
    )


class _ModelFunction:
    """A CatheterModel attribute holding one of its Functions, made on first use (:meth:`CatheterModel.function`)."""

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    def __get__(self, model, owner=None):
        return self if model is None else model.function(self.name)


class CatheterModel:
    """The symbolic model of one description and one propagation variant.

    Functions (SI in, SI out; ``p`` = parameter vector, see :attr:`layout`):

    - ``chain(tau, s, p) -> (pose, q, tension, points, phis, total_angle)``: explicit pass.
    - ``fk(q, s, p) -> (pose, tension, tau, total_angle, q_residual)``: displacement control.
    - ``fk_jac(q, s, p) -> (pose, dpose_dq)``: pose and its exact Jacobian.
    - ``shape(q, s, p) -> points``: spring-axis points under displacement control.
    - ``fk_tension(T, s, p) -> (pose, q, points)``: force control.

    Numeric helpers in mm/deg (:meth:`tip_pose`) convert at the boundary.

    Each Function is made on first use: loaded from the on-disk cache
    (:mod:`tdscr_ctrl.function_cache`, keyed on :attr:`cache_key`) when an earlier process
    saved it, else built with all the others (one symbolic pass, :meth:`_build`) and saved.
    A loaded Function is the built one's serialised form: the same graph, the same numbers.
    """

    chain = _ModelFunction()
    fk = _ModelFunction()
    jac_tau = _ModelFunction()
    fk_jac = _ModelFunction()
    fk_warm = _ModelFunction()
    shape = _ModelFunction()
    fk_tension = _ModelFunction()

    def __init__(self, desc: Description, variant: Variant = "improved"):
        if variant not in VARIANTS:
            raise InputError(f"unknown model variant {variant!r}; choose one of {', '.join(VARIANTS)}")
        self.desc = desc
        self.variant: Variant = variant
        self.layout = param_layout(desc)
        self.nseg = desc.n_segments
        self.ncells = sum(s.cells for s in desc.segments)
        self.has_tip_load = any(e.name == "tip_load" for e in desc.effects)
        self._D0_m = desc.D0_mm / MM_PER_M
        #: on-disk cache key: the description's TOML form (name and provenance aside) and the variant
        self.cache_key = function_cache.key_of("CatheterModel", _content_toml(desc), variant)
        self._functions: dict[str, ca.Function] = {}  # made so far (shared by copies of this model)
        self._unsaved: set[str] = set()  # built here, not in the disk cache yet

    def function(self, name: str) -> ca.Function:
        """The model's Function ``name`` (one of :data:`FUNCTIONS`): in memory, else from the disk
        cache, else built (with all the others) and saved for the next process."""
        f = self._functions.get(name)
        if f is None:
            if name not in FUNCTIONS:
                raise KeyError(f"the model has no Function {name!r}; it has {', '.join(FUNCTIONS)}")
            f = function_cache.load(name, self.cache_key)
            if f is None:
                built = self._build()
                self._unsaved |= {n for n in built if n not in self._functions}
                for n, g in built.items():
                    self._functions.setdefault(n, g)
                f = self._functions[name]
            else:
                self._functions[name] = f
        if name in self._unsaved:
            self._unsaved.discard(name)
            function_cache.save(f, self.cache_key)
        return f

    @property
    def p_nominal(self) -> np.ndarray:
        return self.layout.nominal.copy()

    def _build(self) -> dict[str, ca.Function]:
        """Every Function of the model, built from one symbolic pass of the chain."""
        nseg, npar = self.nseg, len(self.layout.names)
        tau, s, p = ca.SX.sym("tau", nseg), ca.SX.sym("s", nseg), ca.SX.sym("p", npar)
        c = _build_chain(self.desc, self.variant, tau, s, p)
        opts = {"cse": CSE}
        chain = ca.Function(
            "chain", [tau, s, p], [c.pose, c.q, c.tension, c.points, c.phis, c.total_angle],
            ["tau", "s", "p"], list(CHAIN_OUTPUTS), opts,
        )
        # Displacement control: unrolled Newton on q(tau) = q_cmd. With a tip load, the load
        # angles m are held during Newton steps and updated from the shape between them.
        q_of_tau = ca.Function("q_of_tau", [tau, s, p], [c.q, ca.jacobian(c.q, tau)], ["tau", "s", "p"],
                               ["q", "dq_dtau"], opts)
        q_cmd = ca.SX.sym("q", nseg)
        n_cells = ca.DM([seg.cells for seg in self.desc.segments])
        t = self.capstan_start(q_cmd, s, p, n_cells)
        if self.has_tip_load:
            mm = ca.SX.sym("m", self.ncells)
            cm = _build_chain(self.desc, self.variant, tau, s, p, m_in=mm)
            q_of_tau_m = ca.Function("q_of_tau_m", [tau, s, p, mm], [cm.q, ca.jacobian(cm.q, tau)],
                                     ["tau", "s", "p", "m"], ["q", "dq_dtau"], opts)
            m_of = ca.Function("m_next", [tau, s, p, mm], [cm.m_next], ["tau", "s", "p", "m"], ["m_next"], opts)
            m_val = ca.DM.zeros(self.ncells)
            for k_pass in range(TIP_LOAD_FIXED_POINT):
                for _ in range(FK_NEWTON_ITERATIONS if k_pass == 0 else 2):
                    qm, J = q_of_tau_m(t, s, p, m_val)
                    t = t - ca.solve(J, qm - q_cmd)
                m_val = m_of(tau=t, s=s, p=p, m=m_val)["m_next"]
            for _ in range(2):
                qm, J = q_of_tau_m(t, s, p, m_val)
                t = t - ca.solve(J, qm - q_cmd)
            c_at = ca.Function("chain_m", [tau, s, p, mm], [cm.pose, cm.q, cm.tension, cm.points, cm.phis, cm.total_angle],
                               ["tau", "s", "p", "m"], list(CHAIN_OUTPUTS), opts)(tau=t, s=s, p=p, m=m_val)
            q_res = q_of_tau_m(tau=t, s=s, p=p, m=m_val)["q"] - q_cmd
        else:
            for _ in range(FK_NEWTON_ITERATIONS):
                qm, J = q_of_tau(t, s, p)
                t = t - ca.solve(J, qm - q_cmd)
            q_res = q_of_tau(tau=t, s=s, p=p)["q"] - q_cmd
            c_at = chain(tau=t, s=s, p=p)
        pose, tension, points, total = c_at["pose"], c_at["tension"], c_at["points"], c_at["total_angle"]
        fk = ca.Function(
            "fk", [q_cmd, s, p], [pose, tension, t, total, q_res],
            ["q", "s", "p"], list(FK_OUTPUTS), opts,
        )
        # Exact Jacobian through the implicit function theorem at the converged tau:
        # dpose/dq = dpose/dtau (dq/dtau)^-1, which is what the unrolled graph converges to.
        ts = ca.SX.sym("tau_star", nseg)
        cs = _build_chain(self.desc, self.variant, ts, s, p)
        Jp, Jq = ca.jacobian(cs.pose, ts), ca.jacobian(cs.q, ts)
        jac_tau = ca.Function(
            "jac_tau", [ts, s, p], [cs.pose, cs.q, Jp, Jq, cs.total_angle, cs.tension],
            ["tau", "s", "p"], ["pose", "q", "dpose_dtau", "dq_dtau", "total_angle", "tension"], opts,
        )
        if self.has_tip_load:
            # Jacobian with the load angles held at their converged values (dm/dq neglected:
            # first order in the load); exact for every description without a tip load.
            Jm = ca.Function("jac_m", [tau, s, p, mm], [ca.jacobian(cm.pose, tau), ca.jacobian(cm.q, tau)],
                             ["tau", "s", "p", "m"], ["dpose_dtau", "dq_dtau"], opts)
            J_t = Jm(tau=t, s=s, p=p, m=m_val)
        else:
            J_t = jac_tau(tau=t, s=s, p=p)
        Jp_t, Jq_t = J_t["dpose_dtau"], J_t["dq_dtau"]
        fk_jac = ca.Function(
            "fk_jac", [q_cmd, s, p], [pose, ca.mtimes(Jp_t, ca.inv(Jq_t))],
            ["q", "s", "p"], ["pose", "dpose_dq"], opts,
        )
        # Warm-started inversion for loops that move a little per step (plant, estimator):
        # FK_WARM_ITERATIONS Newton steps from the previous tau; q_residual tells if it converged.
        # (With a tip load the load fixed point is restarted anyway: fk_warm is fk.)
        tw = ca.SX.sym("tau_guess", nseg)
        if self.has_tip_load:
            f = fk(q=q_cmd, s=s, p=p)
            fw = [f[k] for k in FK_OUTPUTS]
        else:
            t2 = tw
            for _ in range(FK_WARM_ITERATIONS):
                qm, J = q_of_tau(t2, s, p)
                t2 = t2 - ca.solve(J, qm - q_cmd)
            cw = chain(tau=t2, s=s, p=p)
            fw = [cw["pose"], cw["tension"], t2, cw["total_angle"], q_of_tau(tau=t2, s=s, p=p)["q"] - q_cmd]
        fk_warm = ca.Function(
            "fk_warm", [q_cmd, s, p, tw], list(fw),
            ["q", "s", "p", "tau_guess"], list(FK_OUTPUTS), opts,
        )
        shape = ca.Function("shape", [q_cmd, s, p], [points], ["q", "s", "p"], ["points"], opts)
        T = ca.SX.sym("T", nseg)
        k = ca.vertcat(*[
            self._D0_m * seg.l0_mm / MM_PER_M / p[self.layout.index(param_names.EI(j))]
            for j, seg in enumerate(self.desc.segments, start=1)
        ])
        ct = chain(tau=k * T, s=s, p=p)
        fk_tension = ca.Function(
            "fk_tension", [T, s, p], [ct["pose"], ct["q"], ct["points"]], ["T", "s", "p"], ["pose", "q", "points"], opts
        )
        return {"chain": chain, "fk": fk, "jac_tau": jac_tau, "fk_jac": fk_jac, "fk_warm": fk_warm, "shape": shape,
                "fk_tension": fk_tension}

    def capstan_start(self, q_cmd, s, p, n_cells):
        """Start of the Newton inversion: tensions decaying geometrically along the segment.

        With the simplified ratio rho = 1 - 2 s mu sin(tau_mean / 2) at the mean cell angle,
        sum_i tau_1 rho^(i-1) = q / D0 gives tau_1 = (q / D0) (1 - rho) / (1 - rho^n).
        """
        if self.variant == "pcc":
            return q_cmd / (self._D0_m * n_cells)
        out = []
        for j in range(self.nseg):
            n = self.desc.segments[j].cells
            mean = q_cmd[j] / (self._D0_m * n)
            mu = p[self.layout.index(param_names.mu(j + 1))]
            x = 2.0 * s[j] * mu * ca.sin(mean / 2.0)  # 1 - rho
            small = ca.fabs(x) < 1e-9
            xs = ca.if_else(small, 1.0, x)
            geo = ca.if_else(small, 1.0 / n, xs / (1.0 - (1.0 - xs) ** n))
            out.append(q_cmd[j] / self._D0_m * geo)
        return ca.vertcat(*out)

    @cached_property
    def _fk_cache(self) -> dict[int, ca.Function]:
        return {}

    def fk_batch(self, n: int) -> ca.Function:
        """``fk`` mapped over ``n`` columns (inputs of shape (nseg, n), (npar, n) or (npar, 1))."""
        f = self._fk_cache.get(n)
        if f is None:
            f = self._fk_cache[n] = self.fk.map(n, "serial")
        return f

    # ---- numeric helpers at the mm/deg boundary ----------------------------------------
    def _check(self, q_mm: np.ndarray, dirs: np.ndarray) -> None:
        if not np.all(np.isfinite(q_mm)):
            raise InputError(f"tendon displacements must be finite, got {q_mm[~np.isfinite(q_mm)][:3]} ...")
        if not np.all(np.isin(dirs, (-1, 1))):
            raise InputError("motion directions must be +1 (pulled) or -1 (released)")

    def tip_pose(self, q_mm, dirs, p=None):
        """Tip pose under displacement control.

        ``q_mm`` and ``dirs`` have shape (nseg,) or (N, nseg). Returns a dict of arrays:
        ``x_mm, y_mm, phi_deg`` (N,), ``T_N`` (N, nseg), ``total_angle_deg`` (N, nseg),
        ``q_residual_mm`` (N, nseg), for one row the leading axis removed.
        """
        q = np.asarray(q_mm, dtype=float)
        single = q.ndim == 1
        q = np.atleast_2d(q)
        d = np.broadcast_to(np.atleast_2d(np.asarray(dirs, dtype=float)), q.shape)
        if q.shape[1] != self.nseg:
            raise InputError(f"expected {self.nseg} tendon displacements per row, got {q.shape[1]}")
        self._check(q, d)
        pp = self.p_nominal if p is None else np.asarray(p, dtype=float)
        N = q.shape[0]
        o = self.fk_batch(N)(q=mm_to_m(q).T, s=d.T, p=pp.reshape(-1, 1) if pp.ndim == 1 else pp.T)
        pose = np.asarray(o["pose"])
        out = {
            "x_mm": m_to_mm(pose[0]),
            "y_mm": m_to_mm(pose[1]),
            "phi_deg": rad_to_deg(pose[2]),
            "T_N": np.asarray(o["tension"]).T,
            "total_angle_deg": rad_to_deg(np.asarray(o["total_angle"])).T,
            "q_residual_mm": m_to_mm(np.asarray(o["q_residual"])).T,
        }
        if single:
            out = {key: v[0] for key, v in out.items()}
        return out

    def shape_mm(self, q_mm, dirs, p=None) -> np.ndarray:
        """Spring-axis points (ncells+1, 2) in mm under displacement control."""
        pp = self.p_nominal if p is None else np.asarray(p, dtype=float)
        q = np.asarray(q_mm, dtype=float)
        self._check(q, np.asarray(dirs))
        return m_to_mm(np.asarray(self.shape(mm_to_m(q), np.asarray(dirs, float), pp))).T

    def tip_pose_tension(self, T_N, dirs, p=None):
        """Tip pose under force control: entry tensions ``T_N`` (nseg,). Returns x, y (mm), phi (deg), q (mm)."""
        T = np.asarray(T_N, dtype=float)
        if not np.all(np.isfinite(T)):
            raise InputError(f"tensions must be finite, got {T}")
        pp = self.p_nominal if p is None else np.asarray(p, dtype=float)
        o = self.fk_tension(T=T, s=np.asarray(dirs, float), p=pp)
        pose, q = np.asarray(o["pose"]).ravel(), o["q"]
        return {
            "x_mm": float(m_to_mm(pose[0])),
            "y_mm": float(m_to_mm(pose[1])),
            "phi_deg": float(rad_to_deg(pose[2])),
            "q_mm": m_to_mm(np.asarray(q).ravel()),
        }


_MODELS: dict[tuple[str, str], CatheterModel] = {}


def _content_toml(desc: Description) -> str:
    """The description's TOML form without its name and provenance: what the model is built from."""
    return description_to_toml(replace(desc, name="", text="", source=""))


def build_model(desc: Description, variant: Variant = "improved") -> CatheterModel:
    """Build (or fetch the already built) symbolic model of a description and variant.

    Models are cached by the description's content (its TOML form, name aside), so two
    loads of the same file, or a calibrated copy equal to the nominal, share one build.
    """


    key = (_content_toml(desc), variant)
    m = _MODELS.get(key)
    if m is None:
        m = _MODELS[key] = CatheterModel(desc, variant)
    elif m.desc != desc:  # the same build, but the caller's description (its name and provenance)
        m = copy.copy(m)
        m.desc = desc
    return m
