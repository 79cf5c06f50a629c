"""Simulated sensors: quantised encoders and a camera with latency, noise, dropouts and outliers.

Numbers come from a :class:`~tdscr_ctrl.sensor_spec.SensorSpec`; every random draw comes
from a seeded ``numpy.random.Generator``, and every frame draws the same number of
values whatever happens to it, so a run with the same seed repeats exactly and two
plants with the same seed see the same noise sequence.
"""

from __future__ import annotations

from collections import deque
from typing import Callable

import numpy as np

from ..model.effects import camera_from_base
from ..sensor_spec import CameraSpec, EncoderSpec
from ..signals import CameraSample


def quantise(value, resolution):
    """Round to the encoder resolution (resolution 0: exact)."""
    v = np.asarray(value, dtype=float)
    r = np.asarray(resolution, dtype=float)
    return np.where(r > 0, np.round(v / np.where(r > 0, r, 1.0)) * r, v) + 0.0  # + 0.0: no negative zero


def encoder_resolutions(spec: EncoderSpec) -> np.ndarray:
    """Resolution of the (q1, q2, rot, ins) encoders in (mm, mm, deg, mm)."""
    return np.array([spec.resolution_mm, spec.resolution_mm, spec.resolution_deg, spec.resolution_mm])


class SimCamera:
    """The simulated tip camera (implements the ``Camera`` protocol).

    The plant calls :meth:`take` at each frame time with the true base-frame tip pose;
    the camera maps it through its misalignment (``camera_from_base``), adds the spec's
    noise, or makes the frame a dropout or an outlier, and queues it for arrival
    ``latency_s`` later. ``poll(t_s)`` returns what has arrived by ``min(t_s, clock())``
    (a frame cannot arrive after the simulation's present).
    """

    def __init__(self, spec: CameraSpec, rng: np.random.Generator, misalignment, clock: Callable[[], float]):
        self.spec = spec
        self.rng = rng
        self.misalignment = tuple(misalignment)  # (rotation_deg, scale, offset_x_mm, offset_y_mm)
        self.clock = clock
        self._sigma = np.array([spec.noise_xy_mm, spec.noise_xy_mm, spec.noise_phi_deg])
        self._queue: deque[CameraSample] = deque()
        self.frames = 0
        self.dropouts = 0
        self.outliers = 0

    def take(self, t_s: float, pose_base) -> CameraSample:
        """Expose one frame at ``t_s`` of the true tip pose (x_mm, y_mm, phi_deg, base frame)."""
        u = self.rng.random(2)
        z = self.rng.standard_normal(6)
        x, y, phi = (float(v) for v in camera_from_base(pose_base[0], pose_base[1], pose_base[2], *self.misalignment))
        pose = np.array([x, y, phi])
        s = self.spec
        self.frames += 1
        t_arr = t_s + s.latency_s
        if u[0] < s.dropout_prob:
            self.dropouts += 1
            sample = CameraSample(t_s, t_arr, np.nan, np.nan, np.nan, valid=False)
        else:
            if u[1] < s.outlier_prob / max(1.0 - s.dropout_prob, 1e-300):
                # a wild point: outlier_scale sigmas away, in a random direction
                self.outliers += 1
                d = z[3:] / max(np.linalg.norm(z[3:]), 1e-12)
                pose = pose + s.outlier_scale * self._sigma * d
            else:
                pose = pose + self._sigma * z[:3]
            sample = CameraSample(t_s, t_arr, float(pose[0]), float(pose[1]), float(pose[2]), valid=True)
        self._queue.append(sample)
        return sample

    def poll(self, t_s: float) -> list[CameraSample]:
        t = min(float(t_s), self.clock())
        out = []
        while self._queue and self._queue[0].t_arrival_s <= t + 1e-12:
            out.append(self._queue.popleft())
        return out

    def pending(self) -> int:
        """Frames taken that have not arrived (or not been polled) yet."""
        return len(self._queue)
