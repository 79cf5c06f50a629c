"""Signals that cross the seams between actuator, sensors, estimator, controller and recorder.

All are frozen dataclasses in user units (mm, deg, s, N). Order of tendons: (q1, q2) =
(proximal sheath, distal tendon).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Setpoint:
    """A command to the actuator: tendon displacements (mm), rotation (deg), insertion (mm)."""

    q_mm: tuple[float, float]
    rot_deg: float = 0.0
    ins_mm: float = 0.0

    def as_array(self) -> np.ndarray:
        return np.array([self.q_mm[0], self.q_mm[1], self.rot_deg, self.ins_mm], dtype=float)

    @classmethod
    def from_array(cls, a) -> "Setpoint":
        a = np.asarray(a, dtype=float)
        return cls((float(a[0]), float(a[1])), float(a[2]), float(a[3]))


@dataclass(frozen=True)
class EncoderState:
    """Timestamped encoder readings of the four drives."""

    t_s: float
    q_mm: tuple[float, float]
    rot_deg: float = 0.0
    ins_mm: float = 0.0

    def as_array(self) -> np.ndarray:
        return np.array([self.q_mm[0], self.q_mm[1], self.rot_deg, self.ins_mm], dtype=float)


@dataclass(frozen=True)
class CameraSample:
    """One camera measurement of the tip in the base frame, taken at ``t_taken_s``,
    available to software from ``t_arrival_s`` (latency). ``valid`` is False for a dropout
    frame (then the pose fields are NaN)."""

    t_taken_s: float
    t_arrival_s: float
    x_mm: float
    y_mm: float
    phi_deg: float
    valid: bool = True

    def pose(self) -> np.ndarray:
        return np.array([self.x_mm, self.y_mm, self.phi_deg], dtype=float)


@dataclass(frozen=True)
class SafetyReport:
    """What the safety layer did to one setpoint before it reached the backend."""

    requested: Setpoint | None
    sent: Setpoint
    clipped: tuple[str, ...] = ()  # names of the limits that were active
    refused: str = ""  # non-empty: the request was refused (held instead) and why
