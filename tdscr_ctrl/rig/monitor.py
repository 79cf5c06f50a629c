"""Per-step timing, deadline accounting, deadline-streak holds and device-fault holds of the loop.

The closed loop (loop.run_loop) calls, every step::

    t0 = begin(k, t0, t)  # step k due at t0 + t on the actuator's clock; deadline = due + period
    mark("read") ... mark("estimate") ... hold_reason() ... mark("mpc") ... mark("send") ... mark("record")
    end()

``mark(stage)`` closes a stage (its wall time, ``time.perf_counter``, since the previous
mark); a stage never marked in a step is NaN (e.g. ``safety`` without a timed backend:
the safety layer's time is then inside ``send``). With ``realtime`` the lateness of a step
is the actuator's clock at the end of ``send`` (the command is out) minus the deadline; a
positive lateness is a deadline miss. In simulated time the actuator's clock does not run
while the loop computes, so there is no lateness (NaN) and no miss: one loop body serves both.

Holds: a step that begins more than ``late_start_hold_periods`` behind its schedule (after a
long step; 0: never) holds instead of running the MPC, so that it meets its deadline (counted,
``late_holds``; no alarm); ``miss_streak_hold`` misses in a row make ``hold_reason()`` say so (the loop holds
the catheter) until a step meets its deadline again; an alarm is raised once per *episode*
(a streak that begins less than ``episode_gap_s`` after the last one ended belongs to its
episode: an overloaded machine gives one alarm, not one per streak; counted in the summary);
a device fault (the driver's ``health()``) holds until it clears (alarm at the onset and
at the clearing; a fault of the kind that cleared less than ``episode_gap_s`` ago continues
that episode without alarms, unless it lasts ``episode_gap_s`` itself), and one lasting
``fault_abort_s`` sets ``stop`` (the loop ends the run).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .attribution import attribution
from .stalls import FIELDS as STALL_FIELDS

STAGES = ("read", "estimate", "mpc", "safety", "send", "record")
#: steps in a row whose camera frames may wait for the next step's time after the send (frames_after_send)
CAMERA_HOLD_MAX = 5
#: the hold reason of a step that began too late to run the MPC (StepMonitor.late_start_hold_periods)
LATE_START_HOLD = "deadline: the step began late"
_INDEX = {s: i for i, s in enumerate(STAGES)}


@dataclass(frozen=True)
class StepTiming:
    """One step's timing as recorded: stage wall times (s) up to ``send`` (``record`` is the
    previous step's), lateness at the end of ``send`` (s; NaN in simulated time), miss flag."""

    stage_s: tuple[float, ...]  # in the order of STAGES
    lateness_s: float = math.nan
    missed: bool = False
    start_lateness_s: float = math.nan  # how late the step began (s)
    camera_held: bool = False  # the step's camera frames held to the next step's prepare (StepMonitor.frames_after_send)


