"""Moves in actuator space shared by the planners: minimum-jerk moves within the rate limits, tendon
directions along a sequence, the approach from rest, going past a target and back (:func:`approach_via`),
the model's tip along a move.
"""

from __future__ import annotations

import math

import numpy as np

from ..conventions import PLAN_DEADBAND_MM, PULL, RELEASE, directions_from_sequence, initial_direction
from ..errors import InputError
from ..input_limits import InputLimits
from ..model.catheter import CatheterModel
from ..model.effects import REVERSAL_PLAY_MAX_MM, DriveEffects
from .settings import TrajoptSettings
from .tip import ModelTip

APPROACH_OVERSHOOT_MM = 0.3  #: the approach ends moving the way the path starts: past the start by this, then back


def first_motion_directions(q_mm: np.ndarray, deadband_mm: float = PLAN_DEADBAND_MM) -> np.ndarray:
    """Direction of each tendon's first motion along a sequence (N, 2) (+1 when it never moves)."""
    dq = np.diff(np.asarray(q_mm, dtype=float), axis=0)
    out = np.ones(dq.shape[1], dtype=int)
    for j in range(dq.shape[1]):
        moving = np.flatnonzero(np.abs(dq[:, j]) > deadband_mm)
        if moving.size:
            out[j] = 1 if dq[moving[0], j] > 0 else -1
    return out


def sequence_directions(q_mm: np.ndarray, initial: np.ndarray, deadband_mm: float = PLAN_DEADBAND_MM) -> np.ndarray:
    """Directions along a sequence that starts moving with ``initial`` (rule 8 thereafter)."""
    return directions_from_sequence(q_mm, deadband_mm=deadband_mm, initial=np.asarray(initial, dtype=int))


