"""The closed loop: reference -> control -> actuate -> sense -> estimate -> record, every control period.

::

    Trajectory (trajopt) ──reference over the horizon──┐
    TipEstimator (encoders + camera) ──estimate────────┼──> MPC ──Setpoint──> SafeActuator ──> plant / hardware
    SafeActuator.read(), Camera.poll() ──sense─────────┘                                  │
    every step ──StepRecord──> RunRecorder (logs/<UTC>_<task>.rrd)                          │
    truth (simulation only) ──────────────────────────── scored, never seen by the controller

The controller sees only what a bench would give it: encoder readings and camera samples,
through the estimator. A simulated plant's truth (``truth`` callback) is recorded and
scored, and nothing else. A hold (the estimate is not usable, the QP failed or answered
wrong, the safety layer distrusts the encoders, any non-finite number) repeats the last
command; the safety layer is the last line, not the first: the MPC keeps its commands
within the limits itself. Every hold is named in the run's ``status`` (``LoopRun.holds``)
and the onset of each is an alarm (``/log/alarm``). SIGINT/SIGTERM (``stopping.py``) and
OSQP's ``interrupted`` end the run within one control period, the catheter held.
"""

from __future__ import annotations

import itertools
import math
import signal
import time
from dataclasses import replace, dataclass, field
from typing import Callable

import numpy as np

from .actuator import SafeActuator
from .conventions import PLAN_DEADBAND_MM, DirectionTracker, direction_deadband_mm
from .errors import InputError
from .estimation import TipEstimator, filter_settings_for, prepare_between_steps
from .mpc import MPC, ControlStep, MPCSettings
from .paths import DEFAULT_PLANT
from .plant import load_plant
from .plant.simulated import PlantTruth
from .plant.faults import attach_solver_faults
from .recording.sink import RunRecorder
from .rig.monitor import StepMonitor
from .rig.session import RigSession
from .sensor_spec import EncoderSpec, believed_sensors
from .signals import Estimate, Setpoint, SolverStats, StepRecord
from .stopping import stop_on_signals
from .supervisor import Supervisor, SupervisorSettings
from .tasks.path import PathTask
from .tasks.pose_set import PoseSet
from .trajopt import TrajoptSettings

#: direction deadband of the controller's own tracker when the estimator has no settings to give it
#: (conventions.direction_deadband_mm of the default 1 um encoder: 1.5 counts)
DIRECTION_DEADBAND_MM = direction_deadband_mm(EncoderSpec().resolution_mm)


@dataclass(frozen=True)
class LoopSettings:
    """How the loop runs: rate (Hz), how often the (costly) true shape is recorded, progress output."""

    control_rate_hz: float = 250.0
    shape_every: int = 10  # record the true catheter shape every n steps (0: never)
    progress_every_s: float = 5.0  # print progress every this much simulated time (0: silent)
    feedforward_reversals: bool = False  # follow the plan through its tendon reversals (through_planned_reversal)
    take_up_mm_s: float = 0.2  # ... and at a dwell, a reversed tendon still in its drive's play goes on this fast