@dataclass(frozen=True)
class TimingSummary:
    """A run's deadline and stage statistics (times in s) and its alarms."""

    realtime: bool
    period_s: float
    steps: int
    misses: int
    longest_streak: int
    streak_holds: int  # steps held because of a deadline streak
    fault_holds: int  # steps held because of a device fault
    stage_s: dict  # stage -> (median, p99, max) over the steps that have it
    step_s: tuple  # whole step (read .. record): (median, p99, max)
    lateness_s: tuple  # (median, p99, max), NaN in simulated time
    alarms: tuple = ()  # (step, text)
    hold_latency_s: tuple = ()  # per fault onset: detection -> first hold command out (host clock)
    stop: str = ""  # a fault that ended the run ("kind: message"), "" if none
    stop_kind: str = ""
    record_dropped: int = 0
    record_written: int = 0
    record_ungated: int = 0  # steps the writer wrote without waiting for the loop's sleep (a backlog)
    record_writer: str = "thread"  # "process": record_written counts the steps handed to the writer process
    record_handoffs: dict = field(default_factory=dict)  # the writer process's batches: writer_process.handoff_summary
    reference_table: tuple = ()  # (steps whose reference came from the table sampled before the run, steps sampled)
    camera_before_run: int = 0  # camera frames that arrived before the run's clock started (dropped: rig/session.py)
    attribution: dict = field(default_factory=dict)  # whose time the misses are (rig/attribution.py; real time only)
    slips: int = 0  # steps that started a period or more late and re-based the schedule
    slip_s: float = 0.0  # the time the schedule was moved by in all (s)
    streaks: int = 0  # miss streaks that held the catheter
    streak_episodes: int = 0  # ... grouped into episodes (one alarm each: streaks less than episode_gap_s apart)
    faults: int = 0  # device fault onsets
    fault_episodes: int = 0  # ... alarmed: an onset of the kind that cleared less than episode_gap_s ago is not
    late_holds: int = 0  # steps held because they began late (StepMonitor.late_start_hold_periods)
    misses_carried: int = 0  # misses of steps that began later than they missed by: their own work fit the period
    stalls: dict = field(default_factory=dict)  # what stalled the steps (StepMonitor.probe; rig/stalls.py): see stall_lines
    camera_held: int = 0  # steps whose camera frames waited for the next step's time after the send

    def lines(self) -> list[str]:
        ms = lambda v: f"{v * 1e3:.3f}" if np.isfinite(v) else "nan"  # noqa: E731
        out = []
        if self.realtime:
            out.append(f"deadline misses: {self.misses} of {self.steps} steps ({self.misses - self.misses_carried} "
                       f"whose own work took a period or more, {self.misses_carried} begun late after a long step; "
                       f"period {self.period_s * 1e3:.3f} ms; "
                       f"longest streak {self.longest_streak}; {self.streak_holds} steps held on {self.streaks} "
                       f"streaks in {self.streak_episodes} episodes; "
                       f"{self.late_holds} held for beginning late; "
                       f"schedule re-based {self.slips} times, {self.slip_s:.3f} s in all)")
            out.append("lateness at send vs the deadline (ms): median {}, p99 {}, max {}".format(*map(ms, self.lateness_s)))
        parts = [f"{s} {ms(v[0])}/{ms(v[1])}/{ms(v[2])}" for s, v in self.stage_s.items() if np.isfinite(v[0])]
        out.append("stage times median/p99/max (ms): " + "; ".join(parts))
        out.append("whole step (read .. record) median/p99/max (ms): {}/{}/{}".format(*map(ms, self.step_s)))
        if self.realtime and self.record_writer == "process":
            h = self.record_handoffs
            how = (f" in {h['in_sleep'] + h['in_step']} batches ({h['in_sleep']} in the loop's sleep, {h['in_step']} "
                   "inside a step; a batch's hand-off median/p99/max {} ms)".format("/".join(map(ms, h["wall_s"])))
                   if h else "")
            out.append(f"recording: {self.record_written} steps handed to the writer process{how}, "
                       f"{self.record_dropped} dropped (its backlog full)")
        elif self.realtime:
            out.append(f"recording: {self.record_written} steps written ({self.record_ungated} while the loop computed: "
                       f"a backlog), {self.record_dropped} dropped (writer queue full)")
        if self.fault_holds or self.hold_latency_s:
            lat = ", ".join(f"{v * 1e3:.2f}" for v in self.hold_latency_s)
            out.append(f"device faults: {self.faults} onsets in {self.fault_episodes} alarmed episodes, "
                       f"{self.fault_holds} steps held; fault -> hold out (ms): {lat or '-'}")
        if self.reference_table:
            out.append(f"reference over the horizon: {self.reference_table[0]} steps from the table sampled before "
                       f"the run, {self.reference_table[1]} sampled in the step (rig/reference_cache.py); "
                       f"{self.camera_before_run} camera frames from before the run dropped; "
                       f"{self.camera_held} steps' camera frames held to the next step (too little time left)")
        out += self.attribution_lines()
        out += self.stall_lines()
        if self.alarms:
            out.append(f"alarms: {len(self.alarms)}")
            out += [f"  step {k}: {a}" for k, a in self.alarms[:10]]
            if len(self.alarms) > 10:
                out.append(f"  ... {len(self.alarms) - 10} more (in the recording: /log/alarm)")
        if self.stop:
            out.append(f"run ended by a device fault: {self.stop}")
        return out


    def attribution_lines(self) -> list[str]:
        """The misses replayed from the stage times with parts of the work taken out (rig/attribution.py)."""
        a = self.attribution
        if not a:
            return []
        f = lambda v: f"{v[0]} ({v[1]} begun late)"  # noqa: E731
        return [f"misses replayed from the stage times: {f(a['replayed'])}; with only the controller's computation "
                f"(estimate + mpc stages) {f(a['controller_only'])}; with everything but it "
                f"{f(a['without_controller'])}; steps whose controller computation alone took a period or more: "
                f"{a['controller_over_period']} (own work read .. send: {a['own_work_over_period']}); the work "
                "between the steps (MPC.prepare, TipEstimator.prepare) median/p99/max (ms): "
                + "/".join(f"{v * 1e3:.3f}" for v in a.get("between_steps_s", (math.nan,) * 3))]

    def stall_lines(self) -> list[str]:
        """What the control thread lost in its steps (empty without a probe)."""
        s = self.stalls
        if not s:
            return []
        ms = lambda v: f"{v * 1e3:.2f}" if np.isfinite(v) else "nan"  # noqa: E731
        three = lambda k: "/".join(map(ms, s[k]))  # noqa: E731
        return [f"control thread per step median/p99/max (ms): on a CPU {three('cpu_s')}; runnable but not running "
                f"{three('desched_s')}; blocked (interpreter lock, I/O) {three('blocked_s')}; off a CPU without "
                f"a switch (the hypervisor's steal) {three('stolen_s')}; "
                f"switches {s['invol']} involuntary, {s['vol']} voluntary; page faults {s['faults']} "
                f"(max {s['faults_max']} in a step); collector {s['gc_count']} pauses in steps, {ms(s['gc_s'])} ms in all, "
                f"the longest {ms(s['gc_max_s'])} ms ({s['gc_full']} full)",
                f"woke after an on-time step this late (ms) median/p99/max {three('wake_s')}; "
                f"steps over {ms(LONG_STEP_S)} ms: {s['long']}, of them mostly computing {s['long_cpu']}, "
                f"descheduled {s['long_desched']}, blocked {s['long_blocked']}, stolen {s['long_stolen']}, "
                f"the collector {s['long_gc']}"]


