"""The model's limits on a setpoint: tendon tension and segment bending angle, through the catheter model.

Used by the safety layer (:class:`~tdscr_ctrl.actuator.SafeActuator`), which owns the
state (the last safe setpoint, the tendons' motion directions); this module is the
algorithm only:

- :meth:`ModelLimits.violation` evaluates a setpoint with the model: per limit,
  ``value / limit - 1`` (``<= 0``: inside), ``[T_1.., bend_1..]``.
- :meth:`ModelLimits.clip` moves a candidate back towards the last safe setpoint until
  every model limit holds. When the model has no coupling between the segments (no
  ``coupling``/``tip_load``: each segment's tension and angle depend on its own tendon
  and direction only) its limits are exactly a q-range per tendon and direction, found
  once by bisection (:meth:`ModelLimits.boxes`) and then applied like a stroke. Otherwise a
  violating step is shortened along the way from the last safe setpoint (a bracketing
  root search), then each tendon is moved on its own as far as it goes, so a tendon at
  its limit does not stop the other.

The model can only tighten the geometric limits, never loosen them. Limit names:
``T{j}_tension`` (``|T_j| <= tension_N[j]``), ``bend{j}_model`` (the model's segment
angle ``<= bending_limit_deg``).
"""

from __future__ import annotations

import math

import numpy as np

from .conventions import MM_PER_M, PULL, RELEASE

MIN_MODEL_STEP_MM = 1e-6  #: a model-clipped step shorter than this is no step: the setpoint stays put
BOX_TOL_MM = 1e-7  #: resolution of the per-tendon model boxes (always on the safe side)
_BOX_CACHE: dict = {}  # (model, params, limits) -> boxes: models are built once and reused, so are these


