"""The tip estimator: the encoder-driven model fused with the (slow, late, noisy) camera.

Data flow, one control step (:meth:`TipEstimator.step`)::

    EncoderState ──drive effects, directions (reversals.py)──> tendon q, s ──model_pose.py──> model pose m_k
                                                                                        │
    CameraSample(s) ──camera frame -> base frame──> z at t_taken ──Mahalanobis gate──┐  │
                                                                                     ▼  ▼
                      anchor (filter state at the newest camera sample's t_taken) ──KF──> Estimate

The equations, the noise settings and the reversal logic are in docs/estimation.md; the
algebra in kalman.py, the step buffer in history.py, the noise adaptation in adaptation.py.
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from dataclasses import dataclass, replace
from typing import Literal, Sequence

import numpy as np

from ..arrays import same
from ..conventions import MM_PER_M, wrap_deg
from ..errors import InputError
from .. import residual_map
from ..model.catheter import CatheterModel
from ..model.effects import DriveEffects, inside_play, play_step
from ..signals import CameraSample, EncoderState, Estimate
from . import kalman
from .adaptation import NoiseAdaptation
from .camera_frame import CameraToBase
from .history import StepHistory
from .kalman import Anchor, Measurement
from .model_pose import PoseSolution, PoseSolver
from .reversals import ReversalEvent, ReversalTracker
from .settings import FLIP_FRACTIONS, FilterSettings
from .subcount import SubcountFit
from .timebase import TimeBase, TimeBaseState


@dataclass(frozen=True)
class Rejection:
    """A camera sample the filter did not use: why, and how far it was from the estimate."""

    t_taken_s: float
    t_arrival_s: float
    reason: Literal["gate", "stale", "non-finite"]
    mahalanobis2: float = float("nan")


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
    restamped: int = 0  # camera samples applied at their stamp corrected by the time-base check
    retimed: int = 0  # flips made by travel a camera frame showed too early (moved to its time)


class TipEstimator:
    """Kalman filter of the tip pose from encoders (through the model) and camera samples.

    ``model`` is the controller's model (never the plant's truth); ``p`` its parameter
    vector (default ``model.p_nominal``; a calibrated vector after calibration). The
    model's description supplies the drive effects (a calibrated backlash or drift is
    applied to the encoder readings before the model); the camera frame comes from the
    settings. ``compile``: the model's chain as compiled C (model_pose.py).

    After each :meth:`step`: :attr:`pose_cov` is the 3x3 covariance of the returned pose
    (mm^2, mm deg, deg^2), :attr:`rejected` lists every rejected camera sample
    (:class:`Rejection`), :attr:`counts` holds the running totals and :attr:`noise_scale`
    the adapted scale of the model-error random walk per axis (x, y, phi).
    """

    def __init__(self, model: CatheterModel, settings: FilterSettings, p: np.ndarray | None = None,
                 compile: bool = True):
        kalman.load()  # filterpy (and scipy.stats) now, not inside the first step with a camera frame
        self.model = model
        self.settings = settings
        self.p = model.p_nominal if p is None else np.asarray(p, dtype=float).copy()
        if self.p.shape != model.p_nominal.shape or not np.all(np.isfinite(self.p)):
            raise InputError(f"parameter vector must be {model.p_nominal.size} finite numbers, got {p!r}")
        self._drive = DriveEffects.of(model.desc)
        self._has_backlash = bool(np.any(self._drive.backlash_mm > 0))
        self._has_map = any(e.name == residual_map.NAME for e in model.desc.effects)
        self._R = settings.R_camera
        self._to_base = CameraToBase(settings.camera_frame)  # (base_from_camera with the rotation made once)
        self._gate_d2 = settings.gate_d2
        self._sb2 = np.square(np.asarray(settings.bias_sigma, dtype=float))
        self._enc_var = settings.encoder_sigma_mm**2
        self._rev2 = np.square(np.asarray(settings.reversal_sigma, dtype=float))
        self._keep = float(settings.reversal_keep)
        self._keep2 = self._keep**2
        self._solver = PoseSolver(model, self.p, settings.fk_tolerance_mm / MM_PER_M, compile)
        self._adapt = NoiseAdaptation(settings)
        self._rev = ReversalTracker(model.nseg, settings, self._drive.backlash_mm)
        self._fit = SubcountFit(settings.encoder_fit_steps, settings.encoder_sigma_mm * math.sqrt(12.0))
        self._hist = StepHistory(resolve=self._pose_of)
        self._timebase = TimeBase(np.diag(self._R))
        self.rejected: list[Rejection] = []
        self.counts = EstimatorCounts()
        self.pose_cov = np.full((3, 3), np.nan)
        self._pending: list[CameraSample] = []
        self._z_base: dict[tuple[float, float, float], np.ndarray] = {}  # camera poses in the base frame (_base_pose)
        self._q_enc_last = np.full(model.nseg, np.nan)  # the last accepted encoder reading (mm)
        self._s_prev: np.ndarray | None = None
        self._tendon_prev: np.ndarray | None = None
        self._in_known_play = np.zeros(model.nseg, dtype=bool)  # the drive inside its calibrated backlash now
        self._sol: PoseSolution | None = None  # the model at the newest step (the next step's Newton start)
        self._jump_sol: PoseSolution | None = None  # the no-play hypothesis in a camera gap (_unconfirmed_jump2)
        self._fk_key: tuple[np.ndarray, np.ndarray] | None = None  # (q_t, s) of self._sol's pose
        self._J: np.ndarray | None = None
        self._t_J = -math.inf
        self._last: Estimate | None = None
        self._anchors: list[Anchor] = []
        self._streak: list[Measurement] = []
        self._trim_due = False  # the history's trim after a good step, made by prepare() or the next step
        self._deferred_due = False  # camera_after_send: samples held back from the last estimate (prepare())
        self._deferred = (0, 0, 0)  # (used, rejected, dropouts) of samples applied since the last estimate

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
        return None if self._rev.committed is None else self._rev.committed.copy()

    @property
    def in_play(self) -> np.ndarray | None:
        """Which tendons sit in a drive play now, so that the tip does not respond to that drive
        (None before the first reading): an unknown play (the encoders reversed, the model's
        friction has not flipped yet), or the description's calibrated ``backlash`` with the drive
        inside it (the play operator holds the tendon while the drive moves: from rest, and after
        a reversal until the drive has crossed the play's width)."""
        return None if self._rev.committed is None else self._rev.waiting | self._in_known_play

    @property
    def reversals(self) -> list[ReversalEvent]:
        """Every reversal of a tendon whose play is unknown (and every turn the camera showed)."""
        return self._rev.events

    @property
    def play_mm(self) -> np.ndarray:
        """The play of each drive measured online: the mean over the camera-confirmed reversals (NaN: none yet)."""
        return self._rev.play_mm

    @property
    def play_lower_mm(self) -> np.ndarray:
        """The first engagement of each drive from rest: a lower bound of its play (NaN: none yet)."""
        return self._rev.play_lower_mm

    @property
    def reversal_tracker(self) -> ReversalTracker:
        """The per-tendon direction state machine (reversals.py)."""
        return self._rev

    @property
    def time_base(self) -> TimeBaseState:
        """The camera's stamps checked against the encoders' motion (timebase.py): their offset
        (s), whether enough motion was seen, and whether they are off by more than the tolerance
        (``wrong``: the filter then applies each sample at its stamp plus the measured offset, and
        the loop should alarm)."""
        return self._timebase.state

    @property
    def noise_scale(self) -> np.ndarray:
        """Current adapted scale of the model-error random walk (x, y, phi); 1 = as derived."""
        return self._anchors[-1].lam.copy() if self._anchors else np.ones(3)

    def step(self, encoder: EncoderState, camera: Sequence[CameraSample]) -> Estimate:
        """Predict with this encoder reading, apply this step's camera samples at their
        ``t_taken_s``, and return the estimate at ``encoder.t_s`` (mm, deg). Never raises
        on bad data: ``ok=False`` then (see docs/estimation.md).

        With ``settings.camera_after_send`` the samples are applied after the estimate, in
        :meth:`prepare` (a real-time loop's time after the send), and reach the next step's
        estimate: the filter makes the same computations in the same order, every estimate of
        a step without a sample is the same, and a sample reaches the controller one period
        later. Without a :meth:`prepare` call the next step applies them first (the same numbers)."""
        if self._deferred_due:  # (camera_after_send, no prepare() since the last step)
            self._apply_deferred()
        if self._trim_due:  # (no prepare() since the last step)
            self._trim()
        self.counts.steps += 1
        if camera:
            self._pending.extend(self._time_base(camera))
        if not self._model_step(encoder):
            return self._not_ok(encoder.t_s)
        if self.settings.camera_after_send:
            (used, rejected, dropouts), self._deferred = self._deferred, (0, 0, 0)
            self._deferred_due = bool(self._pending)
        else:
            used, rejected, dropouts = self._apply_pending() if self._pending else (0, 0, 0)
        m, C, Qe = self._hist.last  # (a confirmed reversal rewrites them)
        a = self._anchors[-1]
        gap = self._gap(a, self._hist.t[-1], C)
        if gap is not kalman.ZERO3 and self._rev.waiting.any():
            gap = gap + self._unconfirmed_jump2(m)
        pose, bias, cov = kalman.predict_pose(a, m, C, Qe, self._keep, gap)
        if not np.isfinite(np.concatenate((pose, cov.ravel(), bias))).all():
            self.counts.resets += 1
            self._anchors = [self._prior_anchor(self._hist.t[-1], m, C, Qe)]
            self._streak = []
            return self._not_ok(encoder.t_s)
        self._trim_due = True
        self.pose_cov = cov
        est = Estimate(
            t_s=float(encoder.t_s),
            pose=pose,
            std=np.sqrt(np.diag(cov)),
            model_pose=m.copy(),
            bias=bias.copy(),
            camera_used=used,
            camera_rejected=rejected,
            camera_dropouts=dropouts,
            ok=True,
        )
        self._last = est
        return est

    @property
    def camera_due(self) -> bool:
        """camera_after_send: the last step held camera samples back for :meth:`prepare`."""
        return self._deferred_due

    def prepare(self, camera: bool = True) -> None:
        """Work between the steps that needs no new reading (a control loop calls it after the
        step's stages): with ``settings.camera_after_send`` the step's camera samples (``camera=False``:
        they wait for the next step's prepare, a real-time loop with too little time left); the
        history's trim after the step, and the time-base check's comparisons the step made due
        (timebase.TimeBase.settle). Optional: without it the next :meth:`step` does the same
        work first, and the comparisons are made where the time base is read; the estimates are
        the same either way, bit for bit."""
        if self._deferred_due:
            if camera:
                self._apply_deferred()
            else:
                self._deferred_due = False  # (still waiting: the next good step holds them for its prepare)
        if self._trim_due:
            self._trim()
        self._timebase.settle()

    def warm_up(self, encoder: EncoderState) -> None:
        """Before a real-time loop's clock starts: this (resting) encoder reading's first step made
        once on a probe estimator that shares this one's pose solver, which keeps the model solved
        from scratch there (model_pose.PoseSolver.keeping_cold): a first step at the same reading
        then finds that solution instead of spending ~2 ms on it. Changes no estimate (the same call
        with the same numbers; another reading is solved as before) and no count."""
        if self._hist:
            return
        probe = TipEstimator(self.model, self.settings, self.p, compile=False)
        probe._solver = self._solver
        n = self._solver.cold_solves
        with self._solver.keeping_cold():
            probe.step(encoder, ())
        self._solver.cold_solves = n

    def _apply_pending(self) -> tuple[int, int, int]:
        """The waiting camera samples applied in time order (at most ``camera_per_step``; the rest
        wait, as do those taken after the newest encoder reading): (used, rejected, dropouts)."""
        used = rejected = dropouts = 0
        pending, self._pending = self._pending, []
        cap = self.settings.camera_per_step
        for n, smp in enumerate(sorted(pending, key=lambda c: (c.t_taken_s, c.t_arrival_s))):
            if cap and n >= cap:  # (a burst: the newer samples wait for the next steps, in order)
                self._pending.append(smp)
                continue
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
        return used, rejected, dropouts

    def _apply_deferred(self) -> None:
        """camera_after_send: the samples held back from the last estimate, applied now; the next
        estimate reports them."""
        self._deferred_due = False
        got = self._apply_pending()
        self._deferred = tuple(a + b for a, b in zip(self._deferred, got))

    # ---- model side ------------------------------------------------------------------
    def _prior_anchor(self, t: float, m: np.ndarray, C: np.ndarray, Qe: np.ndarray) -> Anchor:
        """The a-priori state: pose = model pose, model error 0 with the model's accuracy."""
        x, P = kalman.prior(m, np.diag(self._sb2), Qe)
        w0 = self._adapt.prior_weights(self._sb2, self._R)
        return Anchor(t, C.copy(), x, P, np.ones(3), w0.copy(), w0.copy())

    def _model_step(self, encoder: EncoderState) -> bool:
        """Encoder reading -> (model pose, cumulative C, Q_e), appended to the history; False if unusable."""
        q_enc = np.asarray(encoder.q_mm, dtype=float)
        t = float(encoder.t_s)
        if q_enc.shape != (self.model.nseg,) or not np.isfinite(q_enc).all() or not math.isfinite(t):
            return False
        hist = self._hist
        if hist and t == hist.t[-1] and same(q_enc, self._q_enc_last):
            # the same reading again (a real-time driver's read() between two device readings): nothing
            # new to predict; the same stamp with another reading is bad input (below)
            return True
        if hist and t <= hist.t[-1]:
            return False
        # drive effects of the model's description (calibrated): drift, then the play operator
        q_t = q_enc + self._drive.drift_mm_s * t
        in_known_play = self._in_known_play
        if self._has_backlash:
            prev = np.zeros_like(q_t) if self._tendon_prev is None else self._tendon_prev
            q_d, q_t = q_t, play_step(prev, q_t, self._drive.backlash_mm)
            # inside the play: the tendon held off both of its edges (at an edge the drive carries it)
            in_known_play = inside_play(q_d, q_t, self._drive.backlash_mm)
        q_drv = q_t.copy()  # the tendon as the drive side puts it (encoders + calibrated drive effects)
        n_events = len(self._rev.events)
        was_waiting = self._rev.waiting
        s, moving = self._rev.directions(q_drv, t)
        sub, qvar = self._fit(q_enc, t)
        q_t = self._rev.tendon(q_drv, sub)
        started = self._rev.waiting & ~was_waiting
        here = False  # (not solved yet)
        if started.any() and self._sol is not None:
            here = self._judge_stand_in(np.flatnonzero(started), q_t, s)
        key = self._fk_key
        if key is None or not (same(key[0], q_t) and same(key[1], s)):
            # (nothing moved, a hold: the same pose; a stand-in judgement has solved this very reading)
            sol = self._solve(q_t, s, self._sol) if here is False else here
            if sol is None:
                return False
            self._sol, self._fk_key = sol, (q_t.copy(), s.copy())
        self._rev.record(q_drv, t, moving)
        m = self._sol.pose
        # Jacobian (mm/mm, deg/mm) for the quantisation noise, refreshed every jacobian_period_s
        if self._J is None or t - self._t_J >= self.settings.jacobian_period_s:
            J = self._sol.jacobian_mm()
            if np.isfinite(J).all():
                self._J, self._t_J = J, t
        if self._J is None:
            Qe = np.zeros((3, 3))
        elif not self._fit.on or np.all(qvar == 1.0):
            Qe = self._enc_var * (self._J @ self._J.T)
        else:  # the sub-count fit of a moving encoder leaves a share of its quantisation variance
            Qe = (self._J * (self._enc_var * qvar)) @ self._J.T
        # model-error random walk: bias_sigma^2 per bias_travel_mm of tendon travel and per bias_time_s
        if hist:
            travel = float(np.abs(q_t - self._tendon_prev).sum())
            dt = t - hist.t[-1]
            n_rev = int(np.count_nonzero(s != self._s_prev))
            C = kalman.renewed(hist.C[-1], n_rev, self._keep2, self._rev2) if n_rev else hist.C[-1].copy()
            C[:3] += self._sb2 * (travel / self.settings.bias_travel_mm + dt / self.settings.bias_time_s)
            C[7] += travel
            if self._J is not None:
                C[3:6] += self._assumed_play2(self._rev.events[n_events:])
        else:
            C = np.zeros(8)
        self._s_prev = s
        self._q_enc_last = q_enc.copy()
        self._in_known_play = in_known_play
        hist.append(t, m, C, Qe, q_drv, q_t)
        self._timebase.add_model(t, m)
        self._tendon_prev = q_t
        if not self._anchors:  # first good reading: the prior is anchored here
            self._anchors = [self._prior_anchor(t, m, C, Qe)]
        return True

    def _time_base(self, camera: Sequence[CameraSample]) -> list[CameraSample]:
        """Every finite sample goes to the time-base check at its own stamp; while that says the
        stamps are wrong, the samples are applied at their stamp plus the measured offset."""
        for smp in camera:
            if smp.valid and math.isfinite(smp.t_taken_s) and math.isfinite(smp.x_mm + smp.y_mm + smp.phi_deg):
                self._timebase.add_sample(smp.t_taken_s, self._base_pose(smp.x_mm, smp.y_mm, smp.phi_deg))
        tb = self._timebase.state
        if not (tb.wrong and self.settings.restamp):
            return list(camera)
        self.counts.restamped += len(camera)
        return [replace(smp, t_taken_s=smp.t_taken_s + tb.offset_s) for smp in camera]

    def _base_pose(self, x_mm: float, y_mm: float, phi_deg: float) -> np.ndarray:
        """A camera pose in the base frame (the settings' camera frame; read-only). Each sample is
        mapped once: the time-base check and the filter both use it (kept until it is applied)."""
        key = (x_mm, y_mm, phi_deg)
        z = self._z_base.get(key)
        if z is None:
            if len(self._z_base) > 64:  # (samples that were never applied)
                self._z_base.clear()
            z = self._to_base(x_mm, y_mm, phi_deg)
            z.flags.writeable = False
            self._z_base[key] = z
        return z

    def _gap(self, a: Anchor, t: float, C: np.ndarray) -> np.ndarray:
        """Model-error variance a camera gap adds from anchor ``a`` to time ``t`` (kalman.gap_noise)."""
        return kalman.gap_noise(a, t, C, self._sb2, self.settings.bias_travel_mm, self.settings.gap_after_s)

    def _assumed_play2(self, events: list) -> np.ndarray:
        """Model-error variance (mm^2, deg^2) of reversals made after the assumed play without the
        camera (``how == "travel"``): the true play is anywhere in [0, L] (L the play assumed), the
        tendon's position after the flip off by up to L: variance L^2 / 3 through the Jacobian."""
        out = kalman.ZERO3
        for ev in events:
            if ev.how == "travel":
                j = ev.tendon - 1
                out = out + np.square(self._J[:, j]) * ev.travel_mm**2 / 3.0
        return out

    def _judge_stand_in(self, js, q_t: np.ndarray, s: np.ndarray) -> PoseSolution | None:
        """A reversal of the tendons ``js`` begins (they wait in an unknown play): wait for the
        camera, or let the first engagement from rest stand in for the play? Flipping at that
        lower bound is wrong by the model's friction jump until the tendon really turns;
        waiting leaves the model's tendon standing while the real one moves on, wrong by about
        the lower bound's travel through the Jacobian (and the controller, seeing no response,
        pushes on). The camera decides only where the jump is the larger error
        (reversals.ReversalTracker.play_limit). Returns the model at (q_t, s) from the last step's
        solution (None: not placed), the step's own model pose."""
        here = self._solve(q_t, s, self._sol)
        if here is None:
            return None
        J = here.jacobian_mm()
        for j in js:
            lower = float(self._rev.play_lower_mm[j])
            if not math.isfinite(lower):
                continue
            flipped = s.copy()
            flipped[j] = -s[j]  # (a waiting tendon keeps its old direction in s)
            other = self._solve(q_t, flipped, self._sol)
            if other is None:
                continue
            jump_mm = float(np.hypot(*(other.pose[:2] - here.pose[:2])))
            standing_mm = lower * float(np.hypot(*J[:2, j]))
            self._rev.stand_in[j] = not jump_mm > standing_mm
        return here

    def _unconfirmed_jump2(self, m: np.ndarray) -> np.ndarray:
        """In a camera gap, with a tendon waiting in its unknown play: the square of the jump (mm^2, deg^2)
        the model would make had the tendon left its play at once (no play), which no camera can
        decide now: the estimate's variance takes it in."""
        hist = self._hist
        t = hist.t[-1]
        q_h, s_h, _ = self._rev.flip_hypothesis(hist, t, -math.inf, 0.0)
        sol = self._solve(q_h, s_h, self._jump_sol or self._sol)
        if sol is None:
            return kalman.ZERO3
        self._jump_sol = sol
        d = sol.pose - m
        return d * d

    def _renewed(self, C: np.ndarray, reversals: int) -> np.ndarray:
        return kalman.renewed(C, reversals, self._keep2, self._rev2)

    def _solve(self, q_mm: np.ndarray, s: np.ndarray, warm: PoseSolution | None) -> PoseSolution | None:
        """The model at tendon positions ``q_mm`` with directions ``s`` (None: not placed), Newton
        from ``warm``."""
        sol = self._solver.solve(np.asarray(q_mm, dtype=float) / MM_PER_M, np.asarray(s, dtype=float), warm)
        self.counts.fk_fallbacks = self._solver.cold_solves
        return sol

    def _recompute(self, t0: float, js: list, moved_on: bool) -> None:
        """Buffered model poses after ``t0`` with the committed directions (tendons ``js`` just
        flipped; ``moved_on``: they left a play and move on with the drive from where they sat),
        with the model-error renewal of their reversals."""
        hist, rev = self._hist, self._rev
        s = rev.committed.copy()
        for i in hist.since(t0):
            q = hist.qt[i].copy()
            if moved_on:
                for j in js:
                    q[j] = hist.q[i][j] + rev.offset[j]
            self._rewrite(i, q, s)
            hist.C[i] = self._renewed(hist.C[i], len(js))
        self._s_prev = s
        self._fk_key = None

    def _rewrite(self, i: int, q_mm: np.ndarray, s: np.ndarray) -> None:
        """Buffered step ``i`` is the model at tendon positions ``q_mm`` with directions ``s``: the
        newest step is solved now (the estimate's pose and the next step's Newton start), an older
        one when a camera sample is applied next to it (StepHistory.mark)."""
        hist = self._hist
        if i < len(hist.t) - 1:
            hist.mark(i, q_mm, s)
            return
        got = self._solve(q_mm, s, self._sol)
        if got is not None:
            self._sol = got
            hist.m[i], hist.qt[i] = got.pose, q_mm

    def _pose_of(self, q_mm: np.ndarray, s: np.ndarray) -> np.ndarray | None:
        """The model pose at (q_mm, s), Newton from the newest step's solution (StepHistory.resolve)."""
        got = self._solve(q_mm, s, self._sol)
        return None if got is None else got.pose

    # ---- camera side -----------------------------------------------------------------
    def _apply(self, smp: CameraSample) -> str:
        if not smp.valid:
            return "dropout"
        zc = np.array([smp.x_mm, smp.y_mm, smp.phi_deg], dtype=float)
        t, t_arr = float(smp.t_taken_s), float(smp.t_arrival_s)
        hist, rev = self._hist, self._rev
        if not (math.isfinite(zc[0]) and math.isfinite(zc[1]) and math.isfinite(zc[2]) and math.isfinite(t)):
            self.rejected.append(Rejection(t, t_arr, "non-finite"))
            return "rejected"
        if t > hist.t[-1]:
            return "pending"  # taken after the newest encoder reading: apply when the encoders cover it
        k = bisect_right([a.t_s for a in self._anchors], t) - 1  # last anchor at or before t
        later = [a.meas for a in self._anchors[k + 1 :]]
        if t < hist.t[0] or k < 0 or any(mm is None for mm in later):
            # older than the history, or before a re-acquisition: it cannot be applied exactly
            self.rejected.append(Rejection(t, t_arr, "stale"))
            return "rejected"
        if self._has_map:  # the model's data-driven camera term (residual_map.py): what the camera adds
            q_t = hist.lerp_q(hist.q, t)[None, :]
            zc = zc - residual_map.correction(self.model.desc, q_t, self._s_prev[None, :], None, zc[None, :], warn=False)[0]
            z_base = self._to_base(zc[0], zc[1], zc[2])
        else:
            z_base = self._z_base.pop((smp.x_mm, smp.y_mm, smp.phi_deg), None)
            if z_base is None:
                z_base = self._to_base(zc[0], zc[1], zc[2])
        m, C, Qe = hist.at(t)
        meas = Measurement(t, t_arr, z_base, self._R, m, C, Qe)
        if not later and rev.late and self._retimed(self._anchors[k], t, t_arr, z_base, m, C, Qe):
            m, C, Qe = hist.at(t)
            meas = Measurement(t, t_arr, z_base, self._R, m, C, Qe)
        waiting = rev.waiting
        turning = rev.turn_candidates(t) if not later else ()
        if not later and (np.any(waiting) or len(turning)):  # a flip the encoders do not show?
            a = self._anchors[k]

            gap = self._gap(a, t, C)

            def score(pose, Ch):  # squared Mahalanobis distance of the sample from a model pose
                return kalman.distance2(a, Measurement(t, t_arr, z_base, self._R, pose, Ch, Qe), self._keep, gap)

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

            if np.any(waiting):  # a tendon sits in its play: still?
                warm = self._sol
                for frac in FLIP_FRACTIONS:  # when did it leave the play, if it did?
                    q_h, s_h, flips = rev.flip_hypothesis(hist, t, a.t_s, frac)
                    hyp = self._solve(q_h, s_h, warm)
                    warm = hyp or warm  # (the fractions' poses are close: each starts from the last)
                    consider(None if hyp is None else hyp.pose, len(flips), "play", flips)
            if d2_none > self._gate_d2:  # a turn is looked for only where the model cannot explain the sample
                for js in ([[j] for j in turning] + ([list(turning)] if len(turning) > 1 else [])):
                    # the encoders do not show it yet
                    hyp = self._solve(hist.lerp_q(hist.qt, t), rev.turn_directions(js), self._sol)
                    consider(None if hyp is None else hyp.pose, len(js), "turn", js)
            if best[1] == "turn":
                self._recompute(rev.turned(best[2], t, a.t_s), list(best[2]), moved_on=False)
            elif best[1] == "play":  # (a flip time that fits the sample only with the flip's renewal: not told)
                upper = None if best[0] <= self._gate_d2 else hist.lerp_q(hist.q, t)
                self._recompute(rev.confirm(best[2], upper), list(best[2]), moved_on=True)
            if best[1] is not None:
                m, C, Qe = hist.at(t)
                meas = Measurement(t, t_arr, z_base, self._R, m, C, Qe)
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

    def _retimed(self, a: Anchor, t: float, t_arr: float, z_base: np.ndarray, m: np.ndarray, C: np.ndarray,
                 Qe: np.ndarray) -> bool:
        """A sample taken just after a flip made by travel at the measured play, which the model
        before the flip explains better than the flipped one by ``reversal_confirm_d2`` (and
        inside the gate): the flip came too early (this reversal's play is wider, or the drive's
        timing is off by a step), so it moves to the sample's time and the buffered poses since
        the old flip are recomputed (True). The encoders cannot time such a flip to better than
        the play's spread over the drive's speed: without this test a sample in that window is
        applied to the flipped model with the flip's renewed model error, drags the estimate by
        the friction jump, and the next samples are gated out until a re-acquisition."""
        hist, rev = self._hist, self._rev
        js = rev.retime_candidates(hist, t)
        if not js:
            return False
        q_h, s_h = rev.unflip_hypothesis(hist, t, js)
        hyp = self._solve(q_h, s_h, self._sol)
        if hyp is None:
            return False
        i_old = bisect_left(hist.t, min(rev.late[j].t_made_s for j in js))  # the step whose model flipped
        C_pre = hist.C[max(i_old - 1, 0)]
        gap = self._gap(a, t, C)

        def meas(pose, Ch):
            return Measurement(t, t_arr, z_base, self._R, pose, Ch, Qe)

        # the sample tells the two poses apart (the same covariance, as a flip's confirmation), and
        # the model before the flip is the likelier one although the flip's renewal of the model
        # error lets the flipped model stretch further (a likelihood ratio with both covariances)
        margin = self.settings.reversal_confirm_d2
        d2_pre, nll_pre = kalman.distance2_and_nll(a, meas(hyp.pose, C_pre), self._keep, gap)
        if not (d2_pre <= self._gate_d2 and d2_pre <= kalman.distance2(a, meas(m, C_pre), self._keep, gap) - margin):
            return False
        if nll_pre > kalman.distance2_and_nll(a, meas(m, C), self._keep, gap)[1] - margin:
            return False
        before = {j: (rev.late[j].q_sat_mm, rev.late[j].direction) for j in js}
        rev.retime(js, t, hist)
        i_new = bisect_right(hist.t, t)  # the first step after the sample: the flip's step now
        # the flip's renewal of the model error (and its assumed-play variance) moves with it (with
        # keep = 1 the steps before it get their variance back exactly)
        excess = hist.C[i_old][3:7] - C_pre[3:7] if i_old > 0 and self._keep2 == 1.0 else None
        for i in range(i_old, len(hist.t)):
            q, s = hist.qt[i].copy(), rev.committed.copy()
            for j in js:
                if i < i_new:
                    q[j], s[j] = before[j]
                else:
                    q[j] = hist.q[i][j] + rev.offset[j]
            self._rewrite(i, q, s)
            if excess is not None and i < i_new:
                Ci = hist.C[i].copy()
                Ci[3:7] -= excess
                hist.C[i] = Ci
        self._tendon_prev = hist.qt[-1]
        self._fk_key = None
        self.counts.retimed += len(js)
        return True

    def _update(self, a: Anchor, meas: Measurement, gate: bool) -> Anchor | None:
        """Transition from anchor ``a`` to the sample, gate, update, adapt: the new anchor (None: rejected)."""
        gap = self._gap(a, meas.t_s, meas.C)
        x, P = kalman.transition(a, meas.m, meas.C, meas.Qe, self._keep, gap)
        z, y, d2, S = kalman.innovation(x, P, meas)
        if gate and d2 > self._gate_d2:
            self.rejected.append(Rejection(meas.t_s, meas.t_arrival_s, "gate", d2))
            return None
        x, P = kalman.update(x, P, z, meas.R, S)
        lam, num, den = self._adapt(a, meas, y, gap=gap is not kalman.ZERO3 and bool((gap > 0).any()))
        return Anchor(meas.t_s, meas.C, x, P, lam, num, den, meas)

    def _maybe_reacquire(self, meas: Measurement) -> None:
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
            S = last.R + prev.R + last.Qe + prev.Qe + np.diag(kalman.bias_noise(prev.C, last.C, np.maximum(a.lam, 1.0), self._keep)[1])
            if float(d @ np.linalg.solve(S, d)) > self._gate_d2:
                self._streak = self._streak[-(n - 1):]
                return
        x, P = kalman.reacquired(last.z, last.m, last.R + last.Qe)
        # the jump is evidence that the model error moves faster than lam says: it enters the
        # noise adaptation (clipped, as every innovation)
        gap = self._gap(a, last.t_s, last.C)
        xp, _ = kalman.transition(a, last.m, last.C, last.Qe, self._keep, gap)
        y = last.z - xp[:3]
        y[2] = float(wrap_deg(y[2]))
        lam, num, den = self._adapt(a, last, y, gap=bool(np.any(gap > 0)))
        self._anchors.append(Anchor(last.t_s, last.C, x, P, lam, num, den))
        self.counts.reacquisitions += 1
        self._streak = []

    # ---- housekeeping ----------------------------------------------------------------
    def _trim(self) -> None:
        self._trim_due = False
        t_min = self._hist.t[-1] - self.settings.history_s
        self._hist.trim(t_min)
        if len(self._anchors) > 1 and self._anchors[1].t_s <= t_min:
            k = bisect_right([a.t_s for a in self._anchors], t_min) - 1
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


def prepare_between_steps(estimator, camera: bool = True) -> None:
    """The filter's work after a step's send (:meth:`TipEstimator.prepare`; an estimator without it:
    none). ``camera`` False: the frames it holds wait for a later step's (the step's recorded
    ``camera_held``): the control loop and the replay of a recording call this one function."""
    if camera:
        getattr(estimator, "prepare", tuple)()
    else:
        estimator.prepare(camera=False)
