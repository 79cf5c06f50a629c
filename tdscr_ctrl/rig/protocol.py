"""The wire protocol between the host and a device: newline-delimited JSON over a stream socket.

One message per line: a UTF-8 JSON object ending in ``\\n`` with a ``"type"``. Units are
the project's (mm, deg, N, s); device times are the device's own clock (``t_dev_s``), a
float of seconds from any origin, monotonic. A non-finite number is sent as ``null``
(JSON has no NaN). Unknown keys are ignored (a newer peer may add some); a missing or
ill-typed key is a :class:`ProtocolError`. docs/hardware.md has the table.

host -> device
    ``hello``     ``{"type": "hello", "protocol": 1, "client": str}`` (first line of a connection)
    ``setpoint``  ``{"type": "setpoint", "seq": int, "q_mm": [q1, q2], "rot_deg": x, "ins_mm": x}``
    ``heartbeat`` ``{"type": "heartbeat", "seq": int}`` (the host is alive)
    ``bye``       ``{"type": "bye"}`` (the host closes; the device holds)

device -> host
    ``hello``     ``{"type": "hello", "protocol": 1, "device": str, "t_dev_s": t, "rate_hz": f,
                  "sensors": {"encoders": {..}, "camera": {..}}}`` (sensors optional: sensor_spec tables)
    ``encoder``   ``{"type": "encoder", "t_dev_s": t, "q_mm": [q1, q2], "rot_deg": x, "ins_mm": x}``
                  (the reading and the time it was taken, sent at once)
    ``camera``    ``{"type": "camera", "t_taken_dev_s": t, "x_mm": .., "y_mm": .., "phi_deg": .., "valid": b}``
                  (a frame, base frame, sent when it is available; a dropout: valid false, nulls)
    ``heartbeat`` ``{"type": "heartbeat", "t_dev_s": t, "seq": int, "status": "ok" | "error"}``
    ``error``     ``{"type": "error", "t_dev_s": t, "code": str, "message": str}`` (the device holds
                  until a heartbeat with status "ok" clears it)
    ``truth``     ``{"type": "truth", "t_dev_s": t, "pose": [x, y, phi], "drive": [q1, q2, rot, ins],
                  "tension_N": [T1, T2]}`` (a SIMULATED device only: scoring, never the controller)
"""

from __future__ import annotations

import json
import math
import socket
from dataclasses import dataclass

from ..errors import DataError

PROTOCOL_VERSION = 1
MAX_LINE_BYTES = 65536  #: a longer line is a protocol error (a peer that is not speaking this protocol)


class ProtocolError(DataError):
    """A line that is not a message of this protocol."""


def _num(v):
    return None if v is None or not math.isfinite(v) else float(v)


def _number(v, key: str, where: str, nullable: bool) -> float:
    """``v`` as a float (None -> NaN when ``nullable``); ProtocolError naming ``key`` otherwise."""
    t = type(v)
    if t is float or t is int:  # (the usual case first: the receiver decodes ~650 lines/s)
        return float(v)
    if v is None and nullable:
        return math.nan
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ProtocolError(f"{where}: {key!r} must be a number, got {v!r}")
    return float(v)


def _f(d: dict, key: str, where: str, nullable: bool = False) -> float:
    v = d.get(key, ...)
    if v is ... :
        raise ProtocolError(f"{where}: missing {key!r}")
    return _number(v, key, where, nullable)


def _vec(d: dict, key: str, n: int, where: str, nullable: bool = False) -> tuple[float, ...]:
    v = d.get(key, ...)
    if not isinstance(v, list) or len(v) != n:
        raise ProtocolError(f"{where}: {key!r} must be a list of {n} numbers, got {v!r}")
    return tuple(_number(x, "x", f"{where} {key}", nullable) for x in v)


def _i(d: dict, key: str, where: str) -> int:
    v = d.get(key, ...)
    if isinstance(v, bool) or not isinstance(v, int):
        raise ProtocolError(f"{where}: {key!r} must be a whole number, got {v!r}")
    return v


def _s(d: dict, key: str, where: str) -> str:
    v = d.get(key, ...)
    if not isinstance(v, str):
        raise ProtocolError(f"{where}: {key!r} must be a string, got {v!r}")
    return v


@dataclass(frozen=True)
class Hello:
    protocol: int
    name: str  # the client's or the device's name
    t_dev_s: float = math.nan  # device -> host only
    rate_hz: float = math.nan  # device -> host only: its encoder rate
    sensors: dict | None = None  # device -> host, optional: sensor_spec tables {"encoders": {..}, "camera": {..}}


@dataclass(frozen=True)
class SetpointMsg:
    seq: int
    q_mm: tuple[float, float]
    rot_deg: float
    ins_mm: float


@dataclass(frozen=True)
class EncoderMsg:
    t_dev_s: float
    q_mm: tuple[float, float]
    rot_deg: float
    ins_mm: float