@dataclass
class LoopRun:
    """What a run produced, step by step (arrays grow while running; :meth:`freeze` makes them numpy).

    World plane: x_mm, z_mm = y + ins, phi_deg at the encoder's rotation. ``truth_world``
    uses the plant's true insertion (simulation only; NaN rows on hardware).
    """

    t_s: list = field(default_factory=list)
    phase: list = field(default_factory=list)
    ref_world: list = field(default_factory=list)
    est_world: list = field(default_factory=list)
    est_ok: list = field(default_factory=list)
    truth_world: list = field(default_factory=list)
    truth_rot_ins: list = field(default_factory=list)
    t_ref_s: list = field(default_factory=list)  # the reference's time at each step (ref_world, phase: sampled at it)
    u_sent: list = field(default_factory=list)
    u_meas: list = field(default_factory=list)
    status: list = field(default_factory=list)
    step_time_s: list = field(default_factory=list)
    qp_time_s: list = field(default_factory=list)
    iterations: list = field(default_factory=list)
    clipped: list = field(default_factory=list)
    refused: list = field(default_factory=list)
    wall_s: float = 0.0
    recording: str = ""
    timing: object = None  # rig.monitor.TimingSummary: stage times, deadline misses, alarms
    stopped: str = ""  # the signal that ended the run early ("SIGINT", "SIGTERM"; "" when it ran to its end)

    def freeze(self) -> "LoopRun":
        out = LoopRun(**{k: (np.asarray(v) if isinstance(v, list) and k not in ("phase", "status", "clipped",
                                                                                  "refused") else v)
                         for k, v in self.__dict__.items()})
        return out

    @property
    def alarms(self) -> tuple:
        """(step, text) of every alarm of the run (also in the recording, /log/alarm)."""
        return tuple(getattr(self.timing, "alarms", ()) or ())

    @property
    def holds(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for s in self.status:
            if s != "solved":
                out[s] = out.get(s, 0) + 1
        return out


def world_from_base(pose_base, ins_mm: float) -> np.ndarray:
    """Base-frame tip pose (x_mm, y_mm, phi_deg) -> world plane (x_mm, z_mm = y + ins, phi_deg)."""
    p = np.asarray(pose_base, dtype=float)
    return np.array([p[0], p[1] + ins_mm, p[2]])


def path_reference(task, trajectory) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Reference sampler of a path task: as ``trajectory.sample``, but where the trajectory has an
    arc length (settle, follow, hold) the reference point is the path's own point at that arc
    length, not the chord between two knots (which cuts a corner by ~0.2 mm at 0.8 mm knots)."""
    def sample(t_s):
        ref, u = trajectory.sample(t_s)
        s = np.interp(np.clip(np.atleast_1d(np.asarray(t_s, dtype=float)), trajectory.t_s[0], trajectory.t_s[-1]),
                      trajectory.t_s, trajectory.s_mm)
        on = np.isfinite(s)
        if on.any():
            x, z, _ = task.point_at(s[on])
            ref[on, 0], ref[on, 1] = x, z
        return ref, u
    return sample


def through_planned_reversal(ctrl, mpc, estimator, trajectory, t: float, u_prev, take_up_mm_s: float):
    """The plan's inputs instead of the QP's while the plan reverses a tendon (now or within
    the horizon) whose model friction is still the old one (the drive has not turned yet, or
    is taking up its play): the linear model cannot see the friction flip the reversal is
    about to cause, and would chase the reference's jump with the other inputs (measured on
    the pose grid: while q2 was being reversed the MPC pushed q1 0.42 mm past the plan and the
    tip 5.6 mm past the target).

    Where the plan holds still (a dwell) but the filter still holds a reversed tendon in its
    drive's play (``estimator.in_play``: the planned reversal was shorter than the play), the
    plan's input cannot be reached by standing on it: that tendon goes on in the planned
    direction at ``take_up_mm_s`` (LoopSettings; the others stand on the plan) until the filter sees it engage
    and flips its model; then the QP's answer is used again. Slow enough that the camera (30 Hz,
    50 ms late) sees the engagement within ~20 um of travel past it. A tendon the plan holds still
    that the filter does not hold in a play is fed back (the QP's answer). Every move stays inside
    the MPC's first-move box (rate, direction and margin-scaled limits); the safety layer checks
    it as every command."""
    model_dirs = getattr(estimator, "model_directions", None)
    if model_dirs is None:
        return ctrl
    look = np.concatenate([[t], t + np.asarray(mpc.horizon_s) + mpc.settings.lead_s])
    _, u_look = trajectory.sample(look)
    dirs_look = trajectory.dirs_at(look)
    other = np.any(dirs_look != np.asarray(model_dirs)[None, :], axis=0)  # (2,) not the model's
    if not other.any():
        return ctrl
    d_now = dirs_look[:1]  # (the plan's directions now: look[0] is t)
    u = u_look[0].copy()
    if not (other & (np.ptp(u_look[:, :2], axis=0) > PLAN_DEADBAND_MM)).any():  # the plan stands still
        in_play = getattr(estimator, "in_play", None)
        take = other & (np.zeros(2, dtype=bool) if in_play is None else np.asarray(in_play, dtype=bool)[:2])
        if not take.any() or take_up_mm_s <= 0:
            return ctrl
        u[:2] = np.where(take, np.asarray(u_prev, dtype=float)[:2] + take_up_mm_s * mpc.dt_s * d_now[0], u[:2])
    lo, hi = mpc.first_move_box(u_prev, d_now)
    mpc.counts["feedforward"] += 1
    return replace(ctrl, u=np.clip(u, lo, hi))


def run_loop(*, actuator, camera, estimator, mpc: MPC, trajectory, settings: LoopSettings, recorder=None,
             truth: PlantTruth | None = None,
             score: Callable[[float, np.ndarray], tuple[float | None, float | None, bool | None]] | None = None,
             duration_s: float | None = None, progress: Callable[[str], None] | None = None,
             reference: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
             monitor=None, stop=None, supervisor=None) -> LoopRun:
    """Run the closed loop along ``trajectory`` for its duration (or ``duration_s``).

    ``stop``: a stopping.StopRequest; once it is set (SIGINT/SIGTERM, or OSQP reports
    ``interrupted``) the run ends after the current step, the catheter held, and
    ``LoopRun.stopped`` names the signal. ``supervisor``: a supervisor.Supervisor (graceful
    degradation): it checks the camera's time base and sets how fast the reference advances
    (slower, then held, when the estimate's uncertainty would leave the margin); the run then
    lasts until the reference reaches its end (at most ``MAX_EXTENSION_S`` longer). A step the
    ``monitor`` holds (a deadline streak, a device fault) does not advance the reference, and
    the run lasts one step longer for it (at most ``MAX_HOLD_EXTENSION_S`` in all).

    ``reference(t) -> (ref (n, 3), u (n, 4))`` samples the reference (default
    ``trajectory.sample``; :func:`path_reference` for a path).

    ``actuator``: the SafeActuator in front of the backend; ``camera``: a Camera;
    ``estimator``: a TipEstimator; ``truth``: the simulation's truth (None on hardware);
    ``score(t, truth_world)`` -> (tip error mm, heading error deg, inside corridor) for the record.
    ``monitor``: a rig.monitor.StepMonitor (default: stage times only, simulated time); a
    real-time rig's monitor counts deadline misses on the actuator's clock and holds on a
    miss streak or a device fault, and its ``stop`` ends the run early.
    """
    dt = 1.0 / settings.control_rate_hz
    T = trajectory.duration_s if duration_s is None else float(duration_s)
    n_steps = int(math.floor(T / dt + 1e-9)) + 1
    n_max = n_steps + (int(MAX_EXTENSION_S / dt) if supervisor is not None else 0)
    n_waited, max_waited = 0, int(MAX_HOLD_EXTENSION_S / dt)  # steps the monitor held: the run lasts that much longer
    lag, speed = 0.0, 1.0  # how far the reference's time is behind the run's, and how fast it runs (supervisor)
    run, wall0 = LoopRun(), time.perf_counter()
    # the estimator's deadband (derived from its sensors' encoder description): one rule-8 deadband per run
    tracker = DirectionTracker(2, getattr(getattr(estimator, "settings", None), "direction_deadband_mm",
                                          DIRECTION_DEADBAND_MM))
    u_prev = actuator.read().as_array()
    actuator.send(Setpoint.from_array(u_prev))  # start: hold where the drives are (sets the rate limits' clock)
    u_prev = actuator.last_report.sent.as_array()
    look = mpc.horizon_s + mpc.settings.lead_s
    if monitor is None:
        monitor = StepMonitor(dt, actuator.now)
    if monitor.realtime:  # a wall-clock run: the filter's and the MPC's first-call costs before its clock starts
        enc0 = actuator.read()
        getattr(estimator, "warm_up", lambda _: None)(enc0)  # (TipEstimator.warm_up: the resting reading solved)
        u0 = enc0.as_array()
        ry, ru = trajectory.sample(look)
        mpc.warm_up(to_world=lambda pose: world_from_base(pose, u0[3]), u_meas=u0, dirs=tracker.dirs,
                    u_prev=u_prev, ref_y=ry, ref_u=ru, ref_dirs=trajectory.dirs_at(look),
                    model_dirs=tracker.dirs)  # (the filter's model starts on the encoders' directions)
        # the frames of the warm-up are not the run's either (rig/session.py drops those before it)
        monitor.camera_warm_up = len(camera.poll(actuator.now()))
    t0 = actuator.now() + dt
    actuator.wait_until(t0)
    sample = reference or trajectory.sample
    dirs_at = getattr(reference, "dirs_at", None) or trajectory.dirs_at  # (rig/reference_cache.py: a table)
    n_rejected = len(getattr(estimator, "rejected", ()))
    onsets: dict[str, tuple[str, float]] = {}
    for k in itertools.count():
        if k >= n_max + min(n_waited, max_waited):
            break
        t = k * dt  # time since the start of the run
        tau = (k - n_waited) * dt - lag  # the reference's time (exactly t while nothing slowed or held it)
        if tau > T + 1e-9:
            break
        t0 = monitor.begin(k, t0, t)  # real time: a step that starts a period late re-bases the schedule
        ref_y, ref_u = sample(tau + speed * look)  # reference over the horizon
        ref_d = dirs_at(tau + speed * look)
        enc = actuator.read()  # sense
        if getattr(actuator, "encoder_fault", ""):  # a jump no drive can make: sense the last plausible reading
            enc = actuator.trusted_reading
        samples = camera.poll(t0 + t)
        if supervisor is not None:  # a stamp that disagrees with its arrival is not followed
            samples = supervisor.check_samples(t, samples)
        monitor.mark("read")
        est: Estimate = estimator.step(enc, samples)  # estimate
        monitor.mark("estimate")
        u_meas = enc.as_array()
        dirs = tracker.update(u_meas[:2]) if np.all(np.isfinite(u_meas[:2])) else tracker.dirs
        y_est = world_from_base(est.pose, u_meas[3])
        if supervisor is not None:
            err = float(np.hypot(*(y_est[:2] - ref_y[0, :2]))) if est.ok else math.inf
        hold = mon_hold = monitor.hold_reason()  # a deadline streak or a device fault (the monitor raises its alarm)
        if hold is None and getattr(actuator, "encoder_fault", ""):
            hold = "safety: encoders not trusted"  # the safety layer refuses to move on them anyway
        if est.ok and hold is None:  # control
            ctrl: ControlStep = mpc.step(y_est=y_est, u_meas=u_meas, dirs=dirs, u_prev=u_prev, ref_y=ref_y,
                                         ref_u=ref_u, ref_dirs=ref_d,
                                         model_dirs=getattr(estimator, "model_directions", None),
                                         in_play=getattr(estimator, "in_play", None),
                                         budget_s=monitor.budget_s())
        else:
            ctrl = mpc.hold(u_prev, hold or "estimate not usable")
        if settings.feedforward_reversals and ctrl.status == "solved":
            ctrl = through_planned_reversal(ctrl, mpc, estimator, trajectory, tau, u_prev, settings.take_up_mm_s)
        monitor.mark("mpc")
        actuator.send(Setpoint.from_array(ctrl.u))  # actuate
        monitor.mark("send")
        frames_now = monitor.frames_after_send(getattr(estimator, "camera_due", False))  # (recorded: replay holds them too)
        u_prev = actuator.last_report.sent.as_array()
        if supervisor is not None:  # the speed of the reference from the next step on (after send: not before it)
            speed = supervisor.step(t, est, u_meas[:2], err, dt, trajectory.phase_at(tau))
            supervisor.check_time_base(t, getattr(estimator, "time_base", None))
            for a in supervisor.take_alarms():
                monitor.alarm(a)
        if ctrl.status.startswith("stop:") and stop is not None:
            stop.request(signal.SIGINT)  # OSQP caught a SIGINT while solving
        if stop is not None and stop.requested:
            run.stopped = stop.signal_name
            monitor.alarm(f"stop: {stop.signal_name}; the catheter holds and the recording is closed")
        _alarm_onsets(monitor, "solved" if mon_hold else ctrl.status, actuator.last_report, onsets, t)
        rejected = tuple(r.t_taken_s for r in getattr(estimator, "rejected", ())[n_rejected:])
        n_rejected += len(rejected)
        _record(run, recorder, k, t, trajectory, enc, samples, est, y_est, ctrl, actuator.last_report, truth, score,
                rejected, settings, sample, monitor, t_ref=tau)  # record
        if mon_hold or ctrl.budget_hold:  # a held step (deadline streak, device fault, no time left for the
            n_waited += 1  # MPC): the catheter stands, the reference waits a period (n_waited)
        else:
            lag += (1.0 - speed) * dt
        monitor.mark("record")
        monitor.end()
        if monitor.stop is not None or run.stopped:  # a device fault lasted too long, or a signal: end (held)
            break
        mpc.prepare()  # the next step's model evaluations that need no new reading, after this step's stages
        # the filter's work that needs no new reading (TipEstimator.prepare): its camera frames, unless too
        prepare_between_steps(estimator, camera=frames_now)  # little time is left (they wait for the next step's)
        if progress and settings.progress_every_s and (k + 1) % max(1, round(settings.progress_every_s / dt)) == 0:
            w = time.perf_counter() - wall0
            progress(f"  t = {t:6.1f} s / {T:.1f} s  ({trajectory.phase_at(tau)})  wall {w:.1f} s, "
                     f"ETA {w * (T - t) / max(t, dt):.0f} s")
        actuator.wait_until(t0 + t + dt)  # time runs on to the next step
    run.wall_s = time.perf_counter() - wall0
    run.timing = monitor.summary()
    t_ref = np.asarray(run.t_ref_s, dtype=float)  # the reference of every step, sampled once the run is over
    run.ref_world = list(sample(t_ref)[0]) if t_ref.size else []
    run.phase = list(trajectory.phases_at(t_ref))
    return run.freeze()


#: with a supervisor, a run may last this much longer than its trajectory (the reference slowed or held)
MAX_EXTENSION_S = 30.0
#: a run whose rig held it (deadline streaks, device faults: the reference waited) may last this much longer still
MAX_HOLD_EXTENSION_S = 300.0
#: an alarm of the same kind and reason is raised again only after this much simulated time
ALARM_REPEAT_S = 1.0


def frames_per_step_cap(wanted: int, camera_rate_hz: float, control_rate_hz: float) -> int:
    """The camera frames a real-time filter applies per step (a burst spread over the steps): ``wanted``,
    but at least one more than a control period brings on average, so that a backlog drains."""
    return max(int(wanted), int(camera_rate_hz // control_rate_hz) + 1)


def _alarm_onsets(monitor, status: str, rep, onsets: dict, t_s: float) -> None:
    """An alarm at the onset of each hold (the controller's) and each refusal (the safety layer's);
    a reason that comes back within ``ALARM_REPEAT_S`` of its last alarm is not raised again."""
    for kind, reason, text in (("hold", "" if status == "solved" else status, f"controller {status}"),
                               ("refused", rep.refused.split(" (")[0] if rep.refused else "",
                                f"safety layer: {rep.refused}")):
        if reason and reason != onsets.get(kind) and t_s - onsets.get((kind, reason), -math.inf) >= ALARM_REPEAT_S:
            monitor.alarm(text)
            onsets[(kind, reason)] = t_s
        onsets[kind] = reason


def _record(run: LoopRun, recorder, k, t, trajectory, enc, samples, est, y_est, ctrl, rep, truth, score, rejected,
            settings: LoopSettings, sample, monitor=None, t_ref=None) -> None:
    """Append to the run, hand the step to the recorder (``t_ref``: the reference's time at this
    step, when a supervisor slowed it; default ``t``). Only what the next steps need happens
    here: the reference and phase of the run are sampled after it (run_loop), and the scoring
    of the truth (simulation only) and the step record are built by :meth:`PendingStep.build`,
    on the recorder's writer thread or process when it has one (``log_pending``: rig/writer.py,
    rig/writer_process.py)."""
    t_ref = t if t_ref is None else t_ref
    u_meas = enc.as_array()
    tb = drive = tension = None
    tw = np.full(3, np.nan)
    if truth is not None:
        tb, drive, tension = truth.now()
        tw = world_from_base(tb, drive[3])
    run.t_s.append(t)
    run.t_ref_s.append(t_ref)
    run.est_world.append(y_est)
    run.est_ok.append(bool(est.ok))
    run.truth_world.append(tw)
    run.truth_rot_ins.append((drive[2], drive[3]) if drive is not None else (np.nan, np.nan))
    run.u_sent.append(rep.sent.as_array())
    run.u_meas.append(u_meas)
    run.status.append(ctrl.status)
    run.step_time_s.append(ctrl.step_time_s)
    run.qp_time_s.append(ctrl.qp_time_s)
    run.iterations.append(ctrl.iterations)
    run.clipped.append(rep.clipped)
    run.refused.append(rep.refused)
    if recorder is None:
        return
    shape = truth.shape_mm() if (truth is not None and settings.shape_every and k % settings.shape_every == 0) else None
    timing = monitor.timing() if monitor is not None else None
    alarms = monitor.step_alarms() if monitor is not None else ()
    pending = PendingStep(
        StepRecord(step=k, t_s=t, encoder=enc, sent=rep.sent, requested=rep.requested, safety_clipped=rep.clipped,
                   safety_refused=rep.refused, camera=tuple(samples), estimate=est,
                   truth=None if tb is None else np.asarray(tb, float), shape_mm=shape,
                   tension_N=None if tension is None else np.asarray(tension, float),
                   solver=SolverStats(ctrl.status, int(ctrl.iterations), float(ctrl.step_time_s),
                                      float(ctrl.qp_time_s)),
                   camera_rejected_t_taken_s=rejected, timing=timing, alarms=alarms),
        t_ref, tw, float(u_meas[3]))
    log_pending = getattr(recorder, "log_pending", None)
    if log_pending is not None:
        log_pending(pending, sample, score)
    else:
        recorder.log_step(pending.build(sample, score))


@dataclass(frozen=True, eq=False)
class PendingStep:
    """A step's record before its reference sample and the scoring of the truth (plain data:
    picklable, so that a writer process can build it). ``record``: every field but
    ``reference`` and the error fields; ``t_ref_s``: the reference's time; ``truth_world``:
    the true tip in the world plane (NaN on hardware); ``ins_mm``: the measured insertion."""

    record: StepRecord
    t_ref_s: float
    truth_world: np.ndarray
    ins_mm: float

    def build(self, sample, score) -> StepRecord:
        """The finished record: ``sample(t) -> (ref, u)`` the run's reference, ``score(t, truth_world)``."""
        scored = (None, None, None)
        if self.record.truth is not None and score is not None:
            scored = score(self.record.t_s, self.truth_world)
        return self._finished(sample(np.array([self.t_ref_s]))[0][0], scored)

    def _finished(self, ref_now, scored) -> StepRecord:
        """The record with the reference ``ref_now`` (world plane; recorded in the base frame) and the
        scoring ``(err, head, inside)`` of the truth."""
        err, head, inside = scored
        return replace(self.record, reference=np.array([ref_now[0], ref_now[1] - self.ins_mm, ref_now[2]]),
                       tip_error_mm=err, heading_error_deg=head, inside_corridor=inside)

    @staticmethod
    def build_many(steps: list, sample, score_many) -> list[StepRecord]:
        """:meth:`build` of a batch: the references in one ``sample`` call, the scoring of the truth by
        ``score_many(t (n,), truth_world (n, 3)) -> [(err, head, inside)]`` (scoring.PathScorer.step_many)."""
        ref = sample(np.array([p.t_ref_s for p in steps]))[0]
        has = [i for i, p in enumerate(steps) if p.record.truth is not None]
        scored: list = [(None, None, None)] * len(steps)
        if has:
            got = score_many(np.array([steps[i].record.t_s for i in has]), np.array([steps[i].truth_world for i in has]))
            for i, v in zip(has, got):
                scored[i] = v
        return [p._finished(r, sc) for p, r, sc in zip(steps, ref, scored)]


