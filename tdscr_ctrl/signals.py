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


@dataclass(frozen=True)
class Estimate:
    """The tip estimate after one control step (base frame, mm/deg).

    ``pose`` is the fused estimate, ``std`` its 1-sigma, ``model_pose`` the encoder-only
    model prediction (no camera), ``bias`` the filter's model-error states (documented
    by the estimator), and the counters say what happened to camera data this step.
    """

    t_s: float
    pose: np.ndarray  # (3,) x_mm, y_mm, phi_deg
    std: np.ndarray  # (3,)
    model_pose: np.ndarray  # (3,)
    bias: np.ndarray
    camera_used: int = 0
    camera_rejected: int = 0
    camera_dropouts: int = 0
    ok: bool = True  # False: the estimate is not usable (NaN input, diverged): control must hold


@dataclass(frozen=True)
class SolverStats:
    """What the controller's solver did in one step."""

    status: str  # "solved", "hold:<reason>", ...
    iterations: int = 0
    step_time_s: float = 0.0  # linearisation + QP
    qp_time_s: float = 0.0  # the QP solver's own share


@dataclass(frozen=True)
class StepRecord:
    """Everything the closed loop hands to the recorder for one control step.

    The loop builds it; the recorder writes it to fixed entity paths; inspect and
    replay read it back. Optional fields are None when a run has no such data.
    """

    step: int
    t_s: float
    encoder: EncoderState
    sent: Setpoint
    requested: Setpoint | None = None
    safety_clipped: tuple[str, ...] = ()
    safety_refused: str = ""
    camera: tuple[CameraSample, ...] = ()  # samples that arrived during this step
    estimate: Estimate | None = None
    reference: np.ndarray | None = None  # (3,) x_mm, y_mm, phi_deg
    truth: np.ndarray | None = None  # (3,) simulated true tip pose (simulation only)
    shape_mm: np.ndarray | None = None  # (M, 2) spring-axis points, bending plane
    tension_N: np.ndarray | None = None  # (2,)
    tip_error_mm: float | None = None  # distance to the reference / path centre line
    heading_error_deg: float | None = None
    inside_corridor: bool | None = None
    solver: SolverStats | None = None
    camera_rejected_t_taken_s: tuple[float, ...] = ()  # t_taken_s of samples the estimator rejected this step
    timing: object = None  # rig.monitor.StepTiming: stage wall times, lateness vs the deadline, miss
    alarms: tuple[str, ...] = ()  # alarms raised this step (deadline streak, device fault, clock)
