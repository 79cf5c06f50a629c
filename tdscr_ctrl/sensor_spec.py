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

A missing key takes the default below; an unknown key, a non-number or a value outside
its physical range (``_CAMERA_CHECKS``, with the reason) is a :class:`DescriptionError`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

from . import schema
from .description import read_toml
from .errors import DescriptionError, InputError
from .schema import PROBABILITY, Range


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


#: key -> physical range of each table (tdscr_ctrl.schema: one validator, one error format)
_ENCODER_CHECKS = {
    "resolution_mm": Range(0.0, 1.0, "an encoder count of a tendon or insertion drive, at most 1 mm"),
    "resolution_deg": Range(0.0, 10.0, "an encoder count of the rotation drive, at most 10 deg"),
}
_CAMERA_CHECKS = {
    "rate_hz": Range(0.0, 10000.0, "a camera's frame rate, at most 10 kHz", low_open=True),
    "latency_s": Range(0.0, 10.0, "a camera's latency, at most 10 s"),
    "noise_xy_mm": Range(0.0, 100.0, "a camera's position noise (1-sigma), at most 100 mm"),
    "noise_phi_deg": Range(0.0, 90.0, "a camera's heading noise (1-sigma), at most 90 deg"),
    "dropout_prob": PROBABILITY,
    "outlier_prob": PROBABILITY,
    "outlier_scale": Range(0.0, 1000.0, "an outlier's error in noise sigmas, at most 1000"),
}


def _table(cls, table: Mapping[str, Any] | None, checks: Mapping[str, Range], path: str, where: str):
    table = {} if table is None else table
    schema.keys(path, table, (), checks, where)
    return cls(**{k: schema.number(path, where + k, v, checks[k]) for k, v in table.items()})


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

    data = read_toml(path)
    return parse_sensor_spec(data.get("encoders"), data.get("camera"), str(path))


def sensor_spec_to_tables(spec: SensorSpec) -> dict[str, dict[str, float]]:
    """The inverse of :func:`parse_sensor_spec`: ``{"encoders": {...}, "camera": {...}}``."""
    return {
        "encoders": {f.name: getattr(spec.encoder, f.name) for f in fields(EncoderSpec)},
        "camera": {f.name: getattr(spec.camera, f.name) for f in fields(CameraSpec)},
    }


def believed_sensors(sensors: "SensorSpec | str | Path | None", default: SensorSpec) -> SensorSpec:
    """What the controller (the filter, the supervisor) believes about the sensors: ``sensors`` as
    given (a :class:`SensorSpec`, or a sensor or plant file whose ``[encoders]``/``[camera]``
    tables are read), else ``default`` (the plant file's or the rig's own tables). The simulated
    plant draws its data from its own tables whatever is believed, so that the two can differ."""
    if sensors is None:
        return default
    if isinstance(sensors, SensorSpec):
        return sensors
    if isinstance(sensors, (str, Path)):
        return load_sensor_spec(sensors)
    raise InputError(f"the believed sensors must be a SensorSpec or a sensor file, got {type(sensors).__name__}")
