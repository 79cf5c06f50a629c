"""The safety layer: limits hold for any input (hypothesis, NaN/inf included), reports, watchdog."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from tdscr_ctrl.actuator import Actuator, DirectionTracker, SafeActuator, SafetySettings
from tdscr_ctrl.conventions import MM_PER_M, directions_from_sequence
from tdscr_ctrl.errors import InputError
from tdscr_ctrl.model import build_model
from tdscr_ctrl.model.effects import effect
from tdscr_ctrl.signals import EncoderState, Setpoint

EPS = 1e-9
ROOT = Path(__file__).resolve().parents[1]


class FakeBackend:
    """A backend whose drives jump to the setpoint; it keeps everything it was sent."""

    def __init__(self, description, start=(0.0, 0.0, 0.0, 0.0)):
        self.description = description
        self.t = 0.0
        self.pos = np.asarray(start, dtype=float)
        self.sent: list[tuple[float, Setpoint]] = []

    def send(self, sp: Setpoint) -> None:
        self.sent.append((self.t, sp))
        self.pos = sp.as_array()

    def read(self) -> EncoderState:
        return EncoderState(self.t, (float(self.pos[0]), float(self.pos[1])), float(self.pos[2]), float(self.pos[3]))

    def now(self) -> float:
        return self.t

    def wait_until(self, t_s: float) -> None:
        self.t = max(self.t, t_s)


@pytest.fixture(scope="module")
def ideal_plant():
    from tdscr_ctrl.plant import load_plant

    return load_plant(ROOT / "models" / "plants" / "ideal.toml", control_rate_hz=1000.0)


@pytest.fixture(scope="module")
def tight_desc(paper_desc):
    """The paper prototype with tension limits low enough to bind inside the stroke."""
    return replace(paper_desc, limits=replace(paper_desc.limits, tension_N=(0.25, 0.12), ins_mm=(0.0, 20.0)))


def _box(safe: SafeActuator):
    return safe.lo, safe.hi


def test_fake_and_safe_are_actuators(paper_desc, paper_model):
    b = FakeBackend(paper_desc)
    assert isinstance(b, Actuator)
    assert isinstance(SafeActuator(b, paper_desc, model=paper_model), Actuator)


def test_direction_tracker_is_rule_8(paper_desc):
    rng = np.random.default_rng(3)
    q = np.cumsum(rng.choice([-0.3, 0.0, 0.0, 0.2], size=(60, 2)), axis=0)
    ref = directions_from_sequence(q, deadband_mm=1e-9)
    tr = DirectionTracker(2)
    got = np.array([tr.update(row) for row in q])
    np.testing.assert_array_equal(got, ref)


def test_geometric_limits_clip_and_name(paper_desc, paper_model):
    b = FakeBackend(paper_desc)
    safe = SafeActuator(b, paper_desc, model=paper_model)
    qb = paper_desc.q_bend_limit_mm()  # 3.665 mm: inside the 3.8 mm stroke, so it binds
    for k in range(1, 40):  # walk out slowly enough that only the range limits act
        b.wait_until(0.1 * k)
        safe.send(Setpoint((10.0, -10.0), rot_deg=500.0, ins_mm=-5.0))
    rep = safe.last_report
    assert rep.sent.q_mm[0] == pytest.approx(qb) and rep.sent.q_mm[1] == pytest.approx(-qb)
    assert rep.sent.rot_deg == paper_desc.limits.rot_deg[1]
    assert rep.sent.ins_mm == paper_desc.limits.ins_mm[0]
    assert {"q1_bend", "q2_bend", "rot_range", "ins_range"} <= set(rep.clipped)
    assert not rep.refused
    s = safe.summary()
    assert s.commands == 39 and s.clipped == 39 and s.by_limit["q1_bend"] == 39


def test_rate_limit_per_elapsed_time(paper_desc, paper_model):
    b = FakeBackend(paper_desc)
    safe = SafeActuator(b, paper_desc, model=paper_model)
    b.wait_until(0.01)
    safe.send(Setpoint((1.0, 0.02)))
    rate = paper_desc.limits.q_rate_mm_s
    assert safe.last_report.sent.q_mm[0] == pytest.approx(rate * 0.01)
    assert safe.last_report.sent.q_mm[1] == pytest.approx(0.02)  # below its rate step: untouched
    assert safe.last_report.clipped == ("q1_rate",)
    # after a long pause the step is capped at max_step_s, not the whole pause
    b.wait_until(0.03)
    safe.send(Setpoint((0.05, 0.02)))  # un-clipped: resets the watchdog
    b.wait_until(10.0)
    safe.send(Setpoint((3.0, 0.02)))
    assert safe.last_report.sent.q_mm[0] == pytest.approx(0.05 + rate * safe.settings.max_step_s)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_is_refused_and_held(paper_desc, paper_model, bad):
    b = FakeBackend(paper_desc)
    safe = SafeActuator(b, paper_desc, model=paper_model)
    b.wait_until(0.05)
    safe.send(Setpoint((0.1, 0.1)))
    good = safe.last_report.sent
    for sp in (Setpoint((bad, 0.0)), Setpoint((0.0, 0.0), rot_deg=bad), Setpoint((0.0, 0.0), ins_mm=bad)):
        b.wait_until(b.t + 0.01)
        safe.send(sp)
        rep = safe.last_report
        assert rep.refused.startswith("non-finite") and rep.sent == good
        assert b.sent[-1][1] == good  # the backend was told to hold
    assert safe.summary().refused == 3


def test_tension_limit_through_the_model(tight_desc, paper_model):
    b = FakeBackend(tight_desc)
    safe = SafeActuator(b, tight_desc, model=paper_model)
    for k in range(1, 120):  # ramp q1 towards 3.5 mm at the rate limit
        b.wait_until(0.01 * k)
        safe.send(Setpoint((3.5, 0.0)))
    rep = safe.last_report
    assert "T1_tension" in rep.clipped
    q = np.array(rep.sent.q_mm) / MM_PER_M
    _, T, _, _, _ = paper_model.fk(q, [1, 1], paper_model.p_nominal)
    T1 = float(np.asarray(T)[0, 0])
    assert T1 <= 0.25 + 1e-9
    assert T1 > 0.25 * (1 - 1e-2)  # it stops at the limit, not far before it
    assert rep.sent.q_mm[0] < 3.5


@pytest.fixture(scope="module")
def coupled(paper_desc):
    desc = paper_desc.with_effects((effect("coupling", mm_per_N=0.3),), name="coupled")
    return desc, build_model(desc)


def test_bending_limit_through_the_model_with_coupling(coupled):
    """Coupling adds c*T2 to segment I: at q1 = D0*theta_max it bends beyond 150 deg unless clipped."""
    desc, model = coupled
    b = FakeBackend(desc)
    safe = SafeActuator(b, desc, model=model)
    qb = desc.q_bend_limit_mm()
    for k in range(1, 200):
        b.wait_until(0.01 * k)
        safe.send(Setpoint((qb, 3.0)))
    rep = safe.last_report
    assert "bend1_model" in rep.clipped
    q = np.array(rep.sent.q_mm) / MM_PER_M
    total = np.degrees(np.asarray(model.fk(q, [1, 1], model.p_nominal)[3]).ravel())
    assert total[0] <= 150.0 + 1e-6 and total[0] > 149.5
    assert rep.sent.q_mm[0] < qb - 0.05  # the model tightened the geometric limit


setpoint_value = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(min_value=-5.0, max_value=5.0),
    st.sampled_from([-1e3, 1e3]),  # far beyond the limits: pushes into them
)
elapsed = st.one_of(st.sampled_from([0.0, 0.01, 0.1, 0.3]), st.floats(0.0, 0.3))
command = st.tuples(setpoint_value, setpoint_value, setpoint_value, setpoint_value, elapsed)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cmds=st.lists(command, min_size=1, max_size=12))
@example(cmds=[(1e3, -1e3, 0.0, 0.0, 0.1)] * 6 + [(math.nan, 0.0, 0.0, 0.0, 0.1), (-1e3, 1e3, 0.0, 0.0, 0.3)])
def test_sent_commands_never_exceed_limits(tight_desc, paper_model, cmds):
    b = FakeBackend(tight_desc)
    safe = SafeActuator(b, tight_desc, model=paper_model)
    lo, hi = _box(safe)
    rate = safe.rate
    prev_t, prev = 0.0, np.zeros(4)
    for q1, q2, rot, ins, dt in cmds:
        b.wait_until(b.t + dt)
        safe.send(Setpoint((q1, q2), rot, ins))
        t, sp = b.sent[-1]
        a = sp.as_array()
        assert np.all(np.isfinite(a))
        assert np.all(a >= lo - EPS) and np.all(a <= hi + EPS)
        allowed = rate * min(t - prev_t, safe.settings.max_step_s)
        assert np.all(np.abs(a - prev) <= allowed + EPS), (a, prev, allowed)
        if not np.all(np.isfinite([q1, q2, rot, ins])):
            assert safe.last_report.refused and np.array_equal(a, prev)
        else:
            prev_t = t
        prev = a
    # the tension and bending limits hold through the model along the whole sequence,
    # with the directions the sequence itself implies (CONVENTIONS rule 8)
    qs = np.array([sp.q_mm for _, sp in b.sent])
    dirs = directions_from_sequence(qs, deadband_mm=1e-9)
    out = paper_model.tip_pose(qs, dirs)
    assert np.all(np.abs(out["T_N"]) <= np.array(tight_desc.limits.tension_N) * (1 + 1e-9))
    assert np.all(np.abs(out["total_angle_deg"]) <= tight_desc.bending_limit_deg + 1e-6)


def test_watchdog_holds_the_simulated_catheter(ideal_plant):
    plant = ideal_plant
    plant.reset()
    safe = SafeActuator(plant.actuator, plant.nominal, model=plant.nominal_model,
                        settings=SafetySettings(watchdog_timeout_s=0.01))  # shorter than the servo lag settles
    t, dt = 0.0, plant.dt_s
    for _ in range(300):  # ramp q1 at 4 mm/s for 0.3 s
        t += dt
        safe.send(Setpoint((4.0 * t, 0.0)))
        safe.wait_until(t)
    last_cmd = safe.held_setpoint.q_mm[0]
    lag = last_cmd - plant.drive_positions()[0]
    assert lag > 0.05  # the servo lags the setpoint: without a hold it would keep moving
    safe.wait_until(t + 2.0)  # commands stop
    rep = safe.last_report
    assert rep.refused.startswith("watchdog") and safe.holding
    assert safe.summary().watchdog_holds == 1
    held = rep.sent.q_mm[0]
    assert held < last_cmd - 0.02  # it holds where the catheter was at the timeout, not where it was going
    assert abs(plant.drive_positions()[0] - held) < 1e-3  # and the drive stopped there
    enc = safe.read()
    assert abs(enc.q_mm[0] - held) <= 0.0005 + 1e-12
    # the next valid command resumes, rate-limited from the hold (the elapsed time is capped)
    safe.send(Setpoint((3.0, 0.0)))
    assert not safe.holding
    step = plant.nominal.limits.q_rate_mm_s * safe.settings.max_step_s
    assert safe.last_report.sent.q_mm[0] == pytest.approx(held + step)
    assert "q1_rate" in safe.last_report.clipped


def test_start_outside_the_box_is_pulled_in(paper_desc, paper_model):
    b = FakeBackend(paper_desc, start=(3.9, -3.9, 0.0, 0.0))
    safe = SafeActuator(b, paper_desc, model=paper_model)
    lo, hi = _box(safe)
    assert np.all(safe.held_setpoint.as_array() <= hi) and np.all(safe.held_setpoint.as_array() >= lo)
    b.wait_until(0.01)
    safe.send(Setpoint((3.9, -3.9)))
    assert abs(b.sent[-1][1].q_mm[0]) <= hi[0] + EPS


def test_settings_and_inputs_are_checked(paper_desc, paper_model):
    with pytest.raises(InputError):
        SafetySettings(watchdog_timeout_s=0.0)
    with pytest.raises(InputError):
        SafetySettings(max_step_s=math.nan)
    b = FakeBackend(paper_desc)
    safe = SafeActuator(b, paper_desc, model=paper_model)
    safe.send("q1 = 2")  # not a Setpoint: refused, held
    assert safe.last_report.refused.startswith("not a setpoint")
    with pytest.raises(InputError):  # a broken encoder at start: no position to hold
        SafeActuator(FakeBackend(paper_desc, start=(math.nan, 0.0, 0.0, 0.0)), paper_desc, model=paper_model)


def test_model_boxes_agree_with_the_line_search(tight_desc, paper_model):
    """The per-tendon boxes (separable model) and the general line search give the same limits."""
    out = []
    for boxes in (True, False):
        b = FakeBackend(tight_desc)
        safe = SafeActuator(b, tight_desc, model=paper_model, settings=SafetySettings(separable_boxes=boxes))
        assert (safe._boxes is not None) == boxes
        for k in range(1, 160):
            b.wait_until(0.01 * k)
            safe.send(Setpoint((3.0 * math.sin(0.02 * k), -3.0 * math.sin(0.03 * k))))
        out.append(np.array([sp.q_mm for _, sp in b.sent]))
    np.testing.assert_allclose(out[0], out[1], atol=2e-3)
    assert np.abs(out[0]).max(axis=0).min() < 3.0 * 0.9  # the tension limits were active


near_limit = st.one_of(st.sampled_from([-3.6, -3.4, 3.4, 3.6]), st.floats(-3.6, 3.6))
start_q = st.tuples(near_limit, near_limit)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(start=start_q, cmds=st.lists(command, min_size=1, max_size=8))
@example(start=(3.4, 3.4), cmds=[(1e3, 1e3, 0.0, 0.0, 0.1)] * 3)  # coupling bends segment I past 150 deg
def test_limits_hold_through_a_coupled_model(coupled, start, cmds):
    """The general path (coupling: no per-tendon boxes) keeps the model's limits too,
    from any start inside them (the start drawn near the limits, where it matters)."""
    desc, model = coupled
    q0 = np.array(start)
    out0 = model.tip_pose(q0, np.where(q0 < 0, -1, 1))
    assume(np.all(np.abs(out0["total_angle_deg"]) <= desc.bending_limit_deg))
    b = FakeBackend(desc, start=(start[0], start[1], 0.0, 0.0))
    safe = SafeActuator(b, desc, model=model)
    assert safe._boxes is None
    for q1, q2, rot, ins, dt in cmds:
        b.wait_until(b.t + dt)
        safe.send(Setpoint((q1, q2), rot, ins))
        a = b.sent[-1][1].as_array()
        assert np.all(np.isfinite(a)) and np.all(a >= safe.lo - EPS) and np.all(a <= safe.hi + EPS)
    qs = np.array([q0] + [sp.q_mm for _, sp in b.sent])
    out = model.tip_pose(qs, directions_from_sequence(qs, deadband_mm=1e-9))
    assert np.all(np.abs(out["T_N"]) <= np.array(desc.limits.tension_N) * (1 + 1e-9))
    assert np.all(np.abs(out["total_angle_deg"]) <= desc.bending_limit_deg + 1e-6)


# ---- backends that lie: glitching encoders, broken clocks, a send that raises ----------------
class FaultyBackend(FakeBackend):
    """A backend whose drives follow the setpoint with a lag, and whose sensors and clock fail
    as a schedule says: per step, (glitch the encoder read by this many mm, clock fault
    "nan"/"back"/"", raise on send). It keeps every setpoint it accepted with the TRUE time."""

    def __init__(self, description, schedule):
        super().__init__(description)
        self.schedule = list(schedule)
        self.k = 0

    def _fault(self):
        return self.schedule[min(self.k, len(self.schedule) - 1)]

    def send(self, sp: Setpoint) -> None:
        if self._fault()[2]:
            raise RuntimeError("drive bus timeout")
        self.sent.append((self.t, sp))
        self.target = sp.as_array()

    def read(self) -> EncoderState:
        glitch = self._fault()[0]
        p = self.pos.copy()
        p[int(abs(glitch) * 10) % 2] += glitch  # a glitch on q1 or q2
        return EncoderState(self.t, (float(p[0]), float(p[1])), float(p[2]), float(p[3]))

    def now(self) -> float:
        c = self._fault()[1]
        return math.nan if c == "nan" else (self.t - 0.5 if c == "back" else self.t)

    def wait_until(self, t_s: float) -> None:
        if math.isfinite(t_s) and t_s > self.t:
            target = getattr(self, "target", self.pos)
            self.pos = self.pos + 0.7 * (target - self.pos)  # a lagging drive
            self.t = t_s
        self.k += 1


fault_step = st.tuples(
    st.one_of(st.just(0.0), st.just(0.0), st.sampled_from([3.6, -3.6, 0.8, -0.05, 150.0])),  # encoder glitch, mm
    st.sampled_from(["", "", "", "nan", "back"]),  # clock fault
    st.sampled_from([False] * 15 + [True]),  # the send raises
)


def _check_sent(backend, safe, desc, model):
    """Every setpoint the backend accepted: finite, in the box, rate-limited on the TRUE clock, inside the
    model's tension and bending limits with the directions the sequence implies. Returns the violations."""
    bad = 0
    prev_t, prev = 0.0, np.zeros(4)
    for t, sp in backend.sent:
        a = sp.as_array()
        allowed = safe.rate * min(t - prev_t, safe.settings.max_step_s)
        ok = (np.all(np.isfinite(a)) and np.all(a >= safe.lo - EPS) and np.all(a <= safe.hi + EPS)
              and np.all(np.abs(a - prev) <= allowed + EPS))
        bad += int(not ok)
        if not np.array_equal(a, prev):
            prev_t = t
        prev = a
    if backend.sent:
        qs = np.array([sp.q_mm for _, sp in backend.sent])
        out = model.tip_pose(qs, directions_from_sequence(qs, deadband_mm=1e-9))
        bad += int(np.sum(np.any(np.abs(out["T_N"]) > np.array(desc.limits.tension_N) * (1 + 1e-9), axis=1)))
        bad += int(np.sum(np.any(np.abs(out["total_angle_deg"]) > desc.bending_limit_deg + 1e-6, axis=1)))
    return bad


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cmds=st.lists(st.tuples(command, fault_step), min_size=1, max_size=25))
@example(cmds=[((1e3, -1e3, 0.0, 0.0, 0.01), (0.0, "", False))] * 20
         + [((1e3, 1e3, 0.0, 0.0, 0.01), (3.6, "", False)), ((1e3, 1e3, 0.0, 0.0, 0.2), (-3.6, "nan", False))])
