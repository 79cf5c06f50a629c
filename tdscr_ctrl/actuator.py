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

Rules of the safety layer (docs/control.md has the reasoning). The layer trusts nothing
it is given: not the caller's setpoints, not the backend's clock, not its encoders.

1. A setpoint with a NaN or infinite field is *refused*: the backend is sent the last
   safe setpoint again (the catheter holds), ``last_report.refused`` says why.
2. Every other setpoint is *clipped* into the limits, never refused, and
   ``last_report.clipped`` names every limit that was active:
   ``q{j}_stroke`` (``limits.q_mm``), ``q{j}_bend`` (``|q_j| <= D0 theta_max``, eq. 18),
   ``q{j}_rate`` (``limits.q_rate_mm_s`` x the time since the last setpoint, at most
   ``max_step_s``), ``rot_range``, ``rot_rate``, ``ins_range``, ``ins_rate``, and, through
   the model (``tdscr_ctrl/limits.py``), ``T{j}_tension`` (``|T_j| <= limits.tension_N[j]``)
   and ``bend{j}_model`` (the model's segment angle ``<= bending_limit_deg``). The model
   can only tighten the geometric limits, never loosen them.
3. The actuator's clock is checked on every call: a non-finite time, or one earlier than
   a time it already gave or (without a host clock) than the time the layer last waited
   until, less half a control period (backwards), refuses the setpoint (``refused = "clock: ..."``)
   and holds; the rate limits are measured on the last valid time only. So does a clock
   that jumps *forward*: later than the loop's schedule (the time it last waited for,
   ``wait_until``) by more than ``clock_jump_periods`` control periods (the schedule's
   own step) and at least ``max_step_s`` (a smaller jump widens one rate step by at
   most ``max_step_s``, as a pause does).
4. The encoders are checked on every ``read``: a non-finite reading, or a jump no drive
   can make (faster than ``encoder_rate_factor`` x the rate limit, plus
   ``encoder_tol_mm``, since the last plausible reading), makes ``encoder_fault`` name
   it, and the next setpoint is refused (held) with that reason.
5. Watchdog: when no valid setpoint has come for ``watchdog_timeout_s`` of the actuator's
   clock, the layer holds: at the last plausible encoder reading *moved from the last
   safe setpoint through rules 2* (so within a rate step of it and inside every limit),
   or at the last safe setpoint itself when the encoders are not plausible. It keeps
   holding until the next valid setpoint, which starts rate-limited from there.
6. A backend whose ``send`` raises is not commanded again (what it got is unknown):
   the layer raises :class:`~tdscr_ctrl.errors.ActuatorError` and refuses every later
   setpoint without calling the backend (``fault`` says why).
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from .conventions import DirectionTracker  # noqa: F401  (DirectionTracker re-exported)
from .description import Description
from .errors import ActuatorError, InputError
from .limits import ModelLimits
from .model import build_model
from .signals import CameraSample, EncoderState, SafetyReport, Setpoint

AXES = ("q1_mm", "q2_mm", "rot_deg", "ins_mm")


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
    encoder_rate_factor: float = 2.0  # an encoder moving faster than this x the rate limit is a glitch
    encoder_tol_mm: float = 0.01  # plus this much (mm, deg for rot): quantisation and noise
    clock_jump_periods: float = 10.0  # the clock ahead of the loop's schedule by more periods than this: a fault

    def __post_init__(self):
        for name in ("watchdog_timeout_s", "max_step_s", "encoder_rate_factor", "encoder_tol_mm", "clock_jump_periods"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"SafetySettings.{name} must be a positive number, got {v!r}")


@dataclass(frozen=True)
class SafetySummary:
    """Counts over a run: setpoints, how many were clipped/refused, watchdog holds, per limit."""

    commands: int
    clipped: int
    refused: int
    watchdog_holds: int
    by_limit: dict[str, int] = field(default_factory=dict)
    by_refusal: dict[str, int] = field(default_factory=dict)  # refusal kind ("clock", "encoders", ...) -> count

    def lines(self) -> list[str]:
        out = [
            f"safety: {self.commands} setpoints, {self.clipped} clipped, {self.refused} refused, "
            f"{self.watchdog_holds} watchdog holds"
        ]
        for name, n in sorted(self.by_limit.items()):
            out.append(f"  limit {name}: active on {n} setpoints")
        for name, n in sorted(self.by_refusal.items()):
            out.append(f"  refused ({name}): {n} setpoints")
        return out


