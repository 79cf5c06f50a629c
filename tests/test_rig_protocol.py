"""The wire protocol (round trips, refusals), clock discipline, and the socket driver against the simulated device."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from tdscr_ctrl.rig import protocol as P

MESSAGES = [
    P.Hello(1, "tdscr-ctrl"),
    P.Hello(1, "dev", 12.5, 1000.0, {"encoders": {"resolution_mm": 0.001}, "camera": {"rate_hz": 30.0}}),
    P.SetpointMsg(7, (0.123456789012345, -1.5), 10.0, 2.25),
    P.EncoderMsg(3.0000001, (0.001, 0.002), 0.0, 12.0),
    P.CameraMsg(2.5, 1.0, 60.123, -12.5, True),
    P.HeartbeatMsg(4),
    P.HeartbeatMsg(5, 9.75, "error"),
    P.ErrorMsg(1.0, "encoder", "encoder 2 lost counts"),
    P.TruthMsg(1.0, (1.0, 2.0, 3.0), (0.1, 0.2, 0.0, 5.0), (0.3, 0.4)),
    P.Bye(),
]


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_every_message_round_trips_exactly(msg):
    line = P.encode(msg)
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    assert P.decode(line) == msg


def test_non_finite_numbers_travel_as_null():
    line = P.encode(P.CameraMsg(1.0, math.nan, math.nan, math.nan, False))
    assert b"null" in line and b"NaN" not in line
    back = P.decode(line)
    assert not back.valid and math.isnan(back.x_mm)


def test_the_setpoint_and_encoder_fast_paths_write_the_bytes_of_encode():
    rng = np.random.default_rng(5)
    specials = [0.0, -0.0, math.nan, math.inf, -math.inf, 1e308, -1e-320, 5e-324, 0.1, 1 / 3, 123456789.123, -3.665]
    values = specials + list(rng.normal(0.0, 2.0, 200)) + list(10.0 ** rng.uniform(-12, 12, 100))
    finite = [v for v in values if math.isfinite(v)]
    for i in range(400):
        seq = int(rng.integers(0, 2**40))
        q1, q2, rot, ins = (values[int(j)] for j in rng.integers(0, len(values), 4))
        assert P.encode_setpoint(seq, np.float64(q1), q2, rot, ins) == \
            P.encode(P.SetpointMsg(seq, (q1, q2), rot, ins)), (seq, q1, q2, rot, ins)
        t = abs(finite[int(rng.integers(0, len(finite)))])  # (a stamp is always a number)
        assert P.encode_encoder(t, q1, np.float64(q2), rot, ins) == \
            P.encode(P.EncoderMsg(t, (q1, q2), rot, ins)), (t, q1, q2, rot, ins)
    with pytest.raises(ValueError):  # a stamp that is not a number is refused as encode refuses it
        P.encode_encoder(math.nan, 0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("line, what", [
    (b"not json", "not JSON"),
    (b"[1, 2]", "JSON object"),
    (b'{"type": "warp"}', "unknown message type"),
    (b'{"type": "setpoint", "seq": 1, "q_mm": [1], "rot_deg": 0, "ins_mm": 0}', "q_mm"),
    (b'{"type": "encoder", "q_mm": [1, 2], "rot_deg": 0, "ins_mm": 0}', "t_dev_s"),
    (b'{"type": "camera", "t_taken_dev_s": 1, "x_mm": 1, "y_mm": 1, "phi_deg": 1, "valid": 1}', "valid"),
    (b'{"type": "heartbeat", "seq": 1, "t_dev_s": 1, "status": "fine"}', "status"),
    (b'{"type": "setpoint", "seq": true, "q_mm": [1, 2], "rot_deg": 0, "ins_mm": 0}', "seq"),
])
def test_malformed_lines_are_protocol_errors(line, what):
    with pytest.raises(P.ProtocolError, match=what):
        P.decode(line)


def test_line_reader_splits_a_stream_at_any_boundary():
    stream = b"".join(P.encode(m) for m in MESSAGES)
    for cut in (1, 7, 64):
        r = P.LineReader()
        lines = []
        for i in range(0, len(stream), cut):
            lines += r.feed(stream[i:i + cut])
        assert [P.decode(ln) for ln in lines] == MESSAGES


def test_clock_sync_recovers_offset_and_drift_from_the_delay_envelope():
    from tdscr_ctrl.rig.clock import ClockSync

    rng = np.random.default_rng(5)
    off_s, drift = 123.4, 80e-6  # device = (1 + drift) host + offset
    cs = ClockSync()
    errs = []
    for i in range(15000):  # 15 s of 1 kHz readings, delays 0.1 ms + exponential(0.5 ms), a few slow ones
        host_sent = i * 1e-3
        d = (1 + drift) * host_sent + off_s
        delay = 1e-4 + rng.exponential(5e-4) + (0.02 if i % 997 == 0 else 0.0)
        delay += 0.05 if 3000 <= i < 4000 else 0.0  # a second in which every pair is late (a starved receiver)
        cs.add(d, host_sent + delay)
        if i > 6000:
            errs.append(cs.to_host(d) - host_sent)
    assert cs.disagreements == 0
    assert cs.drift == pytest.approx(-drift / (1 + drift), abs=5e-6)
    errs = np.array(errs)
    assert np.all(errs > 0.0) and np.all(errs < 3e-4)  # within the smallest delays, never ahead of the truth


def test_clock_sync_flags_a_stepped_device_clock_and_follows_it():
    from tdscr_ctrl.rig.clock import ClockSync

    cs = ClockSync()
    for i in range(6000):
        cs.add(i * 1e-3 + 50.0, i * 1e-3 + 2e-4)
    assert cs.disagreements == 0
    for i in range(6000, 7000):  # the device clock jumps 0.5 s forward
        cs.add(i * 1e-3 + 50.5, i * 1e-3 + 2e-4)
    assert cs.disagreements == 1 and "clock" in cs.take_alarms()[0]
    assert cs.to_host(6999e-3 + 50.5) == pytest.approx(6999e-3, abs=1e-3)


@pytest.fixture
def device():
    from tdscr_ctrl.plant import load_plant
    from tdscr_ctrl.rig.device import start_in_thread

    plant = load_plant("models/plants/default.toml", seed=3, control_rate_hz=500.0)
    dev, th = start_in_thread(plant, port=0, rate_hz=500.0, clock_offset_s=1000.0, serve_forever=True, max_s=60.0)
    yield dev
    dev.stop.set()
    th.join(5.0)
    assert not th.is_alive()


def wait_for(cond, timeout_s=5.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return False


def test_socket_driver_against_the_simulated_device(device):
    from tdscr_ctrl.rig.socket_driver import SocketDevice
    from tdscr_ctrl.signals import Setpoint

    d = SocketDevice("127.0.0.1", device.port, connect_timeout_s=10.0)
    try:
        assert d.device_sensors["camera"]["rate_hz"] == 30.0 and d.health() is None
        e0 = d.read()
        assert abs(e0.t_s - d.now()) < 0.5  # device stamps arrive in host time (the device clock is 1000 s off)
        d.send(Setpoint((0.3, 0.1), 0.0, 2.0))
        assert wait_for(lambda: d.read().q_mm[0] > 0.25 and d.read().ins_mm > 1.9)
        assert wait_for(lambda: len(d.poll(d.now())) > 0)  # camera frames come through
        # a device that stops answering: the heartbeat goes stale
        device.pause(0.6)
        assert wait_for(lambda: d.health() is not None and d.health().kind == "heartbeat", 3.0)
        assert wait_for(lambda: d.health() is None, 5.0)
        # a device error holds until a heartbeat says ok again
        device.inject_error("overcurrent", "drive 1 overcurrent", 0.3)
        assert wait_for(lambda: d.health() is not None and d.health().kind == "device_error", 3.0)
        assert "overcurrent" in d.health().message
        assert wait_for(lambda: d.health() is None, 5.0)
        # a lost connection, then the driver reconnects by itself
        device.drop_connection()
        assert wait_for(lambda: d.health() is not None and d.health().kind == "connection", 3.0)
        assert wait_for(lambda: d.health() is None, 5.0)
        assert d.counts["connections"] == 2 and device.connections == 2
    finally:
        d.close()


def test_no_device_is_a_one_line_error():
    import socket

    from tdscr_ctrl.errors import InputError
    from tdscr_ctrl.rig.socket_driver import SocketDevice

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    with pytest.raises(InputError, match=f"no device answered at 127.0.0.1:{port}"):
        SocketDevice("127.0.0.1", port, connect_timeout_s=0.5)