# ---- a whole run: plant, safety layer, estimator, MPC, recorder --------------------------------
def mpc_settings_for(task, **overrides):
    """The MPC settings a task kind is followed with (``overrides``: any MPCSettings field).

    A path is followed with the trade-off it was planned with (trajopt.TrajoptSettings,
    one source): the heading is soft (1 deg counts as 0.01 mm), and the position error is
    split into *across* the path (the corridor: full weight) and *along* it (the time law:
    ``weight_tangential``), i.e. contouring. A tendon reversal makes the tip jump at once
    (the model's friction, CONVENTIONS 8); the planner puts the reversal where that jump
    runs along the path, and the contouring weight lets the controller take it as a change
    of progress rather than pull the tip across the path to undo it. A pose set is x and
    phi (tdscr poses): the axial position is free, the heading weighs 0.1 mm per deg, and the
    plan's reversals are fed forward (no crawl).
    Other tasks (rings, arch) track the reference pose itself (MPCSettings defaults).
    """
    kw = {}
    if isinstance(task, PathTask):
        t = TrajoptSettings()
        kw = dict(weight_heading=t.weight_heading, weight_tangential=t.weight_tangential)
    elif isinstance(task, PoseSet):  # a pose is x and phi (the axial position is free), as tdscr poses
        # its reversals are fed forward (through_planned_reversal), so the path's crawl through a
        # fed-back reversal is off (docs/control.md: the grid's seeds 1-2 0.083 / 0.085 mm against 0.088 / 0.090)
        kw = dict(weight_axial=0.0, weight_heading=0.1, play_crawl_mm_s=0.0)
    kw.update(overrides)
    return MPCSettings(**kw)