@dataclass(frozen=True)
class CameraMsg:
    t_taken_dev_s: float
    x_mm: float
    y_mm: float
    phi_deg: float
    valid: bool


@dataclass(frozen=True)
class HeartbeatMsg:
    seq: int
    t_dev_s: float = math.nan  # device -> host only
    status: str = "ok"


@dataclass(frozen=True)
class ErrorMsg:
    t_dev_s: float
    code: str
    message: str


@dataclass(frozen=True)
class TruthMsg:
    t_dev_s: float
    pose: tuple[float, float, float]
    drive: tuple[float, float, float, float]
    tension_N: tuple[float, ...]


@dataclass(frozen=True)
class Bye:
    pass


Message = Hello | SetpointMsg | EncoderMsg | CameraMsg | HeartbeatMsg | ErrorMsg | TruthMsg | Bye


def to_dict(m) -> dict:
    """The JSON object of a message (non-finite numbers as null)."""
    if isinstance(m, Hello):
        d = {"type": "hello", "protocol": m.protocol}
        if math.isnan(m.t_dev_s):
            d["client"] = m.name
        else:
            d.update(device=m.name, t_dev_s=m.t_dev_s, rate_hz=_num(m.rate_hz))
            if m.sensors is not None:
                d["sensors"] = m.sensors
        return d
    if isinstance(m, SetpointMsg):
        return {"type": "setpoint", "seq": m.seq, "q_mm": [_num(q) for q in m.q_mm], "rot_deg": _num(m.rot_deg),
                "ins_mm": _num(m.ins_mm)}
    if isinstance(m, EncoderMsg):
        return {"type": "encoder", "t_dev_s": m.t_dev_s, "q_mm": [_num(q) for q in m.q_mm],
                "rot_deg": _num(m.rot_deg), "ins_mm": _num(m.ins_mm)}
    if isinstance(m, CameraMsg):
        return {"type": "camera", "t_taken_dev_s": m.t_taken_dev_s, "x_mm": _num(m.x_mm), "y_mm": _num(m.y_mm),
                "phi_deg": _num(m.phi_deg), "valid": bool(m.valid)}
    if isinstance(m, HeartbeatMsg):
        d = {"type": "heartbeat", "seq": m.seq}
        if not math.isnan(m.t_dev_s):
            d.update(t_dev_s=m.t_dev_s, status=m.status)
        return d
    if isinstance(m, ErrorMsg):
        return {"type": "error", "t_dev_s": m.t_dev_s, "code": m.code, "message": m.message}
    if isinstance(m, TruthMsg):
        return {"type": "truth", "t_dev_s": m.t_dev_s, "pose": [_num(v) for v in m.pose],
                "drive": [_num(v) for v in m.drive], "tension_N": [_num(v) for v in m.tension_N]}
    if isinstance(m, Bye):
        return {"type": "bye"}
    raise ProtocolError(f"not a protocol message: {type(m).__name__}")


def encode(m) -> bytes:
    """One message as a line of bytes."""
    return (json.dumps(to_dict(m), separators=(",", ":"), allow_nan=False) + "\n").encode()


def encode_setpoint(seq: int, q1_mm: float, q2_mm: float, rot_deg: float, ins_mm: float) -> bytes:
    """``encode(SetpointMsg(seq, (q1_mm, q2_mm), rot_deg, ins_mm))`` without the message and its
    dictionary (the host sends one every period): the same bytes (tested)."""
    return (f'{{"type":"setpoint","seq":{int(seq)},"q_mm":[{_json_number(q1_mm)},{_json_number(q2_mm)}],'
            f'"rot_deg":{_json_number(rot_deg)},"ins_mm":{_json_number(ins_mm)}}}\n').encode()


def encode_encoder(t_dev_s: float, q1_mm: float, q2_mm: float, rot_deg: float, ins_mm: float) -> bytes:
    """``encode(EncoderMsg(t_dev_s, (q1_mm, q2_mm), rot_deg, ins_mm))`` without the message and its
    dictionary (a device sends one every tick): the same bytes (tested)."""
    t = float(t_dev_s)
    if not math.isfinite(t):  # (the stamp is never null: encode's error)
        return encode(EncoderMsg(t, (q1_mm, q2_mm), rot_deg, ins_mm))
    return (f'{{"type":"encoder","t_dev_s":{float.__repr__(t)},"q_mm":[{_json_number(q1_mm)},'
            f'{_json_number(q2_mm)}],"rot_deg":{_json_number(rot_deg)},"ins_mm":{_json_number(ins_mm)}}}\n').encode()


def _json_number(v) -> str:
    """A float as ``json.dumps`` writes it (``float.__repr__``), ``null`` when not finite."""
    v = float(v)
    return float.__repr__(v) if math.isfinite(v) else "null"


