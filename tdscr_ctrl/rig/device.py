"""A simulated device: the simulated plant behind the wire protocol, in wall-clock time.

``python -m tdscr_ctrl.rig.device --plant models/plants/default.toml --port 7700`` listens
on 127.0.0.1 (one host at a time) and, every tick of ``--rate-hz`` of the wall clock,
brings the plant to the present (integrated at ``--plant-rate-hz``), applies the setpoints that came, and sends an
``encoder`` reading stamped with its own clock, the ``camera`` frames that became
available (after the camera's latency), ``--truth-hz`` times a second the simulation's
``truth`` (scoring only; a model evaluation per message while the catheter moves) and,
every ``--heartbeat-s``, a ``heartbeat``. Its clock runs ``(1 + drift) t + offset`` of the
plant's time (``--clock-offset-s``, ``--clock-drift-ppm``: what clock discipline has to
undo). A non-finite or malformed setpoint is answered with an ``error`` (the device holds
until the next good one). Without a setpoint for ``--watchdog-s`` the device holds its
drives where they are, as a bench controller would. A host that says ``bye`` ends the
process (``--serve-forever`` keeps it for the next host); ``--max-s`` bounds its life.
A dropped connection (no ``bye``) leaves the plant running for a reconnect.
"""

from __future__ import annotations

import argparse
import math
import select
import socket
import sys
import threading
import time

import numpy as np

from ..errors import TdscrError
from ..plant import load_plant
from ..sensor_spec import sensor_spec_to_tables
from ..signals import Setpoint
from . import protocol as P
from .priority import pin, raise_priority

DEFAULT_RATE_HZ = 500.0  #: encoder readings per second (the device's tick)
DEFAULT_PLANT_RATE_HZ = 250.0  #: the plant's integration step (as the simulated-time loop at 250 Hz)
DEFAULT_TRUTH_HZ = 100.0  #: truth messages per second (each a model evaluation while the catheter moves)


