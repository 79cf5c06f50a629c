"""The real-time loop: deadline accounting (exact, on a virtual clock; and on the wall clock),
a miss streak holds, a device that stops answering holds and the run resumes, a lasting fault
ends the run with its kind, and the wall-clock loop agrees with the simulated-time loop. What a
real-time run prepares before its clock starts: the reference table (its answers the sampler's
own, bitwise, for every step of the path), the camera frames from before the run dropped."""

from __future__ import annotations

import gc
import itertools
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tdscr_ctrl.rig import RigDriver, parse_rig
from tdscr_ctrl.rig.reference_cache import PrecomputedReference, step_queries

from test_rig import short_plan  # noqa: F401  (the fixture: a short planned path)

ROOT = Path(__file__).resolve().parents[1]
PLANT = ROOT / "models" / "plants" / "default.toml"
SEED = 3


def scorer(task):
    from tdscr_ctrl.scoring import task_scorer

    return task_scorer(task)


def follow_on(model, task, traj, logs, rig, rate_hz, duration_s, mpc_wrap=None, supervise=True):
    """loop.follow on ``rig``; ``mpc_wrap(mpc)`` may replace the MPC (a slow stage)."""
    from tdscr_ctrl import loop
    from tdscr_ctrl.loop import FollowConfig, mpc_settings_for

    sc = scorer(task)
    cfg = FollowConfig(plant_path=str(PLANT), control_rate_hz=rate_hz, seed=SEED, logs_dir=str(logs),
                       mpc=mpc_settings_for(task, compile=False), duration_s=duration_s, supervise=supervise)
    if mpc_wrap is None:
        return loop.follow(task, traj, model, cfg, score=sc.step, static=sc.static(), rig=rig)
    real = loop.MPC

    def make(*a, **kw):
        return mpc_wrap(real(*a, **kw))

    loop.MPC = make  # follow builds its MPC from loop.MPC's module name at call time
    try:
        import tdscr_ctrl.mpc as mpc_mod

        saved = mpc_mod.MPC
        mpc_mod.MPC = make
        try:
            return loop.follow(task, traj, model, cfg, score=sc.step, static=sc.static(), rig=rig)
        finally:
            mpc_mod.MPC = saved
    finally:
        loop.MPC = real


class SlowMPC:
    """The real MPC with a stage made slow on purpose: ``delay(k) -> s`` spent before step k's solve."""

    def __init__(self, mpc, delay):
        self._mpc, self._delay, self.k = mpc, delay, 0

    def step(self, **kw):
        self._delay(self.k)
        self.k += 1
        return self._mpc.step(**kw)

    def hold(self, *a, **kw):
        self.k += 1
        return self._mpc.hold(*a, **kw)

    def __getattr__(self, name):
        return getattr(self._mpc, name)


# ---- a virtual clock: the loop's deadlines without the machine's load --------------------------
class VirtualClockPlant:
    """The simulated plant on a virtual clock that only the loop's waits and ``spend`` move."""

    def __init__(self, plant):
        self.plant, self.description, self.t = plant, plant.actuator.description, 0.0

    def spend(self, seconds):
        self.t += seconds
        self.plant.advance(self.t)

    def send(self, sp):
        self.plant.actuator.send(sp)

    def read(self):
        return self.plant.actuator.read()

    def now(self):
        return self.t

    def wait_until(self, t_s):
        self.t = max(self.t, t_s)
        self.plant.advance(self.t)

    def poll(self, t_s):
        return self.plant.camera.poll(t_s)


_VIRTUAL: dict = {}


def open_virtual(settings, context):
    from tdscr_ctrl.loop import PlantTruth
    from tdscr_ctrl.plant import load_plant

    plant = load_plant(PLANT, seed=SEED, control_rate_hz=context.control_rate_hz)
    drv = VirtualClockPlant(plant)
    _VIRTUAL["drv"] = drv
    return RigDriver(actuator=drv, camera=drv, sensors=plant.sensors, truth=PlantTruth(plant), name="virtual")


def virtual_rig(streak=3, late_start_hold_periods=0.0):
    """A real-time rig on the virtual clock. Its clock is not the wall clock, so it has no MPC budget
    (``budget_mpc = false``: the budget is wall-clock time, docs/hardware.md): the deadlines counted
    here are the virtual clock's alone, whatever the machine's speed."""
    return parse_rig({"driver": f"{__name__}:open_virtual", "realtime": True,
                      "deadline": {"miss_streak_hold": streak, "late_start_hold_periods": late_start_hold_periods,
                                   "budget_mpc": False}},
                     str(ROOT / "rigs" / "virtual.toml"))


