"""What the sensors are: encoder resolution, camera rate, latency, noise, dropouts, outliers.

A lab describes its own sensors with these numbers; the simulated plant draws its
sensor data from them, and the estimator derives its noise settings from them (not
from magic numbers). Read from the ``[encoders]`` and ``[camera]`` tables of a plant
file (models/plants/*.toml) or of a standalone sensor file (same two tables):

.. code-block:: toml

    [encoders]
    resolution_mm = 0.001     # tendon and insertion encoders (paper II: 1 um)
    resolution_deg = 0.01     # rotation encoder

    [camera]
    rate_hz = 30.0            # frames per second
    latency_s = 0.05          # exposure -> available to software
    noise_xy_mm = 0.10        # 1-sigma Gaussian noise of x and y (each)
    noise_phi_deg = 0.5       # 1-sigma Gaussian noise of phi
    dropout_prob = 0.02       # probability that a frame is lost (valid=False, NaN pose)
    outlier_prob = 0.01       # probability that a frame is a wild point
    outlier_scale = 30.0      # an outlier's error, in noise sigmas

A missing key takes the default below; an unknown key, a non-number, a negative value,
a probability outside [0, 1] or a non-positive rate is a :class:`DescriptionError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

from .errors import DescriptionError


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

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class SensorSpec:
    encoder: EncoderSpec = field(default_factory=EncoderSpec)
    camera: CameraSpec = field(default_factory=CameraSpec)


#: key -> check ("positive", "nonneg", "prob") of each table
_ENCODER_CHECKS = {"resolution_mm": "nonneg", "resolution_deg": "nonneg"}
_CAMERA_CHECKS = {
    "rate_hz": "positive",
    "latency_s": "nonneg",
    "noise_xy_mm": "nonneg",
    "noise_phi_deg": "nonneg",
    "dropout_prob": "prob",
    "outlier_prob": "prob",
    "outlier_scale": "nonneg",
}


def _table(cls, table: Mapping[str, Any] | None, checks: Mapping[str, str], path: str, where: str):
    table = {} if table is None else table
    if not isinstance(table, Mapping):
        raise DescriptionError(path, where.rstrip("."), f"must be a table, got {table!r}")
    allowed = {f.name for f in fields(cls)}
    for k in sorted(set(table) - allowed):
        raise DescriptionError(path, where + k, f"unknown key (allowed: {', '.join(sorted(allowed))})")
    values = {}
    for k, v in table.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            raise DescriptionError(path, where + k, f"must be a finite number, got {v!r}")
        v = float(v)
        rule = checks[k]
        if rule == "positive" and v <= 0:
            raise DescriptionError(path, where + k, f"must be > 0, got {v}")
        if rule in ("nonneg", "prob") and v < 0:
            raise DescriptionError(path, where + k, f"must be >= 0, got {v}")
        if rule == "prob" and v > 1:
            raise DescriptionError(path, where + k, f"is a probability: must be <= 1, got {v}")
        values[k] = v
    return cls(**values)


def parse_sensor_spec(
    encoders: Mapping[str, Any] | None, camera: Mapping[str, Any] | None, path: str = "<sensors>"
) -> SensorSpec:
    """Build a :class:`SensorSpec` from the ``[encoders]`` and ``[camera]`` tables (None: defaults)."""
    enc = _table(EncoderSpec, encoders, _ENCODER_CHECKS, path, "encoders.")
    cam = _table(CameraSpec, camera, _CAMERA_CHECKS, path, "camera.")
    if cam.dropout_prob + cam.outlier_prob > 1.0:
        raise DescriptionError(path, "camera.outlier_prob", "dropout_prob + outlier_prob must not exceed 1")
    return SensorSpec(enc, cam)


def load_sensor_spec(path: str | Path) -> SensorSpec:
    """Read the ``[encoders]`` and ``[camera]`` tables of a sensor or plant file (other tables ignored)."""
    from .description import read_toml

    data = read_toml(path)
    return parse_sensor_spec(data.get("encoders"), data.get("camera"), str(path))


def sensor_spec_to_tables(spec: SensorSpec) -> dict[str, dict[str, float]]:
    """The inverse of :func:`parse_sensor_spec`: ``{"encoders": {...}, "camera": {...}}``."""
    return {
        "encoders": {f.name: getattr(spec.encoder, f.name) for f in fields(EncoderSpec)},
        "camera": {f.name: getattr(spec.camera, f.name) for f in fields(CameraSpec)},
    }
