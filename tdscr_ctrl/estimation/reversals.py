"""Per-tendon friction directions of the estimator's model: rule 8 with the encoders'
deadband, a reversal whose drive play is unknown held in the play until the camera (or the
travel) confirms it, the play measured online, and turns inside the deadband
(docs/estimation.md, "Reversals with an unknown play").

:class:`ReversalTracker` is the state machine; it proposes hypotheses (directions and tendon
positions) and the estimator scores them with the camera."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from ..conventions import DirectionTracker
from ..errors import InputError
from .history import StepHistory
from .settings import RETIME_PLAY_SHARE, TURN_PLAY_FREE, FilterSettings


@dataclass(frozen=True)
class ReversalEvent:
    """A tendon reversal whose drive play is unknown: the encoders reversed at ``t_detected_s``,
    the model's friction flipped at ``t_made_s`` after ``travel_mm`` of travel back (an
    online measurement of the play), ``how``: "camera" (the camera favoured the flipped
    model), "travel" (REVERSAL_PLAY_MAX_MM reached), "back" (the tendon turned back first) or
    "turn" (the camera showed the friction flipped while the encoders still stood at the turn:
    a drive without play that turned inside the direction deadband; ``t_detected_s`` is then
    the encoders' last recorded motion) or "unturn" (the camera took such a turn back).
    A flip made by travel at the measured play (short of the bound) can be moved later:
    "retimed" (the first camera frame after the flip still showed the tendon in its play: the
    flip is placed at that frame's ``t_made_s``, the drive's ``travel_mm`` then; a lower bound of
    this reversal's play, not learned as a measurement).
    ``from_rest``: the tendon's first motion from the straight catheter, whose drive started
    somewhere inside its play (any turn before the tendon was surely engaged: a flip made, or
    the play's bound travelled from the straight catheter): its travel is not the play and is
    not learned as such.
    ``resolved`` False: a "camera" flip whose time the sample did not tell (no flip time fitted it
    without the flip's renewed model error: the flipped model's jump is the wrong size, its
    friction off): ``t_made_s`` is the likeliest time, ``travel_mm`` the drive's travel up to the
    sample (the tendon had flipped by then: an upper bound of the play), learned as the play;
    from rest, the travel at the likeliest time as before (what is learned there is a lower bound)."""

    tendon: int
    t_detected_s: float
    t_made_s: float
    travel_mm: float
    how: Literal["camera", "travel", "back", "turn", "unturn", "retimed"]
    from_rest: bool = False
    resolved: bool = True


@dataclass(frozen=True)
class MadeByTravel:
    """A wait ended by travel at the measured play: what it was, so that the camera can retime it."""

    t_made_s: float  # the step whose model flipped
    travel_mm: float  # the drive's travel from the turn there (the play limit it flipped at)
    q_sat_mm: float  # the tendon where it sat in the play
    d0_mm: float  # the drive where it turned
    t0_s: float  # when the encoders turned
    offset_mm: float  # the play taken up before the turn (tendon = drive + offset)
    direction: float  # the friction direction before the flip
    from_rest: bool


class ReversalTracker:
    """The friction directions the model uses (``committed``) and the tendon positions it uses.

    ``backlash_mm``: the calibrated play of each drive in the model's description (a tendon with
    one is never tested for a turn inside the deadband: the play operator times its flips).
    """

    def __init__(self, nseg: int, settings: FilterSettings, backlash_mm: np.ndarray):
        self.settings = settings
        self.tracker = DirectionTracker(nseg, settings.direction_deadband_mm)
        self._motion: tuple | None = None  # (reading, moving, directions) of directions(), for record()
        pm = np.asarray(settings.reversal_play_max_mm, dtype=float)
        if pm.size not in (0, nseg):
            raise InputError(f"FilterSettings.reversal_play_max_mm needs 0 or {nseg} values, got {pm.size}")
        self.play_max = pm if pm.size else np.zeros(nseg)
        self.committed: np.ndarray | None = None  # the directions the model uses (rule 8, confirmed)
        self.offset = np.zeros(nseg)  # tendon = drive + offset (the play taken up at made reversals)
        self.rev_q0 = np.full(nseg, np.nan)  # tendon where an unconfirmed reversal began (it sits there)
        self.rev_d0 = np.full(nseg, np.nan)  # drive position there
        self.rev_t0 = np.full(nseg, np.nan)
        self.play_mm = np.full(nseg, np.nan)  # the play of each drive: mean of the camera-measured reversals
        self.play_lower_mm = np.full(nseg, np.nan)  # the first engagement from rest: a lower bound
        self.plays: list[list[float]] = [[] for _ in range(nseg)]
        self.moved = np.zeros(nseg, dtype=bool)  # the drive has left the straight catheter
        # the tendon has surely been carried by its drive since rest: a flip was made, or the drive
        # travelled the play's bound from the straight catheter (it started somewhere inside its play)
        self.engaged = np.zeros(nseg, dtype=bool)
        self.rev_rest = np.zeros(nseg, dtype=bool)  # the waiting reversal is the first motion from rest
        self.t_moved = np.full(nseg, -math.inf)  # each drive's last motion the rule-8 tracker recorded
        self.early = np.zeros(nseg, dtype=bool)  # flipped by the camera, the encoders still at the turn
        self.turn_ok = (np.asarray(backlash_mm) <= 0) & (settings.turn_window_s > 0)
        # per waiting tendon: its flip is too small for one camera sample to confirm, so the first
        # engagement from rest stands in for the play (set by the estimator when the wait begins)
        self.stand_in = np.zeros(nseg, dtype=bool)
        # per tendon whose flip was made by travel at its measured play (short of the bound): the
        # wait it ended, while a camera frame may still show it too early (:meth:`retime_candidates`)
        self.late: dict[int, MadeByTravel] = {}
        self.events: list[ReversalEvent] = []

    # ---- every step ----------------------------------------------------------------
    @property
    def waiting(self) -> np.ndarray:
        """Which tendons sit in an unconfirmed play."""
        return ~np.isnan(self.rev_q0)

    def directions(self, q_drv: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(the directions the model uses at the drive positions ``q_drv``, the tracker's motion test)."""
        moving, s_enc = self.tracker.motion(q_drv)  # (the tracker does not change before record() below)
        self._motion = (q_drv, moving, s_enc)
        return self._used_directions(s_enc, q_drv, t, moving), moving

    def tendon(self, q_drv: np.ndarray, sub: np.ndarray) -> np.ndarray:
        """The tendon positions the model uses: where a waiting tendon turned, else the drive
        plus the play taken up plus the sub-count reading ``sub``."""
        return np.where(self.waiting, self.rev_q0, q_drv + self.offset + sub)

    def record(self, q_drv: np.ndarray, t: float, moving: np.ndarray) -> None:
        """The step is accepted: the rule-8 tracker records its motion."""
        self.t_moved[moving] = t
        c = self._motion
        if c is not None and c[0] is q_drv and c[1] is moving:  # (this step's motion, worked out in directions())
            self.tracker.record(q_drv, moving, c[2])
        else:
            self.tracker.update(q_drv)
        self._motion = None
        self.moved |= np.abs(q_drv) > self.tracker.deadband_mm
        self.engaged |= np.abs(q_drv) >= self.play_max

    def _used_directions(self, s_enc: np.ndarray, q_drv: np.ndarray, t: float, moving: np.ndarray) -> np.ndarray:
        """The encoders' directions (rule 8), except that a tendon with an unknown drive play
        (``reversal_play_max_mm`` > 0) is taken to sit in its play after a reversal (old
        direction, where it turned: the tip does not move) until the camera shows it moving
        back with the flipped friction, or the drive has moved back the play measured at its
        last reversal (or ``reversal_play_max_mm``)."""
        if self.committed is None:
            self.committed = s_enc.copy()
        for j in range(s_enc.size):
            lt = self.late.get(j)
            if lt is not None and (s_enc[j] != self.committed[j] or abs(q_drv[j] - lt.d0_mm) >= self.play_max[j]
                                   or t - lt.t_made_s > self.settings.retime_window_s + self.settings.history_s):
                del self.late[j]  # turned back, past the bound, or no sample of the window can still come
            if self.early[j]:  # flipped by the camera at a turn inside the deadband (:meth:`turned`)
                if s_enc[j] == self.committed[j]:  # the drive now moves the new way, as the camera said
                    self.early[j] = False
                elif moving[j]:  # it moved on the old way
                    self.early[j] = False
                    self.committed[j] = s_enc[j]
                continue
            if s_enc[j] == self.committed[j]:
                if not math.isnan(self.rev_q0[j]):  # turned back inside the play
                    self.events.append(ReversalEvent(j + 1, float(self.rev_t0[j]), t,
                                                     abs(float(q_drv[j] - self.rev_d0[j])), "back",
                                                     bool(self.rev_rest[j])))
                    self.offset[j] = self.rev_q0[j] - q_drv[j]
                    self._end_wait(j)
                continue
            if self.play_max[j] <= 0:
                self.committed[j] = s_enc[j]
                continue
            if math.isnan(self.rev_q0[j]):
                d0 = self.tracker.ref_mm[j]  # where the drive last moved the old way
                self.rev_d0[j], self.rev_q0[j], self.rev_t0[j] = d0, d0 + self.offset[j], t
                # from rest until the tendon has surely been engaged: a turn after a few um of travel from
                # the straight catheter (a controller's first wiggle) is still the first motion from rest
                self.rev_rest[j] = not self.engaged[j]
            if abs(q_drv[j] - self.rev_d0[j]) >= self.play_limit(j):
                self.made(j, t, float(q_drv[j]), "travel", s_enc[j])
        return self.committed.copy()

    def made(self, j: int, t: float, q_drv_j: float, how: str, direction: float | None = None,
             upper_drv_mm: float | None = None) -> None:
        """Tendon ``j`` leaves its play at ``t`` with the drive at ``q_drv_j``: the model's friction
        flips, the tendon moves on from where it sat, the play travelled is measured (``upper_drv_mm``:
        the camera did not tell when; the drive where it had surely flipped, the play's upper bound)."""
        back = float(self.rev_d0[j]) - q_drv_j  # signed travel of the drive since the turn
        rest = bool(self.rev_rest[j])
        # (from rest the travel is a lower bound of the play: an upper bound is no stand-in for it)
        travel = abs(back) if upper_drv_mm is None or rest else abs(float(self.rev_d0[j]) - float(upper_drv_mm))
        if how == "travel" and self.play_guess(j) < self.play_max[j]:  # the expected play, not the detection lag
            back = math.copysign(min(travel, self.play_guess(j)), back)
        if how == "travel" and self.play_limit(j) < self.play_max[j] and self.settings.retime_window_s > 0:
            # the first camera frame after the flip may yet show it too early (:meth:`retime_candidates`)
            self.late[j] = MadeByTravel(float(t), travel, float(self.rev_q0[j]), float(self.rev_d0[j]),
                                        float(self.rev_t0[j]), float(self.offset[j]), float(self.committed[j]),
                                        bool(self.rev_rest[j]))
        self.committed[j] = self.tracker.dirs[j] if direction is None else direction
        self.offset[j] = self.rev_q0[j] - self.rev_d0[j] + back  # the tendon moves on from where it sat
        self.engaged[j] = True
        if how == "camera":
            # a real reversal measures the play (averaged over them); the first motion from rest only
            # bounds it from below (the drive started inside it) and stands in until a real one
            if not rest:
                self.plays[j].append(travel)
                self.play_mm[j] = float(np.mean(self.plays[j]))
            else:
                self.play_lower_mm[j] = travel
                if not self.plays[j]:
                    self.play_mm[j] = travel  # stands in for the play until a real reversal measures it
        self.events.append(ReversalEvent(j + 1, float(self.rev_t0[j]), float(t), travel, how, rest,  # type: ignore[arg-type]
                                         upper_drv_mm is None))
        self._end_wait(j)

    def _end_wait(self, j: int) -> None:
        self.rev_q0[j] = self.rev_d0[j] = self.rev_t0[j] = np.nan
        self.stand_in[j] = False

    def play_guess(self, j: int) -> float:
        """The play of drive ``j`` taken up at a reversal made by travel, where the tendon moves on
        from (mm): the measured play, else the first engagement from rest (a lower bound: the
        tendon is taken to have moved on since), else the bound ``reversal_play_max_mm``."""
        if self.plays[j]:
            return min(float(self.play_mm[j]), float(self.play_max[j]))
        if math.isfinite(self.play_lower_mm[j]):
            return min(float(self.play_lower_mm[j]), float(self.play_max[j]))
        return float(self.play_max[j])

    def play_limit(self, j: int) -> float:
        """Drive travel after which an unconfirmed reversal of tendon ``j`` is made (mm): the
        measured play (the mean over the camera-confirmed real reversals), else the bound
        ``reversal_play_max_mm``. The first engagement from rest is only a lower bound of the
        play (the drive started somewhere inside it): flipping there would flip before the
        tendon does, so until a real reversal is measured the camera decides (or the bound),
        except where the flip's jump is too small for a camera sample to confirm
        (:attr:`stand_in`): waiting would only leave the model's tendon standing while the real
        one moves on, so the lower bound stands in there."""
        if self.plays[j]:
            return min(float(self.play_mm[j]), float(self.play_max[j]))
        if self.stand_in[j] and math.isfinite(self.play_lower_mm[j]):
            return min(float(self.play_lower_mm[j]), float(self.play_max[j]))
        return float(self.play_max[j])

    # ---- hypotheses the camera decides --------------------------------------------------
    def flip_hypothesis(self, hist: StepHistory, t: float, t_prev: float, frac: float
                        ) -> tuple[np.ndarray, np.ndarray, dict]:
        """The waiting tendons taken to have left their play at the fraction ``frac`` of the way
        from the previous camera sample ``t_prev`` (or the turn, if later) to ``t``: (tendon
        positions, directions) of the model at ``t`` (flipped friction, each tendon moved on from
        where it sat) and, per tendon, (t_flip, drive at t_flip)."""
        pend = np.flatnonzero(self.waiting)
        q = hist.lerp_q(hist.qt, t).copy()
        q_now = hist.lerp_q(hist.q, t)
        s = self.committed.copy()
        flips = {}
        for j in pend:
            a = max(t_prev, float(self.rev_t0[j]))
            t_f = a + frac * (t - a)
            d_f = float(hist.lerp_q(hist.q, t_f)[j]) if t_f > self.rev_t0[j] else float(self.rev_d0[j])
            q[j] = self.rev_q0[j] + (q_now[j] - d_f)
            s[j] = self.tracker.dirs[j]
            flips[int(j)] = (t_f, d_f)
        return q, s, flips

    def confirm(self, flips: dict, upper_drv_mm: np.ndarray | None = None) -> float:
        """The camera saw the waiting tendons moving back: each left its play at its ``t_flip``.
        ``upper_drv_mm`` (drive positions at the sample): given when the sample did not tell the
        flip's time (the flipped model fits it at no ``t_flip`` without its renewed model error);
        the play learned is then the travel up to the sample, an upper bound (the likeliest
        ``t_flip`` of a poorly fitting model is no measurement of it: taken as one, a short play
        flips the next reversal by travel while the tendon still sits in its play).
        Returns the earliest flip (the buffered model poses from then on are to be recomputed)."""
        for j, (t_f, d_f) in flips.items():
            self.made(j, t_f, d_f, "camera", upper_drv_mm=None if upper_drv_mm is None else float(upper_drv_mm[j]))
        return min(t_f for t_f, _ in flips.values())

    def retime_candidates(self, hist: StepHistory, t: float) -> list[int]:
        """Tendons whose flip, made by travel at the measured play, may have come too early for a
        camera sample taken at ``t``: the model flipped at most ``retime_window_s`` (the first
        frame after the flip) before ``t``, and the drive had travelled at most
        :data:`RETIME_PLAY_SHARE` of the play more by ``t`` (the spread of a drive's play; a frame
        that puts the flip later is the flipped model's error, which the filter estimates as such:
        read as the play it fed on itself, a wrong model after the flip growing the play)."""
        if not self.late:
            return []
        q = hist.lerp_q(hist.q, t)
        w = self.settings.retime_window_s
        return [j for j, lt in self.late.items()
                if lt.t_made_s <= t <= lt.t_made_s + w and abs(float(q[j]) - lt.d0_mm) < self.play_max[j]
                and abs(float(q[j]) - lt.d0_mm) <= lt.travel_mm * (1.0 + RETIME_PLAY_SHARE)]

    def unflip_hypothesis(self, hist: StepHistory, t: float, js: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """(tendon positions, directions) of the model at ``t`` had the tendons ``js`` still sat in
        their play: each where it sat, with its friction before the flip."""
        q = hist.lerp_q(hist.qt, t).copy()
        s = self.committed.copy()
        for j in js:
            q[j], s[j] = self.late[j].q_sat_mm, self.late[j].direction
        return q, s

    def retime(self, js: list[int], t: float, hist: StepHistory) -> float:
        """The camera sample taken at ``t`` showed the tendons ``js`` still in their play after
        their flip by travel: each flip moves to ``t``, the tendon moving on from where it sat
        with the drive from there. Returns the earliest flip moved (the buffered model poses from
        then on are to be recomputed)."""
        q = hist.lerp_q(hist.q, t)
        t_old = math.inf
        for j in js:
            lt = self.late[j]
            d_f = float(q[j])
            travel = abs(d_f - lt.d0_mm)
            self.offset[j] = lt.q_sat_mm - d_f
            self.late[j] = replace(lt, t_made_s=float(t))  # (a frame in the window after it may move it again)
            self.events.append(ReversalEvent(j + 1, lt.t0_s, float(t), travel, "retimed", lt.from_rest))
            t_old = min(t_old, lt.t_made_s)
        return t_old

    def turn_candidates(self, t: float) -> np.ndarray:
        """Tendons that may have turned inside the direction deadband by ``t``: no calibrated play,
        and a play measured by the camera at real reversals of at most TURN_PLAY_FREE deadbands
        (a drive of unknown play may well have one: a turn there is not looked for), not
        waiting in a play, and stopped (no recorded motion since) less than ``turn_window_s``
        before ``t``; or turned by the camera already (then the camera may turn it back)."""
        since = t - self.t_moved
        ok = self.turn_ok & self.moved & np.isnan(self.rev_q0) & (since > 0)
        if not ok.any():  # (none, whatever the plays and the window)
            return np.flatnonzero(ok)
        # (play_max 0: the settings say none; play_mm is the mean over the real reversals in plays)
        free_mm = TURN_PLAY_FREE * self.tracker.deadband_mm
        ok &= np.array([pm <= 0 or (bool(p) and play <= free_mm)
                        for pm, p, play in zip(self.play_max.tolist(), self.plays, self.play_mm.tolist())])
        return np.flatnonzero(ok & ((since <= self.settings.turn_window_s) | self.early))

    def turn_directions(self, js) -> np.ndarray:
        """The model's directions with the tendons ``js`` turned (friction flipped)."""
        s = self.committed.copy()
        s[list(js)] *= -1.0
        return s

    def turned(self, js, t: float, t_prev: float) -> float:
        """The camera saw the tendons ``js`` turned while their encoders stand at the turn: their
        friction flips halfway between the later of (last recorded motion, previous sample) and
        ``t``. Returns the earliest flip (the buffered poses from then on are to be recomputed)."""
        t0 = math.inf
        for j in js:
            a = max(t_prev, float(self.t_moved[j]))
            t_f = a + 0.5 * (t - a)
            t0 = min(t0, t_f)
            self.committed[j] = -self.committed[j]
            self.early[j] = not self.early[j]  # (a turn the camera takes back: the encoders' direction again)
            self.events.append(ReversalEvent(int(j) + 1, float(self.t_moved[j]), t_f, 0.0,
                                             "turn" if self.early[j] else "unturn"))
        return t0