def test_deadline_accounting_is_exact_on_a_virtual_clock(paper_model, short_plan, tmp_path):
    task, traj = short_plan
    rate = 100.0
    dt = 1.0 / rate
    # isolated slow steps (1.5 periods): each misses; the next starts half a period late and is on time
    isolated = {5, 15, 25}
    # three slow steps in a row (1.2 periods each) miss 3 deadlines in a row: step 43 is held
    # (it starts 0.6 periods late, meets its deadline) and control resumes at 44
    burst = {40, 41, 42}
    # one stall of 3.5 periods: missed; the next step starts 2.5 periods late and re-bases the schedule
    stall = 50

    def delay(k):
        if k in isolated:
            _VIRTUAL["drv"].spend(1.5 * dt)
        elif k in burst:
            _VIRTUAL["drv"].spend(1.2 * dt)
        elif k == stall:
            _VIRTUAL["drv"].spend(3.5 * dt)

    res = follow_on(paper_model, task, traj, tmp_path, virtual_rig(), rate, 0.6, lambda m: SlowMPC(m, delay))
    t = res.run.timing
    assert t.steps >= 61 and t.realtime  # (the supervisor may slow the reference: more steps)
    assert t.misses == len(isolated) + len(burst) + 1
    assert t.misses_carried == 0  # (every one of them took a period or more itself)
    assert t.longest_streak == 3 and t.streak_holds == 1
    status = list(res.run.status)
    assert [k for k, s in enumerate(status) if s.startswith("hold:deadline")] == [43]
    assert status[44] == "solved"
    assert [k for k, a in t.alarms if a.startswith("deadline:")] == [43], t.alarms
    assert t.slips == 1 and t.slip_s == pytest.approx(2.5 * dt, abs=1e-9)
    assert np.all(np.isfinite(t.lateness_s))


def test_a_miss_is_told_apart_by_whether_its_own_work_took_a_period():
    """A step that overran (1.5 periods) misses on its own; the next begins half a period late and
    misses by 0.2 periods with 0.7 of its own (carried); the third begins 0.2 late and is on time."""
    from tdscr_ctrl.rig.monitor import StepMonitor

    P = 0.01
    clock = {"t": 0.0}
    mon = StepMonitor(P, lambda: clock["t"], realtime=True, miss_streak_hold=5)
    t0 = 0.0
    for k, work in enumerate((1.5, 0.7, 0.5)):
        t0 = mon.begin(k, t0, k * P)
        clock["t"] += work * P
        for stage in ("read", "estimate", "mpc", "safety", "send", "record"):
            mon.mark(stage)
        mon.end()
    t = mon.summary()
    assert (t.misses, t.misses_carried) == (2, 1)
    assert "1 whose own work took a period or more, 1 begun late after a long step" in t.lines()[0]


def test_a_step_that_begins_late_holds_instead_of_missing_too(paper_model, short_plan, tmp_path):
    """late_start_hold_periods = 0.25: after a slow step (1.5 periods: missed) the next begins half a
    period late and holds (no MPC: it meets its deadline), counted, without an alarm; a step beginning
    0.2 periods late (after a 1.2-period step) still runs the MPC."""
    task, traj = short_plan
    rate = 100.0
    dt = 1.0 / rate
    slow, mild = {5, 15}, 25

    def delay(k):
        if k in slow:
            _VIRTUAL["drv"].spend(1.5 * dt)
        elif k == mild:
            _VIRTUAL["drv"].spend(1.2 * dt)

    res = follow_on(paper_model, task, traj, tmp_path, virtual_rig(late_start_hold_periods=0.25), rate, 0.4,
                    lambda m: SlowMPC(m, delay))
    t = res.run.timing
    status = list(res.run.status)
    late = [k for k, s in enumerate(status) if s == "hold:deadline: the step began late"]
    assert late == [k + 1 for k in sorted(slow)] and t.late_holds == len(slow)
    assert t.misses == len(slow) + 1  # the slow steps and the mild one; none of the held ones
    assert status[mild + 1] == "solved"
    assert not any("began late" in a for _, a in t.alarms)