@dataclass(frozen=True)
class FollowConfig:
    """What ``tdscr follow`` (and ``tdscr poses``) run on: files, rate, seed, QP backend."""

    plant_path: str = str(DEFAULT_PLANT)  # the project's own file, wherever the process runs
    control_rate_hz: float = 250.0
    seed: int | None = None
    logs_dir: str = "logs"
    mpc: "object" = None  # MPCSettings (None: mpc_settings_for(task))
    duration_s: float | None = None
    shape_every: int = 10
    feedforward_reversals: bool = False  # LoopSettings.feedforward_reversals (tdscr poses: its approach moves)
    record: bool = True  # False: no recording is written (FollowResult.recording is "")
    supervise: bool = True  # graceful degradation (supervisor.py): slow / hold on an uncertain estimate
    sensors: object = None  # what the filter and supervisor believe about the sensors: a SensorSpec or a sensor
    #   file (sensor_spec.believed_sensors; None: the plant file's or the rig's own [encoders]/[camera] tables)

    def __post_init__(self):
        d = self.duration_s
        if d is not None and (isinstance(d, bool) or not isinstance(d, (int, float)) or not math.isfinite(d) or d <= 0):
            raise InputError(f"the run's duration must be a finite number of seconds > 0, got {d!r}")
        s = self.seed
        if s is not None and (isinstance(s, bool) or not isinstance(s, int) or s < 0):
            raise InputError(f"the plant's seed must be a whole number >= 0, got {s!r}")


