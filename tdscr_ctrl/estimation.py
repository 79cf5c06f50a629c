"""Tip state estimation: the encoder-driven model fused with the (slow, late, noisy) camera.

Data flow, one control step (:meth:`TipEstimator.step`)::

    EncoderState ──drive effects, rule-8 directions──> tendon q, s ──model.fk_warm──> model pose m_k
                 (a reversal whose drive play is unknown: the tendon sits in its play until the camera
                  shows it moving back, see "Reversals" below)
                                                                                        │
    CameraSample(s) ──camera frame -> base frame──> z at t_taken ──Mahalanobis gate──┐  │
                                                                                     ▼  ▼
                      anchor (filter state at the newest camera sample's t_taken) ──KF──> Estimate

The filter (a linear Kalman filter, filterpy's ``predict``/``update``)
-------------------------------------------------------------------------
State ``s = [x, y, phi, b_x, b_y, b_phi]`` (mm, mm, deg): the tip pose and the model
error ``b = true pose - model pose`` (``Estimate.bias``). The encoders are the filter's
*input*: the model turns each reading into a pose ``m_k``, and

    pose_k = m_k + b_k + e_k     e_k ~ N(0, Q_e,k)   encoder quantisation through the Jacobian
    b_k    = b_{k-1} + w_k       w_k ~ N(0, Q_b,k)   model error: a random walk
    z      = pose(t_taken) + v   v ~ N(0, R)         camera, mapped to the base frame

``Q_b,k = diag(lam * bias_sigma^2 (travel_k / bias_travel_mm + dt_k / bias_time_s)
+ reversal_sigma^2 * reversals_k)``: the model error wanders with tendon travel and
(slowly) with time, and is renewed when a tendon reverses (friction and play change
sides). ``lam`` (per axis, 1 = as derived) is adapted online by covariance matching of
the camera innovations (weighted least squares with a 1 s memory, wild innovations
clipped), so a model that turns out better or worse than the paper's accuracy gets a
consistent covariance.

The model is nonlinear in ``q`` but ``q`` is measured, so the filter is *linear in its
state*: ``F = [[0, I], [0, I]]``, ``u = [m_k, 0]``, ``H = [I, 0]``. A plain Kalman filter
is therefore the exact Bayesian filter of this model (an EKF would linearise nothing and
a UKF would spend 13 sigma points on a linear map), so the KF is the right filterpy tool.

Latency, exactly, in closed form
--------------------------------
``F`` is idempotent (``F^n = F``) and the process noise adds up, so the transition from
any instant ``i`` to any later ``j`` is one step: ``F``, input ``m_j`` and the noise
``[[dC + Q_e,j, dC], [dC, dC]]`` with ``dC = C_j - C_i``, where ``C`` is the cumulative
model-error variance kept per control step. The filter therefore lives at an *anchor*:
the state at the ``t_taken`` of the newest camera sample applied. A new sample is
applied by one transition from the anchor to its ``t_taken`` (model pose and ``C``
interpolated between the buffered control steps), which becomes the new anchor; the
estimate "now" is one transition from the anchor to the present step. Because nothing
but encoders (known inputs) happens between the anchor and now, this gives the same
numbers as rolling back to ``t_taken``, updating, and re-propagating step by step
(tests/test_estimation.py checks it against that brute-force filter to 1e-9), at O(1)
cost per sample, and a delayed camera ends bit for bit where an undelayed one ends. A
sample taken before the anchor (out of order) rolls back over the anchors instead: from
the last anchor before its ``t_taken``, it and the later samples are re-applied in time
order.

Noise from the descriptions (:func:`filter_settings_for`, README.md): ``R`` from
the camera's noise sigmas (rotated and scaled into the base frame by the description's
calibrated camera frame), ``Q_e = J diag(res^2 / 12) J^T`` from the encoder resolution
and the model Jacobian, the initial model error, its random walk and its renewal at
reversals from the model's accuracy as the paper measured it, for the model's variant.

Robustness: a dropout (``valid=False``) is counted and skipped (prediction only: the
covariance keeps growing); a sample whose Mahalanobis distance exceeds the chi-square
gate is rejected and recorded (:attr:`TipEstimator.rejected`); when several consecutive
rejected samples agree with each other (the model error jumped) the filter re-acquires
on the camera. A NaN reading, a time that does not advance, a model that cannot place
the reading, or a non-finite filter give ``Estimate(ok=False)`` (the fields repeat the
last good estimate) and never raise: the loop holds. Camera samples that arrive during
a bad step are kept and applied at the next good one.

Reversals with an unknown drive play (``reversal_play_max_mm`` > 0 for a tendon whose
description has no calibrated backlash): from the turn, the model takes the tendon to sit
in its play (old friction direction, the tendon where it turned). Each camera sample is
tested against "it left the play at a fraction FLIP_FRACTIONS of the way since the previous
sample, moving back with the flipped friction since"; the likeliest flip, if it beats "still
in the play" by ``reversal_confirm_d2``, is made there: the buffered model poses from then
on are recomputed and the reversal's model-error renewal applied. The drive travel at the
flip is the play, measured online (:attr:`TipEstimator.play_mm`, :attr:`TipEstimator.reversals`);
the tendon's next reversal flips after that much travel unless the camera shows it sooner,
and without confirmation after ``reversal_play_max_mm``. (Rule 8 alone would flip the model
at the first encoder counts, a play's travel before a real drive does.) A first motion from
rest only bounds the play from below (:attr:`TipEstimator.play_lower_mm`); it stands in for
the play until a real reversal is measured (README: why not twice it). A flip must also
pass the gate under the flipped model (an outlier confirms nothing).

Turns inside the direction deadband (``turn_window_s`` > 0, a drive whose play the camera
measured as zero, or the settings say is): a smooth turn flips the friction before the
encoders have come back the deadband; while they stand still (for less than
``turn_window_s``), a sample the model cannot explain is also tested against "turned:
friction flipped, nothing moved" and a confirmed turn flips the model at once
(``ReversalEvent.how == "turn"``; the camera may take it back: "unturn").

Optional sub-count encoder reading (``encoder_fit_steps`` >= 3, off by default): a moving
encoder is read between its counts by a line through its last readings, clipped to the
count it shows, and its quantisation variance shrinks accordingly (README: measured effect,
and why it is off).

What the filter cannot do: tell a camera-frame error from a model error (both are the
same residual); the camera frame must come calibrated (a ``camera_misalignment`` effect
in the model's description, as calibration writes it). Where the model is exact (no
effect acts on that axis) the filter can only tie it.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections import deque
from dataclasses import MISSING, asdict, dataclass, fields
from typing import Literal, Sequence

import numpy as np
from filterpy.kalman import predict as kf_predict
from filterpy.kalman import update as kf_update
from scipy.stats import chi2

from .conventions import DirectionTracker
from .conventions import DEG_PER_RAD, MM_PER_M, planar_rotation, wrap_deg
from .description import Description
from .errors import InputError
from .model.catheter import VARIANTS, CatheterModel
from .model import residual_map
from .model.effects import DriveEffects, base_from_camera, camera_params, play_step
from .sensor_spec import SensorSpec
from .signals import CameraSample, EncoderState, Estimate

#: ASSUMED (no measurement): with the catheter at rest the model error (tendon creep,
#: thermal drift of the tendon zeros) wanders by the model's accuracy in this time.
MODEL_ERROR_REST_TIME_S = 60.0
#: Noise adaptation (covariance matching of the innovations): memory in seconds of camera
#: frames, and the range the derived model-error random walk may be scaled within.
ADAPT_MEMORY_S = 1.0
ADAPT_RANGE = (1e-4, 1e2)
ADAPT_CLIP = float(chi2.ppf(0.99, 1))  #: innovations above the 99 % point count as that much
#: Probability that a consistent camera sample passes the gate (chi-square, 3 dof).
GATE_PROBABILITY = 1.0 - 1e-4
#: A run of rejected samples is a jump of the model error, not outliers, when its chance
#: as outliers (outlier_prob ** n) is below this.
REACQUIRE_FALSE_ALARM = 1e-6
#: ASSUMED bound on the unknown play of a tendon drive (a lead screw and a sheath): a reversal the
#: camera has not confirmed after this much travel back is taken as made
REVERSAL_PLAY_MAX_MM = 0.3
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

_Z3 = np.zeros((3, 3))
_I3 = np.eye(3)
_F = np.block([[_Z3, _I3], [_Z3, _I3]])  # pose_j = m_j + b_i (+ noise); b_j = b_i (+ noise)
_B = np.eye(6)
_H = np.hstack([_I3, _Z3])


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
        }
        for name, ok in checks.items():
            value = getattr(self, name)
            if not ok or not np.all(np.isfinite(np.asarray(value, dtype=float) if name != "variant" else 0.0)):
                raise InputError(f"FilterSettings.{name} = {value!r} is not valid")

    @property
    def gate_d2(self) -> float:
        """Squared Mahalanobis distance above which a camera sample is rejected."""
        return float(chi2.ppf(self.gate_probability, 3))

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
        ints = {"reacquire_after", "adapt_updates", "encoder_fit_steps"}
        for k in tuples & set(kw):
            kw[k] = tuple(float(v) for v in kw[k])
        for k in ints & set(kw):
            kw[k] = int(kw[k])
        kw["variant"] = str(kw["variant"])
        for k in (names - tuples - ints - {"variant"}) & set(kw):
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
      the quantisation noise is refreshed once per camera period (it only scales Q_e).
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
        direction_deadband_mm=1.5 * res,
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
    )


@dataclass(frozen=True)
class Rejection:
    """A camera sample the filter did not use: why, and how far it was from the estimate."""

    t_taken_s: float
    t_arrival_s: float
    reason: Literal["gate", "stale", "non-finite"]
    mahalanobis2: float = float("nan")


@dataclass(frozen=True)
class ReversalEvent:
    """A tendon reversal whose drive play is unknown: the encoders reversed at ``t_detected_s``,
    the model's friction flipped at ``t_made_s`` after ``travel_mm`` of travel back (an
    online measurement of the play), ``how``: "camera" (the camera favoured the flipped
    model), "travel" (REVERSAL_PLAY_MAX_MM reached), "back" (the tendon turned back first) or
    "turn" (the camera showed the friction flipped while the encoders still stood at the turn:
    a drive without play that turned inside the direction deadband; ``t_detected_s`` is then
    the encoders' last recorded motion) or "unturn" (the camera took such a turn back).
    ``from_rest``: the tendon's first motion from the straight catheter, whose drive started
    somewhere inside its play: its travel is not the play and is not learned as such."""

    tendon: int
    t_detected_s: float
    t_made_s: float
    travel_mm: float
    how: Literal["camera", "travel", "back", "turn", "unturn"]
    from_rest: bool = False


@dataclass
class EstimatorCounts:
    """Running totals of what happened to inputs (for reports and tests)."""

    steps: int = 0
    not_ok: int = 0
    camera_used: int = 0
    camera_rejected: int = 0
    camera_dropouts: int = 0
    reacquisitions: int = 0
    out_of_order: int = 0
    fk_fallbacks: int = 0
    resets: int = 0


@dataclass(frozen=True)
class _Meas:
    """A camera sample ready to apply: base-frame pose, its noise, and the model at t_taken."""

    t_s: float
    t_arrival_s: float
    z: np.ndarray  # (3,) base frame
    R: np.ndarray  # (3, 3)
    m: np.ndarray  # (3,) model pose at t_taken
    C: np.ndarray  # (7,) at t_taken: discounted cumulative model-error variance, random walk (3) and
    # reversal renewals (3), and the number of reversals so far (see _bias_noise)
    Qe: np.ndarray  # (3, 3) model-pose noise at t_taken


@dataclass(frozen=True)
class _Anchor:
    """Filter state at the t_taken of an applied sample (or at the start / a re-acquisition).

    ``lam`` scales the bias random walk per axis (noise adaptation); ``num``/``den`` are the
    running sums it is the ratio of.
    """

    t_s: float
    C: np.ndarray  # (7,) as _Meas.C
    x: np.ndarray  # (6,)
    P: np.ndarray  # (6, 6)
    lam: np.ndarray  # (3,)
    num: np.ndarray  # (3,)
    den: np.ndarray  # (3,)
    meas: _Meas | None = None  # the sample that produced it (None: start or re-acquisition)


def _decay(Ca: np.ndarray, Cb: np.ndarray, keep: float) -> float:
    """Factor by which the model error is kept from Ca to Cb: keep ** (reversals in between)."""
    n = Cb[6] - Ca[6]
    return 1.0 if n == 0 else keep**n


def _bias_noise(Ca: np.ndarray, Cb: np.ndarray, lam: np.ndarray, keep: float) -> tuple[float, np.ndarray]:
    """(decay, diagonal of the model-error noise) accumulated from Ca to Cb (C = [D_rw, D_rev, N])."""
    f = _decay(Ca, Cb, keep)
    return f, lam * (Cb[:3] - f * f * Ca[:3]) + (Cb[3:6] - f * f * Ca[3:6])


def _transition(a: _Anchor, m: np.ndarray, C: np.ndarray, Qe: np.ndarray, keep: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact multi-step prediction from an anchor to an instant with model pose m, cumulative C."""
    f, q = _bias_noise(a.C, C, a.lam, keep)
    dC = np.diag(q)
    Q = np.empty((6, 6))
    Q[:3, :3] = dC + Qe
    Q[:3, 3:] = Q[3:, :3] = Q[3:, 3:] = dC
    F = _F if f == 1.0 else f * _F
    x, P = kf_predict(a.x, a.P, F=F, Q=Q, u=np.concatenate([m, np.zeros(3)]), B=_B)
    return x, 0.5 * (P + P.T)


def _innovation(x: np.ndarray, P: np.ndarray, meas: _Meas) -> tuple[np.ndarray, np.ndarray, float]:
    """Heading-unwrapped measurement, its innovation, squared Mahalanobis distance."""
    z = meas.z.copy()
    z[2] = x[2] + float(wrap_deg(z[2] - x[2]))  # the camera may wrap phi to [-180, 180)
    y = z - x[:3]
    d2 = float(y @ np.linalg.solve(P[:3, :3] + meas.R, y))
    return z, y, d2


class TipEstimator:
    """Kalman filter of the tip pose from encoders (through the model) and camera samples.

    ``model`` is the controller's model (never the plant's truth); ``p`` its parameter
    vector (default ``model.p_nominal``; a calibrated vector after calibration). The
    model's description supplies the drive effects (a calibrated backlash or drift is
    applied to the encoder readings before the model); the camera frame comes from the
    settings. See the module docstring for the equations.

    After each :meth:`step`: :attr:`pose_cov` is the 3x3 covariance of the returned pose
    (mm^2, mm deg, deg^2), :attr:`rejected` lists every rejected camera sample
    (:class:`Rejection`), :attr:`counts` holds the running totals and :attr:`noise_scale`
    the adapted scale of the model-error random walk per axis (x, y, phi).
    """

    def __init__(self, model: CatheterModel, settings: FilterSettings, p: np.ndarray | None = None):
        self.model = model
        self.settings = settings
        self.p = model.p_nominal if p is None else np.asarray(p, dtype=float).copy()
        if self.p.shape != model.p_nominal.shape or not np.all(np.isfinite(self.p)):
            raise InputError(f"parameter vector must be {model.p_nominal.size} finite numbers, got {p!r}")
        self._drive = DriveEffects.of(model.desc)
        self._has_map = any(e.name == residual_map.NAME for e in model.desc.effects)
        self._R = settings.R_camera
        self._gate_d2 = settings.gate_d2
        self._sb2 = np.square(np.asarray(settings.bias_sigma, dtype=float))
        self._Sb = np.diag(self._sb2)
        self._enc_var = settings.encoder_sigma_mm**2
        self._rev2 = np.square(np.asarray(settings.reversal_sigma, dtype=float))
        self._keep = float(settings.reversal_keep)
        self._keep2 = self._keep**2
        self._s_prev: np.ndarray | None = None
        self._tol_m = settings.fk_tolerance_mm / MM_PER_M
        self._alpha = 1.0 / settings.adapt_updates if settings.adapt_updates > 0 else 0.0
        self._lam_lo, self._lam_hi = settings.adapt_range
        self.rejected: list[Rejection] = []
        self.counts = EstimatorCounts()
        self.pose_cov = np.full((3, 3), np.nan)
        self._t: list[float] = []
        self._q_enc_last = np.full(model.nseg, np.nan)  # the last accepted encoder reading (mm)
        self._m: list[np.ndarray] = []
        self._C: list[np.ndarray] = []
        self._Qe: list[np.ndarray] = []
        self._pending: list[CameraSample] = []
        self._tracker = DirectionTracker(model.nseg, settings.direction_deadband_mm)
        pm = np.asarray(settings.reversal_play_max_mm, dtype=float)
        if pm.size not in (0, model.nseg):
            raise InputError(f"FilterSettings.reversal_play_max_mm needs 0 or {model.nseg} values, got {pm.size}")
        self._play_max = pm if pm.size else np.zeros(model.nseg)
        self._committed: np.ndarray | None = None  # the directions the model uses (rule 8, confirmed)
        self._offset = np.zeros(model.nseg)  # tendon = drive + offset (the play taken up at made reversals)
        self._rev_q0 = np.full(model.nseg, np.nan)  # tendon where an unconfirmed reversal began (it sits there)
        self._rev_d0 = np.full(model.nseg, np.nan)  # drive position there
        self._rev_t0 = np.full(model.nseg, np.nan)
        self.play_mm = np.full(model.nseg, np.nan)  # the play of each drive: mean of the camera-measured reversals
        self.play_lower_mm = np.full(model.nseg, np.nan)  # the first engagement from rest: a lower bound
        self._plays: list[list[float]] = [[] for _ in range(model.nseg)]
        self._moved = np.zeros(model.nseg, dtype=bool)  # the drive has left the straight catheter
        self._rev_rest = np.zeros(model.nseg, dtype=bool)  # the waiting reversal is the first motion from rest
        self._t_moved = np.full(model.nseg, -math.inf)  # each drive's last motion the rule-8 tracker recorded
        self._early = np.zeros(model.nseg, dtype=bool)  # flipped by the camera, the encoders still at the turn
        self._turn_ok = (self._drive.backlash_mm <= 0) & (settings.turn_window_s > 0)
        nf = settings.encoder_fit_steps
        self._enc_hist: deque[tuple[float, np.ndarray]] = deque(maxlen=max(nf, 1))  # (t, raw reading): sub-count fit
        i = np.arange(max(nf, 3))  # with independent count errors, the share of their variance the fit keeps
        self._fit_share = 1.0 / i.size + ((i.size - 1) / 2.0) ** 2 / float(np.sum((i - i.mean()) ** 2))
        self._res = settings.encoder_sigma_mm * math.sqrt(12.0)  # the encoder count (mm)
        self._q: list[np.ndarray] = []  # drive-side tendon position per buffered step
        self._qt: list[np.ndarray] = []  # tendon position the model used per buffered step
        self.reversals: list[ReversalEvent] = []
        self._tendon_prev: np.ndarray | None = None
        self._tau_prev: np.ndarray | None = None
        self._fk_key: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (q_t, s, pose) of the last fk
        self._J: np.ndarray | None = None
        self._t_J = -math.inf
        self._last: Estimate | None = None
        self._anchors: list[_Anchor] = []
        self._streak: list[_Meas] = []

    # ---- public --------------------------------------------------------------------
    @property
    def rejected_t_taken_s(self) -> tuple[float, ...]:
        """``t_taken_s`` of every rejected camera sample so far (for the recorder)."""
        return tuple(r.t_taken_s for r in self.rejected)

    @property
    def model_directions(self) -> np.ndarray | None:
        """The friction directions the model uses now (+1 pulled, -1 released): the encoders'
        (rule 8), except a tendon still sitting in an unknown play or turned by the camera
        (None before the first reading)."""
        return None if self._committed is None else self._committed.copy()

    @property
    def noise_scale(self) -> np.ndarray:
        """Current adapted scale of the model-error random walk (x, y, phi); 1 = as derived."""
        return self._anchors[-1].lam.copy() if self._anchors else np.ones(3)

    def step(self, encoder: EncoderState, camera: Sequence[CameraSample]) -> Estimate:
        """Predict with this encoder reading, apply this step's camera samples at their
        ``t_taken_s``, and return the estimate at ``encoder.t_s`` (mm, deg). Never raises
        on bad data: ``ok=False`` then (see the module docstring)."""
        self.counts.steps += 1
        self._pending.extend(camera)
        got = self._model_step(encoder)
        if got is None:
            return self._not_ok(encoder.t_s)
        m, C, Qe = got
        used = rejected = dropouts = 0
        pending, self._pending = self._pending, []
        for smp in sorted(pending, key=lambda c: (c.t_taken_s, c.t_arrival_s)):
            verdict = self._apply(smp)
            if verdict == "pending":
                self._pending.append(smp)
            elif verdict == "used":
                used += 1
            elif verdict == "dropout":
                dropouts += 1
            else:
                rejected += 1
        self.counts.camera_used += used
        self.counts.camera_rejected += rejected
        self.counts.camera_dropouts += dropouts
        m, C, Qe = self._m[-1], self._C[-1], self._Qe[-1]  # (a confirmed reversal rewrites them)
        x, P = _transition(self._anchors[-1], m, C, Qe, self._keep)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
            self.counts.resets += 1
            self._anchors = [self._prior_anchor(self._t[-1], m, C, Qe)]
            self._streak = []
            return self._not_ok(encoder.t_s)
        self._trim()
        self.pose_cov = P[:3, :3].copy()
        est = Estimate(
            t_s=float(encoder.t_s),
            pose=x[:3].copy(),
            std=np.sqrt(np.diag(P[:3, :3])),
            model_pose=m.copy(),
            bias=x[3:].copy(),
            camera_used=used,
            camera_rejected=rejected,
            camera_dropouts=dropouts,
            ok=True,
        )
        self._last = est
        return est

    # ---- model side ------------------------------------------------------------------
    def _prior_anchor(self, t: float, m: np.ndarray, C: np.ndarray, Qe: np.ndarray) -> _Anchor:
        """The a-priori state: pose = model pose, model error 0 with the model's accuracy."""
        Sb = self._Sb
        # the derived noise (lam = 1) counts as one update after adapt_prior_travel_mm of travel
        d0 = self._sb2 * self.settings.adapt_prior_travel_mm / self.settings.bias_travel_mm
        w0 = d0 * d0 / (np.diag(self._R) + d0) ** 2
        return _Anchor(t, C.copy(), np.concatenate([m, np.zeros(3)]), np.block([[Sb + Qe, Sb], [Sb, Sb]]),
                       np.ones(3), w0.copy(), w0.copy())

    def _model_step(self, encoder: EncoderState):
        """Encoder reading -> (model pose, cumulative C, Q_e), appended to the history; None if unusable."""
        q_enc = np.asarray(encoder.q_mm, dtype=float)
        t = float(encoder.t_s)
        if q_enc.shape != (self.model.nseg,) or not np.all(np.isfinite(q_enc)) or not math.isfinite(t):
            return None
        if self._t and t == self._t[-1] and self._m and np.array_equal(q_enc, self._q_enc_last):
            # the same reading again (a real-time driver's read() between two device readings): nothing
            # new to predict; the same stamp with another reading is bad input (below)
            return self._m[-1], self._C[-1], self._Qe[-1]
        if self._t and t <= self._t[-1]:
            return None
        # drive effects of the model's description (calibrated): drift, then the play operator
        q_t = q_enc + self._drive.drift_mm_s * t
        if np.any(self._drive.backlash_mm > 0):
            prev = np.zeros_like(q_t) if self._tendon_prev is None else self._tendon_prev
            q_t = play_step(prev, q_t, self._drive.backlash_mm)
        q_drv = q_t.copy()  # the tendon as the drive side puts it (encoders + calibrated drive effects)
        moving = self._tracker.moving(q_drv)  # (the tracker does not change before its update below)
        s_enc = self._tracker.peek(q_drv)
        s = self._used_directions(s_enc, q_drv, t, moving)
        sub, qvar = self._subcount(q_enc, t)
        q_t = np.where(~np.isnan(self._rev_q0), self._rev_q0, q_drv + self._offset + sub)
        q_m = q_t / MM_PER_M
        if self._fk_key is not None and np.array_equal(self._fk_key[0], q_t) and np.array_equal(self._fk_key[1], s):
            pose_si, tau = self._fk_key[2], self._tau_prev  # nothing moved (a hold): the same pose
        else:
            got = self._fk(q_m, s)
            if got is None:
                return None
            pose_si, tau = got
        self._fk_key = (q_t.copy(), s.copy(), pose_si)
        self._t_moved[moving] = t  # (the motion update() records)
        self._tracker.update(q_drv)
        self._moved |= np.abs(q_drv) > self._tracker.deadband_mm
        m = np.array([pose_si[0] * MM_PER_M, pose_si[1] * MM_PER_M, pose_si[2] * DEG_PER_RAD])
        # Jacobian (mm/mm, deg/mm) for the quantisation noise, refreshed every jacobian_period_s
        if self._J is None or t - self._t_J >= self.settings.jacobian_period_s:
            jt = self.model.jac_tau(tau, s, self.p)
            J = np.asarray(jt[2]) @ np.linalg.inv(np.asarray(jt[3]))
            J[2] *= DEG_PER_RAD / MM_PER_M
            if np.all(np.isfinite(J)):
                self._J, self._t_J = J, t
        if self._J is None:
            Qe = np.zeros((3, 3))
        elif np.all(qvar == 1.0):
            Qe = self._enc_var * (self._J @ self._J.T)
        else:  # the sub-count fit of a moving encoder leaves a share of its quantisation variance
            Qe = (self._J * (self._enc_var * qvar)) @ self._J.T
        # model-error random walk: bias_sigma^2 per bias_travel_mm of tendon travel and per bias_time_s
        if self._t:
            travel = float(np.sum(np.abs(q_t - self._tendon_prev)))
            dt = t - self._t[-1]
            C = self._renewed(self._C[-1], int(np.count_nonzero(s != self._s_prev)))
            C[:3] += self._sb2 * (travel / self.settings.bias_travel_mm + dt / self.settings.bias_time_s)
        else:
            C = np.zeros(7)
        self._s_prev = s.copy()
        self._t.append(t)
        self._q_enc_last = q_enc.copy()
        self._m.append(m)
        self._q.append(q_drv)
        self._qt.append(q_t.copy())
        self._C.append(C)
        self._Qe.append(Qe)
        self._tendon_prev = q_t
        self._tau_prev = tau
        if not self._anchors:  # first good reading: the prior is anchored here
            self._anchors = [self._prior_anchor(t, m, C, Qe)]
        return m, C, Qe

    def _used_directions(self, s_enc: np.ndarray, q_drv: np.ndarray, t: float, moving: np.ndarray) -> np.ndarray:
        """The directions the model uses: the encoders' (rule 8), except that a tendon with an
        unknown drive play (``reversal_play_max_mm`` > 0) is taken to sit in its play after a
        reversal (old direction, where it turned: the tip does not move) until the camera
        shows it moving back with the flipped friction (:meth:`_apply`), or the drive has
        moved back the play measured at its last reversal (or ``reversal_play_max_mm``).
        ``moving``: the tracker's motion test of ``q_drv``."""
        if self._committed is None:
            self._committed = s_enc.copy()
        for j in range(s_enc.size):
            if self._early[j]:  # flipped by the camera at a turn inside the deadband (:meth:`_turned`)
                if s_enc[j] == self._committed[j]:  # the drive now moves the new way, as the camera said
                    self._early[j] = False
                elif moving[j]:  # it moved on the old way
                    self._early[j] = False
                    self._committed[j] = s_enc[j]
                continue
            if s_enc[j] == self._committed[j]:
                if not math.isnan(self._rev_q0[j]):  # turned back inside the play
                    self.reversals.append(ReversalEvent(j + 1, float(self._rev_t0[j]), t,
                                                        abs(float(q_drv[j] - self._rev_d0[j])), "back",
                                                        bool(self._rev_rest[j])))
                    self._offset[j] = self._rev_q0[j] - q_drv[j]
                    self._end_wait(j)
                continue
            if self._play_max[j] <= 0:
                self._committed[j] = s_enc[j]
                continue
            if math.isnan(self._rev_q0[j]):
                d0 = self._tracker.ref_mm[j]  # where the drive last moved the old way
                self._rev_d0[j], self._rev_q0[j], self._rev_t0[j] = d0, d0 + self._offset[j], t
                self._rev_rest[j] = not self._moved[j]
            if abs(q_drv[j] - self._rev_d0[j]) >= self._play_limit(j):
                self._made(j, t, float(q_drv[j]), "travel", s_enc[j])
        return self._committed.copy()

    def _made(self, j: int, t: float, q_drv_j: float, how: str, direction: float | None = None) -> None:
        """Tendon ``j`` leaves its play at ``t`` with the drive at ``q_drv_j``: the model's friction
        flips, the tendon moves on from where it sat, the play travelled is measured."""
        back = float(self._rev_d0[j]) - q_drv_j  # signed travel of the drive since the turn
        travel = abs(back)
        if how == "travel" and self._play_limit(j) < self._play_max[j]:  # the expected play, not the detection lag
            back = math.copysign(min(travel, self._play_limit(j)), back)
        self._committed[j] = self._tracker.dirs[j] if direction is None else direction
        self._offset[j] = self._rev_q0[j] - self._rev_d0[j] + back  # the tendon moves on from where it sat
        rest = bool(self._rev_rest[j])
        if how == "camera":
            # a real reversal measures the play (averaged over them); the first motion from rest only
            # bounds it from below (the drive started inside it) and stands in until a real one
            if not rest:
                self._plays[j].append(travel)
                self.play_mm[j] = float(np.mean(self._plays[j]))
            else:
                self.play_lower_mm[j] = travel
                if not self._plays[j]:
                    self.play_mm[j] = travel  # stands in for the play until a real reversal measures it
        self.reversals.append(ReversalEvent(j + 1, float(self._rev_t0[j]), float(t), travel, how, rest))  # type: ignore[arg-type]
        self._end_wait(j)

    def _end_wait(self, j: int) -> None:
        """Tendon ``j`` no longer waits in its play."""
        self._rev_q0[j] = self._rev_d0[j] = self._rev_t0[j] = np.nan

    def _subcount(self, q_enc: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Where inside its count each encoder is now (mm, within +-half a count), and the share
        of the quantisation variance left: a least-squares line through the last
        ``encoder_fit_steps`` readings, evaluated now and clipped to the count the encoder shows.
        A drive at rest (or creeping, less than a count per step) gets 0 and the full variance:
        its count errors are one and the same. A moving one gets the ramp the staircase of counts
        samples; with independent count errors the line's end point keeps
        1/n + (n-1)^2/4 / sum((i - mean)^2) of the variance (0.42 for n = 8). (The model's heading
        is (q1 + q2) / D0: where the model is exact, quantisation is its only heading error.)"""
        n = self.settings.encoder_fit_steps
        zero, full = np.zeros_like(q_enc), np.ones_like(q_enc)
        if n < 3:
            return zero, full
        self._enc_hist.append((t, q_enc.copy()))
        if len(self._enc_hist) < n:
            return zero, full
        ts = np.array([h[0] for h in self._enc_hist]) - t
        qs = np.array([h[1] for h in self._enc_hist]) - q_enc
        A = np.column_stack([np.ones_like(ts), ts])
        (c0, slope) = np.linalg.lstsq(A, qs, rcond=None)[0]
        dt = (ts[-1] - ts[0]) / (n - 1)
        moving = np.abs(slope) * dt >= self._res
        half = 0.5 * self._res
        return np.where(moving, np.clip(c0, -half, half), 0.0), np.where(moving, self._fit_share, 1.0)

    def _play_limit(self, j: int) -> float:
        """Drive travel after which an unconfirmed reversal of tendon ``j`` is made (mm): the
        measured play (the mean over real reversals; before any, the first engagement from
        rest stands in), else the bound ``reversal_play_max_mm``."""
        if math.isfinite(self.play_mm[j]):
            return min(float(self.play_mm[j]), float(self._play_max[j]))
        return float(self._play_max[j])

    def _fk(self, q_m: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(pose (SI), first-cell angles) of the model at tendon positions ``q_m`` (m) with directions
        ``s``: warm-started from the last step's angles, cold when that does not converge; None
        when the model cannot place the reading."""
        def placed(out):
            pose, tau = np.asarray(out[0]).ravel(), np.asarray(out[2]).ravel()
            return (pose, tau) if np.all(np.isfinite(pose)) and np.all(np.isfinite(tau)) else None

        if self._tau_prev is not None:
            out = self.model.fk_warm(q_m, s, self.p, self._tau_prev)
            if np.all(np.abs(np.asarray(out[4])) <= self._tol_m):
                return placed(out)
            self.counts.fk_fallbacks += 1
        out = self.model.fk(q_m, s, self.p)
        return placed(out) if np.all(np.abs(np.asarray(out[4])) <= self._tol_m) else None

    def _renewed(self, C: np.ndarray, reversals: int) -> np.ndarray:
        """Cumulative model-error variance C after ``reversals`` tendon reversals: each keeps the
        share ``reversal_keep`` of the model error and renews it by ``reversal_sigma^2``."""
        C = C.copy()
        for _ in range(reversals):
            C[:6] *= self._keep2
            C[3:6] += self._rev2
            C[6] += 1.0
        return C

    def _pose(self, q_mm: np.ndarray, s: np.ndarray) -> np.ndarray | None:
        """Model pose (mm, deg) at tendon positions ``q_mm`` with directions ``s`` (None: not placed)."""
        got = self._fk(np.asarray(q_mm, dtype=float) / MM_PER_M, s)
        if got is None:
            return None
        pose = got[0]
        return np.array([pose[0] * MM_PER_M, pose[1] * MM_PER_M, pose[2] * DEG_PER_RAD])

    def _lerp_q(self, buf: list, t: float) -> np.ndarray:
        i = bisect_right(self._t, t) - 1
        if i < 0:
            return buf[0]
        if i >= len(self._t) - 1:
            return buf[-1]
        w = (t - self._t[i]) / (self._t[i + 1] - self._t[i])
        return buf[i] + w * (buf[i + 1] - buf[i])

    def _flip_hypothesis(self, t: float, t_prev: float, frac: float):
        """The waiting tendons taken to have left their play at the fraction ``frac`` of the way
        from the previous camera sample ``t_prev`` (or the turn, if later) to ``t``: the model
        pose at ``t`` (flipped friction, each tendon moved on from where it sat) and, per tendon,
        (t_flip, drive at t_flip). None if the model cannot place it."""
        pend = np.flatnonzero(~np.isnan(self._rev_q0))
        q = self._lerp_q(self._qt, t).copy()
        q_now = self._lerp_q(self._q, t)
        s = self._committed.copy()
        flips = {}
        for j in pend:
            a = max(t_prev, float(self._rev_t0[j]))
            t_f = a + frac * (t - a)
            d_f = float(self._lerp_q(self._q, t_f)[j]) if t_f > self._rev_t0[j] else float(self._rev_d0[j])
            q[j] = self._rev_q0[j] + (q_now[j] - d_f)
            s[j] = self._tracker.dirs[j]
            flips[int(j)] = (t_f, d_f)
        pose = self._pose(q, s)
        return (pose, flips) if pose is not None else None

    def _confirm(self, flips: dict) -> None:
        """The camera saw the waiting tendons moving back: each left its play at its ``t_flip``;
        the buffered model poses from then on are recomputed (flipped friction, the tendon moving
        on from where it sat), with the model-error renewal of a reversal."""
        t0 = min(t_f for t_f, _ in flips.values())
        for j, (t_f, d_f) in flips.items():
            self._made(j, t_f, d_f, "camera")
        self._recompute(t0, list(flips), moved_on=True)

    def _turn_candidates(self, t: float) -> np.ndarray:
        """Tendons that may have turned inside the direction deadband by ``t``: no calibrated play,
        and a play measured by the camera at real reversals of at most TURN_PLAY_FREE deadbands
        (a drive of unknown play may well have one: a turn there is not looked for), not
        waiting in a play, and stopped (no recorded motion since) less than ``turn_window_s``
        before ``t``; or turned by the camera already (then the camera may turn it back)."""
        since = t - self._t_moved
        # (play_max 0: the settings say none; play_mm is the mean over the real reversals in _plays)
        free = np.array([pm <= 0 or (bool(p) and float(play) <= TURN_PLAY_FREE * self._tracker.deadband_mm)
                         for pm, p, play in zip(self._play_max, self._plays, self.play_mm)])
        ok = self._turn_ok & free & self._moved & np.isnan(self._rev_q0) & (since > 0)
        return np.flatnonzero(ok & ((since <= self.settings.turn_window_s) | self._early))

    def _turn_hypothesis(self, t: float, js) -> np.ndarray | None:
        """Model pose at ``t`` with the tendons ``js`` turned (friction flipped), none of them moved."""
        s = self._committed.copy()
        s[list(js)] *= -1.0
        return self._pose(self._lerp_q(self._qt, t), s)

    def _turned(self, js, t: float, t_prev: float) -> None:
        """The camera saw the tendons ``js`` turned while their encoders stand at the turn: their
        friction flips halfway between the later of (last recorded motion, previous sample) and
        ``t``; the buffered model poses from then on are recomputed (:meth:`_recompute`)."""
        t0 = math.inf
        for j in js:
            a = max(t_prev, float(self._t_moved[j]))
            t_f = a + 0.5 * (t - a)
            t0 = min(t0, t_f)
            self._committed[j] = -self._committed[j]
            self._early[j] = not self._early[j]  # (a turn the camera takes back: the encoders' direction again)
            self.reversals.append(ReversalEvent(int(j) + 1, float(self._t_moved[j]), t_f, 0.0,
                                                "turn" if self._early[j] else "unturn"))
        self._recompute(t0, list(js), moved_on=False)

    def _recompute(self, t0: float, js: list, moved_on: bool) -> None:
        """Buffered model poses after ``t0`` with the committed directions (tendons ``js`` just
        flipped; ``moved_on``: they left a play and move on with the drive from where they sat),
        with the model-error renewal of their reversals."""
        s = self._committed.copy()
        for i in range(bisect_right(self._t, t0), len(self._t)):
            q = self._qt[i].copy()
            if moved_on:
                for j in js:
                    q[j] = self._q[i][j] + self._offset[j]
            pose = self._pose(q, s)
            if pose is not None:
                self._m[i], self._qt[i] = pose, q
            self._C[i] = self._renewed(self._C[i], len(js))
        self._s_prev = s
        self._fk_key = None

    def _at(self, t: float):
        """Model pose, cumulative C and Q_e at time t, linear between the buffered steps."""
        i = bisect_right(self._t, t) - 1
        if i >= len(self._t) - 1:
            return self._m[-1], self._C[-1], self._Qe[-1]
        t0, t1 = self._t[i], self._t[i + 1]
        w = (t - t0) / (t1 - t0)
        lerp = lambda a, b: a + w * (b - a)  # noqa: E731
        # a reversal is detected at a step: a sample taken before that step is before it
        C = lerp(self._C[i], self._C[i + 1]) if self._C[i][6] == self._C[i + 1][6] else self._C[i]
        return lerp(self._m[i], self._m[i + 1]), C, lerp(self._Qe[i], self._Qe[i + 1])

    # ---- camera side -----------------------------------------------------------------
    def _apply(self, smp: CameraSample) -> str:
        if not smp.valid:
            return "dropout"
        zc = np.array([smp.x_mm, smp.y_mm, smp.phi_deg], dtype=float)
        t, t_arr = float(smp.t_taken_s), float(smp.t_arrival_s)
        if not (np.all(np.isfinite(zc)) and math.isfinite(t)):
            self.rejected.append(Rejection(t, t_arr, "non-finite"))
            return "rejected"
        if t > self._t[-1]:
            return "pending"  # taken after the newest encoder reading: apply when the encoders cover it
        k = bisect_right([a.t_s for a in self._anchors], t) - 1  # last anchor at or before t
        later = [a.meas for a in self._anchors[k + 1 :]]
        if t < self._t[0] or k < 0 or any(mm is None for mm in later):
            # older than the history, or before a re-acquisition: it cannot be applied exactly
            self.rejected.append(Rejection(t, t_arr, "stale"))
            return "rejected"
        if self._has_map:  # the model's data-driven camera term (model/residual_map.py): what the camera adds
            q_t = self._lerp_q(self._q, t)[None, :]
            zc = zc - residual_map.correction(self.model.desc, q_t, self._s_prev[None, :], None, zc[None, :], warn=False)[0]
        z_base = np.array(base_from_camera(zc[0], zc[1], zc[2], *self.settings.camera_frame), dtype=float)
        m, C, Qe = self._at(t)
        meas = _Meas(t, t_arr, z_base, self._R, m, C, Qe)
        turning = self._turn_candidates(t) if not later else ()
        if not later and (np.any(~np.isnan(self._rev_q0)) or len(turning)):  # a flip the encoders do not show?
            a = self._anchors[k]

            def score(pose, Ch):  # squared Mahalanobis distance of the sample from a model pose
                xh, Ph = _transition(a, pose, Ch, Qe, self._keep)
                return _innovation(xh, Ph, _Meas(t, t_arr, z_base, self._R, pose, Ch, Qe))[2]

            # a flip is made where it explains the sample better than "no flip" by the margin (the
            # same covariance: a likelihood ratio), and the sample passes the gate under the
            # flipped model with the renewal the flip brings (an outlier confirms nothing)
            d2_none = score(m, C)
            best = (d2_none - self.settings.reversal_confirm_d2, None, None)

            def consider(pose, flips, kind, what):
                nonlocal best
                if pose is None:
                    return
                d2 = score(pose, C)
                if d2 < best[0] and score(pose, self._renewed(C, flips)) <= self._gate_d2:
                    best = (d2, kind, what)

            if np.any(~np.isnan(self._rev_q0)):  # a tendon sits in its play: still?
                for frac in FLIP_FRACTIONS:  # when did it leave the play, if it did?
                    hyp = self._flip_hypothesis(t, a.t_s, frac)
                    if hyp is not None:
                        consider(hyp[0], len(hyp[1]), "play", hyp[1])
            if d2_none > self._gate_d2:  # a turn is looked for only where the model cannot explain the sample
                for js in ([[j] for j in turning] + ([list(turning)] if len(turning) > 1 else [])):
                    consider(self._turn_hypothesis(t, js), len(js), "turn", js)  # the encoders do not show it yet
            if best[1] == "turn":
                self._turned(best[2], t, a.t_s)
            elif best[1] == "play":
                self._confirm(best[2])
            if best[1] is not None:
                m, C, Qe = self._at(t)
                meas = _Meas(t, t_arr, z_base, self._R, m, C, Qe)
        if later:
            self.counts.out_of_order += 1
        new = self._update(self._anchors[k], meas, gate=True)
        if new is None:
            if not later:
                self._maybe_reacquire(meas)
            return "rejected"
        self._streak = []
        anchors = self._anchors[: k + 1] + [new]
        for mm in later:  # re-apply the samples taken after this one (each was accepted once)
            anchors.append(self._update(anchors[-1], mm, gate=False))
        self._anchors = anchors
        return "used"

    def _update(self, a: _Anchor, meas: _Meas, gate: bool) -> _Anchor | None:
        """Transition from anchor ``a`` to the sample, gate, update, adapt: the new anchor (None: rejected)."""
        x, P = _transition(a, meas.m, meas.C, meas.Qe, self._keep)
        z, y, d2 = _innovation(x, P, meas)
        if gate and d2 > self._gate_d2:
            self.rejected.append(Rejection(meas.t_s, meas.t_arrival_s, "gate", d2))
            return None
        x, P = kf_update(x, P, z, meas.R, _H)
        lam, num, den = self._adapt(a, meas, y)
        return _Anchor(meas.t_s, meas.C, x, 0.5 * (P + P.T), lam, num, den, meas)

    def _adapt(self, a: _Anchor, meas: _Meas, y: np.ndarray):
        """Covariance matching, per axis: E[y^2] = base + lam dC, base = P_bb(anchor) + Q_e + R.
        Weighted least squares for lam (weights 1/Var(y^2) = 1/(2 S^2))
        with exponential forgetting; y^2 clipped at ADAPT_CLIP S so that a few wild
        innovations (reversal transients) do not set the scale of the typical ones."""
        if self._alpha <= 0.0 or meas.C[6] != a.C[6]:
            # (a reversal renewal in the interval: its innovation says nothing clean about lam)
            return a.lam, a.num, a.den
        dC = meas.C[:3] - a.C[:3]
        base = np.diag(a.P[3:, 3:]) + np.diag(meas.Qe) + np.diag(meas.R)
        S = base + a.lam * dC
        y2 = np.minimum(y * y, ADAPT_CLIP * S)
        w = dC / (S * S)
        al = self._alpha
        num = (1.0 - al) * a.num + al * w * (y2 - base)
        den = (1.0 - al) * a.den + al * w * dC
        return np.clip(num / den, self._lam_lo, self._lam_hi), num, den

    def _maybe_reacquire(self, meas: _Meas) -> None:
        """After ``reacquire_after`` consecutive rejections that agree with each other, the
        model error has jumped: restart the bias from the newest sample (covariance R + Q_e)."""
        self._streak.append(meas)
        n = self.settings.reacquire_after
        if len(self._streak) < n:
            return
        last = self._streak[-1]
        a = self._anchors[-1]
        for prev in self._streak[-n:-1]:
            d = last.z - last.m - (prev.z - prev.m)
            d[2] = float(wrap_deg(d[2]))
            S = last.R + prev.R + last.Qe + prev.Qe + np.diag(_bias_noise(prev.C, last.C, np.maximum(a.lam, 1.0), self._keep)[1])
            if float(d @ np.linalg.solve(S, d)) > self._gate_d2:
                self._streak = self._streak[-(n - 1):]
                return
        Pb = last.R + last.Qe
        x = np.concatenate([last.z, last.z - last.m])
        # the jump is evidence that the model error moves faster than lam says: it enters the
        # noise adaptation (clipped, as every innovation)
        xp, _ = _transition(a, last.m, last.C, last.Qe, self._keep)
        y = last.z - xp[:3]
        y[2] = float(wrap_deg(y[2]))
        lam, num, den = self._adapt(a, last, y)
        self._anchors.append(_Anchor(last.t_s, last.C, x, np.block([[Pb, Pb], [Pb, Pb]]), lam, num, den))
        self.counts.reacquisitions += 1
        self._streak = []

    # ---- housekeeping ----------------------------------------------------------------
    def _trim(self) -> None:
        t_min = self._t[-1] - self.settings.history_s
        n = bisect_right(self._t, t_min) - 1
        if n > 64:  # drop in blocks (amortised O(1))
            del self._t[:n], self._m[:n], self._C[:n], self._Qe[:n], self._q[:n], self._qt[:n]
        k = bisect_right([a.t_s for a in self._anchors], t_min) - 1
        if k > 0:
            del self._anchors[:k]

    def _not_ok(self, t_s: float) -> Estimate:
        self.counts.not_ok += 1
        last = self._last
        nan3 = np.full(3, np.nan)
        return Estimate(
            t_s=float(t_s) if math.isfinite(t_s) else float("nan"),
            pose=nan3.copy() if last is None else last.pose.copy(),
            std=nan3.copy() if last is None else last.std.copy(),
            model_pose=nan3.copy() if last is None else last.model_pose.copy(),
            bias=nan3.copy() if last is None else last.bias.copy(),
            ok=False,
        )
