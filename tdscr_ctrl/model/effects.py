"""The effect library: what a real catheter does beyond the nominal cell model.

One definition of each effect's physics, shared by the simulated plant (truth
parameters), calibration (fitted parameters) and prediction. Effects act in three
places:

- drive side (encoder reading -> tendon displacement at the catheter): ``drift`` (the
  tendon zero moves at ``rate_mm_per_s``) and ``backlash`` (a play operator of width
  ``width_mm``: after a reversal the tendon does not move until the play is taken up);
- mechanics (inside the symbolic chain, model/catheter.py): ``compliance`` (tendon
  stretch ``mm_per_N`` x entry tension), ``coupling`` (distal entry tension shifts the
  proximal segment's effective displacement by ``mm_per_N`` x T2), ``tip_load``;
- measurement side: ``camera_misalignment`` (the camera reports
  ``scale * R(rotation) (x, y) + offset`` and ``phi + rotation``, R as eq. 16).

Beside the physics, a description may hold the data-driven ``residual_map``
(``residual_map.py``): an additive correction of the camera pose that calibration
fits where the residual has structure no effect here explains; ``predict_measured`` adds it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..conventions import EXACT_DEADBAND_MM, directions_from_sequence, planar_rotation
from ..description import Description, Effect, EFFECT_PARAMS, parse_effect
from .. import residual_map

DRIVE_EFFECTS = ("drift", "backlash")
MEASUREMENT_EFFECTS = ("camera_misalignment",)


def play_step(q_tendon_prev, q_drive, width_mm):
    """One step of the backlash play operator (mm): the tendon stays put inside the play."""
    half = 0.5 * np.asarray(width_mm, dtype=float)
    return np.minimum(np.maximum(q_tendon_prev, q_drive - half), q_drive + half)


def inside_play(q_drive, q_tendon, width_mm) -> np.ndarray:
    """Bool per drive: the play operator holds the tendon off both edges of the play (the drive
    moves without it); at an edge, to within 1e-9 mm of the operator's rounding, the drive carries it."""
    half = 0.5 * np.asarray(width_mm, dtype=float)
    return np.abs(np.asarray(q_drive, dtype=float) - np.asarray(q_tendon, dtype=float)) < half - 1e-9


def backlash_sequence(q_drive_mm, width_mm, q_tendon0_mm=None) -> np.ndarray:
    """Play operator over a time-ordered sequence (N, k) -> tendon displacement (N, k).

    The tendon starts centred in its play (``q_tendon0_mm`` = 0, the straight catheter).
    """
    q = np.atleast_2d(np.asarray(q_drive_mm, dtype=float))
    out = np.empty_like(q)
    prev = np.zeros(q.shape[1]) if q_tendon0_mm is None else np.asarray(q_tendon0_mm, float)
    for i in range(q.shape[0]):
        prev = play_step(prev, q[i], width_mm)
        out[i] = prev
    return out


#: ASSUMED bound on the unknown play of a tendon drive (a lead screw and a sheath) whose
#: description has no backlash: the estimator takes a reversal the camera has not confirmed
#: after this much travel back as made; the planner backs off this much before a reversal
REVERSAL_PLAY_MAX_MM = 0.3


@dataclass(frozen=True)
class DriveEffects:
    """Drive-side effect sizes per tendon (mm, mm/s); zeros switch them off."""

    backlash_mm: np.ndarray
    drift_mm_s: np.ndarray

    @classmethod
    def of(cls, desc: Description) -> "DriveEffects":
        k = desc.n_segments
        b, d = np.zeros(k), np.zeros(k)
        for e in desc.effects:
            if e.name == "backlash":
                b[e.segment - 1] = e.params["width_mm"]
            elif e.name == "drift":
                d[e.segment - 1] = e.params["rate_mm_per_s"]
        return cls(b, d)


