"""The filter's settings: :class:`FilterSettings` and their derivation from the model's
description and the believed sensors (:func:`filter_settings_for`; docs/estimation.md
"Noise settings" gives each derivation)."""

from __future__ import annotations

import math
from dataclasses import MISSING, asdict, dataclass, fields
from typing import Literal

import numpy as np
from scipy.special import gammaincinv

from ..conventions import direction_deadband_mm, planar_rotation
from ..description import Description
from ..errors import InputError
from ..model.catheter import VARIANTS
from ..model.effects import REVERSAL_PLAY_MAX_MM, DriveEffects, camera_params
from ..sensor_spec import SensorSpec

#: ASSUMED (no measurement): with the catheter at rest the model error (tendon creep,
#: thermal drift of the tendon zeros) wanders by the model's accuracy in this time.
MODEL_ERROR_REST_TIME_S = 60.0
#: Noise adaptation (covariance matching of the innovations): memory in seconds of camera
#: frames, and the range the derived model-error random walk may be scaled within.
ADAPT_MEMORY_S = 1.0
ADAPT_RANGE = (1e-4, 1e2)
#: innovations above the 99 % point (chi-square, 1 dof: 2 * gammaincinv(1/2, p)) count as that much
ADAPT_CLIP = float(2.0 * gammaincinv(0.5, 0.99))
#: Probability that a consistent camera sample passes the gate (chi-square, 3 dof).
GATE_PROBABILITY = 1.0 - 1e-4
#: A run of rejected samples is a jump of the model error, not outliers, when its chance
#: as outliers (outlier_prob ** n) is below this.
REACQUIRE_FALSE_ALARM = 1e-6
#: readings a moving encoder's sub-count position is fitted over (a line, clipped to its count),
#: when the sub-count fit is on (``FilterSettings.encoder_fit_steps``; off by default, README:
#: it beats the model's heading where the model is exact, and moved the paper path's peak)
ENCODER_FIT_STEPS = 8
#: ASSUMED: a drive that turns inside the encoders' direction deadband moves on out of it within this
#: time (a reversal continues the other way); one that stands still longer is held, not turning
TURN_WINDOW_S = 0.5
#: a drive whose play, measured at its real reversals, is at most this many direction deadbands
#: may turn inside the deadband (one whose play is unknown or larger is not tested for that)
TURN_PLAY_FREE = 3.0
#: where between two camera samples a confirmed flip is placed: the likeliest of these fractions
FLIP_FRACTIONS = (0.0, 0.25, 0.5, 0.75)
#: frame periods (after the latency) without an applied camera sample that make a gap: two, so that a
#: single lost or rejected frame is not one
GAP_FRAMES = 2.0
#: frame periods after a flip made by travel in which a camera frame may show it too early: the
#: first frame after it, whatever its jitter
RETIME_FRAMES = 1.5
#: share of the play by which such a flip may come late: the spread of a drive's play from one
#: reversal to the next (ASSUMED; the camera places a flip within half a frame's travel)
RETIME_PLAY_SHARE = 0.25