class NotRecorded:
    """Stands in for the RunRecorder of a run that is not recorded (FollowConfig.record = False, open_loop)."""

    path = ""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None

    def log_static(self, *args, **kwargs) -> None:
        return None

    def log_report(self, *args, **kwargs) -> None:
        return None

    def log_step(self, *args, **kwargs) -> None:
        return None


@dataclass(frozen=True, eq=False)
class FollowResult:
    """A finished run: the step arrays, solver and safety statistics, the recording's path."""

    run: LoopRun
    recording: str
    mpc_counts: dict
    hold_reasons: dict
    safety: object  # actuator.SafetySummary
    estimator_counts: object  # estimation.EstimatorCounts
    plant_name: str
    control_rate_hz: float
    linearizer_backend: str

    def solver_lines(self) -> list[str]:
        r = self.run
        st, qp = np.asarray(r.step_time_s) * 1e3, np.asarray(r.qp_time_s) * 1e3
        solved = np.array([s == "solved" for s in r.status])
        it = np.asarray(r.iterations)[solved]
        lines = [
            f"MPC: {len(r.status)} steps at {self.control_rate_hz:g} Hz, {int(solved.sum())} solved, "
            f"{int((~solved).sum())} holds, {self.mpc_counts.get('fallback', 0)} fallbacks to qpsolvers"
            + (f", {self.mpc_counts['cut']} QPs cut at the step's deadline (their iterate used)"
               if self.mpc_counts.get("cut") else "")
            + (f", {self.mpc_counts['feedforward']} on the plan's inputs through its tendon reversals"
               if self.mpc_counts.get("feedforward") else ""),
            f"MPC step (linearisation + QP): median {np.median(st[solved]) if solved.any() else float('nan'):.3f} ms, "
            f"p95 {np.percentile(st[solved], 95) if solved.any() else float('nan'):.3f} ms, max {st.max():.3f} ms; "
            f"QP alone median {np.median(qp[solved]) if solved.any() else float('nan'):.3f} ms; "
            f"OSQP iterations median {np.median(it) if it.size else 0:.0f} (linearisation: {self.linearizer_backend})",
        ]
        for reason, n in sorted(r.holds.items(), key=lambda kv: -kv[1])[:6]:
            lines.append(f"  hold x{n}: {reason}")
        return lines