@example(cmds=[((0.0, 0.0, 0.0, 0.0, 0.0), (0.0, "", False)), ((0.0, 0.0, 0.0, 1.0, 0.3), (0.0, "", False)),
               ((0.0, 0.0, 0.0, 0.0, 0.3), (0.0, "", False)), ((0.0, 0.0, 0.0, 0.0, 0.0), (0.0, "nan", False)),
               ((0.0, 0.0, 0.0, 0.0, 0.0), (0.0, "back", False)), ((0.0, 0.0, 0.0, 0.0, 0.0), (0.0, "", False))])
def test_faulty_backends_never_get_a_setpoint_outside_the_limits(tight_desc, paper_model, cmds):
    """The prior layer held at 'whatever the encoders report' and let a NaN clock disable the rate limit."""
    from tdscr_ctrl.errors import ActuatorError

    b = FaultyBackend(tight_desc, [(0.0, "", False)] + [f for _, f in cmds])  # a sane start
    safe = SafeActuator(b, tight_desc, model=paper_model, settings=SafetySettings(watchdog_timeout_s=0.05))
    b.k = 1
    for (q1, q2, rot, ins, dt), _ in cmds:
        try:
            safe.read()
            safe.send(Setpoint((q1, q2), rot, ins))
            safe.wait_until(b.t + max(dt, 1e-3))
        except ActuatorError:
            assert safe.fault.startswith("backend")
            b.wait_until(b.t + max(dt, 1e-3))
    assert _check_sent(b, safe, tight_desc, paper_model) == 0