class SimulatedDevice:
    """The device's server (a thread in tests, the main thread of ``python -m``)."""

    def __init__(self, plant, *, port: int = 0, rate_hz: float = DEFAULT_RATE_HZ, heartbeat_s: float = 0.05,
                 watchdog_s: float = 0.25, clock_offset_s: float = 0.0, clock_drift_ppm: float = 0.0,
                 send_truth: bool = True, truth_hz: float = DEFAULT_TRUTH_HZ, name: str = "tdscr-simulated-device"):
        self.plant = plant
        self.rate_hz = float(rate_hz)
        self.heartbeat_s = float(heartbeat_s)
        self.watchdog_s = float(watchdog_s)
        self.offset_s = float(clock_offset_s)
        self.drift = float(clock_drift_ppm) * 1e-6
        self.send_truth = bool(send_truth)
        self.truth_period_s = 1.0 / float(truth_hz)  # truth (a model evaluation while moving) this often
        self.name = name
        self._srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind(("127.0.0.1", int(port)))
        self._srv.listen(1)
        self.port = self._srv.getsockname()[1]
        self.stop = threading.Event()
        self._t0 = time.monotonic()
        self._pause_until = 0.0
        self._error_until = -1.0
        self._error: tuple[str, str] | None = None
        self._drop = threading.Event()
        self.connections = 0
        self.setpoints = 0
        self.errors_sent = 0
        self.holds = 0
        self.ticks = 0
        self.max_tick_s = 0.0  # the longest tick (advance, read, send), wall time

    # ---- clocks -------------------------------------------------------------------------------
    def plant_time(self) -> float:
        return time.monotonic() - self._t0

    def device_time(self, t_plant_s: float) -> float:
        return (1.0 + self.drift) * t_plant_s + self.offset_s

    # ---- test hooks (thread-safe enough: single assignments) ------------------------------------
    def pause(self, seconds: float) -> None:
        """Stop answering for ``seconds`` (no reading, no sending; the plant runs on)."""
        self._pause_until = time.monotonic() + float(seconds)

    def inject_error(self, code: str, message: str, seconds: float) -> None:
        """Report an error now and hold (ignore setpoints) for ``seconds``."""
        self._error = (code, message)
        self._error_until = time.monotonic() + float(seconds)

    def drop_connection(self) -> None:
        """Close the host's connection (without ``bye``); the next host may connect."""
        self._drop.set()

    # ---- serving ----------------------------------------------------------------------------
    def serve(self, *, serve_forever: bool = False, max_s: float = 3600.0) -> str:
        """Accept hosts one after the other until one says ``bye`` (or ``stop``, or ``max_s``)."""
        end = time.monotonic() + max_s
        self._srv.settimeout(0.1)
        try:
            while not self.stop.is_set() and time.monotonic() < end:
                self._advance()
                try:
                    conn, _ = self._srv.accept()
                except socket.timeout:
                    continue
                self.connections += 1
                why = self._session(conn, end)
                if why == "bye" and not serve_forever:
                    return why
            return "stopped" if self.stop.is_set() else "max_s"
        finally:
            self._srv.close()

    def _advance(self) -> None:
        t = self.plant_time()
        if t > self.plant.t_s:
            self.plant.advance(t)

    def _hold(self) -> None:
        self.plant.actuator.send(Setpoint.from_array(self.plant.drive_positions()))
        self.holds += 1

    def _session(self, conn: socket.socket, end: float) -> str:
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(1.0)
        reader = P.LineReader()
        period = 1.0 / self.rate_hz

        hello = P.Hello(P.PROTOCOL_VERSION, self.name, self.device_time(self.plant_time()), self.rate_hz,
                        sensor_spec_to_tables(self.plant.sensors))
        out = [P.encode(hello)]
        self._advance()
        self.plant.camera.poll(self.plant.t_s)  # frames taken while no host was connected are not this host's
        last_sp = self.plant_time()
        holding = False
        hb_seq, next_hb = 0, 0.0
        next_tick = time.monotonic()
        in_error = False
        next_truth = 0.0
        self._drop.clear()
        try:
            while not self.stop.is_set() and time.monotonic() < end:
                if self._drop.is_set():
                    return "dropped"
                if time.monotonic() < self._pause_until:
                    time.sleep(min(0.01, self._pause_until - time.monotonic()))
                    next_tick = time.monotonic()
                    continue
                wait = max(0.0, next_tick - time.monotonic())
                r, _, _ = select.select([conn], [], [], wait)
                if r:
                    data = conn.recv(65536)
                    if not data:
                        return "closed"
                    for line in reader.feed(data):
                        try:
                            msg = P.decode(line)
                        except P.ProtocolError as exc:
                            out.append(self._error_msg("bad_message", str(exc)))
                            continue
                        if isinstance(msg, P.Bye):
                            self._hold()
                            return "bye"
                        if isinstance(msg, P.SetpointMsg):
                            a = np.array([msg.q_mm[0], msg.q_mm[1], msg.rot_deg, msg.ins_mm])
                            if in_error:
                                continue
                            if not np.all(np.isfinite(a)):
                                out.append(self._error_msg("bad_setpoint", f"setpoint {msg.seq} is not finite: {a}"))
                                continue
                            self._advance()
                            self.plant.actuator.send(Setpoint.from_array(a))
                            self.setpoints += 1
                            last_sp, holding = self.plant_time(), False
                if time.monotonic() < next_tick:
                    if out:
                        conn.sendall(b"".join(out))
                        out = []
                    continue
                next_tick = max(next_tick + period, time.monotonic())
                t_tick = time.monotonic()
                self._advance()
                t = self.plant.t_s
                td = self.device_time(t)
                # errors (injected) and the device's own watchdog
                if self._error is not None and time.monotonic() < self._error_until and not in_error:
                    in_error = True
                    out.append(self._error_msg(*self._error))
                    self._hold()
                elif in_error and time.monotonic() >= self._error_until:
                    in_error = False
                    self._error = None
                if not holding and t - last_sp > self.watchdog_s:
                    self._hold()
                    holding = True
                enc = self.plant.actuator.read()
                out.append(P.encode_encoder(td, enc.q_mm[0], enc.q_mm[1], enc.rot_deg, enc.ins_mm))
                for c in self.plant.camera.poll(t):
                    out.append(P.encode(P.CameraMsg(self.device_time(c.t_taken_s), c.x_mm, c.y_mm, c.phi_deg, c.valid)))
                if self.send_truth and t >= next_truth:
                    next_truth = t + self.truth_period_s
                    pose, drive, ten = self.plant.truth_pose(), self.plant.drive_positions(), self.plant.truth_tension_N()
                    out.append(P.encode(P.TruthMsg(td, tuple(pose), tuple(drive), tuple(ten))))
                if t >= next_hb:
                    out.append(P.encode(P.HeartbeatMsg(hb_seq, td, "error" if in_error else "ok")))
                    hb_seq += 1
                    next_hb = t + self.heartbeat_s
                conn.sendall(b"".join(out))
                out = []
                self.max_tick_s = max(self.max_tick_s, time.monotonic() - t_tick)
                self.ticks += 1
            return "stopped"
        except (OSError, P.ProtocolError):
            return "lost"
        finally:
            if not holding:
                self._hold()  # the host is gone: hold the drives where they are
            P.end_connection(conn)

    def _error_msg(self, code: str, message: str) -> bytes:
        self.errors_sent += 1
        return P.encode(P.ErrorMsg(self.device_time(self.plant_time()), code, message))