def drive_to_tendon(desc: Description, q_enc_mm, t_s) -> np.ndarray:
    """Encoder readings (N, k) at times t_s (N,) -> tendon displacement at the catheter (N, k).

    Order: a data-driven tendon map (``residual_map`` on a tendon, a function of the reading),
    the drift, then the backlash play."""
    eff = DriveEffects.of(desc)
    q = np.atleast_2d(np.asarray(q_enc_mm, dtype=float))
    t = np.asarray(t_s, dtype=float).reshape(-1, 1)
    if any(e.name == residual_map.NAME for e in desc.effects):  # a data-driven drive-side shift (tendon map)
        dirs = directions_from_sequence(q, deadband_mm=EXACT_DEADBAND_MM)
        q = q + residual_map.tendon_offset(desc, q, dirs)
    q = q + eff.drift_mm_s * t
    if np.any(eff.backlash_mm > 0):
        q = backlash_sequence(q, eff.backlash_mm)
    return q


def camera_params(desc: Description) -> tuple[float, float, float, float]:
    """(rotation_deg, scale, offset_x_mm, offset_y_mm) of the description's camera (identity if none)."""
    for e in desc.effects:
        if e.name == "camera_misalignment":
            p = e.params
            return (p["rotation_deg"], p["scale"], p["offset_x_mm"], p["offset_y_mm"])
    return (0.0, 1.0, 0.0, 0.0)


def camera_from_base(x_mm, y_mm, phi_deg, rotation_deg=0.0, scale=1.0, offset_x_mm=0.0, offset_y_mm=0.0):
    """Base-frame tip pose -> what a misaligned camera reports (mm, deg)."""
    R = planar_rotation(np.radians(rotation_deg))
    xy = np.stack([np.asarray(x_mm, float), np.asarray(y_mm, float)])
    xc, yc = scale * np.tensordot(R, xy, axes=1) + np.array([offset_x_mm, offset_y_mm]).reshape(2, *([1] * (xy.ndim - 1)))
    return xc, yc, np.asarray(phi_deg, float) + rotation_deg


def base_from_camera(xc_mm, yc_mm, phic_deg, rotation_deg=0.0, scale=1.0, offset_x_mm=0.0, offset_y_mm=0.0):
    """Inverse of :func:`camera_from_base`."""
    R = planar_rotation(np.radians(rotation_deg))
    d = np.stack([np.asarray(xc_mm, float) - offset_x_mm, np.asarray(yc_mm, float) - offset_y_mm]) / scale
    x, y = np.tensordot(R.T, d, axes=1)
    return x, y, np.asarray(phic_deg, float) - rotation_deg


def predict_measured(desc: Description, model, q_enc_mm, t_s, p=None) -> dict[str, np.ndarray]:
    """What the camera of this description would report for a time-ordered encoder sequence.

    ``model`` is ``build_model(desc, variant)``. Drive effects turn encoder readings into
    tendon displacements; directions follow from their order (CONVENTIONS rule 8); the
    mechanics run in the symbolic model; the camera effect maps to camera coordinates.
    Returns x_mm, y_mm, phi_deg (camera frame), q_tendon_mm, dirs, T_N.
    """
    q_t = drive_to_tendon(desc, q_enc_mm, t_s)
    dirs = directions_from_sequence(q_t, deadband_mm=EXACT_DEADBAND_MM)
    out = model.tip_pose(q_t, dirs, p)
    xc, yc, phic = camera_from_base(out["x_mm"], out["y_mm"], out["phi_deg"], *camera_params(desc))
    if any(e.name == residual_map.NAME for e in desc.effects):  # the data-driven term, if the description has one
        pose = np.column_stack([np.ravel(xc), np.ravel(yc), np.ravel(phic)])
        T = np.atleast_2d(np.asarray(out["T_N"], float))
        corr = residual_map.correction(desc, np.atleast_2d(np.asarray(q_enc_mm, float))[:, : desc.n_segments],
                                       np.atleast_2d(dirs), T.reshape(pose.shape[0], -1), pose)
        shape = np.shape(xc)
        xc, yc, phic = ((pose[:, i] + corr[:, i]).reshape(shape) for i in range(3))
    return {"x_mm": xc, "y_mm": yc, "phi_deg": phic, "q_tendon_mm": q_t, "dirs": dirs, "T_N": out["T_N"]}


def effect(name: str, segment: int | None = None, **params: float) -> Effect:
    """Shorthand to make an :class:`Effect` in code (validated like a file entry)."""

    table = {"name": name, **params}
    if EFFECT_PARAMS.get(name, ((), False))[1]:
        table["segment"] = segment
    return parse_effect(table, "<code>", 1, 2)
