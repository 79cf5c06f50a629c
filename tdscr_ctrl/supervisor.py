"""Graceful degradation: slow the reference, then hold, when the estimate can no longer keep the tip in its margin.

The loop asks the supervisor once per control step (:meth:`Supervisor.step`) how fast the
reference may advance (``speed`` in [0, 1]: 1 = as planned, 0 = hold where it is), and
hands it every camera sample first (:meth:`Supervisor.check_samples`)::

    camera samples ──time-base check (latency vs the sensor spec)──> re-stamped on arrival, alarm
    estimate std, tendon travel since the last camera fix ──bound u_mm──> speed ──> reference clock

The bound on the tip's position error is ``u = k_sigma * |std_xy| + g * travel``: the
filter's own uncertainty plus, while the camera is silent (no sample for ``stale_s``),
the model error the tendons' travel can add since the last camera fix; while the camera
is lost the estimated distance from the reference ``e`` adds to it. ``g`` (mm of
model error per mm of tendon travel) is measured online from the filter's bias between
camera fixes (its ``quantile`` over the run, never below ``g_min``): a model whose error
changes fast along the path gets a fast-growing bound. With ``m`` the margin (a path's
corridor half-width), the reference slows linearly from ``e + u = slow_fraction m`` and
stops at ``hold_fraction m``: no
travel, no growth, the tip waits where it is. When the camera is back the travel resets
and the speed ramps up again (at most ``resume_per_s`` per second).

Re-acquisition: when the filter restarts on the camera (consecutive consistent samples
showed that the model error jumped) its covariance restarts wide (the 2-sigma bound
jumped from ~0.1 to 3.3 mm on a healthy demo run) although the camera is seeing the tip.
While the camera is fresh, a jump of the filter's sigma by more than ``jump_factor`` is
therefore judged on the sigma before the jump for up to ``reacquire_grace_s`` (an alarm
says so); a jump while the camera is stale is judged as it is.

Time base: a camera sample's latency ``t_arrival_s - t_taken_s`` must be the sensor
spec's ``latency_s`` within ``latency_tol_s``; the arrival time is the loop's own clock,
so a sample whose stamp disagrees is re-stamped ``t_arrival_s - latency_s`` and an alarm
says so (once per ``ALARM_EVERY_S``): the loop does not follow a wrong time base.

Every transition (camera lost / back, slowing, holding, resuming, time base) is an alarm
(``/log/alarm`` in the recording, printed by ``tdscr follow``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from .signals import CameraSample

ALARM_EVERY_S = 5.0  #: a persisting time-base disagreement is alarmed again after this long


@dataclass(frozen=True)
class SupervisorSettings:
    """Thresholds of graceful degradation (mm, s). ``margin_mm``: how far the tip may be from its reference."""

    margin_mm: float = 1.5
    camera_latency_s: float = 0.05  # the sensor spec's latency (time-base check)
    latency_tol_s: float = 0.03  # a sample's latency may differ from the spec by this much
    stale_s: float = 0.2  # no camera sample for this long: the camera is lost (6 frames at 30 Hz)
    k_sigma: float = 2.0  # the bound takes this many of the filter's sigmas
    g_min: float = 0.3  # mm of model error per mm of tendon travel, at least (measured online above it)
    g_quantile: float = 0.9  # of the measured growth rates
    slow_fraction: float = 0.6  # start slowing when e + u reaches this fraction of the margin
    hold_fraction: float = 0.85  # hold when it reaches this fraction
    resume_per_s: float = 1.0  # the speed comes back at most this fast (1/s)
    phases: tuple[str, ...] | None = None  # act only in these phases of the trajectory (None: all)
    jump_factor: float = 3.0  # a sigma this many times the last one, with the camera fresh: a re-acquisition
    reacquire_grace_s: float = 1.0  # ... judged on the sigma before it for this long

    @classmethod
    def for_run(cls, sensors, task=None, **kw) -> "SupervisorSettings":
        """From the sensor spec (its camera latency) and the task (a path's corridor half-width)."""
        margin = getattr(task, "half_width_mm", None)
        out = cls(camera_latency_s=float(sensors.camera.latency_s), **kw)
        # a path's corridor binds in its follow phase (settling onto the path is not scored)
        return replace(out, margin_mm=float(margin), phases=("follow",)) if margin else out


@dataclass
class Supervisor:
    """See the module docstring."""

    settings: SupervisorSettings
    speed: float = 1.0
    state: str = "nominal"  # nominal | slowing | holding
    camera_lost: bool = False
    bound_mm: float = 0.0
    _t_fix: float = math.nan  # loop time of the last camera sample used
    _travel_mm: float = 0.0  # tendon travel since then
    _q_prev: np.ndarray | None = None
    _fix_bias: np.ndarray | None = None
    _fix_travel_mm: float = 0.0  # travel between the last two fixes
    _growth: deque = field(default_factory=lambda: deque(maxlen=2000))
    _t_timebase_alarm: float = -math.inf
    _t_encoder_timebase_alarm: float = -math.inf
    restamped: int = 0
    _sig_prev: float = math.nan  # the sigma judged at the last step
    _sig_hold: float = math.nan  # the sigma before a re-acquisition's jump
    _t_jump: float = -math.inf
    alarms: list = field(default_factory=list)  # (t_s, text) of this step, taken by the loop

    def check_samples(self, t_s: float, samples: list[CameraSample]) -> list[CameraSample]:
        """The samples with a time stamp that agrees with their arrival; the others re-stamped (alarm)."""
        s = self.settings
        out = []
        for smp in samples:
            lat = smp.t_arrival_s - smp.t_taken_s
            if abs(lat - s.camera_latency_s) > s.latency_tol_s:
                self.restamped += 1
                if t_s - self._t_timebase_alarm >= ALARM_EVERY_S:
                    self._alarm(f"camera time base: a sample's stamp says {lat * 1e3:.0f} ms latency, the spec "
                                f"{s.camera_latency_s * 1e3:.0f} ms; re-stamped on its arrival (not followed)")
                    self._t_timebase_alarm = t_s
                smp = replace(smp, t_taken_s=smp.t_arrival_s - s.camera_latency_s)
            out.append(smp)
        return out

    def check_time_base(self, t_s: float, state) -> None:
        """Alarm when the camera's stamps disagree with the encoders' motion (``state``: the
        estimator's :class:`tdscr_ctrl.estimation.timebase.TimeBaseState`, offset in s): a wrong
        time base is flagged, not followed silently; repeated every ``ALARM_EVERY_S`` while it lasts."""
        if state is None or not getattr(state, "wrong", False):
            return
        if t_s - self._t_encoder_timebase_alarm >= ALARM_EVERY_S:
            self._alarm(f"camera time base: the encoders' motion puts the camera's stamps "
                        f"{state.offset_s * 1e3:+.0f} ms off; check the camera's clock and latency")
            self._t_encoder_timebase_alarm = t_s

    def step(self, t_s: float, est, q_meas_mm, err_mm: float, dt_s: float, phase: str = "") -> float:
        """The reference speed for this step, from the estimate ``est`` (an Estimate), the encoder
        tendon readings ``q_meas_mm`` (2,), the estimated distance ``err_mm`` from the reference,
        in the trajectory's ``phase`` there (outside ``settings.phases`` the speed is 1)."""
        s = self.settings
        q = np.asarray(q_meas_mm, dtype=float)[:2]
        if self._q_prev is not None and np.all(np.isfinite(q)):
            self._travel_mm += float(np.sum(np.abs(q - self._q_prev)))
        if np.all(np.isfinite(q)):
            self._q_prev = q
        if getattr(est, "camera_used", 0) > 0:
            self._fix(t_s, est)
        if not math.isfinite(self._t_fix):  # no camera fix yet: nothing to judge the estimate by
            return self.speed
        if s.phases is not None and phase not in s.phases:
            self.speed, self.state = 1.0, "nominal"
            return self.speed
        stale = t_s - self._t_fix > s.stale_s
        if stale and not self.camera_lost:
            self.camera_lost = True
            self._alarm(f"camera lost: no sample for {t_s - self._t_fix:.2f} s; the bound grows with tendon travel")
        std = np.asarray(getattr(est, "std", np.zeros(3)), dtype=float)
        sig = float(np.hypot(std[0], std[1])) if np.all(np.isfinite(std[:2])) else math.inf
        sig = self._judged_sigma(t_s, sig, stale)
        u = s.k_sigma * sig + (self.growth_mm_per_mm() * self._travel_mm if stale else 0.0)
        self.bound_mm = u
        # while the camera sees the tip, the estimate's error is the filter's alone (the tracking
        # error is the controller's, seen and corrected); once it is lost, the two add up
        e = u + (err_mm if stale else 0.0) if math.isfinite(err_mm) else math.inf
        lo, hi = s.slow_fraction * s.margin_mm, s.hold_fraction * s.margin_mm
        target = 1.0 if e <= lo else (0.0 if e >= hi else (hi - e) / (hi - lo))
        speed = target if target < self.speed else min(target, self.speed + s.resume_per_s * dt_s)
        state = self.state  # with hysteresis, so that a speed near a threshold does not flap
        if speed <= 0.0:
            state = "holding"
        elif speed >= 1.0:
            state = "nominal"
        elif (self.state == "nominal" and speed < 0.9) or (self.state == "holding" and speed > 0.2):
            state = "slowing"
        if state != self.state:
            what = f"estimated error {err_mm if stale else 0.0:.2f} mm + bound {u:.2f} mm"
            if state == "holding":
                self._alarm(f"holding: {what} reaches {s.hold_fraction:g} of the {s.margin_mm:g} mm margin")
            elif state == "nominal":
                self._alarm("resuming: the reference follows its plan again")
            elif self.state == "nominal":
                self._alarm(f"slowing: {what} above {s.slow_fraction:g} of the {s.margin_mm:g} mm margin")
            self.state = state
        self.speed = speed
        return speed

    def growth_mm_per_mm(self) -> float:
        """Model error per tendon travel (mm/mm): the measured quantile, at least ``g_min``."""
        if len(self._growth) < 20:
            return self.settings.g_min
        return max(self.settings.g_min, float(np.quantile(np.asarray(self._growth), self.settings.g_quantile)))

    def take_alarms(self) -> list[str]:
        out, self.alarms = [a for _, a in self.alarms], []
        return out

    # ---- internals ---------------------------------------------------------------------
    def _judged_sigma(self, t_s: float, sig: float, stale: bool) -> float:
        """The filter's sigma, or while the camera is fresh and a re-acquisition made it jump,
        the sigma before the jump (for at most ``reacquire_grace_s``)."""
        s = self.settings
        if stale:
            self._t_jump = -math.inf
        elif (math.isfinite(sig) and math.isfinite(self._sig_prev) and sig > s.jump_factor * self._sig_prev
              and t_s - self._t_jump > s.reacquire_grace_s):
            self._t_jump, self._sig_hold = t_s, self._sig_prev
            self._alarm(f"filter's 2-sigma bound jumped to {s.k_sigma * sig:.2f} mm (re-acquired on the camera, or "
                        f"its model flipped at a reversal); "
                        f"judged on the bound before ({s.k_sigma * self._sig_hold:.2f} mm) for up to "
                        f"{s.reacquire_grace_s:g} s while the camera sees the tip")
        if not stale and t_s - self._t_jump <= s.reacquire_grace_s:
            sig = min(sig, self._sig_hold)
        self._sig_prev = sig
        return sig

    def _fix(self, t_s: float, est) -> None:
        b = np.asarray(getattr(est, "bias", ()), dtype=float).ravel()[:2]
        if self.camera_lost:
            self._alarm(f"camera back after {t_s - self._t_fix:.2f} s ({self._travel_mm:.2f} mm of tendon travel)")
            self.camera_lost = False
        self._fix_travel_mm += self._travel_mm
        if b.size == 2 and np.all(np.isfinite(b)):
            if self._fix_bias is not None and self._fix_travel_mm >= 0.2:  # long enough to see a trend
                self._growth.append(float(np.hypot(*(b - self._fix_bias))) / self._fix_travel_mm)
                self._fix_bias, self._fix_travel_mm = b, 0.0
            elif self._fix_bias is None:
                self._fix_bias, self._fix_travel_mm = b, 0.0
        self._t_fix, self._travel_mm = t_s, 0.0

    def _alarm(self, text: str) -> None:
        self.alarms.append((0.0, text))