@dataclass(frozen=True)
class FilterSettings:
    """Everything the filter uses, in user units (mm, deg, s). :func:`filter_settings_for`
    derives each field from the sensor and model descriptions; README.md gives
    the derivation."""

    control_rate_hz: float
    variant: str  # model propagation variant the accuracy figures are for
    camera_sigma: tuple[float, float, float]  # 1-sigma of camera x_mm, y_mm, phi_deg, camera frame
    camera_frame: tuple[float, float, float, float]  # rotation_deg, scale, offset_x_mm, offset_y_mm
    encoder_sigma_mm: float  # 1-sigma quantisation error of a tendon encoder: resolution / sqrt(12)
    direction_deadband_mm: float  # tendon motion needed to change its direction (rule 8)
    bias_sigma: tuple[float, float, float]  # a-priori model error 1-sigma: x_mm, y_mm, phi_deg
    bias_travel_mm: float  # tendon travel over which the model error's variance grows by bias_sigma^2
    bias_time_s: float  # time (at rest) over which it grows by bias_sigma^2
    reversal_sigma: tuple[float, float, float]  # model error renewed at each tendon reversal: x_mm, y_mm, phi_deg
    reversal_keep: float  # share of the model error (estimate) that survives a tendon reversal
    gate_probability: float  # chi-square (3 dof) probability of the Mahalanobis gate
    reacquire_after: int  # consecutive consistent rejections that mean "the model error jumped"
    history_s: float  # how far back camera samples can be applied (latency + jitter margin)
    fk_tolerance_mm: float  # accepted tendon residual of the warm-started model inversion
    jacobian_period_s: float  # how often the model Jacobian (for the quantisation noise) is refreshed
    adapt_updates: int  # memory (camera updates) of the noise adaptation; 0: no adaptation
    adapt_range: tuple[float, float]  # bounds of the adapted scale of the model-error random walk
    adapt_prior_travel_mm: float  # the derived noise counts as one update after this much tendon travel
    reversal_play_max_mm: tuple[float, ...] = ()  # per tendon: 0 (or absent) = the model flips its friction
    #   when the encoders reverse; > 0 = the drive's play is unknown: the model keeps the old direction until
    #   the camera confirms the flip, or the tendon has moved back this much (see TipEstimator)
    reversal_confirm_d2: float = 2.0 * math.log(100.0)  # log-likelihood margin (x2) of that confirmation
    encoder_fit_steps: int = 0  # sub-count reading: a line through this many readings (< 3: off; ENCODER_FIT_STEPS)
    turn_window_s: float = TURN_WINDOW_S  # a drive without calibrated play whose encoders stopped within this
    #   time may have turned inside the direction deadband: the camera may show the flip first (0: off)
    restamp: bool = False  # a time base the encoders' motion shows wrong (timebase.py): apply the samples at
    #   their stamp plus the measured offset (False: only report it, est.time_base)
    gap_after_s: float = 0.0  # no camera sample applied for longer than this (s after the newest one's t_taken):
    #   the model error grows with the square of the tendon travel since (a smooth error drifting away; 0: off)
    retime_window_s: float = 0.0  # a flip made by travel at the measured play that a camera sample taken within
    #   this time after it shows too early is moved to that sample's time (0: off)
    camera_per_step: int = 0  # at most this many camera samples applied per step, the oldest first; the rest wait
    #   for the next steps (a real-time loop: a burst of late frames spread over the steps; 0: all at once)
    camera_after_send: bool = False  # a step's camera samples applied after its estimate, in prepare() (a
    #   real-time loop's time after the send): they reach the next step's estimate, one period later

    def __post_init__(self) -> None:
        try:
            self._check()
        except (TypeError, ValueError) as exc:
            raise InputError(f"FilterSettings: a field has the wrong type ({exc})") from None

    def _check(self) -> None:
        checks = {
            "control_rate_hz": self.control_rate_hz > 0,
            "variant": self.variant in VARIANTS,
            "camera_sigma": len(self.camera_sigma) == 3 and all(s > 0 for s in self.camera_sigma),
            "camera_frame": len(self.camera_frame) == 4 and self.camera_frame[1] > 0,
            "encoder_sigma_mm": self.encoder_sigma_mm >= 0,
            "direction_deadband_mm": self.direction_deadband_mm >= 0,
            "bias_sigma": len(self.bias_sigma) == 3 and all(s > 0 for s in self.bias_sigma),
            "bias_travel_mm": self.bias_travel_mm > 0,
            "bias_time_s": self.bias_time_s > 0,
            "reversal_sigma": len(self.reversal_sigma) == 3 and all(s >= 0 for s in self.reversal_sigma),
            "reversal_keep": 0.0 <= self.reversal_keep <= 1.0,
            "gate_probability": 0.0 < self.gate_probability < 1.0,
            "reacquire_after": self.reacquire_after >= 1,
            "history_s": self.history_s > 0,
            "fk_tolerance_mm": self.fk_tolerance_mm > 0,
            "jacobian_period_s": self.jacobian_period_s >= 0,
            "adapt_updates": self.adapt_updates >= 0,
            "adapt_range": len(self.adapt_range) == 2 and 0 < self.adapt_range[0] <= 1.0 <= self.adapt_range[1],
            "adapt_prior_travel_mm": self.adapt_prior_travel_mm > 0,
            "reversal_play_max_mm": all(v >= 0 for v in self.reversal_play_max_mm),
            "reversal_confirm_d2": self.reversal_confirm_d2 > 0,
            "turn_window_s": self.turn_window_s >= 0,
            "encoder_fit_steps": self.encoder_fit_steps >= 0,
            "gap_after_s": self.gap_after_s >= 0,
            "retime_window_s": self.retime_window_s >= 0,
            "camera_per_step": isinstance(self.camera_per_step, int) and self.camera_per_step >= 0,
            "camera_after_send": isinstance(self.camera_after_send, bool),
        }
        for name, ok in checks.items():
            value = getattr(self, name)
            if not ok or not np.all(np.isfinite(np.asarray(value, dtype=float) if name != "variant" else 0.0)):
                raise InputError(f"FilterSettings.{name} = {value!r} is not valid")

    @property
    def gate_d2(self) -> float:
        """Squared Mahalanobis distance above which a camera sample is rejected."""
        return float(2.0 * gammaincinv(1.5, self.gate_probability))  # the chi-square (3 dof) quantile

    @property
    def R_camera(self) -> np.ndarray:
        """Camera noise covariance in the base frame (mm^2, deg^2)."""
        rot, scale, _, _ = self.camera_frame
        sx, sy, sp = self.camera_sigma
        A = planar_rotation(math.radians(rot)).T / scale  # d(base xy) / d(camera xy)
        R = np.zeros((3, 3))
        R[:2, :2] = A @ np.diag([sx**2, sy**2]) @ A.T
        R[2, 2] = sp**2
        return R

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d) -> "FilterSettings":
        names = {f.name for f in fields(cls)}
        optional = {f.name for f in fields(cls) if f.default is not MISSING}  # added later: older recordings lack them
        unknown = set(d) - names
        missing = names - set(d) - optional
        if unknown or missing:
            raise InputError(
                f"filter settings: unknown keys {sorted(unknown)}, missing keys {sorted(missing)}"
            )
        kw = dict(d)
        tuples = {"camera_sigma", "camera_frame", "bias_sigma", "reversal_sigma", "adapt_range", "reversal_play_max_mm"}
        ints = {"reacquire_after", "adapt_updates", "encoder_fit_steps", "camera_per_step"}
        for k in tuples & set(kw):
            kw[k] = tuple(float(v) for v in kw[k])
        for k in ints & set(kw):
            kw[k] = int(kw[k])
        kw["variant"] = str(kw["variant"])
        bools = {"restamp", "camera_after_send"}
        for k in bools & set(kw):
            kw[k] = bool(kw[k])
        for k in (names - tuples - ints - bools - {"variant"}) & set(kw):
            kw[k] = float(kw[k])
        return cls(**kw)