def test_wall_clock_deadline_misses_are_counted(paper_model, short_plan, tmp_path):
    """On the wall clock (in-process plant): the steps made slow by 1.5 periods are missed, and counted."""
    task, traj = short_plan
    rate = 20.0
    slow = {6, 14}

    def delay(k):
        if k in slow:
            time.sleep(1.5 / rate)

    res = follow_on(paper_model, task, traj, tmp_path, ROOT / "rigs" / "simulated_realtime.toml", rate, 1.0,
                    lambda m: SlowMPC(m, delay))
    t = res.run.timing
    from tdscr_ctrl.recording.read import read_run

    assert t.steps >= 21 and t.misses >= len(slow)
    assert t.record_written + t.record_dropped == t.steps
    rec = res.recording
    assert Path(rec).exists()
    run = read_run(rec)  # the stage times and the misses read back, step by step
    assert run.has_timing.all() and int(run.missed.sum()) == t.misses
    assert np.isfinite(run.timing_ms[:, 1:3]).all() and (run.timing_ms[sorted(slow), 2] >= 1.5e3 / rate).all()


def test_wall_clock_and_simulated_time_loops_agree(paper_model, short_plan, tmp_path):
    """Same plant, same seed, same plan: the wall-clock run tracks like the simulated-time run
    (within the camera's noise: the two see different frames at different times)."""
    from tdscr_ctrl.tasks.path import score_path

    task, traj = short_plan
    rate = 20.0
    wall_rig = parse_rig({"driver": "tdscr_ctrl.rig.simulated:open_simulated", "realtime": True,
                          "settings": {"plant": str(PLANT), "clock": "wall"}, "deadline": {"miss_streak_hold": 10000}},
                         str(ROOT / "rigs" / "wall.toml"))
    sim = follow_on(paper_model, task, traj, tmp_path / "s", ROOT / "rigs" / "simulated.toml", rate, None)
    wall = follow_on(paper_model, task, traj, tmp_path / "w", wall_rig, rate, None)
    sc = scorer(task)
    out = []
    for r in (sim, wall):
        fol = np.array([p == "follow" for p in r.run.phase])
        tw = r.run.truth_world[fol]
        out.append(score_path(task, tw[:, :2], tw[:, 2], sc.blend_mm))
    assert len(sim.run.t_s) == len(wall.run.t_s)
    noise_mm = 0.1  # the default plant's camera, 1 sigma per axis
    assert out[0].inside_pct == out[1].inside_pct == 100.0
    assert abs(out[0].centre_mae_mm - out[1].centre_mae_mm) < noise_mm
    assert abs(out[0].centre_max_mm - out[1].centre_max_mm) < 3 * noise_mm
    assert sim.run.timing.misses == 0 and wall.run.timing.realtime


# ---- the socket rig: a device that stops answering, a lost device ----------------------------
@pytest.fixture
def device():
    from tdscr_ctrl.plant import load_plant
    from tdscr_ctrl.rig.device import start_in_thread

    plant = load_plant(PLANT, seed=SEED, control_rate_hz=500.0)
    dev, th = start_in_thread(plant, port=0, rate_hz=500.0, serve_forever=True, max_s=120.0)
    yield dev
    dev.stop.set()
    th.join(5.0)
    assert not th.is_alive()


def after_setpoints(device, n: int, action, timeout_s: float = 60.0) -> None:
    """Run ``action`` (in a thread) once the device has received ``n`` setpoints: the loop is running."""
    def wait():
        end = time.monotonic() + timeout_s
        while device.setpoints < n and time.monotonic() < end and not device.stop.is_set():
            time.sleep(0.005)
        action()

    threading.Thread(target=wait, daemon=True).start()


def socket_rig(port, abort_s=2.0):
    return parse_rig({"driver": "tdscr_ctrl.rig.socket_driver:open_socket", "realtime": True,
                      "settings": {"port": port, "connect_timeout_s": 10.0, "heartbeat_timeout_s": 0.3},
                      "deadline": {"fault_abort_s": abort_s, "miss_streak_hold": 1000}},
                     str(ROOT / "rigs" / "test_socket.toml"))


def test_a_device_that_stops_answering_holds_and_the_run_resumes(paper_model, short_plan, tmp_path, device):
    task, traj = short_plan
    after_setpoints(device, 40, lambda: device.pause(0.5))
    res = follow_on(paper_model, task, traj, tmp_path, socket_rig(device.port), 50.0, 2.5)
    t = res.run.timing
    status = list(res.run.status)
    held = [k for k, s in enumerate(status) if s == "hold:device fault (heartbeat)"]
    assert held, status
    assert any(s == "solved" for s in status[held[-1] + 1:])  # control resumed
    assert any("device fault: heartbeat" in a for _, a in t.alarms)
    assert any("cleared" in a for _, a in t.alarms)
    assert t.stop == "" and t.fault_holds == len(held)
    assert len(t.hold_latency_s) >= 1
    from tdscr_ctrl.recording.read import read_run

    run = read_run(res.recording)
    assert run is not None


