"""The simulated catheter behind the ``Actuator`` interface.

One integration step (``1 / control_rate_hz`` or less), in the order the physics runs:

1. servo: each drive moves towards its setpoint (``servo.servo_step``: rate-limited
   first-order lag);
2. drive effects (``model/effects.py``): the tendon at the catheter is the drive position
   plus ``drift`` (rate x time), through the ``backlash`` play operator (``play_step``);
   with the plant's unmodelled effects (``unmodelled.py``), a periodic transmission error
   of the drive is added before the play and the sheath hysteresis acts after it;
3. motion direction of each tendon from its actual motion (CONVENTIONS rule 8);
4. catheter: the truth model's quasi-static shape for that tendon displacement and
   direction (``fk_warm`` from the previous tau, ``fk`` when the warm start has not
   converged); compliance, coupling and tip load are inside the symbolic model.

The catheter is quasi-static, so its shape is a function of the state of step 2-3: it
is evaluated lazily, only when something asks (a camera frame, ``truth_pose()``) and the
tendons moved by more than ``SHAPE_TOL_MM`` since the last evaluation. Encoders read
the drive (quantised), never the tendon at the catheter: backlash, drift and compliance
are invisible to them, as on a real bench. Camera frames are exposed at ``k / rate_hz``
of the plant's clock and see the true tip through ``camera_from_base`` (and an
unmodelled ``lens_distortion`` of the camera image, if the plant has one).
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..conventions import MM_PER_M, m_to_mm, rad_to_deg
from ..description import Description, description_to_toml
from ..errors import InputError, SolverError
from ..model import build_model
from ..model.catheter import MECHANICAL_EFFECTS, CatheterModel
from ..model.effects import DriveEffects, base_from_camera, camera_from_base, camera_params, play_step
from ..sensor_spec import SensorSpec
from ..signals import EncoderState, Setpoint
from ..conventions import EXACT_DEADBAND_MM, DirectionTracker
from .config import PlantConfig, load_plant_config
from .faults import apply_plant_faults
from .sensors import SimCamera, encoder_resolutions, quantise
from .servo import servo_step
from .unmodelled import UnmodelledSet, distort, hysteresis_step
from .. import residual_map

SHAPE_TOL_MM = 1e-9  #: tendon motion below which the catheter shape is not re-evaluated
DIRECTION_DEADBAND_MM = EXACT_DEADBAND_MM  #: the truth is exact: any real tendon motion sets the direction
WARM_RESIDUAL_TOL_M = 1e-12  #: fk_warm accepted below this q residual, else a full fk

_TRUTH_MODELS: dict[tuple[str, str], CatheterModel] = {}


def truth_model(desc: Description, variant) -> CatheterModel:
    """Build (once per distinct mechanics and variant) the truth's symbolic model.

    Only the mechanical effects enter the model (drive and camera effects act outside
    it), so plants that differ only in those share one build.
    """
    mech = desc.with_effects(tuple(e for e in desc.effects if e.name in MECHANICAL_EFFECTS))
    key = (description_to_toml(replace(mech, name="", text="", source="")), variant)
    m = _TRUTH_MODELS.get(key)
    if m is None:
        m = _TRUTH_MODELS[key] = build_model(mech, variant)
    return m


class SimDrive:
    """The raw simulated backend (an ``Actuator``): no limits of its own beyond the servo's.

    Wrap it in :class:`~tdscr_ctrl.actuator.SafeActuator`. It rejects non-finite setpoints
    with :class:`InputError` (a real driver might do anything with them).
    """

    def __init__(self, plant: "SimulatedPlant"):
        self._plant = plant
        self.description = plant.truth
        self.sent = 0

    def send(self, setpoint: Setpoint) -> None:
        a = setpoint.as_array()
        if not np.all(np.isfinite(a)):
            raise InputError(f"the simulated drive got a non-finite setpoint {a}")
        self._plant._setpoint = a
        self.sent += 1

    def read(self) -> EncoderState:
        return self._plant.encoder()

    def now(self) -> float:
        return self._plant.t_s

    def wait_until(self, t_s: float) -> None:
        self._plant.advance(t_s)


class SimulatedPlant:
    """A simulated catheter: truth description with effects, servos, encoders, camera.

    ``actuator`` is the raw backend (wrap it in ``SafeActuator``), ``camera`` the tip
    camera; ``truth_pose()``, ``truth_shape_mm()`` and ``truth_tension_N()`` give the
    simulation's truth now (base frame, mm/deg/N). ``reset(seed)`` starts over: straight
    catheter at t = 0, fresh random streams.
    """

    def __init__(self, config: PlantConfig, *, seed: int | None = None, control_rate_hz: float = 1000.0):
        if not (isinstance(control_rate_hz, (int, float)) and math.isfinite(control_rate_hz) and control_rate_hz > 0):
            raise InputError(f"control_rate_hz must be a positive number, got {control_rate_hz!r}")
        self.config = config
        self.name = config.name
        self.truth: Description = config.truth
        self.nominal: Description = config.nominal
        self.sensors: SensorSpec = config.sensors
        self.control_rate_hz = float(control_rate_hz)
        self.dt_s = 1.0 / self.control_rate_hz
        self.model = truth_model(self.truth, config.variant)
        self.p = self.model.p_nominal
        self.nseg = self.truth.n_segments
        eff = DriveEffects.of(self.truth)
        self.backlash_mm = eff.backlash_mm
        self.drift_mm_s = eff.drift_mm_s
        self.misalignment = camera_params(self.truth)
        self.unmodelled = UnmodelledSet.of(config.unmodelled, self.nseg)
        self._res = encoder_resolutions(self.sensors.encoder)
        sv = config.servo
        self._tau_s = sv.time_constant_s
        self._vmax = np.array([sv.q_rate_mm_s, sv.q_rate_mm_s, sv.rot_rate_deg_s, sv.ins_rate_mm_s])
        self.actuator = SimDrive(self)
        self._seed0 = config.seed if seed is None else int(seed)
        self.reset()

    # ---- state --------------------------------------------------------------------------
    @property
    def nominal_model(self) -> CatheterModel:
        """The improved-variant model of the nominal description (what a lab's safety layer would use)."""
        return truth_model(self.nominal, "improved")

    def reset(self, seed: int | None = None) -> None:
        """Straight catheter, drives at 0, t = 0, random streams from ``seed``.

        ``seed`` None keeps the plant's seed (the one given at construction, else the file's).
        """
        self.seed = self._seed0 if seed is None else int(seed)
        (cam_seq,) = np.random.SeedSequence(self.seed).spawn(1)
        self.t_s = 0.0
        self._drive = np.zeros(4)  # q1, q2 (mm), rot (deg), ins (mm): the true drive positions
        self._setpoint = np.zeros(4)
        self._q_tendon = np.zeros(self.nseg)  # tendon displacement at the catheter (mm)
        self._q_play = np.zeros(self.nseg)  # after the backlash play, before the sheath hysteresis (mm)
        self._sheath_lag = np.zeros(self.nseg)  # lag of the sheath hysteresis (mm)
        self._dirs = DirectionTracker(self.nseg, DIRECTION_DEADBAND_MM)
        self._tau = None
        self._eval_key = None  # (q_tendon, dirs) of the cached evaluation
        self._pose = self._T = None
        self._shape_key = None
        self._shape = None
        self.camera = SimCamera(self.sensors.camera, np.random.default_rng(cam_seq), self.misalignment, lambda: self.t_s)
        self._frame_k = 0  # index of the next frame to expose
        self.frame_truth: list[tuple[float, np.ndarray, np.ndarray]] = []  # (t_taken_s, true pose, true T_N)
        self.evaluations = 0
        self.full_fk = 0
        apply_plant_faults(self)  # [[fault]] tables: wrappers around the drive and the camera

    def encoder(self) -> EncoderState:
        """Encoder readings now: the drive positions quantised to the encoder resolution."""
        r = quantise(self._drive, self._res)
        return EncoderState(self.t_s, (float(r[0]), float(r[1])), float(r[2]), float(r[3]))

    def drive_positions(self) -> np.ndarray:
        """True (unquantised) drive positions q1_mm, q2_mm, rot_deg, ins_mm."""
        return self._drive.copy()

    def tendon_mm(self) -> np.ndarray:
        """Tendon displacement at the catheter (after drift and backlash), mm."""
        return self._q_tendon.copy()

    def directions(self) -> np.ndarray:
        """Motion direction of each tendon at the catheter (+1 pulled, -1 released)."""
        return self._dirs.dirs.astype(int).copy()

    # ---- dynamics -----------------------------------------------------------------------
    def advance(self, t_s: float) -> None:
        """Integrate to ``t_s`` (exposing the camera frames that fall in the interval)."""
        t_s = float(t_s)
        if not math.isfinite(t_s):
            raise InputError(f"cannot advance the plant to t = {t_s}")
        period = self.sensors.camera.period_s
        while True:
            t_frame = self._frame_k * period
            if t_frame > t_s:
                break
            self._integrate(t_frame)
            pose, T = self._evaluate()
            self.camera.take(t_frame, self._camera_view(pose, T))
            self.frame_truth.append((t_frame, pose.copy(), T.copy()))
            self._frame_k += 1
        self._integrate(t_s)

    def _integrate(self, t_s: float) -> None:
        while self.t_s < t_s - 1e-12:
            dt = min(self.dt_s, t_s - self.t_s)
            self._drive = servo_step(self._drive, self._setpoint, dt, self._tau_s, self._vmax)
            self.t_s = t_s if t_s - self.t_s - dt < 1e-12 else self.t_s + dt
            q_drive = self._drive[: self.nseg]
            q_in = q_drive + self.unmodelled.transmission_mm(q_drive) + self.drift_mm_s * self.t_s
            q_prev = self._q_play
            self._q_play = play_step(q_prev, q_in, self.backlash_mm)
            if self.unmodelled.has_hysteresis:
                u = self.unmodelled
                self._sheath_lag = hysteresis_step(self._sheath_lag, q_prev, self._q_play, u.hyst_lag_mm, u.hyst_length_mm)
            self._q_tendon = self._q_play - self._sheath_lag
            self._dirs.update(self._q_tendon)

    def _camera_view(self, pose_base: np.ndarray, T_N: np.ndarray | None = None) -> np.ndarray:
        """The base-frame pose to expose so that the camera reports its distorted image.

        The camera maps through its misalignment (``camera_from_base``); a lens distortion
        acts on the image, after it: the pose is mapped to the image, distorted, and mapped
        back, so that the camera's own map lands on the distorted image. A calibrated truth's
        data-driven ``residual_map`` (residual_map.py) is added to the image the same way.
        """
        lens = self.unmodelled.lens
        has_map = any(e.name == residual_map.NAME for e in self.truth.effects)
        if lens is None and not has_map:
            return pose_base
        cam = camera_from_base(pose_base[0], pose_base[1], pose_base[2], *self.misalignment)
        img = distort(lens, *cam) if lens is not None else cam
        if has_map:
            img_arr = np.array([float(v) for v in img])
            T = np.full(self.nseg, np.nan) if T_N is None else np.asarray(T_N, float)
            corr = residual_map.correction(self.truth, self._drive[None, : self.nseg], self._dirs.dirs[None, :],
                                           T[None, :], img_arr[None, :])[0]
            img = tuple(img_arr + corr)
        return np.array([float(v) for v in base_from_camera(*img, *self.misalignment)])

    # ---- the catheter (quasi-static, lazily evaluated) ----------------------------------
    def _key(self):
        return self._q_tendon.copy(), self._dirs.dirs.copy()

    def _evaluate(self):
        q, d = self._key()
        k = self._eval_key
        if k is not None and np.array_equal(k[1], d) and np.all(np.abs(k[0] - q) <= SHAPE_TOL_MM):
            return self._pose, self._T
        m, q_m = self.model, q / MM_PER_M
        out = None
        if self._tau is not None:
            out = m.fk_warm(q=q_m, s=d, p=self.p, tau_guess=self._tau)
            if not np.all(np.abs(np.asarray(out["q_residual"])) < WARM_RESIDUAL_TOL_M):
                out = None
        if out is None:
            out = m.fk(q=q_m, s=d, p=self.p)
            self.full_fk += 1
        pose, T, tau, res = (np.asarray(out[k], dtype=float).ravel() for k in ("pose", "tension", "tau", "q_residual"))
        if not np.all(np.abs(res) < 1e3 * WARM_RESIDUAL_TOL_M):
            raise SolverError(
                f"plant {self.name}: the truth model did not converge at q = {q} mm, directions {d} "
                f"(q residual {res * MM_PER_M} mm)", problem=(q, d), answer=res,
            )
        self.evaluations += 1
        self._tau = tau
        self._pose = np.array([m_to_mm(pose[0]), m_to_mm(pose[1]), rad_to_deg(pose[2])], dtype=float)
        self._T = np.asarray(T, dtype=float).ravel()
        self._eval_key = (q, d)
        return self._pose, self._T

    def truth_pose(self) -> np.ndarray:
        """True tip pose now: (x_mm, y_mm, phi_deg) in the base frame."""
        return self._evaluate()[0].copy()

    def truth_tension_N(self) -> np.ndarray:
        """True entry tension of each tendon now (N)."""
        return self._evaluate()[1].copy()

    def truth_shape_mm(self) -> np.ndarray:
        """True spring-axis points now, (ncells + 1, 2) in mm, base frame."""
        q, d = self._key()
        k = self._shape_key
        if k is None or not np.array_equal(k[1], d) or np.any(np.abs(k[0] - q) > SHAPE_TOL_MM):
            self._shape = self.model.shape_mm(q, d, self.p)
            self._shape_key = (q, d)
        return self._shape.copy()


class PlantTruth:
    """The simulation's truth, for scoring and recording only (the controller never sees it)."""

    def __init__(self, plant):
        self.plant = plant

    def now(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(true base pose (3,), true drive positions (4,) q1, q2, rot, ins, true tensions (2,))."""
        return self.plant.truth_pose(), self.plant.drive_positions(), self.plant.truth_tension_N()

    def shape_mm(self) -> np.ndarray:
        return self.plant.truth_shape_mm()


def load_plant(path: str | Path, *, seed: int | None = None, control_rate_hz: float = 1000.0) -> SimulatedPlant:
    """Load ``models/plants/<name>.toml`` into a ready :class:`SimulatedPlant` (straight, t = 0).

    ``seed`` replaces the file's seed; ``control_rate_hz`` sets the integration step
    (the encoders are read at the control rate by whoever drives the plant).
    """
    return SimulatedPlant(load_plant_config(path), seed=seed, control_rate_hz=control_rate_hz)
