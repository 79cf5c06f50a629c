"""Plant files: ``models/plants/<name>.toml`` -> a frozen :class:`PlantConfig`.

A plant file describes a simulated catheter the way a lab would describe its bench:

.. code-block:: toml

    name = "default"
    description = "what this plant is for"
    truth = "../paper_prototype.toml"   # the catheter description it starts from (relative to this file)
    variant = "improved"                # propagation variant of the truth model
    seed = 1                            # seed of every random stream (camera noise, dropouts, outliers)

    [overrides]                         # truth numbers that differ from that description
    mu = [0.23, 0.33]                   # friction coefficient per segment
    EI_Nm2 = [12.2e-6, 5.2e-6]          # bending stiffness per segment

    [[effect]]                          # effects the controller's model does not have
    name = "backlash"                   # same format as [[effect]] in a description
    segment = 1
    width_mm = 0.06

    [servo]                             # position loops of the drives
    time_constant_s = 0.02
    q_rate_mm_s = 10.0
    rot_rate_deg_s = 180.0
    ins_rate_mm_s = 40.0

    [[unmodelled]]                      # effects outside the calibration library (plant/unmodelled.py)
    [[fault]]                           # injected faults: camera loss, stamps, encoders, solver, clock (plant/faults.py)
    name = "transmission_error"
    segment = 1
    amplitude_mm = 0.015
    period_mm = 1.0

    [encoders]                          # sensor_spec.py
    [camera]

The truth description is the referenced one with the overrides applied and the plant's
effects added (an effect listed in both is an error). The referenced description as
filed is kept as ``nominal``: what a lab's controller believes before calibration.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

from .. import schema
from ..description import Description, check_segment_value, load_description, parse_effect, read_toml
from ..errors import DescriptionError
from ..schema import Range
from ..model.catheter import VARIANTS, Variant
from ..sensor_spec import SensorSpec, parse_sensor_spec
from .faults import Fault, parse_faults
from .unmodelled import Unmodelled, parse_unmodelled_list

_TOP = {"name", "description", "truth", "variant", "seed", "overrides", "effect", "servo", "encoders", "camera", "unmodelled",
        "fault"}
_OVERRIDES = {"mu", "EI_Nm2"}


@dataclass(frozen=True)
class ServoSettings:
    """Position loops of the four drives: first-order lag ``time_constant_s``, rate-limited."""

    time_constant_s: float = 0.02  # lag of the position loop
    q_rate_mm_s: float = 10.0  # tendon drive speed limit (hardware; the safety layer's is lower)
    rot_rate_deg_s: float = 180.0
    ins_rate_mm_s: float = 40.0


@dataclass(frozen=True)
class PlantConfig:
    """A parsed plant file."""

    name: str
    path: str
    truth_path: str
    nominal: Description  # the referenced description as filed
    truth: Description  # nominal + overrides + the plant's effects
    variant: Variant = "improved"
    seed: int = 0
    overrides: Mapping[str, tuple[float, ...]] = field(default_factory=dict)
    servo: ServoSettings = field(default_factory=ServoSettings)
    sensors: SensorSpec = field(default_factory=SensorSpec)
    text: str = ""
    unmodelled: tuple[Unmodelled, ...] = ()  # effects only the plant knows (plant/unmodelled.py)
    faults: tuple[Fault, ...] = ()  # [[fault]]: injected sensor, clock and solver faults (plant/faults.py)

    def with_seed(self, seed: int) -> "PlantConfig":
        return replace(self, seed=int(seed))


#: physical ranges of the [servo] table (tdscr_ctrl.schema)
_SERVO_RANGES = {
    "time_constant_s": Range(0.0, 10.0, "a position loop's lag, at most 10 s", low_open=True),
    "q_rate_mm_s": Range(0.0, 1000.0, "a tendon drive's speed, at most 1 m/s", low_open=True),
    "rot_rate_deg_s": Range(0.0, 3600.0, "a rotation drive's speed, at most 10 turns/s", low_open=True),
    "ins_rate_mm_s": Range(0.0, 1000.0, "an insertion drive's speed, at most 1 m/s", low_open=True),
}


def _servo(path, table: Mapping[str, Any] | None) -> ServoSettings:
    table = table or {}
    schema.keys(path, table, (), _SERVO_RANGES, "servo.")
    return ServoSettings(**{k: schema.number(path, f"servo.{k}", v, _SERVO_RANGES[k]) for k, v in table.items()})


def _apply_overrides(path, desc: Description, table: Mapping[str, Any]) -> tuple[Description, dict]:
    schema.keys(path, table, (), _OVERRIDES, "overrides.")
    out = {}
    segs = list(desc.segments)
    for key, attr in (("mu", "mu"), ("EI_Nm2", "EI_Nm2")):
        if key not in table:
            continue
        v = table[key]
        if not isinstance(v, list) or len(v) != desc.n_segments:
            raise DescriptionError(path, f"overrides.{key}", f"must list one value per segment ({desc.n_segments}), got {v!r}")
        vals = tuple(check_segment_value(path, f"overrides.{key}", key, x) for x in v)
        segs = [replace(s, **{attr: x}) for s, x in zip(segs, vals)]
        out[key] = vals
    return replace(desc, segments=tuple(segs)), out


def parse_plant(data: Mapping[str, Any], path: str | Path) -> PlantConfig:
    """Validate a parsed plant file (``path`` resolves ``truth``) and build a :class:`PlantConfig`."""
    path = Path(path)
    for k in sorted(set(data) - _TOP):
        raise DescriptionError(path, k, f"unknown key (allowed: {', '.join(sorted(_TOP))})")
    for k in ("name", "truth"):
        if k not in data:
            raise DescriptionError(path, k, "missing")
    if not isinstance(data["truth"], str):
        raise DescriptionError(path, "truth", f"must be a path (relative to the plant file), got {data['truth']!r}")
    truth_path = (path.parent / data["truth"]).resolve()
    if not truth_path.exists():
        raise DescriptionError(path, "truth", f"the description {data['truth']!r} does not exist (looked at {truth_path})")
    nominal = load_description(truth_path)
    variant = data.get("variant", "improved")
    if variant not in VARIANTS:
        raise DescriptionError(path, "variant", f"must be one of {', '.join(VARIANTS)}, got {variant!r}")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise DescriptionError(path, "seed", f"must be a whole number >= 0, got {seed!r}")
    overrides = data.get("overrides", {})
    if not isinstance(overrides, Mapping):
        raise DescriptionError(path, "overrides", "must be a table")
    truth, ov = _apply_overrides(path, nominal, overrides)
    raw = data.get("effect", [])
    if not isinstance(raw, list):
        raise DescriptionError(path, "effect", "must be [[effect]] tables")
    effects = tuple(parse_effect(e, str(path), i, truth.n_segments) for i, e in enumerate(raw, 1))
    keys = [e.key() for e in truth.effects + effects]
    if len(set(keys)) != len(keys):
        raise DescriptionError(path, "effect", f"an effect is listed twice (plant file and truth description): {keys}")
    name = str(data["name"])
    truth = replace(truth, effects=truth.effects + effects, name=f"{name}_truth", source=str(path))
    sensors = parse_sensor_spec(data.get("encoders"), data.get("camera"), str(path))
    return PlantConfig(
        name=name,
        path=str(path),
        truth_path=str(truth_path),
        nominal=nominal,
        truth=truth,
        variant=variant,
        seed=seed,
        overrides=ov,
        servo=_servo(path, data.get("servo")),
        sensors=sensors,
        text=str(data.get("description", "")),
        unmodelled=parse_unmodelled_list(data.get("unmodelled"), str(path), truth.n_segments),
        faults=parse_faults(data.get("fault"), str(path)),
    )


def load_plant_config(path: str | Path) -> PlantConfig:
    """Read and validate a plant file (``base = "other.toml"``: that plant file, then this file's keys)."""
    path = Path(path)
    return parse_plant(_with_base(path, read_toml(path, "plant file")), path)


def _with_base(path: Path, data: Mapping[str, Any]) -> dict:
    """A plant file with ``base`` is its base plant file (relative to it) with this file's keys on top;
    its ``[[fault]]`` tables come after the base's. One level only (a base has no base)."""
    if "base" not in data:
        return dict(data)
    b = data["base"]
    base_path = (path.parent / b).resolve() if isinstance(b, str) else None
    if base_path is None or not base_path.exists():
        raise DescriptionError(path, "base", f"must name an existing plant file (relative to this one), got {b!r}")
    base = dict(read_toml(base_path, "plant file"))
    if "base" in base:
        raise DescriptionError(path, "base", f"{b!r} has a base itself; one level only")
    if "truth" in base and isinstance(base["truth"], str):  # relative to the base file: make it relative to this one
        base["truth"] = os.path.relpath(base_path.parent / base["truth"], path.parent.resolve())
    out = {**base, **{k: v for k, v in data.items() if k != "base"}}
    out["fault"] = list(base.get("fault", [])) + list(data.get("fault", []))
    return out