class SafeActuator:
    """The safety layer: an :class:`Actuator` in front of any backend (rules in the module docstring).

    ``description`` gives the limits; ``model`` (a ``CatheterModel`` of that description,
    built with ``build_model(description)`` when None and ``settings.model_checks``) and
    ``params`` (its parameter vector, default nominal) give the tension and the bending
    angle of a setpoint. After every ``send`` (and every watchdog hold) ``last_report``
    says what happened; ``reports`` keeps the last notable ones, ``summary()`` counts all.
    ``encoder_fault`` names what is wrong with the last reading ("" when plausible).

    A forward jump of the backend's clock is refused (the catheter holds for that setpoint):
    in simulated time, a clock more than ``clock_jump_periods`` periods (at least
    ``max_step_s``) ahead of the time the loop last waited for; for a backend in wall-clock
    time (one with a ``host_clock``, e.g. ``time.monotonic``: rig.monitor.TimedBackend of a
    real-time rig), a clock that advanced more than ``max_step_s`` beyond the host clock since
    its last reading. (A late real-time loop re-bases its schedule: the backend's clock then
    runs ahead of the times the loop waited for, legitimately.)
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

        self.model = None
        if self.settings.model_checks:
            if model is None:
                model = build_model(description, "improved")
            if model.nseg != self.nseg:
                raise InputError(f"the safety model has {model.nseg} segments, the description {self.nseg}")
            self.model = model
        self.limits: ModelLimits | None = None
        if self.model is not None:
            self.limits = ModelLimits(
                self.model, params, lo=self.lo, hi=self.hi,
                tension_limit_N=np.asarray(lim.tension_N[: self.nseg], dtype=float),
                bend_limit_rad=math.radians(description.bending_limit_deg), settings=self.settings)

        self.counts: Counter[str] = Counter()
        self.by_limit: Counter[str] = Counter()
        self.by_refusal: Counter[str] = Counter()
        self.reports: deque[SafetyReport] = deque(maxlen=self.settings.keep_reports)
        self.fault = ""  # the backend failed: nothing more is sent to it

        try:
            enc = backend.read()
            t = float(backend.now())
        except Exception as exc:
            raise ActuatorError(f"the backend failed at start: {type(exc).__name__}: {exc}") from exc
        if not np.all(np.isfinite(enc.as_array())):
            raise InputError(f"the backend's encoders read {enc}: the safety layer cannot start from a non-finite position")
        if not math.isfinite(t):
            raise InputError(f"the backend's clock reads {t}: the safety layer cannot start without a time")
        start = np.clip(enc.as_array(), self.lo, self.hi)
        self._held = start
        self._dirs = DirectionTracker(self.nseg, q0_mm=start[: self.nseg])
        self._held_violation = np.zeros(2 * self.nseg)  # per model limit at the held setpoint
        if self.limits is not None and self.limits.boxes is None:
            self._held_violation = self.limits.violation(start[: self.nseg], self._dirs.dirs)
        self._t_sent = self._t_sent_next = t
        self._t_command = t
        self._t_clock = t  # the latest valid time the clock gave
        self._t_wait: float | None = None  # the time the loop last waited for (its schedule)
        self._t_reached = t  # the latest time a backend.wait_until returned for (the clock is at least there)
        self._period_s: float | None = None  # the schedule's step
        self._host_clock = getattr(backend, "host_clock", None)  # wall-clock backends: checked against it
        self._h_clock = None if self._host_clock is None else float(self._host_clock())  # host time at _t_clock
        self._enc_ok = enc.as_array()  # the last plausible encoder reading and its time
        self._t_enc_ok = t
        self.encoder_fault = ""
        self.holding = False
        self.last_report = SafetyReport(requested=None, sent=Setpoint.from_array(start))

    @property
    def _boxes(self):
        """The per-tendon model boxes (None: the model is checked at every setpoint)."""
        return None if self.limits is None else self.limits.boxes

    # ---- Actuator ---------------------------------------------------------------------
    def now(self) -> float:
        return self.backend.now()

    def read(self) -> EncoderState:
        """The backend's reading, checked (rule 4: ``encoder_fault``); runs the watchdog first."""
        t, _ = self._clock()
        if t is not None:
            self._watchdog(t)
        try:
            enc = self.backend.read()
        except Exception as exc:
            raise ActuatorError(f"the backend's read failed: {type(exc).__name__}: {exc}") from exc
        self._check_encoders(enc, t)
        return enc

    def wait_until(self, t_s: float) -> None:
        t_s = float(t_s)
        if self._t_wait is not None and t_s > self._t_wait:  # the schedule's step: the smallest (a re-based
            step = t_s - self._t_wait  # schedule's or a held run's longer wait is not the control period)
            self._period_s = step if self._period_s is None else min(self._period_s, step)
        self._t_wait = t_s if self._t_wait is None else max(self._t_wait, t_s)
        deadline = self._t_command + self.settings.watchdog_timeout_s
        if not self.holding and t_s > deadline:
            self.backend.wait_until(deadline)
            self._t_reached = max(self._t_reached, deadline)
            self._watchdog(deadline, due=True)
        self.backend.wait_until(t_s)
        self._t_reached = max(self._t_reached, t_s)

    def send(self, setpoint: Setpoint) -> None:
        """Make ``setpoint`` safe (refuse non-finite, clip the rest), send it, report in ``last_report``."""
        self.counts["commands"] += 1
        t, clock_problem = self._clock()
        try:
            req = np.asarray(setpoint.as_array(), dtype=float)
            if req.shape != (4,):
                raise ValueError(f"expected 4 fields, got shape {req.shape}")
        except (AttributeError, TypeError, ValueError, IndexError) as exc:
            self._refuse(setpoint, f"not a setpoint: {exc}")
            return
        bad = ~np.isfinite(req)
        if bad.any():
            what = ", ".join(f"{AXES[i]}={req[i]}" for i in np.flatnonzero(bad))
            self._refuse(setpoint, f"non-finite command ({what})")
            return
        if self.fault:
            self._refuse(setpoint, self.fault)
            return
        if clock_problem:
            self._refuse(setpoint, clock_problem)
            return
        if self.encoder_fault:
            self._refuse(setpoint, self.encoder_fault)
            return
        cand, clipped, v = self._make_safe(req, t)
        sent = self._deliver(cand, v)
        self._t_command = t
        self.holding = False
        rep = SafetyReport(requested=setpoint, sent=sent, clipped=clipped)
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
            by_refusal=dict(self.by_refusal),
        )

    @property
    def trusted_reading(self) -> EncoderState:
        """The last plausible encoder reading (rule 4): what the loop senses while ``encoder_fault`` is set."""
        a = self._enc_ok
        return EncoderState(self._t_enc_ok, (float(a[0]), float(a[1])), float(a[2]), float(a[3]))

    @property
    def held_setpoint(self) -> Setpoint:
        """The last setpoint sent to the backend."""
        return Setpoint.from_array(self._held)

    # ---- internals ------------------------------------------------------------------------
    def _clock(self) -> tuple[float | None, str]:
        """The backend's time if valid (finite, not before a time it gave already), else (None, why)."""
        try:
            t = float(self.backend.now())
        except Exception as exc:
            return None, f"clock: the actuator's clock failed ({type(exc).__name__}: {exc})"
        if not math.isfinite(t):
            return None, f"clock: the actuator's clock reads {t}"
        if t < self._t_clock:
            return None, f"clock: the actuator's clock went back by {self._t_clock - t:.6g} s"
        if self._host_clock is not None:  # wall-clock time: the host's monotonic clock is the judge
            h = float(self._host_clock())
            ahead = (t - self._t_clock) - (h - self._h_clock)
            self._t_clock, self._h_clock = t, h  # (a jump is refused once, then followed)
            if ahead > self.settings.max_step_s:
                return None, (f"clock: the actuator's clock ran {ahead:.6g} s ahead of the host's monotonic "
                              f"clock since its last reading")
            return t, ""
        if t < self._t_reached - 0.5 * (self._period_s or 0.0):
            # (back behind a time it was waited until: after a reading that was not valid, the last valid
            # one is older, and a clock that then jumps forward again would widen the next rate step)
            return None, (f"clock: the actuator's clock reads {t:.6g} s, {self._t_reached - t:.6g} s before the "
                          "time the layer waited until")
        if self._t_wait is not None and self._period_s is not None:
            tol = max(self.settings.clock_jump_periods * self._period_s, self.settings.max_step_s)
            if t > self._t_wait + tol:
                return None, (f"clock: the actuator's clock jumped {t - self._t_wait:.6g} s ahead of the loop's "
                              f"schedule (control period {self._period_s:.6g} s)")
        self._t_clock = t
        return t, ""

    def _check_encoders(self, enc: EncoderState, t: float | None) -> None:
        """Rule 4: is ``enc`` a position the drives can have reached since the last plausible reading?"""
        try:
            a = np.asarray(enc.as_array(), dtype=float)
            t_enc = float(enc.t_s)
        except (AttributeError, TypeError, ValueError) as exc:
            self.encoder_fault = f"encoders: not an encoder reading ({exc})"
            return
        if a.shape != (4,) or not np.all(np.isfinite(a)):
            self.encoder_fault = f"encoders: non-finite reading {a}"
            return
        t_now = t if t is not None else self._t_clock
        if not (math.isfinite(t_enc) and t_enc >= self._t_enc_ok):
            t_enc = t_now  # a broken time stamp: judge by the actuator's clock
        dt = max(t_enc - self._t_enc_ok, 0.0)
        allowed = self.settings.encoder_rate_factor * self.rate * dt + self.settings.encoder_tol_mm
        jump = np.abs(a - self._enc_ok)
        over = jump > allowed
        if over.any():
            i = int(np.flatnonzero(over)[0])
            self.encoder_fault = (f"encoders: {AXES[i]} moved {jump[i]:.4g} in {dt:.4g} s, no drive can "
                                  f"(at most {allowed[i]:.4g}); not trusted")
            return
        self._enc_ok, self._t_enc_ok = a, t_enc
        self.encoder_fault = ""

    def _make_safe(self, req: np.ndarray, t: float) -> tuple[np.ndarray, tuple[str, ...], np.ndarray | None]:
        """Rule 2: ``req`` clipped into the ranges, the rate limits from the held setpoint, the model."""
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
        # 2. rates, relative to the last safe setpoint (t is a valid clock time: rule 3)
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
        if self.limits is not None:
            dirs = self._dirs.peek(cand[: self.nseg])
            cand, names, v = self.limits.clip(cand, self._held, self._held_violation, dirs)
            clipped.extend(names)
        self._t_sent_next = t
        return cand, tuple(dict.fromkeys(clipped)), v

    def _deliver(self, cand: np.ndarray, v) -> Setpoint:
        """Send the safe ``cand`` to the backend and make it the held setpoint (rule 6 on failure)."""
        sent = Setpoint.from_array(cand)
        try:
            self.backend.send(sent)
        except Exception as exc:
            self.fault = f"backend: its send failed ({type(exc).__name__}: {exc}); nothing more is sent to it"
            raise ActuatorError(self.fault) from exc
        if self.limits is not None:
            self._dirs.update(cand[: self.nseg])
            if self.limits.boxes is None:
                self._held_violation = v if v is not None else self.limits.violation(cand[: self.nseg], self._dirs.dirs)
        self._held = cand
        self._t_sent = self._t_sent_next
        return sent

    def _refuse(self, setpoint, reason: str) -> None:
        held = Setpoint.from_array(self._held)
        self.counts["refused"] += 1
        self.by_refusal[reason.split(":")[0] if ":" in reason[:24] else reason.split(" (")[0]] += 1
        rep = SafetyReport(requested=setpoint if isinstance(setpoint, Setpoint) else None, sent=held, refused=reason)
        self.last_report = rep
        self.reports.append(rep)
        if not self.fault:
            try:
                self.backend.send(held)
            except Exception as exc:
                self.fault = f"backend: its send failed ({type(exc).__name__}: {exc}); nothing more is sent to it"
                raise ActuatorError(self.fault) from exc

    def _watchdog(self, t_s: float, due: bool = False) -> None:
        """Rule 5: hold if no valid setpoint came for longer than the timeout (``due``: the deadline is now)."""
        if self.holding or self.fault or (not due and t_s <= self._t_command + self.settings.watchdog_timeout_s):
            return
        try:
            self._check_encoders(self.backend.read(), t_s)  # where the drives are now
        except Exception as exc:
            self.encoder_fault = f"encoders: the backend's read failed ({type(exc).__name__}: {exc})"
        t_now, clock_problem = self._clock()  # the rate step is measured on the clock as it reads now
        if self.encoder_fault or t_now is None:
            why = self.encoder_fault or clock_problem
            target, where, t_now = self._held.copy(), f"at the last safe setpoint ({why})", self._t_sent
        else:
            target, where = self._enc_ok.copy(), "at the encoder positions, within the limits from the last safe setpoint"
        cand, _, v = self._make_safe(target, max(t_now, self._t_sent))
        sent = self._deliver(cand, v)
        self.holding = True
        self.counts["watchdog"] += 1
        rep = SafetyReport(
            requested=None, sent=sent,
            refused=f"watchdog: no valid setpoint for {t_s - self._t_command:.3f} s (timeout "
            f"{self.settings.watchdog_timeout_s} s); holding {where}",
        )
        self.last_report = rep
        self.reports.append(rep)