def test_a_lost_device_ends_the_run_with_its_fault(paper_model, short_plan, tmp_path, device):
    from tdscr_ctrl.rig.faults import exit_code

    task, traj = short_plan
    after_setpoints(device, 30, device.stop.set)  # the device goes away and does not come back
    res = follow_on(paper_model, task, traj, tmp_path, socket_rig(device.port, abort_s=0.5), 50.0, 5.0)
    t = res.run.timing
    assert t.stop_kind == "connection" and exit_code(t.stop_kind) == 20
    assert t.steps < 5.0 * 50.0  # ended early
    assert res.run.status[-1].startswith("hold:device fault")
    from tdscr_ctrl.recording.read import read_run

    assert read_run(res.recording).status.startswith("fault: connection")  # the recording says how it ended


def test_a_repeated_encoder_reading_keeps_the_estimate(paper_model):
    """A real-time driver's read() may give the same reading twice (no new one from the device
    within a period): the filter keeps its estimate; a reading older than the last is unusable."""
    from tdscr_ctrl.estimation import TipEstimator, filter_settings_for
    from tdscr_ctrl.sensor_spec import SensorSpec
    from tdscr_ctrl.signals import EncoderState

    est = TipEstimator(paper_model, filter_settings_for(paper_model.desc, SensorSpec(), control_rate_hz=250.0))
    a = est.step(EncoderState(0.0, (0.5, 0.2)), [])
    b = est.step(EncoderState(0.0, (0.5, 0.2)), [])
    c = est.step(EncoderState(-0.004, (0.5, 0.2)), [])
    assert a.ok and b.ok and not c.ok
    np.testing.assert_allclose(b.pose, a.pose)



def test_a_dropped_connection_holds_and_the_loop_resumes_after_reconnect(paper_model, short_plan, tmp_path, device):
    """The device closes the connection (no bye) mid-run: the loop holds on the connection fault,
    the driver reconnects (a new hello clears it) and the loop controls again, in the same run."""
    task, traj = short_plan
    after_setpoints(device, 40, device.drop_connection)
    res = follow_on(paper_model, task, traj, tmp_path, socket_rig(device.port), 50.0, 2.5)
    t = res.run.timing
    status = list(res.run.status)
    held = [k for k, s in enumerate(status) if s == "hold:device fault (connection)"]
    assert held, status
    assert any(s == "solved" for s in status[held[-1] + 1:])  # control resumed after the reconnect
    assert any("device fault: connection" in a for _, a in t.alarms)
    assert any("cleared" in a and "connection" in a for _, a in t.alarms)
    assert t.stop == "" and t.fault_holds >= len(held)  # (under load a late heartbeat may hold too)
    assert device.connections >= 2  # it really reconnected


def test_closed_loop_api_runs_on_a_rig_file(paper_model, short_plan, tmp_path, device):
    """td.closed_loop(..., rig=RIG.toml): the run goes through the rig's driver (the socket device
    received its setpoints) on the wall clock, with deadline statistics and a scored path."""
    import tdscr_ctrl as td

    task, traj = short_plan
    rig = tmp_path / "socket.toml"
    rig.write_text('driver = "tdscr_ctrl.rig.socket_driver:open_socket"\nrealtime = true\n'
                   f'[settings]\nport = {device.port}\nconnect_timeout_s = 10.0\n'
                   '[deadline]\nmiss_streak_hold = 1000\n')
    before = device.setpoints
    res = td.closed_loop(paper_model, traj, task=task, rig=str(rig), duration_s=1.0, logs=tmp_path,
                         control_rate_hz=50.0, compile=False)
    t = res.follow.run.timing
    assert t.realtime and t.steps == res.steps >= 51
    assert device.setpoints - before >= res.steps  # every step's setpoint went to the device
    assert res.follow.plant_name == device.name
    assert np.all(np.isfinite(np.asarray(res.follow.run.truth_world)[-10:]))  # scored on the device's truth
    # the camera frames of the seconds between connecting and the clock's start are not the first step's
    # (dropped, counted: rig/session.py); it gets at most those of its own first period
    from tdscr_ctrl.recording.read import read_run

    assert t.camera_before_run >= 3  # (building the filter and the MPC after connecting takes > 0.1 s: 30 Hz frames)
    assert np.count_nonzero(np.asarray(read_run(res.follow.recording).camera_step) == 0) < t.camera_before_run