#: a step this long (s) is a stall: the summary says what it mostly was
LONG_STEP_S = 0.010


def stall_summary(rows: np.ndarray, whole_s: np.ndarray, start_late_s=(), lateness_s=()) -> dict:
    """The summary of per-step probe rows (n, len(stalls.FIELDS)) beside the whole step times (s);
    ``wake_s``: how late the steps that follow an on-time step began (the sleep's wake-up latency)."""
    if not len(rows):
        return {}
    start, late = np.asarray(start_late_s, float), np.asarray(lateness_s, float)
    after_on_time = np.r_[False, late[:-1] <= 0] if len(late) == len(start) and len(start) else np.zeros(0, bool)
    cpu, d, inv, vol, flt, g, full = (rows[:, i] for i in range(len(STALL_FIELDS)))
    lost = np.maximum(whole_s - np.nan_to_num(cpu) - np.nan_to_num(d), 0.0)  # neither on a CPU nor runnable
    blocked = np.where(vol > 0, lost, 0.0)  # ... with a voluntary switch: the interpreter lock, I/O
    stolen = np.where(vol > 0, 0.0, lost)  # ... without one: the thread ran as far as Linux knows (a VM's steal)
    long = whole_s > LONG_STEP_S
    return {"cpu_s": _pct(cpu), "desched_s": _pct(d), "blocked_s": _pct(blocked), "stolen_s": _pct(stolen),
            "wake_s": _pct(start[after_on_time]) if after_on_time.any() else (math.nan,) * 3,
            "invol": int(np.nansum(inv)), "vol": int(np.nansum(vol)), "faults": int(np.nansum(flt)),
            "faults_max": int(np.nanmax(flt)) if len(flt) else 0, "gc_count": int(np.count_nonzero(g > 0)),
            "gc_s": float(np.sum(g)), "gc_max_s": float(np.max(g)), "gc_full": int(np.sum(full)),
            "long": int(np.count_nonzero(long)),
            "long_desched": int(np.count_nonzero(long & (np.nan_to_num(d) > 0.5 * whole_s))),
            "long_blocked": int(np.count_nonzero(long & (blocked > 0.5 * whole_s))),
            "long_stolen": int(np.count_nonzero(long & (stolen > 0.5 * whole_s))),
            "long_cpu": int(np.count_nonzero(long & (np.nan_to_num(cpu) > 0.5 * whole_s))),
            "long_gc": int(np.count_nonzero(long & (g > 0.5 * whole_s)))}