def start_in_thread(plant, **kw) -> tuple[SimulatedDevice, threading.Thread]:
    """A device serving in a daemon thread (tests): ``dev.stop.set()`` ends it."""
    serve_kw = {k: kw.pop(k) for k in ("serve_forever", "max_s") if k in kw}
    dev = SimulatedDevice(plant, **kw)
    th = threading.Thread(target=dev.serve, kwargs=serve_kw, name="tdscr-simulated-device", daemon=True)
    th.start()
    return dev, th


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tdscr_ctrl.rig.device", description=__doc__.split("\n\n")[0])
    p.add_argument("--plant", default="models/plants/default.toml", help="plant file (default: %(default)s)")
    p.add_argument("--port", type=int, default=7700, help="TCP port on 127.0.0.1 (0: any free one; default %(default)s)")
    p.add_argument("--rate-hz", type=float, default=DEFAULT_RATE_HZ, help="encoder/tick rate [Hz] (default %(default)s)")
    p.add_argument("--seed", type=int, help="seed of the plant's sensor noise (default: the plant file's)")
    p.add_argument("--heartbeat-s", type=float, default=0.05, help="heartbeat period [s] (default %(default)s)")
    p.add_argument("--watchdog-s", type=float, default=0.25, help="hold without a setpoint for this long [s]")
    p.add_argument("--clock-offset-s", type=float, default=0.0, help="the device clock's offset [s]")
    p.add_argument("--clock-drift-ppm", type=float, default=0.0, help="the device clock's drift [ppm]")
    p.add_argument("--no-truth", action="store_true", help="do not send the simulation's truth")
    p.add_argument("--truth-hz", type=float, default=DEFAULT_TRUTH_HZ, help="truth messages per second (default %(default)s)")
    p.add_argument("--plant-rate-hz", type=float, default=DEFAULT_PLANT_RATE_HZ,
                   help="the plant's integration rate [Hz] (default %(default)s)")
    p.add_argument("--serve-forever", action="store_true", help="keep serving after a host said bye")
    p.add_argument("--max-s", type=float, default=3600.0, help="end the process after this long [s]")
    p.add_argument("--cpus", default="",
                   help="comma-separated CPU numbers the device runs on, e.g. 0 (default: every CPU); a bench "
                        "controller has its own processor: on one machine, pin it away from the control loop")
    p.add_argument("--realtime-priority", type=int, default=0,
                   help="serve under SCHED_FIFO at this priority, 1..99, as a device's own controller would "
                        "(0: normal; default %(default)s)")
    args = p.parse_args(argv)
    try:
        for name in ("rate_hz", "plant_rate_hz", "truth_hz", "heartbeat_s", "watchdog_s", "max_s"):
            v = getattr(args, name)
            if not (math.isfinite(v) and v > 0):
                raise TdscrError(f"--{name.replace('_', '-')} must be > 0, got {v}")
        if not 0 <= args.realtime_priority <= 99:
            raise TdscrError(f"--realtime-priority must be 0..99, got {args.realtime_priority}")
        try:
            cpus = [int(c) for c in args.cpus.split(",") if c.strip()]
        except ValueError:
            raise TdscrError(f"--cpus must be comma-separated CPU numbers, e.g. 0 or 0,2; got {args.cpus!r}") from None

        plant = load_plant(args.plant, seed=args.seed, control_rate_hz=args.plant_rate_hz)
        dev = SimulatedDevice(plant, port=args.port, rate_hz=args.rate_hz, heartbeat_s=args.heartbeat_s,
                              watchdog_s=args.watchdog_s, clock_offset_s=args.clock_offset_s,
                              clock_drift_ppm=args.clock_drift_ppm, send_truth=not args.no_truth,
                              truth_hz=args.truth_hz)
    except (TdscrError, OSError) as exc:
        print(f"tdscr device: error: {exc}", file=sys.stderr)
        return 2
    print(f"tdscr device: plant {plant.name} listening on 127.0.0.1:{dev.port} at {args.rate_hz:g} Hz", flush=True)
    for _, why in (pin(cpus), raise_priority(args.realtime_priority)):
        if why:
            print(f"tdscr device: {why}", file=sys.stderr, flush=True)
    try:
        why = dev.serve(serve_forever=args.serve_forever, max_s=args.max_s)
    except KeyboardInterrupt:
        why = "interrupted"
    print(f"tdscr device: {why} after {dev.connections} connection(s), {dev.setpoints} setpoints, "
          f"{dev.holds} holds, {dev.errors_sent} errors sent; {dev.ticks} ticks, the longest {dev.max_tick_s * 1e3:.1f} ms",
          flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