def test_each_fault_is_refused_with_its_name(paper_desc, paper_model):
    from tdscr_ctrl.errors import ActuatorError

    sched = [(0.0, "", False)] * 3 + [(0.0, "nan", False), (0.0, "back", False), (3.6, "", False),
                                      (0.0, "", False), (0.0, "", True), (0.0, "", False)]
    b = FaultyBackend(paper_desc, sched)
    safe = SafeActuator(b, paper_desc, model=paper_model)
    seen = []
    for k in range(len(sched)):
        safe.read()
        try:
            safe.send(Setpoint((0.1 * k, 0.0)))
        except ActuatorError:
            seen.append("raised")
        else:
            seen.append(safe.last_report.refused.split(":")[0])
        b.wait_until(b.t + 0.01)
    assert seen == ["", "", "", "clock", "clock", "encoders", "", "raised", "backend"]
    n_sent = len(b.sent)
    safe.send(Setpoint((0.0, 0.0)))  # after a failed send the backend is never called again
    assert len(b.sent) == n_sent and safe.summary().by_refusal["clock"] == 2


def test_watchdog_holds_within_a_rate_step_when_the_encoders_glitch(paper_desc, paper_model):
    """The prior watchdog sent the glitching reading itself (a 3.6 mm jump one step after 0.1 mm)."""
    sched = [(0.0, "", False)] * 5 + [(3.6, "", False)] * 30
    b = FaultyBackend(paper_desc, sched)
    safe = SafeActuator(b, paper_desc, model=paper_model)
    for _ in range(5):
        safe.read()
        safe.send(Setpoint((0.1, 0.0)))
        safe.wait_until(b.t + 0.004)
    last = safe.held_setpoint.as_array()
    safe.wait_until(b.t + 1.0)  # commands stop while the encoders read 3.6 mm too far
    assert safe.holding and "last safe setpoint" in safe.last_report.refused
    np.testing.assert_array_equal(b.sent[-1][1].as_array(), last)
    assert _check_sent(b, safe, paper_desc, paper_model) == 0