def test_miss_streaks_close_together_are_one_alarm_episode():
    """Streaks of missed deadlines less than episode_gap_s apart give one alarm (an overloaded
    machine: one alarm, not one per streak); a streak after a quiet second is a new episode."""
    from tdscr_ctrl.rig.monitor import StepMonitor

    dt = 0.01
    clock = [0.0]
    mon = StepMonitor(dt, lambda: clock[0], realtime=True, miss_streak_hold=2, episode_gap_s=1.0)
    late = {10, 11, 12, 21, 22, 23, 200, 201, 202}
    t0 = 0.0
    for k in range(260):
        clock[0] = t0 + k * dt  # each step starts on time
        t0 = mon.begin(k, t0, k * dt)
        for s in ("read", "estimate", "mpc", "safety"):
            mon.mark(s)
        clock[0] = t0 + (k + 1) * dt + (0.3 if k in late else -0.3) * dt  # the send is late or on time
        mon.mark("send")
        mon.mark("record")
        mon.end()
    t = mon.summary()
    assert t.misses == len(late) and t.longest_streak == 3
    assert t.streaks == 3 and t.streak_episodes == 2
    assert [k for k, a in t.alarms if a.startswith("deadline:")] == [12, 202]


def test_a_flapping_device_fault_is_one_alarm_episode():
    """A fault of the kind that cleared less than episode_gap_s ago holds again but raises no new
    alarm; one after a quiet second (or one that lasts episode_gap_s) is alarmed."""
    from tdscr_ctrl.rig.monitor import StepMonitor
    from tdscr_ctrl.rig.plugin import Fault

    dt = 0.01
    clock = [0.0]
    down = set(range(10, 13)) | set(range(15, 17)) | set(range(200, 203)) | set(range(220, 350))
    step = [0]
    mon = StepMonitor(dt, lambda: clock[0], realtime=True, fault_abort_s=100.0, episode_gap_s=1.0,
                      health=lambda: Fault("heartbeat", "late", clock[0]) if step[0] in down else None)
    t0 = 0.0
    for k in range(400):
        step[0] = k
        clock[0] = t0 + k * dt
        t0 = mon.begin(k, t0, k * dt)
        held = mon.hold_reason() is not None
        assert held == (k in down)
        for s in ("read", "estimate", "mpc", "safety", "send", "record"):
            mon.mark(s)
        mon.end()
    t = mon.summary()
    assert t.faults == 4 and t.fault_episodes == 3
    onsets = [k for k, a in t.alarms if a.startswith("device fault: heartbeat")]
    assert onsets == [10, 200, 320]  # 15: same episode as 10; 220: within 1 s of 203, alarmed once it lasts 1 s
    assert [k for k, a in t.alarms if "cleared" in a] == [13, 203, 350]


# ---- the safety layer's forward-clock check on a real-time rig ----------------------------------
class _WallBackend:
    """A backend on a settable clock (``t``) with a settable host monotonic clock (``host``):
    the drives hold still; ``host_clock`` is present only when ``wall`` (a real-time rig)."""

    def __init__(self, description, wall: bool):
        from tdscr_ctrl.signals import EncoderState

        self.description, self.t, self.host, self.sent = description, 0.0, 100.0, []
        self._enc = lambda: EncoderState(self.t, (0.0, 0.0), 0.0, 0.0)
        if wall:
            self.host_clock = lambda: self.host

    def send(self, sp):
        self.sent.append(sp)

    def read(self):
        return self._enc()

    def now(self):
        return self.t

    def wait_until(self, t_s):
        pass  # the test moves the clocks itself