def follow(task, trajectory, model, config: FollowConfig, *, score=None, static: dict | None = None,
           progress: Callable[[str], None] | None = None, plant=None, estimator=None, actuator=None,
           rig=None, finish: Callable[["FollowResult"], dict | None] | None = None) -> FollowResult:
    """Set up the simulated plant, the safety layer, the filter and the MPC; run and record the loop.

    ``model`` is the controller's model (its description's limits are the safety layer's);
    the plant keeps its own truth. ``score(t, truth_world)`` fills the record's error fields.
    ``finish(result) -> dict`` (tdscr_ctrl.verdict.TaskReport.to_dict) is called when the loop
    has ended; its report is written into the recording (/run/report) before it is closed.
    ``plant``/``estimator``/``actuator`` may be given (tests inject faults through them).
    ``rig`` (a rigs/*.toml path or rig.RigConfig) runs on that rig's driver instead of
    ``config.plant_path``: its actuator and camera, its sensors, its safety settings; a
    real-time rig is paced by the wall clock and recorded from a writer thread (rig/).
    """
    rate = float(config.control_rate_hz)
    session = None
    if rig is not None:
        session = RigSession.open(rig, control_rate_hz=rate, description=model.desc, seed=config.seed)
        backend, camera, sensors, truth = session.backend, session.camera, session.sensors, session.truth
    else:
        if plant is None:
            plant = load_plant(config.plant_path, seed=config.seed, control_rate_hz=rate)
        backend, camera, sensors, truth = plant.actuator, plant.camera, plant.sensors, PlantTruth(plant)
    sensors = believed_sensors(config.sensors, sensors)  # the plant (or device) keeps its own
    if actuator is None:
        actuator = SafeActuator(backend, model.desc, model=model, settings=session.safety if session else None)
    fs = filter_settings_for(model.desc, sensors, control_rate_hz=rate, variant=model.variant)
    if session is not None and session.config.realtime:  # (recorded with the filter settings: replay does the same)
        d = session.config.deadline
        if d.camera_per_step:
            fs = replace(fs, camera_per_step=frames_per_step_cap(d.camera_per_step, sensors.camera.rate_hz, rate))
        fs = replace(fs, camera_after_send=d.camera_after_send)
    if estimator is None:
        estimator = TipEstimator(model, fs)
    mpc_settings = config.mpc or mpc_settings_for(task)
    mpc = MPC(model, mpc_settings, control_rate_hz=rate)
    supervisor = None
    if config.supervise:
        supervisor = Supervisor(SupervisorSettings.for_run(sensors, task))
    if plant is not None:  # a plant file's [[fault]] kind = "solver" answers in the MPC's place
        attach_solver_faults(mpc, plant)
    loop_settings = LoopSettings(control_rate_hz=rate, shape_every=config.shape_every if session is None or
                                 session.has_shape else 0, feedforward_reversals=config.feedforward_reversals)
    recorder = session.recorder if session else RunRecorder  # a real-time rig: a writer process (rig/)
    with stop_on_signals() as stop, \
            (recorder(getattr(task, "name", "run"), config.logs_dir) if config.record else NotRecorded()) as rec:
        st = dict(static or {})
        rec.log_static(
            model.desc, task=st.pop("task", None), filter_settings=fs.to_dict(),
            controller_settings={"mpc": mpc_settings.to_dict(), "loop": loop_settings.__dict__,
                                 "trajectory": dict(trajectory.meta)},
            plant=session.info() if session else
            {"file": str(config.plant_path), "name": getattr(plant, "name", ""), "seed": getattr(plant, "seed", None)},
            **st,
        )
        kw = dict(actuator=actuator, camera=camera, estimator=estimator, mpc=mpc, trajectory=trajectory,
                  settings=loop_settings, recorder=rec if config.record else None, truth=truth, score=score,
                  duration_s=config.duration_s, progress=progress, stop=stop, supervisor=supervisor,
                  reference=path_reference(task, trajectory) if isinstance(task, PathTask) else None)
        run = session.run(run_loop, **kw) if session else run_loop(**kw)
        path = str(rec.path)
        run.recording = path
        result = FollowResult(run, path, dict(mpc.counts), dict(mpc.hold_reasons), actuator.summary(),
                              estimator.counts, session.name if session else getattr(plant, "name", ""), rate,
                              mpc.lin.backend)
        if finish is not None:  # the task report, written into the recording before it closes
            report = finish(result)
            if report is not None and config.record:
                rec.log_report(report)
        if run.stopped and config.record:
            rec.close(f"interrupted: {run.stopped}")  # the footer is written: rerun rrd verify passes
        elif getattr(run.timing, "stop", "") and config.record:  # a device fault ended the run (rig/)
            rec.close(f"fault: {run.timing.stop}")
    return result
