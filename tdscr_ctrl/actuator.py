"""The seam to the hardware: the ``Actuator`` and ``Camera`` protocols and the one safety layer.

A backend is anything with the four methods of :class:`Actuator` (the simulated plant's
drive in ``tdscr_ctrl/plant``, or a lab's own driver); the closed loop, ``tdscr
simulate`` and every other caller drive it only through :class:`SafeActuator`, which
enforces the limits of a description on every setpoint before the backend sees it::

    backend (lab driver / SimulatedPlant.actuator)
        ^ send(Setpoint within limits)      | read() -> EncoderState
    SafeActuator(backend, description, model)   <- limits, model (bending, tension), watchdog
        ^ send(any Setpoint, NaN included)  | read(), now(), wait_until(t)
    loop / simulate

Rules of the safety layer (README.md has the reasoning):

1. A setpoint with a NaN or infinite field is *refused*: the backend is sent the last
   safe setpoint again (the catheter holds), ``last_report.refused`` says why.
2. Every other setpoint is *clipped* into the limits, never refused, and
   ``last_report.clipped`` names every limit that was active:
   ``q{j}_stroke`` (``limits.q_mm``), ``q{j}_bend`` (``|q_j| <= D0 theta_max``, eq. 18),
   ``q{j}_rate`` (``limits.q_rate_mm_s`` x the time since the last setpoint, at most
   ``max_step_s``), ``rot_range``, ``rot_rate``, ``ins_range``, ``ins_rate``, and, through
   the model, ``T{j}_tension`` (``|T_j| <= limits.tension_N[j]``) and ``bend{j}_model``
   (the model's segment angle ``<= bending_limit_deg``, where effects such as coupling
   change it). The model can only tighten the geometric limits, never loosen them.
   When the model has no coupling between the segments (no ``coupling``/``tip_load``:
   each segment's tension and angle depend on its own tendon and direction only) its
   limits are exactly a q-range per tendon and direction, found once by bisection and
   then applied per tendon like the stroke. Otherwise each setpoint is checked with one
   model evaluation, and a violating step is shortened along the way from the last safe
   setpoint (a bracketing root search), then each tendon is moved on its own as far
   as it goes, so a tendon at its limit does not stop the other.
3. Watchdog: when no valid setpoint has come for ``watchdog_timeout_s`` of the
   actuator's clock, the layer sends a hold (the drives' current encoder positions) and
   keeps holding until the next valid setpoint, which starts rate-limited from there.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from .conventions import MM_PER_M, PULL, RELEASE, DirectionTracker  # noqa: F401  (DirectionTracker re-exported)
from .description import Description
from .errors import InputError
from .signals import CameraSample, EncoderState, SafetyReport, Setpoint

MIN_MODEL_STEP_MM = 1e-6  #: a model-clipped step shorter than this is no step: the setpoint stays put
BOX_TOL_MM = 1e-7  #: resolution of the per-tendon model boxes (always on the safe side)
_BOX_CACHE: dict = {}  # (model, params, limits) -> boxes: models are built once and reused, so are these


@runtime_checkable
class Actuator(Protocol):
    """What a backend (a lab's driver or the simulated plant) implements.

    ``send`` gives the drives new position setpoints (q1, q2 in mm, rot in deg, ins in
    mm); ``read`` returns timestamped encoder readings; ``now`` is the actuator's clock
    (s); ``wait_until(t_s)`` lets the actuator's time run to ``t_s`` (simulation:
    integrate the dynamics; hardware: block until the clock reaches ``t_s``).
    """

    description: Description  # whose limits the safety layer enforces

    def send(self, setpoint: Setpoint) -> None: ...

    def read(self) -> EncoderState: ...

    def now(self) -> float: ...

    def wait_until(self, t_s: float) -> None: ...


@runtime_checkable
class Camera(Protocol):
    """A tip camera: ``poll(t_s)`` returns the samples with ``t_arrival_s <= t_s`` not
    returned before, in arrival order; a dropout frame comes as ``valid=False`` with NaN pose."""

    def poll(self, t_s: float) -> list[CameraSample]: ...


@dataclass(frozen=True)
class SafetySettings:
    """How the safety layer enforces the limits (the limits themselves are the description's)."""

    watchdog_timeout_s: float = 0.1  # hold when no valid setpoint came for this long (actuator clock)
    max_step_s: float = 0.1  # the rate limits allow at most rate x this per setpoint (after a pause too)
    model_checks: bool = True  # bending angle and tension through the model
    bisection_steps: int = 12  # model clipping: at most this many model evaluations per setpoint
    model_tol: float = 1e-4  # model clipping stops within this fraction below a limit
    separable_boxes: bool = True  # a model without coupling/tip load: exact per-tendon boxes, found once
    keep_reports: int = 1000  # the last notable (clipped/refused/watchdog) reports kept in ``reports``
    residual_tol_mm: float = 1e-6  # fk_warm answer accepted below this q residual, else a full fk

    def __post_init__(self):
        for name in ("watchdog_timeout_s", "max_step_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"SafetySettings.{name} must be a positive number of seconds, got {v!r}")


@dataclass(frozen=True)
class SafetySummary:
    """Counts over a run: setpoints, how many were clipped/refused, watchdog holds, per limit."""

    commands: int
    clipped: int
    refused: int
    watchdog_holds: int
    by_limit: dict[str, int] = field(default_factory=dict)

    def lines(self) -> list[str]:
        out = [
            f"safety: {self.commands} setpoints, {self.clipped} clipped, {self.refused} refused, "
            f"{self.watchdog_holds} watchdog holds"
        ]
        for name, n in sorted(self.by_limit.items()):
            out.append(f"  limit {name}: active on {n} setpoints")
        return out


class SafeActuator:
    """The safety layer: an :class:`Actuator` in front of any backend (rules in the module docstring).

    ``description`` gives the limits; ``model`` (a ``CatheterModel`` of that description,
    built with ``build_model(description)`` when None and ``settings.model_checks``) and
    ``params`` (its parameter vector, default nominal) give the tension and the bending
    angle of a setpoint. After every ``send`` (and every watchdog hold) ``last_report``
    says what happened; ``reports`` keeps the last notable ones, ``summary()`` counts all.
    """

    def __init__(
        self,
        backend: Actuator,
        description: Description,
        *,
        model=None,
        settings: SafetySettings | None = None,
        params=None,
    ):
        self.backend = backend
        self.description = description
        self.settings = settings or SafetySettings()
        self.nseg = description.n_segments
        lim = description.limits
        qb = description.q_bend_limit_mm()
        lo, hi = np.zeros(2), np.zeros(2)
        self._lo_name, self._hi_name = ["", ""], ["", ""]
        for j in range(2):
            if j < self.nseg:
                lo[j], hi[j] = description.q_range_mm()
                self._lo_name[j] = f"q{j + 1}_bend" if -qb > lim.q_mm[0] else f"q{j + 1}_stroke"
                self._hi_name[j] = f"q{j + 1}_bend" if qb < lim.q_mm[1] else f"q{j + 1}_stroke"
            else:  # a one-segment catheter has no second tendon: q2 stays 0
                self._lo_name[j] = self._hi_name[j] = f"q{j + 1}_absent"
        self.lo = np.array([lo[0], lo[1], lim.rot_deg[0], lim.ins_mm[0]])
        self.hi = np.array([hi[0], hi[1], lim.rot_deg[1], lim.ins_mm[1]])
        if np.any(self.lo > self.hi):
            raise InputError(f"{description.name}: the limits leave no admissible setpoint (low {self.lo}, high {self.hi})")
        self.rate = np.array([lim.q_rate_mm_s, lim.q_rate_mm_s, lim.rot_rate_deg_s, lim.ins_rate_mm_s])
        self.tension_limit_N = np.asarray(lim.tension_N[: self.nseg], dtype=float)
        self.bend_limit_rad = math.radians(description.bending_limit_deg)

        self.model = None
        if self.settings.model_checks:
            if model is None:
                from .model import build_model

                model = build_model(description, "improved")
            if model.nseg != self.nseg:
                raise InputError(f"the safety model has {model.nseg} segments, the description {self.nseg}")
            self.model = model
        self.params = None
        if self.model is not None:
            self.params = self.model.p_nominal if params is None else np.asarray(params, dtype=float)
        self._tau = None  # warm start of the model checks
        self._boxes = None
        if self.model is not None and self.settings.separable_boxes:
            key = (id(self.model), self.params.tobytes(), self.lo.tobytes(), self.hi.tobytes(),
                   self.tension_limit_N.tobytes(), self.bend_limit_rad)
            hit = _BOX_CACHE.get(key)
            if hit is not None and hit[0] is self.model:
                self._boxes = hit[1]
            else:
                self._boxes = self._separable_boxes()
                _BOX_CACHE[key] = (self.model, self._boxes)
        self._check_cache: tuple[bytes, float, tuple[str, ...]] | None = None
        self._clip_cache: tuple[bytes, np.ndarray, float] | None = None

        self.counts: Counter[str] = Counter()
        self.by_limit: Counter[str] = Counter()
        self.reports: deque[SafetyReport] = deque(maxlen=self.settings.keep_reports)

        enc = backend.read()
        if not np.all(np.isfinite(enc.as_array())):
            raise InputError(f"the backend's encoders read {enc}: the safety layer cannot start from a non-finite position")
        start = np.clip(enc.as_array(), self.lo, self.hi)
        self._held = start
        self._dirs = DirectionTracker(self.nseg, q0_mm=start[: self.nseg])
        self._held_violation = np.zeros(2 * self.nseg)  # per model limit at the held setpoint
        if self.model is not None and self._boxes is None:
            self._held_violation = self._violation(start[: self.nseg], self._dirs.dirs)
        t = backend.now()
        self._t_sent = t
        self._t_command = t
        self.holding = False
        self.last_report = SafetyReport(requested=None, sent=Setpoint.from_array(start))

    # ---- Actuator ---------------------------------------------------------------------
    def now(self) -> float:
        return self.backend.now()

    def read(self) -> EncoderState:
        self._watchdog(self.backend.now())
        return self.backend.read()

    def wait_until(self, t_s: float) -> None:
        deadline = self._t_command + self.settings.watchdog_timeout_s
        if not self.holding and t_s > deadline:
            self.backend.wait_until(deadline)
            self._watchdog(deadline, due=True)
        self.backend.wait_until(t_s)

    def send(self, setpoint: Setpoint) -> None:
        """Make ``setpoint`` safe (refuse non-finite, clip the rest), send it, report in ``last_report``."""
        t = self.backend.now()
        self.counts["commands"] += 1
        try:
            req = np.asarray(setpoint.as_array(), dtype=float)
            if req.shape != (4,):
                raise ValueError(f"expected 4 fields, got shape {req.shape}")
        except (AttributeError, TypeError, ValueError, IndexError) as exc:
            self._refuse(setpoint, f"not a setpoint: {exc}")
            return
        bad = ~np.isfinite(req)
        if bad.any():
            names = ("q1_mm", "q2_mm", "rot_deg", "ins_mm")
            what = ", ".join(f"{names[i]}={req[i]}" for i in np.flatnonzero(bad))
            self._refuse(setpoint, f"non-finite command ({what})")
            return

        clipped: list[str] = []
        cand = req.copy()
        # 1. ranges (stroke, geometric bending limit, rot, ins)
        for i in range(4):
            if cand[i] > self.hi[i]:
                cand[i] = self.hi[i]
                clipped.append(self._hi_name[i] if i < 2 else ("rot_range", "ins_range")[i - 2])
            elif cand[i] < self.lo[i]:
                cand[i] = self.lo[i]
                clipped.append(self._lo_name[i] if i < 2 else ("rot_range", "ins_range")[i - 2])
        # 2. rates, relative to the last safe setpoint
        dt = min(max(t - self._t_sent, 0.0), self.settings.max_step_s)
        step = self.rate * dt
        delta = cand - self._held
        for i in range(4):
            if abs(delta[i]) > step[i]:
                cand[i] = self._held[i] + math.copysign(step[i], delta[i])
                clipped.append((f"q{i + 1}_rate" if i < 2 else ("rot_rate", "ins_rate")[i - 2]))
        cand = np.clip(cand, self.lo, self.hi)  # the held setpoint is inside, so this only removes rounding
        # 3. the model: tension and bending angle
        v = None
        if self.model is not None:
            cand, names, v = self._model_clip(cand)
            clipped.extend(names)
        sent = Setpoint.from_array(cand)
        self.backend.send(sent)
        if self.model is not None:
            self._dirs.update(cand[: self.nseg])
            if v is not None:
                self._held_violation = v
        self._held = cand
        self._t_sent = t
        self._t_command = t
        self.holding = False
        rep = SafetyReport(requested=setpoint, sent=sent, clipped=tuple(dict.fromkeys(clipped)))
        self.last_report = rep
        if rep.clipped:
            self.counts["clipped"] += 1
            self.by_limit.update(rep.clipped)
            self.reports.append(rep)

    # ---- run summary --------------------------------------------------------------------
    def summary(self) -> SafetySummary:
        return SafetySummary(
            commands=self.counts["commands"],
            clipped=self.counts["clipped"],
            refused=self.counts["refused"],
            watchdog_holds=self.counts["watchdog"],
            by_limit=dict(self.by_limit),
        )

    @property
    def held_setpoint(self) -> Setpoint:
        """The last setpoint sent to the backend."""
        return Setpoint.from_array(self._held)

    # ---- internals ------------------------------------------------------------------------
    def _refuse(self, setpoint, reason: str) -> None:
        held = Setpoint.from_array(self._held)
        self.backend.send(held)
        self.counts["refused"] += 1
        rep = SafetyReport(requested=setpoint if isinstance(setpoint, Setpoint) else None, sent=held, refused=reason)
        self.last_report = rep
        self.reports.append(rep)

    def _watchdog(self, t_s: float, due: bool = False) -> None:
        """Hold if no valid setpoint came for longer than the timeout (``due``: the deadline is now)."""
        if self.holding or (not due and t_s <= self._t_command + self.settings.watchdog_timeout_s):
            return
        enc = self.backend.read()
        hold = np.clip(enc.as_array(), self.lo, self.hi)
        if not np.all(np.isfinite(hold)):  # a broken encoder: hold the last safe setpoint instead
            hold = self._held.copy()
        sent = Setpoint.from_array(hold)
        self.backend.send(sent)
        if self.model is not None:
            self._dirs.update(hold[: self.nseg])
            if self._boxes is None:
                self._held_violation = self._violation(hold[: self.nseg], self._dirs.dirs)
        self._held = hold
        self._t_sent = t_s
        self.holding = True
        self.counts["watchdog"] += 1
        rep = SafetyReport(
            requested=None, sent=sent,
            refused=f"watchdog: no valid setpoint for {t_s - self._t_command:.3f} s (timeout "
            f"{self.settings.watchdog_timeout_s} s); holding at the encoder positions",
        )
        self.last_report = rep
        self.reports.append(rep)

    def _violation(self, q_mm: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Per model limit, value / limit - 1 (<= 0: inside): [T_1.., bend_1..] (one model evaluation)."""
        key = np.concatenate([q_mm, dirs]).tobytes()
        if self._check_cache is not None and self._check_cache[0] == key:
            return self._check_cache[1]
        m, p = self.model, self.params
        q_m = np.asarray(q_mm, dtype=float) / MM_PER_M
        out = None
        if self._tau is not None:
            out = [np.asarray(v, dtype=float).ravel() for v in m.fk_warm(q_m, dirs, p, self._tau)]
            if not np.all(np.abs(out[4]) * MM_PER_M < self.settings.residual_tol_mm):
                out = None
        if out is None:
            out = [np.asarray(v, dtype=float).ravel() for v in m.fk(q_m, dirs, p)]
        _, T, tau, total, _ = out
        if np.all(np.isfinite(tau)):
            self._tau = tau
        v = np.concatenate([np.abs(T) / self.tension_limit_N, np.abs(total) / self.bend_limit_rad]) - 1.0
        v = np.where(np.isfinite(v), v, math.inf)
        self._check_cache = (key, v)
        return v

    def _limit_names(self, mask: np.ndarray) -> tuple[str, ...]:
        n = self.nseg
        names = [f"T{j + 1}_tension" for j in range(n)] + [f"bend{j + 1}_model" for j in range(n)]
        return tuple(nm for nm, m in zip(names, mask) if m)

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

    def _box_clip(self, cand: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, tuple[str, ...], None]:
        edges, names = self._boxes
        out = cand.copy()
        clipped = []
        for j in range(self.nseg):
            si = 1 if dirs[j] > 0 else 0
            # a held setpoint outside its box (unsafe start) may stay, not get worse
            lo = min(edges[j, si, 0], self._held[j])
            hi = max(edges[j, si, 1], self._held[j])
            if cand[j] > hi:
                out[j] = hi
                clipped.append(names.get((j, si, 1), f"q{j + 1}_model"))
            elif cand[j] < lo:
                out[j] = lo
                clipped.append(names.get((j, si, 0), f"q{j + 1}_model"))
        return out, tuple(clipped), None

    def _model_clip(self, cand: np.ndarray) -> tuple[np.ndarray, tuple[str, ...], float]:
        """Move ``cand`` back towards the held setpoint until the model's limits hold."""
        n = self.nseg
        dirs = self._dirs.peek(cand[:n])
        if self._boxes is not None:
            return self._box_clip(cand, dirs)
        allowed = np.maximum(self._held_violation, 0.0)  # from an unsafe start: may stay, not get worse
        v = self._violation(cand[:n], dirs)
        if np.all(v <= allowed):
            return cand, (), v
        names = self._limit_names(v > allowed)
        start = self._held
        key = np.concatenate([start, cand, dirs]).tobytes()
        if self._clip_cache is not None and self._clip_cache[0] == key:  # e.g. dwelling at a limit
            return self._clip_cache[1].copy(), names, self._clip_cache[2]
        # the whole step as far as it goes, then each tendon on its own from there (so a
        # tendon at its limit does not stop the other one)
        out, v_out = self._line_search(start, self._held_violation, cand, v, dirs, allowed)
        for j in range(n):
            if out[j] == cand[j]:
                continue
            target = out.copy()
            target[j] = cand[j]
            v_t = self._violation(target[:n], dirs)
            if np.all(v_t <= allowed):
                out, v_out = target, v_t
            else:
                out, v_out = self._line_search(out, v_out, target, v_t, dirs, allowed)
        out[2:] = cand[2:]  # rot and ins do not enter the model
        self._clip_cache = (key, out.copy(), v_out)
        return out, names, v_out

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
            return self._violation((start + alpha * (cand - start))[:n], dirs)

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