def min_jerk(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """n+1 rows from a to b along the minimum-jerk profile 10 r^3 - 15 r^4 + 6 r^5."""
    r = np.linspace(0.0, 1.0, n + 1)[:, None]
    w = 10 * r**3 - 15 * r**4 + 6 * r**5
    return a + (b - a) * w


def move_duration_s(du: np.ndarray, rates: np.ndarray, fraction: float, minimum_s: float = 0.2) -> float:
    """Duration of a minimum-jerk move of ``du`` (4,) whose peak speed (1.875 x mean) stays within fraction x rates."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(rates > 0, 1.875 * np.abs(du) / (fraction * rates), 0.0)
    return max(minimum_s, float(np.max(t)))


def approach_via(model: CatheterModel, u_from: np.ndarray, u_to: np.ndarray, dirs_to, margin: float,
                 play_mm=None, dirs_from=None) -> np.ndarray | None:
    """The point a move from ``u_from`` to ``u_to`` (4,) must pass for each tendon to arrive
    with the direction ``dirs_to`` (2,) (CONVENTIONS 8: that of its last motion; an IK
    solution may need the other one, :func:`tdscr_ctrl.ik.solve_ik_any_directions`), or None
    if the straight move gives them (a tendon that does not move keeps ``dirs_from``, by default
    the straight catheter's at ``u_from``). A tendon whose move runs the other way goes past its
    target and comes back by ``play_mm`` (per tendon; default: the description's calibrated
    backlash, else :data:`tdscr_ctrl.model.effects.REVERSAL_PLAY_MAX_MM`, the assumed bound on an
    unknown drive play, so that the friction really flips), or as much of it as lies inside
    ``margin`` of the stroke, bending and tension limits. Raises InputError if no room is left."""

    u_from, u_to = np.asarray(u_from, dtype=float), np.asarray(u_to, dtype=float)
    want = np.asarray(dirs_to, dtype=float)
    step = u_to[:2] - u_from[:2]
    has = initial_direction(u_from[:2]) if dirs_from is None else np.asarray(dirs_from, dtype=float)
    comes = np.where(step > 0, PULL, np.where(step < 0, RELEASE, has))
    wrong = comes != want
    if not wrong.any():
        return None
    desc = model.desc
    if play_mm is None:
        b = DriveEffects.of(desc).backlash_mm
        play_mm = np.where(b > 0, b, REVERSAL_PLAY_MAX_MM)
    full = np.where(wrong, np.asarray(play_mm, dtype=float) + 2e-3, 0.0)  # (+ 2 encoder counts of deadband)
    lim = InputLimits.of(desc, margin)  # stroke and bending (q), tension and bending (model), scaled by the margin
    lo, hi = lim.lo[:2], lim.hi[:2]
    arrive = np.where(wrong, -want, want)  # the point past the target is reached moving the other way

    def point(f: float) -> np.ndarray:
        u = u_to.copy()
        u[:2] = u_to[:2] - want * full * f
        return u

    def inside(u: np.ndarray) -> bool:
        out = model.tip_pose(u[:2], arrive)
        return bool(np.all((u[:2] >= lo) & (u[:2] <= hi))
                    and np.all(np.abs(out["total_angle_deg"]) <= lim.bend_deg)
                    and np.all(np.abs(out["T_N"]) <= lim.tension_N))

    if inside(point(1.0)):
        return point(1.0)
    a, b = 0.0, 1.0  # the largest share of the play that fits: bisection
    for _ in range(14):
        c = 0.5 * (a + b)
        a, b = (c, b) if inside(point(c)) else (a, c)
    if np.any(full[wrong] * a <= 2e-3):
        raise InputError(f"cannot arrive at q = {u_to[:2]} mm with directions {want}: no room to go past it within "
                         f"{margin:.0%} of the limits")
    return point(a)


def model_reference(model: CatheterModel, u: np.ndarray, dirs: np.ndarray, p=None) -> np.ndarray:
    """The controller model's tip (K, 3) x_mm, z_mm = y + ins, phi_deg for inputs u (K, 4)
    (``model.tip_pose``, by its compiled ``fk``: :class:`~tdscr_ctrl.trajopt.tip.ModelTip`)."""
    out = ModelTip.of(model).pose(u[:, :2], dirs, p)
    return np.column_stack([out["x_mm"], out["y_mm"] + u[:, 3], out["phi_deg"]])


def rates_of(model: CatheterModel) -> np.ndarray:
    lim = model.desc.limits
    return np.array([lim.q_rate_mm_s, lim.q_rate_mm_s, lim.rot_rate_deg_s, lim.ins_rate_mm_s])


def approach(model: CatheterModel, u_start: np.ndarray, dirs_start: np.ndarray, st: TrajoptSettings,
             u_from: np.ndarray | None = None, p=None):
    """Inputs (n, 4) and model reference (n, 3) from rest (or ``u_from``) to ``u_start``, arriving
    with each tendon moving in ``dirs_start`` (past the start by APPROACH_OVERSHOOT_MM and back
    where the direct move would arrive the other way); minimum jerk, at a fraction of the rates."""
    u0 = np.zeros(4) if u_from is None else np.asarray(u_from, dtype=float)
    via = u_start.copy()
    for j in range(2):
        arrive = 1 if u_start[j] - u0[j] > 0 else -1
        if abs(u_start[j] - u0[j]) <= PLAN_DEADBAND_MM or arrive != dirs_start[j]:
            via[j] = u_start[j] - dirs_start[j] * APPROACH_OVERSHOOT_MM
    legs = [(u0, via), (via, u_start)] if np.any(via != u_start) else [(u0, u_start)]
    rows, times, t = [], [], 0.0
    for a, b in legs:
        T = move_duration_s(b - a, rates_of(model), st.approach_rate_fraction)
        n = max(2, int(math.ceil(T / st.knot_dt_s)))
        rows.append(min_jerk(a, b, n)[:-1])
        times.append(t + np.arange(n) * (T / n))
        t += T
    u = np.vstack(rows)
    dirs = directions_from_sequence(np.vstack([u0[None, :2], u[:, :2]]), deadband_mm=PLAN_DEADBAND_MM)[1:]
    return u, model_reference(model, u, dirs, p), np.concatenate(times), t