def _late_loop_refusals(desc, wall: bool) -> tuple[list[str], list[str]]:
    """A loop at 250 Hz whose step takes 0.3 s (the clock runs on past its schedule, with the host's),
    then a backend clock that jumps 0.5 s while the host's advances 4 ms: the refusals of each part."""
    from tdscr_ctrl.actuator import SafeActuator, SafetySettings
    from tdscr_ctrl.signals import Setpoint

    b = _WallBackend(desc, wall)
    safe = SafeActuator(b, desc, settings=SafetySettings(model_checks=False, watchdog_timeout_s=10.0))
    sp = Setpoint((0.0, 0.0), 0.0, 0.0)
    late, jump = [], []
    for k in range(1, 4):  # on schedule
        b.t += 0.004
        b.host += 0.004
        safe.wait_until(0.004 * k)
        safe.send(sp)
    for _ in range(3):  # each step 0.3 s late: the schedule the loop waits for lags the clock
        b.t += 0.3
        b.host += 0.3
        safe.wait_until(safe._t_wait + 0.004)  # noqa: SLF001  (what the loop's re-based schedule asks)
        safe.read()
        safe.send(sp)
        late.append(safe.last_report.refused)
    b.t += 0.5  # the backend's clock jumps
    b.host += 0.004
    safe.send(sp)
    jump.append(safe.last_report.refused)
    b.t += 0.004
    b.host += 0.004
    safe.send(sp)  # and is followed from there
    jump.append(safe.last_report.refused)
    return late, jump


def test_a_late_real_time_loop_is_not_a_clock_jump_but_a_jump_against_the_host_clock_is(paper_desc):
    late, jump = _late_loop_refusals(paper_desc, wall=True)
    assert late == ["", "", ""]  # the clock ran ahead of the schedule with the host's: no refusal
    assert jump[0].startswith("clock:") and "host's monotonic clock" in jump[0]
    assert jump[1] == ""  # refused once, then followed
    # without a host clock (simulated time) the schedule is the judge: the same late loop is refused
    late_sim, _ = _late_loop_refusals(paper_desc, wall=False)
    assert all(r.startswith("clock:") for r in late_sim)


def test_a_real_time_rig_gives_the_safety_layer_the_host_clock(paper_desc):
    import time as _time

    from tdscr_ctrl.rig.session import RigSession

    rt = RigSession.open(virtual_rig(), control_rate_hz=100.0, description=paper_desc, seed=SEED)
    assert rt.backend.host_clock is _time.monotonic
    sim = RigSession.open(ROOT / "rigs" / "simulated.toml", control_rate_hz=100.0, description=paper_desc, seed=SEED)
    assert sim.backend.host_clock is None


def test_a_late_or_held_loop_slows_the_reference_never_jumps_it(paper_model, short_plan, tmp_path):
    """On a virtual clock: slow steps (misses, streak holds) and a stall that re-bases the schedule.
    The reference's time advances at most one period per step, and not at all on a held step;
    the run lasts a step longer for each held step and so reaches the reference's end
    (without the supervisor, whose slowing has its own extension)."""
    task, traj = short_plan
    rate = 100.0
    dt = 1.0 / rate
    slow = set(range(20, 32))  # 1.5 periods each: streaks of 3 misses, then a held step, and again

    def delay(k):
        if k in slow:
            _VIRTUAL["drv"].spend(1.5 * dt)
        elif k == 40:
            _VIRTUAL["drv"].spend(6.5 * dt)  # a stall: the next step re-bases the schedule

    res = follow_on(paper_model, task, traj, tmp_path, virtual_rig(), rate, 0.6, lambda m: SlowMPC(m, delay),
                    supervise=False)
    t_ref, status = np.asarray(res.run.t_ref_s), list(res.run.status)
    held = [k for k, s in enumerate(status[:-1]) if s.startswith("hold:deadline")]
    assert len(held) >= 2 and res.run.timing.slips >= 1
    d = np.diff(t_ref)
    assert np.all(d >= -1e-12) and np.all(d <= dt + 1e-12)  # never backwards, never more than a period
    np.testing.assert_allclose(d[held], 0.0, atol=1e-12)  # a held step: the reference waits for the catheter
    n_held = sum(s.startswith("hold:deadline") for s in status)
    assert len(status) == 61 + n_held and t_ref[-1] == pytest.approx(0.6, abs=1e-9)  # the whole reference ran
    # the reference's time stays on the grid of the reference table, (k - held) dt: every step's reference
    # came from it (rig/reference_cache.py)
    before = np.cumsum([0] + [s.startswith("hold:deadline") for s in status[:-1]])
    assert t_ref.tobytes() == np.array([(k - int(m)) * dt - 0.0 for k, m in enumerate(before)]).tobytes()
    assert res.run.timing.reference_table == (res.run.timing.steps, 0)