def _pct(values) -> tuple[float, float, float]:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if not v.size:
        return (math.nan, math.nan, math.nan)
    return (float(np.median(v)), float(np.percentile(v, 99)), float(v.max()))


@dataclass
class StepMonitor:
    """See the module docstring. ``clock`` is the actuator's clock (s)."""

    period_s: float
    clock: Callable[[], float]
    realtime: bool = False
    miss_streak_hold: int = 3
    health: Callable | None = None  # () -> Fault | None
    alarms_source: Callable | None = None  # () -> list[str]
    fault_abort_s: float = 2.0
    late_start_hold_periods: float = 0.0  # a step that begins later than this (periods) holds instead of the MPC (0: never)
    probe: object = None  # a rig.stalls.StallProbe opened on the control thread: what each step lost (summary.stalls)
    episode_gap_s: float = 1.0  # a miss streak within this long of the last one's end is the same episode (no alarm)
    mpc_reserve_s: float | None = None  # real time: the MPC's budget ends this long before the deadline (None: no budget)
    stop: object = None  # the Fault that ended the run
    camera_warm_up: int = 0  # real time: camera frames that arrived during the loop's warm-up (dropped, as before it)
    camera_idle_fraction: float = 0.0  # real time: a step's frames are applied after its send only with this much of
    #   a period left before the next step (else held to the next step's, at most CAMERA_HOLD_MAX in a row; 0: always)
    _stages: list = field(default_factory=list)
    _lateness: list = field(default_factory=list)
    _start_late: list = field(default_factory=list)
    _missed: list = field(default_factory=list)
    _alarms: list = field(default_factory=list)
    _hold_latency: list = field(default_factory=list)
    _queued: list = field(default_factory=list)  # alarms raised before the first step (note())
    _probed: list = field(default_factory=list)  # per step: the probe's counters over the step (stalls.FIELDS)
    _after: list = field(default_factory=list)  # per step: end() .. the loop's next wait (s): work between the steps

    def __post_init__(self):
        self._streak = 0
        self._longest = 0
        self._streak_alarmed = False
        self._streak_holds = 0
        self._late_holds = 0
        self._episodes = 0  # deadline episodes: streaks closer than episode_gap_s to the last one are one
        self._streaks = 0
        self._last_streak_end = -math.inf  # the actuator clock when the last streak ended
        self._fault = None
        self._fault_since = math.nan
        self._fault_holds = 0
        self._fault_alarmed = False
        self._cleared_kind, self._cleared_at = "", -math.inf
        self.faults = 0  # device fault onsets
        self.fault_episodes = 0  # ... that raised an alarm (a flapping fault is one episode)
        self._pending_hold_latency = None  # fault detection time awaiting its first hold command
        self._k = -1
        self._holding = ""
        self.last_mark = ""
        self._slips = 0
        self._slip_s = 0.0
        self._p0 = None
        self._camera_held = False  # this step's frames held (frames_after_send)
        self._held_row = 0  # steps in a row whose frames were held
        self._camera_held_steps = 0

    # ---- per step -------------------------------------------------------------------------
    def begin(self, k: int, t0_s: float, t_s: float) -> float:
        """Start step ``k`` due at ``t0_s + t_s`` (actuator clock); returns the schedule's origin.

        Real time: a step that starts a period or more behind its schedule re-bases it
        (origin moved so that the step is due now; ``slips``): the loop does not run a
        burst of late steps to catch up, the reference time stretches instead.
        """
        self._k = int(k)
        now = self.clock()
        if self.realtime and now - (t0_s + t_s) >= self.period_s:
            self._slips += 1
            self._slip_s += now - (t0_s + t_s)
            t0_s = now - t_s
        self._deadline = t0_s + t_s + self.period_s
        self._cur = [math.nan] * len(STAGES)
        self._late = math.nan
        self._step_alarms: list[str] = []
        self._holding = ""
        self._camera_held = False
        self._start = math.nan if not self.realtime else now - (t0_s + t_s)
        for a in self._queued:
            self.alarm(a)
        self._queued.clear()
        if self.alarms_source is not None:
            for a in self.alarms_source():
                self.alarm(a)
        if self.health is not None:
            self._check_health(now)
        if self.realtime and self._streak >= self.miss_streak_hold:
            if not self._streak_alarmed:
                self._streaks += 1
                if now - self._last_streak_end >= self.episode_gap_s:  # a new episode: one alarm
                    self._episodes += 1
                    self.alarm(f"deadline: {self._streak} missed in a row; holding the catheter")
                self._streak_alarmed = True
        self._p0 = self.probe.read() if self.probe is not None else None
        self._t_mark = time.perf_counter()
        self.last_mark = "begin"
        return t0_s

    def _check_health(self, now: float) -> None:
        f = self.health()
        if f is not None and self._fault is None:
            self._fault, self._fault_since = f, now
            t_f = getattr(f, "t_s", math.nan)
            self._pending_hold_latency = now if math.isnan(t_f) else t_f
            self.faults += 1
            # a fault of the kind that cleared less than episode_gap_s ago continues its episode: no alarm
            # (unless it lasts episode_gap_s itself)
            self._fault_alarmed = not (f.kind == self._cleared_kind and now - self._cleared_at < self.episode_gap_s)
            if self._fault_alarmed:
                self.fault_episodes += 1
                self.alarm(f"device fault: {f}; holding the catheter")
        elif f is None and self._fault is not None:
            if self._fault_alarmed:
                self.alarm(f"device fault cleared ({self._fault}); resuming")
            self._cleared_kind, self._cleared_at = self._fault.kind, now
            self._fault = None
        elif f is not None:
            if not self._fault_alarmed and now - self._fault_since >= self.episode_gap_s:
                self._fault_alarmed = True
                self.fault_episodes += 1
                self.alarm(f"device fault: {f}; holding the catheter")
            self._fault = f
            if now - self._fault_since >= self.fault_abort_s and self.stop is None:
                self.stop = f
                self.alarm(f"device fault for {now - self._fault_since:.2f} s (limit {self.fault_abort_s:g} s): ending the run")

    def hold_reason(self) -> str | None:
        """Why the loop must hold now (None: control as usual)."""
        if self._fault is not None:
            self._holding = "fault"
            return f"device fault ({self._fault.kind})"
        if self.realtime and self._streak >= self.miss_streak_hold:
            self._holding = "deadline"  # one reason for the whole streak: the loop's alarm is raised once per streak
            return f"deadline: {self.miss_streak_hold} or more missed in a row"
        if self.realtime and self.late_start_hold_periods > 0 and self._start > self.late_start_hold_periods * self.period_s:
            self._holding = "late"  # (no alarm: a late start after one long step is counted, late_holds)
            return LATE_START_HOLD
        return None

    def budget_s(self) -> float | None:
        """The time the MPC may take from now (s, on the actuator's clock): the step's deadline less
        ``mpc_reserve_s``; None in simulated time or without a reserve (no budget)."""
        if not self.realtime or self.mpc_reserve_s is None:
            return None
        return self._deadline - self.mpc_reserve_s - self.clock()

    def frames_after_send(self, due: bool) -> bool:
        """After the send: whether the camera frames the estimator holds for after the estimate (``due``:
        TipEstimator.camera_due) are applied in this step's time between the steps. Real time, with
        ``camera_idle_fraction``: only with that share of a period left before the next step, else they
        wait for the next step's (at most CAMERA_HOLD_MAX steps in a row): a frame near a reversal costs
        the filter up to ~4 ms, which after a long step would make the next one late. Recorded
        (StepTiming.camera_held), so that a replay holds the same frames."""
        if not due or not self.realtime or self.camera_idle_fraction <= 0:
            return True
        if self._deadline - self.clock() >= self.camera_idle_fraction * self.period_s or self._held_row >= CAMERA_HOLD_MAX:
            self._held_row = 0
            return True
        self._held_row += 1
        self._camera_held_steps += 1
        self._camera_held = True
        return False

    def mark(self, stage: str) -> None:
        t = time.perf_counter()
        i = _INDEX[stage]
        self._cur[i] = (0.0 if math.isnan(self._cur[i]) else self._cur[i]) + (t - self._t_mark)
        self._t_mark = t
        self.last_mark = stage
        if stage == "send":
            now = self.clock()
            if self.realtime:
                self._late = now - self._deadline
            if self._holding == "fault" and self._pending_hold_latency is not None:
                self._hold_latency.append(now - self._pending_hold_latency)
                self._pending_hold_latency = None

    def note(self, text: str) -> None:
        """An alarm raised with the next step (e.g. before the run's first)."""
        self._queued.append(text)

    def alarm(self, text: str) -> None:
        self._step_alarms.append(text)
        self._alarms.append((self._k, text))

    def step_alarms(self) -> tuple[str, ...]:
        return tuple(self._step_alarms)

    def timing(self) -> StepTiming:
        """The step's timing so far (for the record, handed over before ``record``)."""
        prev_record = self._stages[-1][_INDEX["record"]] if self._stages else math.nan
        st = list(self._cur)
        st[_INDEX["record"]] = prev_record
        return StepTiming(tuple(st), self._late, bool(self._late > 0), self._start, self._camera_held)

    def waiting(self) -> None:
        """The loop is about to wait for its next period (TimedBackend.wait_until): the time since
        :meth:`end` is the step's work between the steps (``MPC.prepare``, ``TipEstimator.prepare``: a real-time
        rig's camera frames, the progress line)."""
        if len(self._after) < len(self._stages):
            self._after.append(time.perf_counter() - self._t_end)

    def end(self) -> None:
        self._t_end = time.perf_counter()
        if self._p0 is not None:
            self._probed.append(self.probe.delta(self._p0, self.probe.read()))
        self._stages.append(list(self._cur))
        self._lateness.append(self._late)
        self._start_late.append(self._start)
        missed = bool(self._late > 0)
        self._missed.append(missed)
        if self._holding == "deadline":
            self._streak_holds += 1
        elif self._holding == "late":
            self._late_holds += 1
        elif self._holding == "fault":
            self._fault_holds += 1
        if missed:
            self._streak += 1
            self._longest = max(self._longest, self._streak)
        else:
            if self._streak_alarmed:
                self._last_streak_end = self.clock()
            self._streak = 0
            self._streak_alarmed = False

    # ---- run ------------------------------------------------------------------------------
    @property
    def misses(self) -> int:
        return int(sum(self._missed))

    def summary(self, *, record_dropped: int = 0, record_written: int = 0) -> TimingSummary:
        st = np.array(self._stages, float).reshape(-1, len(STAGES))
        whole = np.where(np.isnan(st), 0.0, st).sum(axis=1) if len(st) else np.zeros(0)
        return TimingSummary(
            realtime=self.realtime, period_s=self.period_s, steps=len(self._stages), misses=self.misses,
            longest_streak=self._longest, streak_holds=self._streak_holds, fault_holds=self._fault_holds,
            late_holds=self._late_holds,
            stage_s={s: _pct(st[:, i]) for i, s in enumerate(STAGES)}, step_s=_pct(whole),
            lateness_s=_pct(self._lateness), alarms=tuple(self._alarms), hold_latency_s=tuple(self._hold_latency),
            stop=str(self.stop) if self.stop is not None else "", stop_kind=getattr(self.stop, "kind", "") or "",
            record_dropped=int(record_dropped), record_written=int(record_written),
            slips=self._slips, slip_s=self._slip_s, streaks=self._streaks, streak_episodes=self._episodes,
            faults=self.faults, fault_episodes=self.fault_episodes, misses_carried=self._carried(),
            camera_held=self._camera_held_steps,
            attribution=attribution(st, self.period_s, self._after_s(len(st))) if self.realtime and len(st) else {},
            stalls=stall_summary(np.array(self._probed, float).reshape(-1, len(STALL_FIELDS)), whole,
                                 self._start_late, self._lateness) if len(self._probed) == len(st) and len(st) else {},
        )

    def _after_s(self, n: int) -> np.ndarray:
        """Per step the work between it and the next wait (s; 0 where the loop did not wait after it)."""
        out = np.zeros(n)
        out[:min(n, len(self._after))] = self._after[:n]
        return out

    def _carried(self) -> int:
        """Misses of steps that began later than they missed by (lateness < start lateness): the
        step's own work, read .. send, was shorter than a period; it missed because the one before
        it overran. The others' own work took a period or more."""
        late, start = np.array(self._lateness, float), np.array(self._start_late, float)
        return int(np.count_nonzero((late > 0) & (late < start)))

    def arrays(self) -> dict[str, np.ndarray]:
        """Per step: stage_s (n, 6), lateness_s (n,), missed (n,)."""
        return {"stage_s": np.array(self._stages, float).reshape(-1, len(STAGES)),
                "lateness_s": np.array(self._lateness, float), "missed": np.array(self._missed, bool)}


