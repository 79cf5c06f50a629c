"""The camera frame -> base frame map of the filter's camera samples, with its rotation made once.

:func:`tdscr_ctrl.model.effects.base_from_camera` builds the rotation, stacks and contracts with
``np.tensordot`` at every call; a camera sample of the filter goes through it once per frame
with the same (calibrated) camera frame. :class:`CameraToBase` makes the rotation once and does
the same arithmetic (the same operations on the same operands: the same numbers, pinned in
tests/test_kalman_shortcuts.py)."""

from __future__ import annotations

import numpy as np

from ..conventions import planar_rotation


class CameraToBase:
    """``base_from_camera(x, y, phi, *frame)`` as one array (x_mm, y_mm, phi_deg) for a fixed
    ``frame = (rotation_deg, scale, offset_x_mm, offset_y_mm)``."""

    def __init__(self, frame: tuple[float, float, float, float]):
        rotation_deg, scale, offset_x_mm, offset_y_mm = frame
        self._RT = planar_rotation(np.radians(rotation_deg)).T  # (a transposed view, as base_from_camera's)
        self._rot = rotation_deg
        self._scale = scale
        self._ox, self._oy = offset_x_mm, offset_y_mm

    def __call__(self, xc_mm: float, yc_mm: float, phic_deg: float) -> np.ndarray:
        """The camera pose (mm, deg) in the base frame, shape (3,)."""
        d = np.array([np.float64(xc_mm) - self._ox, np.float64(yc_mm) - self._oy]) / self._scale
        xy = np.dot(self._RT, d.reshape(2, 1))  # (np.tensordot(R.T, d, axes=1) is this product)
        return np.array([xy[0, 0], xy[1, 0], np.float64(phic_deg) - self._rot])