def test_a_re_based_schedule_keeps_the_control_period_of_the_clock_check(paper_desc):
    """A re-base (the loop's next wait comes a period plus the slip later) does not widen the
    schedule's period: a clock 0.5 s ahead of the schedule is still refused (10 periods of 4 ms,
    at least max_step_s 0.1 s), not licensed by the 0.3 s slip."""
    from tdscr_ctrl.actuator import SafeActuator, SafetySettings
    from tdscr_ctrl.signals import Setpoint

    b = _WallBackend(paper_desc, wall=False)  # simulated time: the schedule is the judge
    safe = SafeActuator(b, paper_desc, settings=SafetySettings(model_checks=False, watchdog_timeout_s=10.0))
    sp = Setpoint((0.0, 0.0), 0.0, 0.0)
    refused = []
    for k in range(1, 4):  # on schedule
        b.t += 0.004
        safe.wait_until(b.t)
        safe.send(sp)
        refused.append(safe.last_report.refused)
    b.t += 0.3 + 0.004  # a step 0.3 s late: the schedule re-based, the next wait is due now
    safe.wait_until(b.t)
    safe.send(sp)
    refused.append(safe.last_report.refused)
    assert refused == [""] * 4
    b.t += 0.5  # the clock jumps ahead of the schedule (the step after the re-base)
    safe.send(sp)
    assert safe.last_report.refused.startswith("clock:") and "control period 0.004 s" in safe.last_report.refused


_SEEN: list = []


def open_watched(settings, context):
    """The virtual-clock plant, noting at each wait the CPUs and the collector's freeze."""
    drv = open_virtual(settings, context)
    inner = drv.actuator.wait_until

    def wait_until(t_s):
        _SEEN.append((os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None, gc.get_freeze_count()))
        inner(t_s)

    drv.actuator.wait_until = wait_until
    return drv


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="Linux CPU affinity")
def test_a_real_time_run_is_pinned_and_frozen_only_while_it_runs(paper_model, short_plan, tmp_path):
    """A rig with control_cpus: every wait of the loop on those CPUs with the heap frozen; after the
    run the CPUs and the collector are as before; the summary says what the steps lost."""
    have = os.sched_getaffinity(0)
    one = min(have)
    rig = parse_rig({"driver": f"{__name__}:open_watched", "realtime": True,
                     "deadline": {"control_cpus": [one]}}, str(ROOT / "rigs" / "watched.toml"))
    task, traj = short_plan
    _SEEN.clear()
    res = follow_on(paper_model, task, traj, tmp_path, rig, 100.0, 0.1)
    assert len(_SEEN) >= 10
    assert all(cpus == {one} and frozen > 0 for cpus, frozen in _SEEN[1:]), _SEEN[:3]
    assert os.sched_getaffinity(0) == have and gc.get_freeze_count() == 0
    st = res.run.timing.stalls
    assert st and np.isfinite(st["cpu_s"][0]) and st["long"] >= 0


# ---- the reference table of a real-time run (rig/reference_cache.py) ----------------------------
def _sampler_and_look(model, task, traj, rate_hz):
    from tdscr_ctrl.loop import MPC, mpc_settings_for, path_reference

    mpc = MPC(model, mpc_settings_for(task, compile=False), control_rate_hz=rate_hz)
    return path_reference(task, traj), mpc.horizon_s + mpc.settings.lead_s


def _bits(a) -> bytes:
    a = np.asarray(a)
    return a.dtype.str.encode() + str(a.shape).encode() + a.tobytes()


def test_the_table_answers_every_step_as_the_sampler_does_bitwise(paper_model, short_plan):
    task, traj = short_plan
    rate_hz = 250.0
    sample, look = _sampler_and_look(paper_model, task, traj, rate_hz)
    queries = step_queries(traj.duration_s, 1.0 / rate_hz, look)
    assert len(queries) == int(np.floor(traj.duration_s * rate_hz + 1e-9)) + 1
    table = PrecomputedReference(sample, traj.dirs_at, queries)
    assert len(table) == len(queries)  # (no two steps ask the same times)
    for q in queries:
        ref, u = table(q.copy())
        ref0, u0 = sample(q.copy())
        assert _bits(ref) == _bits(ref0) and _bits(u) == _bits(u0)
        assert _bits(table.dirs_at(q.copy())) == _bits(traj.dirs_at(q))
    assert table.hits == len(queries) and table.misses == 0
    # the reference's time as the loop forms it for step k after m held steps, (k - m) dt - 0.0, is on the table
    k, m, dt = 40, 7, 1.0 / rate_hz
    assert _bits(table.dirs_at(((k - m) * dt - 0.0) + 1.0 * look)) == _bits(traj.dirs_at(queries[k - m]))
    assert table.hits == len(queries) + 1


