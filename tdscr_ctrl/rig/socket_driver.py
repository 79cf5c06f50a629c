"""The reference driver: an Actuator + Camera that talks the wire protocol (protocol.py) over TCP.

``rigs/hil_socket.toml`` opens it (``open_socket``). A receiver thread reads the device's
lines: each ``encoder`` and ``heartbeat`` stamp goes through clock discipline
(clock.ClockSync) so that what the loop and the filter see is in the host's time base
(wallclock.WallClock); ``camera`` frames become CameraSamples taken at the device stamp
mapped to host time, arriving when they were received. ``read()`` is the newest reading,
``poll(t)`` the frames received by ``t``, ``send`` writes a setpoint line, ``now`` and
``wait_until`` are the host's wall clock.

During a real-time run the receiver reads the socket while the loop sleeps between its
periods (rig/idle.py; what arrives while the loop computes waits at most GATE_WAIT_S in
the socket's buffer): its work then does not stretch the loop's steps. It reads once,
READ_AHEAD_S before the loop wakes, what came during the sleep (not at every packet).

Faults (``health()``, the loop holds while there is one): the connection is lost (EOF, a
socket error; the receiver reconnects every ``reconnect_s`` and a new ``hello`` clears
it), the device reports an ``error`` (cleared by a heartbeat with status "ok"), the
newest heartbeat is older than ``heartbeat_timeout_s`` (cleared by the next one). A
clock disagreement or a malformed line is an alarm (``alarms()``), not a hold.
"""

from __future__ import annotations

import math
import os
import select
import socket
import threading
from collections import Counter, deque

import numpy as np

from ..errors import DescriptionError, InputError
from ..sensor_spec import parse_sensor_spec
from ..signals import CameraSample, EncoderState, Setpoint
from . import protocol as P
from .clock import ClockSettings, ClockSync
from .plugin import Fault, RigContext, RigDriver
from .wallclock import WallClock

#: the receiver waits at most this long for the loop to sleep before it reads what came (s)
GATE_WAIT_S = 0.005
#: while the loop sleeps the receiver reads this long before the loop wakes (s): one read per period
#: takes what came during the sleep (the superseded encoder lines are not decoded)
READ_AHEAD_S = 0.0005
PORT_ENV = "TDSCR_DEVICE_PORT"  #: set: the device's port instead of the rig file's settings.port
_KEYS = {"host", "port", "connect_timeout_s", "heartbeat_timeout_s", "reconnect_s", "use_truth"}


