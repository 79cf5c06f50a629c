"""Frames, units and signs of tdscr-ctrl: the one module that encodes docs/conventions.md.

Base (bending-plane) frame: origin on the spring axis at the base of segment I,
``y`` along the catheter axis (distal), ``x`` lateral in the bending plane.
Tip heading ``phi`` is measured from ``+y``, positive clockwise (towards ``+x``).
``q > 0`` means a pulled tendon, bending its segment towards ``+x``.
3-D frame: ``Z`` along the axis (distal), ``X`` = bending-plane ``x`` at ``rot = 0``;
``rot`` turns the bending plane about ``+Z`` (right-hand rule); ``ins`` moves the base along ``+Z``.

Every interface a user sees (files, CLI, logs) is in mm and degrees; the model is SI.
Conversions happen here, once.
"""

from __future__ import annotations

import numpy as np

MM_PER_M = 1000.0
DEG_PER_RAD = 180.0 / np.pi
PULL, RELEASE = 1, -1  #: tendon motion directions (sign of tendon velocity; +1 = pulled in)


def mm_to_m(v_mm):
    return np.asarray(v_mm, dtype=float) / MM_PER_M


def m_to_mm(v_m):
    return np.asarray(v_m, dtype=float) * MM_PER_M


def deg_to_rad(v_deg):
    return np.asarray(v_deg, dtype=float) / DEG_PER_RAD


def rad_to_deg(v_rad):
    return np.asarray(v_rad, dtype=float) * DEG_PER_RAD


def wrap_deg(angle_deg):
    """Wrap an angle (deg) into [-180, 180)."""
    return (np.asarray(angle_deg, dtype=float) + 180.0) % 360.0 - 180.0


def planar_rotation(theta_rad):
    """The paper's eq. (16) rotation R(t) = [[cos t, sin t], [-sin t, cos t]] (clockwise-positive)."""
    c, s = np.cos(theta_rad), np.sin(theta_rad)
    return np.array([[c, s], [-s, c]])


def initial_direction(q_mm) -> np.ndarray:
    """Direction with which a tendon first reaches ``q`` from the straight catheter: sign(q), +1 at 0."""
    q = np.asarray(q_mm, dtype=float)
    return np.where(q < 0.0, RELEASE, PULL).astype(int)


#: CONVENTIONS rule 8 on measured encoder readings: a tendon's direction changes after a motion of more
#: than this many encoder counts (one count of quantisation jitter never flips it)
DEADBAND_ENCODER_COUNTS = 1.5
#: rule 8 on exact signals (a planned minimum-jerk move, the simulated plant's truth, a model's prediction):
#: any real motion counts
EXACT_DEADBAND_MM = 1e-9
#: rule 8 on an optimised plan (trajopt): the optimiser's knots carry solver noise where a tendon holds (the
#: paper path's plan: 202 knot steps between 1e-9 and 1e-6 mm), which must not read as planned reversals
PLAN_DEADBAND_MM = 1e-6


def direction_deadband_mm(resolution_mm: float | None = None) -> float:
    """The motion deadband of rule 8 (mm): ``DEADBAND_ENCODER_COUNTS`` counts of an encoder of
    ``resolution_mm`` (the encoder description, ``sensor_spec.EncoderSpec.resolution_mm``) on
    measured readings; ``EXACT_DEADBAND_MM`` on exact signals (``resolution_mm`` None or 0)."""
    if resolution_mm is None or resolution_mm <= 0.0:
        return EXACT_DEADBAND_MM
    return DEADBAND_ENCODER_COUNTS * float(resolution_mm)