def test_a_query_off_the_table_is_sampled_and_answers_are_copies(paper_model, short_plan):
    task, traj = short_plan
    sample, look = _sampler_and_look(paper_model, task, traj, 250.0)
    queries = step_queries(1.0, 0.004, look)
    table = PrecomputedReference(sample, traj.dirs_at, queries)
    off = queries[10] + 1e-6  # a slowed reference: other times
    ref, u = table(off)
    ref0, u0 = sample(off)
    assert _bits(ref) == _bits(ref0) and _bits(u) == _bits(u0)
    assert _bits(table.dirs_at(off)) == _bits(traj.dirs_at(off))
    assert table.misses == 1 and table.hits == 0
    got, _ = table(queries[3])
    got[:] = np.nan  # the loop's copy, not the table's
    assert np.all(np.isfinite(table(queries[3])[0]))
    assert np.all(np.isfinite(table(list(queries[3]))[0]))  # (another type: sampled)


def test_camera_frames_held_after_a_long_step_are_recorded_and_replayed_bit_for_bit(paper_model, short_plan, tmp_path):
    """A real-time step's camera frames are applied after its send (``camera_after_send``), but only with
    ``camera_idle_fraction`` of a period left; after a step made long on purpose (0.7 periods before its
    MPC) they wait for the next step's time, at most CAMERA_HOLD_MAX steps in a row. Which steps held is
    recorded (``StepTiming.camera_held``), so ``tdscr replay`` holds the same frames: bit for bit."""
    from tdscr_ctrl.recording.read import read_run
    from tdscr_ctrl.recording.replay import replay_run
    from tdscr_ctrl.rig.monitor import CAMERA_HOLD_MAX

    task, traj = short_plan
    rate = 100.0
    dt = 1.0 / rate
    long_steps = set(range(0, 60, 2)) | {31, 33, 35}  # (31..36 long in a row: the cap applies the frames)

    def delay(k):
        if k in long_steps:
            _VIRTUAL["drv"].spend(0.7 * dt)

    res = follow_on(paper_model, task, traj, tmp_path, virtual_rig(), rate, 0.6, lambda m: SlowMPC(m, delay))
    run = read_run(res.recording)
    assert run.filter_settings["camera_after_send"] is True
    held = np.flatnonzero(run.camera_held)
    assert len(held) == res.run.timing.camera_held >= 3 and res.run.timing.misses == 0
    assert set(held) <= long_steps  # (a short step's frames are applied in its own time)
    longest = max(len(list(g)) for _, g in itertools.groupby(run.camera_held) if _)
    assert longest <= CAMERA_HOLD_MAX
    for k in held:  # the held frames reached the estimate one step later than the others
        assert run.camera_used[k + 1] == 0
    rep = replay_run(run, write=False)
    assert rep.identical, rep.max_abs_diff


class BudgetHoldMPC(SlowMPC):
    """The real MPC, held on the steps ``held`` as a step with no time left for it is (budget_hold)."""

    def __init__(self, mpc, held):
        super().__init__(mpc, lambda k: None)
        self._held = held

    def step(self, **kw):
        if self.k in self._held:
            self.k += 1
            from tdscr_ctrl.mpc import ControlStep

            return ControlStep(np.asarray(kw["u_prev"], float).copy(), "hold:deadline: no time left for the MPC",
                               0, 0.0, 0.0, budget_hold=True)
        return super().step(**kw)


def test_a_step_held_for_want_of_time_makes_the_reference_wait(paper_model, short_plan, tmp_path):
    """A real-time step whose MPC had no time left holds the catheter for a period (``budget_hold``);
    the reference waits that period too (as for a deadline streak's hold), so that a controller the
    machine cannot keep up with follows the path slower instead of falling behind it."""
    task, traj = short_plan
    rate = 100.0
    held = set(range(10, 30))
    res = follow_on(paper_model, task, traj, tmp_path, virtual_rig(), rate, 0.6,
                    lambda m: BudgetHoldMPC(m, held), supervise=False)
    t_ref = np.asarray(res.run.t_ref_s)
    steps = np.arange(len(t_ref))
    assert np.all(np.diff(t_ref)[10:29] == 0.0)  # (the reference stood while the catheter did)
    np.testing.assert_allclose(t_ref[30:], (steps[30:] - len(held)) / rate, atol=1e-9)
    assert len(t_ref) == round(0.6 * rate) + 1 + len(held)  # the run lasts the held periods longer