class TimedBackend:
    """An Actuator in front of a backend that splits the loop's ``send`` stage: the time up
    to the backend's ``send`` is the safety layer's (``safety``), the rest the driver's.
    ``host_clock`` (a real-time rig: ``time.monotonic``) is the clock the safety layer checks
    the backend's against (actuator.SafeActuator: a forward jump is refused). ``idle_work``:
    callables ``f(sleep_s)`` the control thread runs before it sleeps until its next period,
    with the time it is about to sleep (the recording's hand-off: rig/writer_process.py)."""

    def __init__(self, backend, monitor: StepMonitor, gate=None, host_clock=None):
        self.backend = backend
        self.monitor = monitor
        self.gate = gate  # a rig.idle.IdleGate: helper threads work while the loop waits for its next period
        self.host_clock = host_clock
        self.description = getattr(backend, "description", None)
        self.idle_work: list = []

    def send(self, setpoint) -> None:
        if self.monitor.last_mark == "mpc":  # the loop's command (not a watchdog hold inside read)
            self.monitor.mark("safety")
        self.backend.send(setpoint)

    def read(self):
        return self.backend.read()

    def now(self) -> float:
        return self.backend.now()

    def wait_until(self, t_s: float) -> None:
        self.monitor.waiting()
        for f in self.idle_work:  # (before the gate opens: the helpers do not compete with it)
            f(t_s - self.backend.now())
        g = self.gate
        if g is None:
            self.backend.wait_until(t_s)
            return
        g.sleeping(t_s - self.backend.now())
        self.backend.wait_until(t_s)
        g.working()