class SocketDevice:
    """See the module docstring. Raises InputError when no device answers within ``connect_timeout_s``."""

    def __init__(self, host: str, port: int, *, description=None, connect_timeout_s: float = 10.0,
                 heartbeat_timeout_s: float = 0.2, reconnect_s: float = 0.2, clock: ClockSettings | None = None):
        self.host, self.port = host, int(port)
        self.description = description
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.reconnect_s = float(reconnect_s)
        self.clock = WallClock()
        self.sync = ClockSync(clock)
        self.counts: Counter[str] = Counter()
        self.device_name = ""
        self.device_rate_hz = math.nan
        self.device_sensors: dict | None = None
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._enc: EncoderState | None = None
        self._truth = None
        self._frames: deque[CameraSample] = deque()
        self._conn_fault: Fault | None = None
        self._dev_fault: Fault | None = None
        self._last_hb = math.nan
        self._alarms: list[str] = []
        self._seq = 0
        self._closed = threading.Event()
        self._got_first = threading.Event()
        self._gate = None  # rig.idle.IdleGate of a run: the receiver reads while the loop sleeps
        deadline = self.clock.now() + connect_timeout_s
        while not self._connect(timeout_s=max(0.05, deadline - self.clock.now())):  # the device may be starting
            if self.clock.now() >= deadline:
                break
            self._closed.wait(min(self.reconnect_s, max(0.0, deadline - self.clock.now())))
        if self._sock is None:
            raise InputError(f"no device answered at {host}:{port} within {connect_timeout_s:g} s "
                             f"(is 'python -m tdscr_ctrl.rig.device --port {port}' running?)")
        self._thread = threading.Thread(target=self._receive, name="tdscr-socket-driver", daemon=True)
        self._thread.start()
        if not self._got_first.wait(connect_timeout_s):
            self.close()
            raise InputError(f"the device at {host}:{port} sent no encoder reading within {connect_timeout_s:g} s")

    # ---- connection ---------------------------------------------------------------------------
    def _connect(self, timeout_s: float) -> bool:
        try:
            s = socket.create_connection((self.host, self.port), timeout=timeout_s)
        except OSError:
            return False
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.settimeout(1.0)
        try:
            s.sendall(P.encode(P.Hello(P.PROTOCOL_VERSION, "tdscr-ctrl")))
        except OSError:
            s.close()
            return False
        with self._send_lock:
            self._sock = s
        self.counts["connections"] += 1
        return True

    def _lost(self, why: str) -> None:
        with self._send_lock:
            s, self._sock = self._sock, None
        if s is not None:
            P.end_connection(s)
        with self._lock:
            if self._conn_fault is None:
                self._conn_fault = Fault("connection", f"{self.host}:{self.port}: {why}", self.clock.now())
                self.counts["connection_lost"] += 1

    def attach_idle_gate(self, gate) -> None:
        """Read the socket while the loop sleeps between its periods (rig/idle.py): what arrives
        while it computes waits in the socket's buffer, at most GATE_WAIT_S."""
        self._gate = gate

    def _receive(self) -> None:
        reader = P.LineReader()
        while not self._closed.is_set():
            g = self._gate
            if g is not None:
                g.wait(GATE_WAIT_S)
                left = g.time_left_s()  # the loop sleeps: read once, just before it wakes (fewer, fuller reads)
                if READ_AHEAD_S < left < 1.0:
                    self._closed.wait(left - READ_AHEAD_S)
            s = self._sock
            if s is None:
                if self._closed.wait(self.reconnect_s):
                    return
                if self._connect(timeout_s=self.reconnect_s):
                    reader = P.LineReader()
                continue
            try:
                r, _, _ = select.select([s], [], [], 0.05)
                if not r:
                    continue
                if g is not None and not g.is_open:  # the loop woke up meanwhile: read once it sleeps again
                    g.wait(GATE_WAIT_S)
                data = s.recv(65536)
            except (OSError, ValueError) as exc:
                self._lost(f"receive failed: {exc}")
                continue
            if not data:
                self._lost("the device closed the connection")
                continue
            t_host = self.clock.now()
            try:
                lines = reader.feed(data)
                skipped = 0
                if self.sync.ready:  # (until the clocks are related, every stamped line counts)
                    lines, skipped = P.newest_only(lines)
            except P.ProtocolError as exc:
                self._alarm(f"protocol: {exc}")
                continue
            if skipped:
                self.counts["superseded"] += skipped
            for line in lines:
                try:
                    self._handle(P.decode(line), t_host)
                except P.ProtocolError as exc:
                    self.counts["bad_lines"] += 1
                    self._alarm(f"protocol: {exc}")
                except Exception as exc:  # never let the receiver die silently: the loop would hold forever
                    self.counts["receiver_errors"] += 1
                    self._alarm(f"driver: {type(exc).__name__}: {exc} handling {line[:80]!r}")

    def _handle(self, m, t_host: float) -> None:
        if isinstance(m, P.EncoderMsg):
            self.sync.add(m.t_dev_s, t_host)
            with self._lock:
                # taken no later than received, and never before the previous reading (a re-fit of
                # the clocks must not make the filter's time run backwards)
                t_prev = self._enc.t_s if self._enc is not None else -math.inf
                t = min(max(self.sync.to_host(m.t_dev_s), t_prev), t_host)
                self._enc = EncoderState(t, m.q_mm, m.rot_deg, m.ins_mm)
            self.counts["encoder"] += 1
            if not self._got_first.is_set():
                self._got_first.set()
        elif isinstance(m, P.CameraMsg):
            t_taken = self.sync.to_host(m.t_taken_dev_s)
            if not math.isfinite(t_taken):  # no encoder or heartbeat stamp yet: the frame's time is unknown
                self.counts["camera_unstamped"] += 1
                return
            c = CameraSample(min(t_taken, t_host), t_host, m.x_mm, m.y_mm, m.phi_deg, m.valid)
            with self._lock:
                self._frames.append(c)
            self.counts["camera"] += 1
        elif isinstance(m, P.TruthMsg):
            self._truth = m
        elif isinstance(m, P.HeartbeatMsg):
            self.sync.add(m.t_dev_s, t_host)
            with self._lock:
                self._last_hb = t_host
                if m.status == "ok":
                    self._dev_fault = None
            self.counts["heartbeat"] += 1
        elif isinstance(m, P.ErrorMsg):
            with self._lock:
                self._dev_fault = Fault("device_error", f"{m.code}: {m.message}", t_host)
            self.counts["device_errors"] += 1
        elif isinstance(m, P.Hello):
            if m.protocol != P.PROTOCOL_VERSION:
                self._alarm(f"protocol: the device speaks version {m.protocol}, this host {P.PROTOCOL_VERSION}")
            self.device_name, self.device_rate_hz, self.device_sensors = m.name, m.rate_hz, m.sensors
            self.sync.reset()  # a new connection (maybe a restarted device): a new clock
            with self._lock:
                self._conn_fault = None
                self._last_hb = t_host
                self._frames.clear()
        for a in self.sync.take_alarms():
            self._alarm(a)

    def _alarm(self, text: str) -> None:
        with self._lock:
            self._alarms.append(text)

    # ---- Actuator ------------------------------------------------------------------------------
    def send(self, setpoint: Setpoint) -> None:
        self._seq += 1
        q = setpoint.q_mm
        line = P.encode_setpoint(self._seq, q[0], q[1], setpoint.rot_deg, setpoint.ins_mm)
        with self._send_lock:
            s = self._sock
            if s is None:
                self.counts["setpoints_unsent"] += 1
                return
            try:
                s.sendall(line)
                self.counts["setpoints"] += 1
                return
            except OSError as exc:
                why = f"send failed: {exc}"
        self._lost(why)
        self.counts["setpoints_unsent"] += 1

    def read(self) -> EncoderState:
        with self._lock:
            return self._enc

    def now(self) -> float:
        return self.clock.now()

    def wait_until(self, t_s: float) -> None:
        self.clock.sleep_until(t_s)

    # ---- Camera --------------------------------------------------------------------------------
    def poll(self, t_s: float) -> list[CameraSample]:
        out = []
        with self._lock:
            while self._frames and self._frames[0].t_arrival_s <= t_s:
                out.append(self._frames.popleft())
        return out

    # ---- rig --------------------------------------------------------------------------------------
    def health(self) -> Fault | None:
        now = self.clock.now()
        with self._lock:
            if self._conn_fault is not None:
                return self._conn_fault
            if self._dev_fault is not None:
                return self._dev_fault
            age = now - self._last_hb
            if age > self.heartbeat_timeout_s:
                return Fault("heartbeat", f"no heartbeat for {age:.3f} s (timeout {self.heartbeat_timeout_s:g} s)",
                             self._last_hb + self.heartbeat_timeout_s)
        return None

    def alarms(self) -> list[str]:
        with self._lock:
            out, self._alarms = self._alarms, []
        return out

    def close(self) -> None:
        if self._closed.is_set():
            return
        with self._send_lock:
            s = self._sock
            if s is not None:
                try:
                    s.sendall(P.encode(P.Bye()))
                except OSError:
                    pass
        self._closed.set()
        th = getattr(self, "_thread", None)
        if th is not None:
            th.join(2.0)
        with self._send_lock:
            s, self._sock = self._sock, None
        if s is not None:
            P.end_connection(s)