class DirectionTracker:
    """CONVENTIONS rule 8 one step at a time: the direction of each tendon's last motion.

    Starts from the straight catheter (reference 0, direction +1 as ``initial_direction``
    gives at 0), or from ``q0_mm`` with directions ``dirs0``; ``update(q_mm)`` records a
    motion larger than ``deadband_mm`` from the position of the last recorded motion and
    returns the directions (+1 pulled, -1 released).
    """

    def __init__(self, n: int, deadband_mm: float = 1e-9, q0_mm=None, dirs0=None):
        q0 = np.zeros(n) if q0_mm is None else np.asarray(q0_mm, dtype=float).copy()
        self.deadband_mm = float(deadband_mm)
        self.ref_mm = q0.copy()
        self.dirs = (initial_direction(q0) if dirs0 is None else np.asarray(dirs0)).astype(float)

    def moving(self, q_mm) -> np.ndarray:
        """Which tendons are more than the deadband away from their last recorded motion."""
        return np.abs(np.asarray(q_mm, dtype=float) - self.ref_mm) > self.deadband_mm

    def motion(self, q_mm) -> tuple[np.ndarray, np.ndarray]:
        """(:meth:`moving`, :meth:`peek`) of one reading, worked out once; :meth:`record` them."""
        d = np.asarray(q_mm, dtype=float) - self.ref_mm
        moved = np.abs(d) > self.deadband_mm
        return moved, np.where(moved, np.where(d > 0, float(PULL), float(RELEASE)), self.dirs)

    def peek(self, q_mm) -> np.ndarray:
        return self.motion(q_mm)[1]

    def record(self, q_mm, moved: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """:meth:`update` with the reading's :meth:`motion` already worked out (nothing recorded since)."""
        self.dirs = dirs
        self.ref_mm = np.where(moved, np.asarray(q_mm, dtype=float), self.ref_mm)
        return dirs

    def update(self, q_mm) -> np.ndarray:
        q = np.asarray(q_mm, dtype=float)
        return self.record(q, *self.motion(q))


def directions_from_sequence(q_mm, deadband_mm: float = 0.0, initial=None) -> np.ndarray:
    """Motion direction of each tendon at each row of a time-ordered sequence (CONVENTIONS rule 8).

    ``q_mm`` has shape (N, k). A tendon starts from the straight catheter (or, with
    ``initial`` (k,), from the first row moving in those directions); afterwards its
    direction is that of its last motion larger than ``deadband_mm`` (encoder noise,
    quantisation), held while it does not move. The row-by-row form is
    :class:`DirectionTracker`.
    """
    q = np.atleast_2d(np.asarray(q_mm, dtype=float))
    tr = DirectionTracker(q.shape[1], deadband_mm, None if initial is None else q[0], initial)
    # the tracker's update, one tendon at a time on plain floats (the same comparisons, ~100x faster)
    out = np.empty(q.shape, dtype=int)
    db = tr.deadband_mm
    for c in range(q.shape[1]):
        ref, d = float(tr.ref_mm[c]), int(tr.dirs[c])
        col = out[:, c]
        for i, v in enumerate(q[:, c].tolist()):
            diff = v - ref
            if abs(diff) > db:
                d = PULL if diff > 0 else RELEASE
                ref = v
            col[i] = d
    return out


def pose3d_from_planar(x_mm, y_mm, phi_deg, rot_deg, ins_mm):
    """Tip position (X, Y, Z) in mm and unit approach direction in the 3-D frame.

    The bending-plane point (x, y) lies at ``x`` along the rotated plane axis
    (cos rot, sin rot, 0) and at ``y + ins`` along ``Z``; the heading ``phi`` tilts the
    approach direction from ``+Z`` towards that axis.
    """
    r = np.radians(rot_deg)
    p = np.radians(phi_deg)
    pos = np.stack([x_mm * np.cos(r), x_mm * np.sin(r), y_mm + ins_mm], axis=-1)
    d = np.stack([np.sin(p) * np.cos(r), np.sin(p) * np.sin(r), np.cos(p)], axis=-1)
    return pos, d


def planar_from_pose3d(pos_mm, direction, rot_deg):
    """Express a 3-D target in the bending plane at rotation ``rot_deg``.

    Returns (x_mm, z_mm, phi_deg, out_of_plane): lateral offset in the plane, axial
    coordinate, in-plane heading of the direction's projection, and the out-of-plane
    component of the unit direction (0 when the direction lies in the plane).
    """
    r = np.radians(rot_deg)
    e_x = np.array([np.cos(r), np.sin(r), 0.0])
    e_n = np.array([-np.sin(r), np.cos(r), 0.0])
    pos = np.asarray(pos_mm, dtype=float)
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    x = float(pos @ e_x)
    phi = float(np.degrees(np.arctan2(d @ e_x, d[2])))
    return x, float(pos[2]), phi, float(d @ e_n)
