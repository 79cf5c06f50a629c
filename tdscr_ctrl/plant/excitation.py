"""Quasi-static excitation of a plant: the data a lab records to calibrate its catheter.

The excitation visits ``n_poses`` tendon targets on a Lissajous path of two triangle
waves (``cycles`` = (2, 3) periods of q1 and q2 by default), so both tendons move in
both directions, reverse several times, and sweep their full admissible range
(``amplitude_fraction`` of the safety layer's stroke/bending box), in many
combinations. The poses are the path's turning points first (from 10 poses on, every
reversal of both tendons at full amplitude is visited), then points filling the path's
largest gaps. The run starts at the straight catheter.

Between targets the setpoint ramps at ``speed_mm_s`` (quasi-static: the tip lags the
drive only through the servo); at each target the run dwells until the encoders have
settled, then takes the next camera frame exposed after ``dwell_s`` as that pose's
row. Everything goes through :class:`~tdscr_ctrl.actuator.SafeActuator`: the safety
layer may clip a target (its report is counted), and the run settles on what it sent.

Rows (``MeasuredData``, CONVENTIONS format): ``sample="settled"``, one row per pose;
``sample="frames"``, one row per camera frame of the whole run (encoders linearly
interpolated to the frame's exposure time). Dropout frames stay as rows with a NaN
pose: that is what the lab's file would hold.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from tqdm import tqdm

from ..actuator import SafeActuator, SafetySettings, SafetySummary
from ..data import MeasuredData
from ..description import Description
from ..errors import InputError
from ..signals import Setpoint, StepRecord
from .simulated import SimulatedPlant, load_plant


@dataclass(frozen=True)
class ExcitationSettings:
    """How the excitation moves and samples."""

    speed_mm_s: float = 2.0  # setpoint speed between poses (quasi-static; the limit is 5 mm/s)
    amplitude_fraction: float = 0.95  # of the admissible range of each tendon
    cycles: tuple[float, float] = (2.0, 3.0)  # triangle-wave periods of q1, q2 over the run
    settle_tol_mm: float = 0.002  # encoders within this of the sent setpoint: settled
    dwell_s: float = 0.1  # after settling, before the pose's frame is exposed
    max_settle_s: float = 3.0  # give up settling after this (counted in the result)
    sample: Literal["settled", "frames"] = "settled"
    with_tension: bool = True  # T1_N, T2_N columns: the truth tension at the frame (a perfect sensor)
    shape_every: int = 10  # recorded runs: the true shape every this many steps (0: never)

    def __post_init__(self):
        for name in ("speed_mm_s", "amplitude_fraction", "settle_tol_mm", "max_settle_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"ExcitationSettings.{name} must be a positive number, got {v!r}")
        if self.amplitude_fraction > 1.0:
            raise InputError(f"ExcitationSettings.amplitude_fraction must be <= 1, got {self.amplitude_fraction}")
        if self.sample not in ("settled", "frames"):
            raise InputError(f"ExcitationSettings.sample must be 'settled' or 'frames', got {self.sample!r}")


@dataclass(frozen=True)
class ExcitationRun:
    """What one excitation run produced and how it went."""

    data: MeasuredData
    targets_mm: np.ndarray  # (n_poses, 2) requested tendon targets
    sent_mm: np.ndarray  # (n_poses, 2) what the safety layer sent at each pose
    safety: SafetySummary
    steps: int
    duration_s: float  # simulated time
    wall_s: float
    frames: int  # exposed during the run
    frames_arrived: int  # of those, arrived before the run ended (the rest were in flight: latency)
    dropouts: int
    outliers: int
    settle_timeouts: int
    seed: int


def triangle(x) -> np.ndarray:
    """Triangle wave of period 1: 0 at 0, +1 at 1/4, 0 at 1/2, -1 at 3/4."""
    return 1.0 - 4.0 * np.abs(np.mod(np.asarray(x, dtype=float) + 0.25, 1.0) - 0.5)


def excitation_phases(n_poses: int, cycles: tuple[float, float]) -> np.ndarray:
    """The path parameters u in (0, 1] of the ``n_poses`` poses, in order.

    The turning points of both triangle waves come first (every reversal of every
    tendon at its full amplitude), evenly thinned when ``n_poses`` is smaller; further
    poses fill the largest gaps of the path (its end, u = 1, the straight catheter, first).
    """
    turns = sorted({
        round((0.25 + 0.5 * m) / c, 12) for c in cycles if c > 0 for m in range(int(math.ceil(2 * c)))
        if (0.25 + 0.5 * m) / c < 1.0
    })
    if n_poses <= len(turns):
        idx = np.unique(np.round(np.linspace(0, len(turns) - 1, n_poses)).astype(int))
        return np.asarray(turns)[idx]
    u = turns + [1.0]
    while len(u) < n_poses:
        edges = [0.0] + u
        gaps = np.diff(edges)
        i = int(np.argmax(gaps))
        u.insert(i, edges[i] + 0.5 * gaps[i])
    return np.asarray(u)


def excitation_targets(
    desc: Description, n_poses: int, settings: ExcitationSettings | None = None, safety: SafeActuator | None = None
) -> np.ndarray:
    """The ``n_poses`` tendon targets (mm), shape (n_poses, 2), inside the admissible box.

    Pose k is the path q_j = A_j tri(cycles_j u_k) at the phases of :func:`excitation_phases`;
    the amplitude A_j is ``amplitude_fraction`` of the safety layer's box (stroke and
    ``|q| <= D0 theta_max``) on each side.
    """
    s = settings or ExcitationSettings()
    if isinstance(n_poses, bool) or not isinstance(n_poses, (int, np.integer)) or n_poses < 1:
        raise InputError(f"the number of excitation poses must be a whole number >= 1, got {n_poses!r}")
    if safety is not None:
        lo, hi = safety.lo[:2], safety.hi[:2]
    else:
        qlo, qhi = desc.q_range_mm()
        lo, hi = np.array([qlo, qlo]), np.array([qhi, qhi])
        if desc.n_segments < 2:
            lo[1] = hi[1] = 0.0
    u = excitation_phases(int(n_poses), s.cycles)
    w = np.column_stack([triangle(s.cycles[0] * u), triangle(s.cycles[1] * u)])
    return np.where(w > 0, w * hi, -w * lo) * s.amplitude_fraction


def run_excitation(
    plant,
    n_poses: int,
    *,
    seed: int | None = None,
    settings: ExcitationSettings | None = None,
    description: Description | None = None,
    safety_settings: SafetySettings | None = None,
    progress: bool = False,
    recorder=None,
) -> ExcitationRun:
    """Drive ``plant`` (a SimulatedPlant or a plant file path) through the excitation.

    The plant is reset (straight, t = 0; ``seed`` replaces its seed). ``description`` is
    the one whose limits the safety layer enforces (default: the plant's nominal
    description, what a lab's controller believes). ``recorder`` (e.g. a RunRecorder)
    gets one :class:`StepRecord` per control step.
    """
    if isinstance(plant, (str, Path)):
        plant = load_plant(plant, seed=seed)
    if not isinstance(plant, SimulatedPlant):
        raise InputError(f"run_excitation needs a SimulatedPlant or a plant file, got {type(plant).__name__}")
    s = settings or ExcitationSettings()
    plant.reset(seed)
    desc = description or plant.nominal
    model = plant.nominal_model if desc is plant.nominal else None
    safe = SafeActuator(plant.actuator, desc, model=model, settings=safety_settings)
    targets = excitation_targets(desc, n_poses, s, safe)
    dt = plant.dt_s
    n = desc.n_segments

    enc0 = safe.read()
    hist_t: list[float] = [enc0.t_s]
    hist_q: list[np.ndarray] = [enc0.as_array()]  # encoder readings q1, q2, rot, ins at each control step
    rows: list[tuple] = []  # (t_s, enc(4), pose(3), T(2))
    frame_i = 0  # index into plant.frame_truth of the next frame polled
    step = 0
    settle_timeouts = 0
    sent = np.zeros((len(targets), 2))
    t_wall = time.perf_counter()

    def encoder_at(t_taken: float, interpolate: bool) -> np.ndarray:
        ts = np.asarray(hist_t)
        qs = np.asarray(hist_q)
        if not interpolate:
            i = max(int(np.searchsorted(ts, t_taken + 1e-12, side="right")) - 1, 0)
            return qs[i]
        return np.array([np.interp(t_taken, ts, qs[:, c]) for c in range(4)])

    def control_step(q_req: np.ndarray) -> list:
        nonlocal step, frame_i
        step += 1
        t = step * dt
        safe.send(Setpoint((float(q_req[0]), float(q_req[1]))))
        safe.wait_until(t)
        enc = safe.read()
        samples = plant.camera.poll(t)
        hist_t.append(enc.t_s)
        hist_q.append(enc.as_array())
        got = []
        for smp in samples:
            t_truth, _, T_true = plant.frame_truth[frame_i]
            frame_i += 1
            if abs(t_truth - smp.t_taken_s) > 1e-9:  # the camera and the plant disagree: a bug, not data
                raise RuntimeError(f"camera frame at {smp.t_taken_s} s does not match the plant's frame at {t_truth} s")
            got.append((smp, T_true))
            if s.sample == "frames":
                rows.append((smp.t_taken_s, encoder_at(smp.t_taken_s, True), smp.pose(), T_true))
        if recorder is not None:
            rep = safe.last_report
            shape = plant.truth_shape_mm() if s.shape_every and step % s.shape_every == 0 else None
            recorder.log_step(StepRecord(
                step=step, t_s=t, encoder=enc, sent=rep.sent, requested=rep.requested,
                safety_clipped=rep.clipped, safety_refused=rep.refused, camera=tuple(samples),
                truth=plant.truth_pose(), shape_mm=shape, tension_N=plant.truth_tension_N(),
            ))
        return got

    if recorder is not None:  # step 0: the start, so that a frame exposed at t = 0 has an encoder reading
        rep = safe.last_report
        recorder.log_step(StepRecord(
            step=0, t_s=enc0.t_s, encoder=enc0, sent=rep.sent, requested=rep.requested,
            truth=plant.truth_pose(), shape_mm=plant.truth_shape_mm() if s.shape_every else None,
            tension_N=plant.truth_tension_N(),
        ))
    bar = None
    if progress:
        bar = tqdm(total=len(targets), desc=f"simulate {plant.name}", unit="pose", leave=False)
    try:
        q_prev = np.zeros(2)
        control_step(q_prev)  # the first setpoint holds the start (the rate limit allows no step at t = 0)
        for k, target in enumerate(targets):
            # ramp the setpoint to the target at the excitation speed
            dist = float(np.max(np.abs(target - q_prev)))
            n_ramp = max(int(math.ceil(dist / (s.speed_mm_s * dt))), 1)
            for i in range(1, n_ramp + 1):
                control_step(q_prev + (target - q_prev) * (i / n_ramp))
            # dwell until the encoders have settled on what the safety layer sent
            t_start = step * dt
            while True:
                control_step(target)
                held = safe.held_setpoint.as_array()[:2]
                enc = hist_q[-1][:2]
                if np.all(np.abs(enc[:n] - held[:n]) <= s.settle_tol_mm):
                    break
                if step * dt - t_start > s.max_settle_s:
                    settle_timeouts += 1
                    break
            sent[k] = safe.held_setpoint.as_array()[:2]
            t_min = step * dt + s.dwell_s
            # the pose's frame: the first one exposed at or after t_min, once it has arrived
            row = None
            while row is None:
                for smp, T_true in control_step(target):
                    if row is None and smp.t_taken_s >= t_min - 1e-12:
                        row = (smp.t_taken_s, encoder_at(smp.t_taken_s, False), smp.pose(), T_true)
            if s.sample == "settled":
                rows.append(row)
            q_prev = target
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()

    t_col = np.array([r[0] for r in rows])
    enc = np.array([r[1] for r in rows]).reshape(-1, 4)
    pose = np.array([r[2] for r in rows]).reshape(-1, 3)
    T = np.array([r[3] for r in rows]).reshape(-1, n) if s.with_tension else None
    if T is not None and n < 2:
        T = np.column_stack([T, np.zeros(len(T))])
    data = MeasuredData(
        t_s=t_col, q_mm=enc[:, :2], x_mm=pose[:, 0], y_mm=pose[:, 1], phi_deg=pose[:, 2],
        rot_deg=enc[:, 2], ins_mm=enc[:, 3], T_N=T,
        source=f"tdscr simulate {plant.config.path} (seed {plant.seed}, {n_poses} poses, {s.sample})",
    )
    cam = plant.camera
    return ExcitationRun(
        data=data, targets_mm=targets, sent_mm=sent, safety=safe.summary(), steps=step, duration_s=step * dt,
        wall_s=time.perf_counter() - t_wall, frames=cam.frames, frames_arrived=frame_i, dropouts=cam.dropouts, outliers=cam.outliers,
        settle_timeouts=settle_timeouts, seed=plant.seed,
    )


def simulate_excitation(plant, n_poses: int, *, seed: int | None = None, **kwargs) -> MeasuredData:
    """Measured data of ``plant`` (SimulatedPlant or plant file) under an ``n_poses`` excitation.

    Keyword arguments as :func:`run_excitation` (settings, description, safety_settings,
    progress, recorder). A run with the same plant and seed repeats exactly.
    """
    return run_excitation(plant, n_poses, seed=seed, **kwargs).data
