"""Effects only the simulated plant knows: physics outside the calibration library.

The effect library (``model/effects.py``) is what calibration can name. A real drive train,
sheath and camera do more; the plant can be given some of it in ``[[unmodelled]]`` tables,
so that calibration is tested on data with an effect nobody wrote down:

- ``transmission_error`` (drive side, periodic): a lead screw or gear with an eccentricity
  moves the tendon by ``amplitude_mm * sin(2 pi q_drive / period_mm + phase_deg)`` on top
  of the drive position, repeating every ``period_mm`` of drive travel;
- ``sheath_hysteresis`` (drive side, hysteretic, rate-independent): friction along the
  sheath makes the tendon at the catheter lag its input by a lag ``z`` that, on any motion
  of travel ``|du|``, relaxes towards ``sign(du) * lag_mm`` as ``exp(-|du| / length_mm)``
  (a Dahl friction loop). Unlike backlash there is no dead band: after a reversal the
  tendon moves at once, at ``1 - 2 lag_mm / length_mm`` of the drive's rate, and the
  loop's corners are round;
- ``lens_distortion`` (measurement side, depends on the pose): the camera image is
  radially distorted about ``(center_x_mm, center_y_mm)`` of its own frame,
  ``p' = c + (p - c) (1 + k1 (|p - c| / radius_mm)^2)``, and the heading is the image of
  the tip tangent under that map.

Each is a frozen dataclass (validated by :func:`parse_unmodelled`) with pure functions
of arrays; the plant (``simulated.py``) keeps the sheath state between steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Union

import numpy as np

from .. import schema
from ..errors import DescriptionError
from ..schema import Range


@dataclass(frozen=True)
class TransmissionError:
    """Periodic transmission error of one tendon drive (mm of tendon per mm of drive travel)."""

    segment: int
    amplitude_mm: float
    period_mm: float
    phase_deg: float = 0.0

    name = "transmission_error"

    def offset_mm(self, q_drive_mm):
        """Tendon minus drive position (mm) at drive position ``q_drive_mm`` (mm)."""
        return transmission_offset_mm(q_drive_mm, self.amplitude_mm, self.period_mm, math.radians(self.phase_deg))


@dataclass(frozen=True)
class SheathHysteresis:
    """Rate-independent hysteresis of one tendon in its sheath (Dahl loop), mm."""

    segment: int
    lag_mm: float  # the lag after a long travel in one direction
    length_mm: float  # the drive travel over which the lag relaxes by 1/e

    name = "sheath_hysteresis"


@dataclass(frozen=True)
class LensDistortion:
    """Radial lens distortion of the camera image (camera frame, mm)."""

    k1: float  # relative radial stretch at radius_mm (negative: barrel)
    radius_mm: float
    center_x_mm: float = 0.0
    center_y_mm: float = 0.0

    name = "lens_distortion"
    segment = None


Unmodelled = Union[TransmissionError, SheathHysteresis, LensDistortion]

#: name -> (class, required keys, optional keys)
UNMODELLED: dict[str, tuple[type, tuple[str, ...], tuple[str, ...]]] = {
    "transmission_error": (TransmissionError, ("segment", "amplitude_mm", "period_mm"), ("phase_deg",)),
    "sheath_hysteresis": (SheathHysteresis, ("segment", "lag_mm", "length_mm"), ()),
    "lens_distortion": (LensDistortion, ("k1", "radius_mm"), ("center_x_mm", "center_y_mm")),
}


def key_of(u: Unmodelled) -> str:
    """``name`` or ``name_<segment>``, as ``Effect.key()``."""
    return u.name if u.segment is None else f"{u.name}_{u.segment}"


# ---- physics ------------------------------------------------------------------------------
def transmission_offset_mm(q_drive_mm, amplitude_mm, period_mm, phase_rad):
    """Tendon minus drive position (mm): ``amplitude sin(2 pi q / period + phase)``; arrays broadcast."""
    q = np.asarray(q_drive_mm, dtype=float)
    return np.asarray(amplitude_mm) * np.sin(2.0 * math.pi * q / np.asarray(period_mm) + np.asarray(phase_rad))


def hysteresis_step(lag_prev_mm, u_prev_mm, u_mm, lag_mm, length_mm):
    """One step of the Dahl loop: the new lag (mm) after the input moved ``u_prev -> u`` (mm).

    Exact for a monotonic move between the two inputs, so the result does not depend on
    how finely a motion is stepped (rate independence). Arrays broadcast per tendon.
    """
    du = np.asarray(u_mm, dtype=float) - np.asarray(u_prev_mm, dtype=float)
    target = np.sign(du) * np.asarray(lag_mm, dtype=float)
    L = np.asarray(length_mm, dtype=float)
    decay = np.exp(-np.abs(du) / np.where(L > 0, L, 1.0))
    new = target + (np.asarray(lag_prev_mm, dtype=float) - target) * decay
    return np.where(du == 0.0, lag_prev_mm, new)


def hysteresis_sequence(u_mm, lag_mm, length_mm, lag0_mm=0.0) -> np.ndarray:
    """Tendon at the catheter (mm) for a time-ordered input sequence ``u_mm`` (N,) or (N, k):
    the input minus the lag, which starts at ``lag0_mm`` (0: the straight catheter)."""
    u = np.asarray(u_mm, dtype=float)
    flat = u.ndim == 1
    u = u.reshape(len(u), -1)
    lag = np.broadcast_to(np.asarray(lag0_mm, dtype=float), u.shape[1:]).copy()
    out = np.empty_like(u)
    prev = u[0] if len(u) else lag
    for i in range(len(u)):
        lag = hysteresis_step(lag, prev, u[i], lag_mm, length_mm)
        prev = u[i]
        out[i] = u[i] - lag
    return out[:, 0] if flat else out


def distort(ld: LensDistortion, x_mm, y_mm, phi_deg):
    """Camera-frame tip pose -> what the distorted image shows (mm, deg).

    Positions move radially about the centre by ``k1 r^3 / radius^2``; the heading is
    the direction of the image of the tip tangent ``(sin phi, cos phi)`` under the map's
    Jacobian (phi from +y, positive towards +x, CONVENTIONS).
    """
    dx = np.asarray(x_mm, dtype=float) - ld.center_x_mm
    dy = np.asarray(y_mm, dtype=float) - ld.center_y_mm
    a = ld.k1 / ld.radius_mm ** 2
    g = 1.0 + a * (dx * dx + dy * dy)
    xd, yd = ld.center_x_mm + g * dx, ld.center_y_mm + g * dy
    ph = np.radians(np.asarray(phi_deg, dtype=float))
    tx, ty = np.sin(ph), np.cos(ph)
    # J = g I + 2 a (d d^T)
    s = 2.0 * a * (dx * tx + dy * ty)
    jx, jy = g * tx + s * dx, g * ty + s * dy
    turn_ccw = np.arctan2(tx * jy - ty * jx, tx * jx + ty * jy)  # counter-clockwise: phi decreases
    return xd, yd, np.degrees(ph - turn_ccw)


# ---- the plant's view -----------------------------------------------------------------------
@dataclass(frozen=True)
class UnmodelledSet:
    """The unmodelled effects of one plant, arranged per tendon (zeros switch them off)."""

    te_amplitude_mm: np.ndarray
    te_period_mm: np.ndarray
    te_phase_rad: np.ndarray
    hyst_lag_mm: np.ndarray
    hyst_length_mm: np.ndarray
    lens: LensDistortion | None = None

    @classmethod
    def of(cls, effects: tuple[Unmodelled, ...], n_segments: int) -> "UnmodelledSet":
        amp, per, ph = np.zeros(n_segments), np.ones(n_segments), np.zeros(n_segments)
        lag, length = np.zeros(n_segments), np.ones(n_segments)
        lens = None
        for u in effects:
            if isinstance(u, TransmissionError):
                j = u.segment - 1
                amp[j], per[j], ph[j] = u.amplitude_mm, u.period_mm, math.radians(u.phase_deg)
            elif isinstance(u, SheathHysteresis):
                j = u.segment - 1
                lag[j], length[j] = u.lag_mm, u.length_mm
            elif isinstance(u, LensDistortion):
                lens = u
        return cls(amp, per, ph, lag, length, lens)

    @property
    def has_hysteresis(self) -> bool:
        return bool(np.any(self.hyst_lag_mm > 0))

    def transmission_mm(self, q_drive_mm) -> np.ndarray:
        """Tendon minus drive of every tendon (mm) at drive positions ``q_drive_mm`` (k,)."""
        return transmission_offset_mm(q_drive_mm, self.te_amplitude_mm, self.te_period_mm, self.te_phase_rad)


# ---- parsing ------------------------------------------------------------------------------
#: physical ranges of the numbers of an [[unmodelled]] table (file units; tdscr_ctrl.schema)
UNMODELLED_RANGES = {
    "amplitude_mm": Range(-10.0, 10.0, "a drive's transmission error, within 10 mm"),
    "period_mm": Range(0.0, 1000.0, "the drive travel of one period of the error", low_open=True),
    "phase_deg": Range(-360.0, 360.0, "a phase, within one turn either way"),
    "lag_mm": Range(0.0, 10.0, "a lag of the tendon behind its drive: not negative, within 10 mm"),
    "length_mm": Range(0.0, 1000.0, "the drive travel over which the lag builds up", low_open=True),
    "k1": Range(-0.3, 0.3, "a lens, not a fish-eye"),
    "radius_mm": Range(0.0, 1e4, "the image radius at which k1 is the relative stretch", low_open=True),
    "center_x_mm": Range(-1000.0, 1000.0, "the distortion centre, within 1 m of the camera frame's origin"),
    "center_y_mm": Range(-1000.0, 1000.0, "the distortion centre, within 1 m of the camera frame's origin"),
}


def parse_unmodelled(table: Mapping[str, Any], path: str, i: int, n_segments: int) -> Unmodelled:
    """Validate one ``[[unmodelled]]`` table of a plant file (``i`` counts from 1; tdscr_ctrl/schema.py)."""
    w = f"unmodelled[{i}]."
    schema.table(path, table, f"unmodelled[{i}]")
    name = table.get("name")
    if name not in UNMODELLED:
        raise DescriptionError(path, w + "name", f"unknown or missing effect {name!r} (known: {', '.join(UNMODELLED)})")
    cls, need, opt = UNMODELLED[name]
    schema.keys(path, table, ("name", *need), opt, w, f"a {name} effect")
    segment = Range(1, n_segments, f"a segment of the plant's catheter, 1..{n_segments}")
    vals: dict[str, Any] = {k: schema.whole(path, w + k, table[k], segment) if k == "segment"
                            else schema.number(path, w + k, table[k], UNMODELLED_RANGES[k])
                            for k in (*need, *opt) if k in table}
    if name == "transmission_error" and abs(vals["amplitude_mm"]) * 2 * math.pi >= vals["period_mm"]:
        raise DescriptionError(path, w + "amplitude_mm",
                               "2 pi |amplitude| must be below the period (else the tendon runs against its drive)")
    if name == "sheath_hysteresis" and 2 * vals["lag_mm"] >= vals["length_mm"]:
        raise DescriptionError(path, w + "lag_mm",
                               "2 lag_mm must be below length_mm (else the tendon runs against its drive after a reversal)")
    return cls(**vals)


def parse_unmodelled_list(raw: Any, path: str, n_segments: int) -> tuple[Unmodelled, ...]:
    """All ``[[unmodelled]]`` tables of a plant file; each effect at most once per place."""
    if raw is None:
        return ()
    out = tuple(parse_unmodelled(t, path, i, n_segments) for i, t in enumerate(schema.tables(path, raw, "unmodelled"), 1))
    keys = [key_of(u) for u in out]
    if len(set(keys)) != len(keys):
        raise DescriptionError(path, "unmodelled", f"an effect is listed twice: {keys}")
    return out