def model_accuracy_sigma(desc: Description, variant: str) -> tuple[float, float, float]:
    """A-priori 1-sigma model error (x_mm, y_mm, phi_deg) of a model variant.

    From the description's measured mean absolute errors (``[accuracy.<variant>]``; for the
    paper prototype its Table I): for a zero-mean Gaussian, the mean of |e| is
    sigma sqrt(2/pi) in 1-D and the mean of the Euclidean norm of an isotropic 2-D error
    is sigma sqrt(pi/2).
    """
    if variant not in VARIANTS:
        raise InputError(f"unknown model variant {variant!r}; choose one of {', '.join(VARIANTS)}")
    if variant not in desc.accuracy:
        raise InputError(
            f"description {desc.name!r} ({desc.source or 'in memory'}) has no [accuracy.{variant}] table: the "
            f"filter needs the model's measured accuracy (pos_mae_mm, ang_mae_deg) to size its model error"
        )
    pos_mae, phi_mae = desc.accuracy[variant]
    s_xy = pos_mae / math.sqrt(math.pi / 2.0)
    s_phi = phi_mae * math.sqrt(math.pi / 2.0)
    return (s_xy, s_xy, s_phi)


def filter_settings_for(
    desc: Description, sensors: SensorSpec, *, control_rate_hz: float, variant: Literal["improved", "simplified", "pcc"] | str = "improved"
) -> FilterSettings:
    """Derive the filter's settings from the model's description and the sensors.

    - camera noise, frame: ``sensors.camera`` sigmas; the description's calibrated
      ``camera_misalignment`` effect (identity if none) maps them to the base frame;
    - encoder: quantisation 1-sigma ``resolution / sqrt(12)``; direction deadband of
      1.5 counts (a one-count change, e.g. a servo dithering at rest, is not a reversal;
      two counts are); warm-start tolerance 1 % of a count;
    - model error: a-priori sigma from the paper's measured accuracy of ``variant``
      (:func:`model_accuracy_sigma`); as a random walk it builds up by that much over one
      tendon stroke (``D0 * bending limit``, eq. 18: the model is exact straight, paper V:
      its error grows with the bending) and, at rest, over :data:`MODEL_ERROR_REST_TIME_S`;
      a tendon reversal renews its uncertainty by the same sigma (friction and play change
      sides) and keeps its estimate (``reversal_keep = 1``: compliance, coupling, a tip load,
      drift or a friction-coefficient error persist through a reversal);
    - reversal confirmation: a tendon whose drive play the description does not know (no
      calibrated ``backlash`` effect) flips the model's friction only when the camera
      favours the flipped model by ``reversal_confirm_d2`` (a likelihood ratio of 100), or
      after :data:`REVERSAL_PLAY_MAX_MM` of travel back; with a calibrated play the play
      operator times the flip and the model flips at once;
    - noise adaptation: 1 s of camera frames of memory, the random walk scaled within
      :data:`ADAPT_RANGE`; the derived value weighs as one frame at the drive's rate limit;
    - gate: chi-square at :data:`GATE_PROBABILITY`; re-acquisition after the smallest
      n >= 2 with ``outlier_prob ** n < REACQUIRE_FALSE_ALARM``;
    - history: three times (latency + camera period), at least 0.25 s; the Jacobian of
      the quantisation noise is refreshed once per camera period (it only scales Q_e);
    - a flip made by travel at the measured play: the encoders time it only to the play's
      spread over the drive's speed, so the first camera frame after it (within
      :data:`RETIME_FRAMES` frame periods, the drive at most :data:`RETIME_PLAY_SHARE` of the
      play further) moves it to its own time where the model before the flip explains the
      frame better;
    - a camera gap (no sample applied for latency + :data:`GAP_FRAMES` periods): the model
      error is a smooth function of the configuration, not a random walk, so over a gap it
      drifts by up to its a-priori size per stroke, ``bias_sigma * travel / bias_travel_mm``,
      and its variance grows with the square of the travel (see :func:`kalman.gap_noise`).
    """
    if not (isinstance(control_rate_hz, (int, float)) and math.isfinite(control_rate_hz) and control_rate_hz > 0):
        raise InputError(f"control_rate_hz must be a positive number, got {control_rate_hz!r}")
    cam, enc = sensors.camera, sensors.encoder
    res = enc.resolution_mm
    # A perfect (zero-noise) camera would make R singular: floor at 1 % of a count / 1e-4 deg.
    sigma = (max(cam.noise_xy_mm, 0.01 * res, 1e-6), max(cam.noise_xy_mm, 0.01 * res, 1e-6), max(cam.noise_phi_deg, 1e-4))
    p_out = cam.outlier_prob
    if p_out <= 0.0:
        n_reacq = 2
    else:
        n_reacq = max(2, math.ceil(math.log(REACQUIRE_FALSE_ALARM) / math.log(min(p_out, 0.5))))
    return FilterSettings(
        control_rate_hz=float(control_rate_hz),
        variant=str(variant),
        camera_sigma=sigma,
        camera_frame=tuple(float(v) for v in camera_params(desc)),
        encoder_sigma_mm=res / math.sqrt(12.0),
        direction_deadband_mm=direction_deadband_mm(res),
        bias_sigma=model_accuracy_sigma(desc, variant),
        bias_travel_mm=desc.q_bend_limit_mm(),
        bias_time_s=MODEL_ERROR_REST_TIME_S,
        reversal_sigma=model_accuracy_sigma(desc, variant),
        reversal_keep=1.0,
        gate_probability=GATE_PROBABILITY,
        reacquire_after=n_reacq,
        history_s=max(0.25, 3.0 * (cam.latency_s + 1.0 / cam.rate_hz)),
        fk_tolerance_mm=max(0.01 * res, 1e-9),
        jacobian_period_s=1.0 / cam.rate_hz,
        adapt_updates=max(1, round(ADAPT_MEMORY_S * cam.rate_hz)),
        adapt_range=ADAPT_RANGE,
        adapt_prior_travel_mm=desc.limits.q_rate_mm_s / cam.rate_hz,
        reversal_play_max_mm=tuple(0.0 if w > 0 else REVERSAL_PLAY_MAX_MM for w in DriveEffects.of(desc).backlash_mm),
        gap_after_s=cam.latency_s + GAP_FRAMES / cam.rate_hz,
        retime_window_s=RETIME_FRAMES / cam.rate_hz,
    )