def decode(line: bytes | str):
    """One line (without or with its ``\\n``) -> a message; :class:`ProtocolError` if it is not one."""
    if isinstance(line, bytes):
        if len(line) > MAX_LINE_BYTES:
            raise ProtocolError(f"a line of {len(line)} bytes (at most {MAX_LINE_BYTES})")
        try:
            line = line.decode()
        except UnicodeDecodeError as exc:
            raise ProtocolError(f"not UTF-8: {exc}") from None
    try:
        d = json.loads(line)
    except json.JSONDecodeError as exc:
        raise ProtocolError(f"not JSON: {exc.msg} in {line[:80]!r}") from None
    if not isinstance(d, dict) or not isinstance(d.get("type"), str):
        raise ProtocolError(f"a message is a JSON object with a 'type', got {line[:80]!r}")
    t = d["type"]
    w = f"{t} message"
    if t == "hello":
        p = _i(d, "protocol", w)
        if "device" in d:
            sensors = d.get("sensors")
            if sensors is not None and not isinstance(sensors, dict):
                raise ProtocolError(f"{w}: 'sensors' must be an object, got {sensors!r}")
            return Hello(p, _s(d, "device", w), _f(d, "t_dev_s", w), _f(d, "rate_hz", w, nullable=True), sensors)
        return Hello(p, _s(d, "client", w))
    if t == "setpoint":
        q = _vec(d, "q_mm", 2, w, nullable=True)
        return SetpointMsg(_i(d, "seq", w), q, _f(d, "rot_deg", w, True), _f(d, "ins_mm", w, True))
    if t == "encoder":
        q = _vec(d, "q_mm", 2, w, nullable=True)
        return EncoderMsg(_f(d, "t_dev_s", w), q, _f(d, "rot_deg", w, True), _f(d, "ins_mm", w, True))
    if t == "camera":
        valid = d.get("valid")
        if not isinstance(valid, bool):
            raise ProtocolError(f"{w}: 'valid' must be true or false, got {valid!r}")
        return CameraMsg(_f(d, "t_taken_dev_s", w), _f(d, "x_mm", w, True), _f(d, "y_mm", w, True),
                         _f(d, "phi_deg", w, True), valid)
    if t == "heartbeat":
        if "t_dev_s" in d:
            st = _s(d, "status", w)
            if st not in ("ok", "error"):
                raise ProtocolError(f"{w}: 'status' must be \"ok\" or \"error\", got {st!r}")
            return HeartbeatMsg(_i(d, "seq", w), _f(d, "t_dev_s", w), st)
        return HeartbeatMsg(_i(d, "seq", w))
    if t == "error":
        return ErrorMsg(_f(d, "t_dev_s", w), _s(d, "code", w), _s(d, "message", w))
    if t == "truth":
        return TruthMsg(_f(d, "t_dev_s", w), _vec(d, "pose", 3, w, True), _vec(d, "drive", 4, w, True),
                        tuple(_number(x, "x", w, True) for x in (d.get("tension_N") or [])))
    if t == "bye":
        return Bye()
    raise ProtocolError(f"unknown message type {t!r}")


_NEWEST_ONLY = {b'{"type":"encoder"': "encoder", b'{"type":"truth"': "truth"}


def newest_only(lines: list[bytes]) -> tuple[list[bytes], int]:
    """The lines of one received chunk without the ``encoder`` and ``truth`` lines that a later
    one of the same type supersedes (recognised by the prefix :func:`encode` writes; lines of any
    other layout are all kept), and how many were left out. The host needs only the newest
    reading; for clock discipline an older line of the chunk carries the same receive time and
    an earlier device stamp, i.e. a larger delay, so it never lies on the envelope (clock.py)."""
    last: dict[str, int] = {}
    kinds = []
    for i, ln in enumerate(lines):
        k = _NEWEST_ONLY.get(ln[:17]) or _NEWEST_ONLY.get(ln[:15])
        kinds.append(k)
        if k is not None:
            last[k] = i
    if not last:
        return lines, 0
    out = [ln for i, (ln, k) in enumerate(zip(lines, kinds)) if k is None or last[k] == i]
    return out, len(lines) - len(out)


class LineReader:
    """Splits a byte stream into lines (``feed(bytes) -> [line, ...]``), bounding a line's length."""

    def __init__(self):
        self._buf = b""

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        *lines, self._buf = self._buf.split(b"\n")
        if len(self._buf) > MAX_LINE_BYTES:
            self._buf = b""
            raise ProtocolError(f"no end of line within {MAX_LINE_BYTES} bytes")
        return [ln for ln in lines if ln.strip()]


def end_connection(s) -> None:
    """Shut a socket's connection down and close it: a forked process (the recording writer,
    rig/writer_process.py) holds a copy of every socket open at its fork, so ``close`` alone
    would leave the connection open until that process ends."""
    try:
        s.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    try:
        s.close()
    except OSError:
        pass
