"""What the sensors are: encoder resolution, camera rate, latency, noise, dropouts, outliers.

A lab describes its own sensors with these numbers; the simulated plant draws its
sensor data from them, and the estimator derives its noise settings from them (not
from magic numbers). Read from the ``[encoders]`` and ``[camera]`` tables of a plant
file (models/plants/*.toml) or of a standalone sensor file.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class EncoderSpec:
    resolution_mm: float = 0.001  # paper II: encoders with an accuracy of 1 um
    resolution_deg: float = 0.01  # rotation encoder (ASSUMED)


@dataclass(frozen=True)
class CameraSpec:
    rate_hz: float = 30.0
    latency_s: float = 0.05  # time from exposure to availability
    noise_xy_mm: float = 0.10  # 1-sigma, Gaussian, each axis
    noise_phi_deg: float = 0.5  # 1-sigma, Gaussian
    dropout_prob: float = 0.02  # a frame is lost (valid=False)
    outlier_prob: float = 0.01  # a frame is a wild point
    outlier_scale: float = 30.0  # an outlier's error, in noise sigmas


@dataclass(frozen=True)
class SensorSpec:
    encoder: EncoderSpec = field(default_factory=EncoderSpec)
    camera: CameraSpec = field(default_factory=CameraSpec)