class ModelLimits:
    """Tension and bending limits of setpoints through ``model`` at parameters ``params``.

    ``lo``/``hi`` (4,) are the geometric ranges (q1_mm, q2_mm, rot_deg, ins_mm) the
    candidates already respect; ``tension_limit_N`` (nseg,) and ``bend_limit_rad`` the
    limits; ``settings`` a :class:`~tdscr_ctrl.actuator.SafetySettings` (bisection steps,
    tolerance, separable boxes, fk residual tolerance).
    """

    def __init__(self, model, params, *, lo, hi, tension_limit_N, bend_limit_rad: float, settings):
        self.model = model
        self.nseg = model.nseg
        self.params = model.p_nominal if params is None else np.asarray(params, dtype=float)
        self.lo, self.hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        self.tension_limit_N = np.asarray(tension_limit_N, dtype=float)
        self.bend_limit_rad = float(bend_limit_rad)
        self.settings = settings
        self._tau = None  # warm start of the model checks
        self._check_cache: tuple[bytes, np.ndarray] | None = None
        self._clip_cache: tuple[bytes, np.ndarray, np.ndarray] | None = None
        self.boxes = None
        if settings.separable_boxes:
            key = (id(model), self.params.tobytes(), self.lo.tobytes(), self.hi.tobytes(),
                   self.tension_limit_N.tobytes(), self.bend_limit_rad)
            hit = _BOX_CACHE.get(key)
            if hit is not None and hit[0] is model:
                self.boxes = hit[1]
            else:
                self.boxes = self._separable_boxes()
                _BOX_CACHE[key] = (model, self.boxes)

    # ---- public -----------------------------------------------------------------------
    def violation(self, q_mm: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Per model limit, value / limit - 1 (<= 0: inside): [T_1.., bend_1..] (one model evaluation)."""
        key = np.concatenate([q_mm, dirs]).tobytes()
        if self._check_cache is not None and self._check_cache[0] == key:
            return self._check_cache[1]
        m, p = self.model, self.params
        q_m = np.asarray(q_mm, dtype=float) / MM_PER_M
        out = None
        if self._tau is not None:
            out = m.fk_warm(q=q_m, s=dirs, p=p, tau_guess=self._tau)
            if not np.all(np.abs(np.asarray(out["q_residual"])) * MM_PER_M < self.settings.residual_tol_mm):
                out = None
        if out is None:
            out = m.fk(q=q_m, s=dirs, p=p)
        T, tau, total = (np.asarray(out[k], dtype=float).ravel() for k in ("tension", "tau", "total_angle"))
        if np.all(np.isfinite(tau)):
            self._tau = tau
        v = np.concatenate([np.abs(T) / self.tension_limit_N, np.abs(total) / self.bend_limit_rad]) - 1.0
        v = np.where(np.isfinite(v), v, math.inf)
        self._check_cache = (key, v)
        return v

    def names(self, mask: np.ndarray) -> tuple[str, ...]:
        """The names of the limits where ``mask`` (over [T_1.., bend_1..]) is set."""
        n = self.nseg
        names = [f"T{j + 1}_tension" for j in range(n)] + [f"bend{j + 1}_model" for j in range(n)]
        return tuple(nm for nm, m in zip(names, mask) if m)

    def clip(self, cand: np.ndarray, held: np.ndarray, held_violation: np.ndarray,
             dirs: np.ndarray) -> tuple[np.ndarray, tuple[str, ...], np.ndarray | None]:
        """Move ``cand`` (4,) back towards ``held`` (the last safe setpoint, whose per-limit
        violation is ``held_violation``) until the model's limits hold, with the tendon
        directions ``dirs`` the move would give. Returns (setpoint, names of the active
        limits, its violation vector or None with the per-tendon boxes)."""
        n = self.nseg
        if self.boxes is not None:
            return self._box_clip(cand, held, dirs)
        allowed = np.maximum(held_violation, 0.0)  # from an unsafe start: may stay, not get worse
        v = self.violation(cand[:n], dirs)
        if np.all(v <= allowed):
            return cand, (), v
        names = self.names(v > allowed)
        key = np.concatenate([held, cand, dirs]).tobytes()
        if self._clip_cache is not None and self._clip_cache[0] == key:  # e.g. dwelling at a limit
            return self._clip_cache[1].copy(), names, self._clip_cache[2]
        # the whole step as far as it goes, then each tendon on its own from there (so a
        # tendon at its limit does not stop the other one)
        out, v_out = self._line_search(held, held_violation, cand, v, dirs, allowed)
        for j in range(n):
            if out[j] == cand[j]:
                continue
            target = out.copy()
            target[j] = cand[j]
            v_t = self.violation(target[:n], dirs)
            if np.all(v_t <= allowed):
                out, v_out = target, v_t
            else:
                out, v_out = self._line_search(out, v_out, target, v_t, dirs, allowed)
        out[2:] = cand[2:]  # rot and ins do not enter the model
        self._clip_cache = (key, out.copy(), v_out)
        return out, names, v_out

    # ---- internals ------------------------------------------------------------------------
    def _ratios(self, q_mm: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Model at rows of (q_mm, dirs): |T|/limit, |angle|/limit, (N, nseg) each, and the raw tensions."""
        out = self.model.tip_pose(np.atleast_2d(q_mm), np.atleast_2d(dirs), self.params)
        T = np.atleast_2d(out["T_N"])
        ang = np.radians(np.atleast_2d(out["total_angle_deg"]))
        return np.abs(T) / self.tension_limit_N, np.abs(ang) / self.bend_limit_rad, T

    def _separable_boxes(self):
        """Per tendon and direction, the q range inside the model's limits, when the model allows it.

        Without coupling or tip load, segment j's tension and angle depend on (q_j, s_j)
        only (CONVENTIONS rule 7; compliance keeps this), and grow with |q_j|: then the
        model's limits are exactly a box per direction, found once here (bisection), and a
        setpoint check is a comparison. The separability and the monotonicity are checked
        numerically; if either fails (or a mechanical coupling is present) the layer uses
        the model at every setpoint instead. Returns (edges (nseg, 2 dirs, 2 sides), names).
        """
        n = self.nseg
        if any(e.name in ("coupling", "tip_load") for e in self.model.desc.effects):
            return None
        rng = np.random.default_rng(0)
        q = rng.uniform(self.lo[:n], self.hi[:n], size=(4, n))
        d = rng.choice([-1.0, 1.0], size=(4, n))
        rt, rb, _ = self._ratios(q, d)
        for j in range(n):
            qj = np.zeros_like(q)
            qj[:, j] = q[:, j]
            rt_j, rb_j, _ = self._ratios(qj, d)
            if not (np.allclose(rt_j[:, j], rt[:, j], rtol=1e-9, atol=1e-12)
                    and np.allclose(rb_j[:, j], rb[:, j], rtol=1e-9, atol=1e-12)):
                return None
        edges = np.zeros((n, 2, 2))
        names: dict[tuple[int, int, int], str] = {}
        for j in range(n):
            for si, sgn in enumerate((RELEASE, PULL)):
                for side, edge in ((0, self.lo[j]), (1, self.hi[j])):
                    if edge == 0.0:
                        continue

                    def ratio(x, j=j, sgn=sgn):
                        qq = np.zeros((np.size(x), n))
                        qq[:, j] = x
                        dd = np.ones((np.size(x), n))
                        dd[:, j] = sgn
                        a, b, _ = self._ratios(qq, dd)
                        return a[:, j], b[:, j]

                    grid = np.linspace(0.0, edge, 17)[1:]
                    a, b = ratio(grid)
                    r = np.maximum(a, b)
                    if not (np.all(np.isfinite(r)) and np.all(np.diff(r) >= -1e-12)):
                        return None  # not monotone in |q|: no box
                    if r[-1] <= 1.0:
                        edges[j, si, side] = edge
                        continue
                    k = int(np.argmax(r > 1.0))
                    x_ok, x_bad = (grid[k - 1] if k else 0.0), grid[k]
                    while abs(x_bad - x_ok) > BOX_TOL_MM:
                        mid = 0.5 * (x_ok + x_bad)
                        am, bm = ratio(np.array([mid]))
                        if max(am[0], bm[0]) <= 1.0:
                            x_ok = mid
                        else:
                            x_bad = mid
                    edges[j, si, side] = x_ok
                    names[(j, si, side)] = f"T{j + 1}_tension" if a[k] >= b[k] else f"bend{j + 1}_model"
        return edges, names

    def _box_clip(self, cand: np.ndarray, held: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, tuple[str, ...], None]:
        edges, names = self.boxes
        out = cand.copy()
        clipped = []
        for j in range(self.nseg):
            si = 1 if dirs[j] > 0 else 0
            # a held setpoint outside its box (unsafe start) may stay, not get worse
            lo = min(edges[j, si, 0], held[j])
            hi = max(edges[j, si, 1], held[j])
            if cand[j] > hi:
                out[j] = hi
                clipped.append(names.get((j, si, 1), f"q{j + 1}_model"))
            elif cand[j] < lo:
                out[j] = lo
                clipped.append(names.get((j, si, 0), f"q{j + 1}_model"))
        return out, tuple(clipped), None

    def _line_search(self, start, v_start, cand, v_cand, dirs, allowed) -> tuple[np.ndarray, np.ndarray]:
        """Largest alpha in [0, 1] with every model limit held at start + alpha (cand - start).

        Regula falsi (Illinois) on g(alpha) = max over the limits violated at ``cand`` of
        (v_i - allowed_i), keeping the bracket [safe lo, unsafe hi] and stopping within
        ``model_tol`` of that limit; if another limit turns out violated at the answer,
        plain bisection on all limits follows. A step shorter than ``MIN_MODEL_STEP_MM`` is
        no step (the setpoint stays exactly at ``start``).
        """
        n = self.nseg
        active = v_cand > allowed
        tol = self.settings.model_tol

        def at(alpha):
            return self.violation((start + alpha * (cand - start))[:n], dirs)

        lo, hi = 0.0, 1.0
        g_lo = min(float(np.max((v_start - allowed)[active])), 0.0)
        g_hi = float(np.max((v_cand - allowed)[active]))
        v_lo = v_start
        side = 0
        for _ in range(self.settings.bisection_steps):
            if g_lo > -tol or hi - lo < 1e-9:
                break
            a = lo - g_lo * (hi - lo) / (g_hi - g_lo)
            a = min(max(a, lo + 1e-3 * (hi - lo)), hi - 1e-3 * (hi - lo))
            va = at(a)
            g = float(np.max((va - allowed)[active]))
            if g <= 0.0:
                lo, g_lo, v_lo = a, g, va
                if side == -1:
                    g_hi *= 0.5
                side = -1
            else:
                hi, g_hi = a, g
                if side == 1:
                    g_lo *= 0.5
                side = 1
        if not np.all(v_lo <= allowed):  # another limit binds first: bisect on all of them
            hi, lo, v_lo = lo, 0.0, v_start
            for _ in range(self.settings.bisection_steps):
                mid = 0.5 * (lo + hi)
                vm = at(mid)
                if np.all(vm <= allowed):
                    lo, v_lo = mid, vm
                else:
                    hi = mid
        out = start + lo * (cand - start)
        if np.max(np.abs(out[:n] - start[:n])) < MIN_MODEL_STEP_MM:
            return start.copy(), v_start
        return out, v_lo