class SocketTruth:
    """The simulated device's truth (``truth`` messages), for scoring only; NaN before the first."""

    has_shape = False

    def __init__(self, dev: SocketDevice):
        self.dev = dev

    def now(self):
        m = self.dev._truth
        if m is None:
            return np.full(3, np.nan), np.full(4, np.nan), np.full(2, np.nan)
        return np.asarray(m.pose, float), np.asarray(m.drive, float), np.asarray(m.tension_N, float)

    def shape_mm(self):
        return None


def _positive(settings, key, default, path):
    v = settings.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
        raise DescriptionError(path, f"settings.{key}", f"must be a positive number, got {v!r}")
    return float(v)


def open_socket(settings: dict, context: RigContext) -> RigDriver:
    """Connect to the device of ``settings.host``:``settings.port`` (rigs/hil_socket.toml)."""
    path = context.rig.path
    for k in sorted(set(settings) - _KEYS):
        raise DescriptionError(path, f"settings.{k}", f"unknown key (allowed: {', '.join(sorted(_KEYS))})")
    if not context.rig.realtime:
        raise DescriptionError(path, "realtime", "a socket device runs in wall-clock time: realtime = true")
    host = settings.get("host", "127.0.0.1")
    if not isinstance(host, str):
        raise DescriptionError(path, "settings.host", f"must be a string, got {host!r}")
    port = settings.get("port")
    env = os.environ.get(PORT_ENV)
    if env:  # the port of this run's device (make demo-hil HIL_PORT=...), instead of the rig file's
        try:
            port = int(env)
        except ValueError:
            raise InputError(f"{PORT_ENV}={env!r} is not a port number") from None
    if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
        raise DescriptionError(path, "settings.port", f"must be a TCP port 1..65535, got {port!r}")
    dev = SocketDevice(host, port, description=context.description,
                       connect_timeout_s=_positive(settings, "connect_timeout_s", 10.0, path),
                       heartbeat_timeout_s=_positive(settings, "heartbeat_timeout_s", 0.2, path),
                       reconnect_s=_positive(settings, "reconnect_s", 0.2, path))
    sensors = None
    if dev.device_sensors is not None:
        sensors = parse_sensor_spec(dev.device_sensors.get("encoders"), dev.device_sensors.get("camera"),
                                    f"{host}:{port} hello")
    use_truth = settings.get("use_truth", True)
    return RigDriver(actuator=dev, camera=dev, sensors=sensors, truth=SocketTruth(dev) if use_truth else None,
                     name=dev.device_name or f"{host}:{port}", health=dev.health, alarms=dev.alarms, close=dev.close,
                     info={"device": dev.device_name, "address": f"{host}:{port}", "device_rate_hz": dev.device_rate_hz})
