"""Catheter descriptions: ``models/<name>.toml`` -> frozen dataclasses.

A description is data: geometry, stiffness, friction, actuator limits and (for a
calibrated model or a simulated plant's truth) the effects beyond the nominal cell
model, with their parameters. Units are in every key name. The loader (with
:mod:`tdscr_ctrl.schema`) rejects a missing key, an unknown key, a value of the wrong
kind, a number outside its physical range (the ranges below, each with its reason) and
an unknown effect, naming the file, the key and the problem (docs/descriptions.md).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import tomli_w

from . import residual_map, schema
from .errors import DescriptionError
from .schema import Range

#: The effect library as a file format: effect name -> (parameter keys, per-segment?).
#: model/effects.py gives each its physics; calibration searches over this list.
EFFECT_PARAMS: dict[str, tuple[tuple[str, ...], bool]] = {
    "backlash": (("width_mm",), True),  # play of a tendon drive: dead band at reversals
    "compliance": (("mm_per_N",), True),  # tendon/sheath stretch proportional to entry tension
    "coupling": (("mm_per_N",), False),  # distal tension shifts the proximal segment's effective q1
    "tip_load": (("fx_N", "fy_N"), False),  # constant external force at the tip, base frame
    "drift": (("rate_mm_per_s",), True),  # slow drift of a tendon's zero
    "camera_misalignment": (("rotation_deg", "scale", "offset_x_mm", "offset_y_mm"), False),
}

#: Data-driven terms a description may hold beside the physical effects (never searched as physics):
#: name -> {key: kind of value}; residual_map.py gives each its evaluation.
DATA_DRIVEN_EFFECTS: dict[str, dict[str, str]] = {
    "residual_map": {  # camera-pose correction or tendon shift fitted to residuals the library does not explain
        "inputs": "names", "kind": "name", "acts_on": "name", "range": "pairs", "q_range_mm": "pairs",
        "period": "number", "harmonics": "count", "degree": "count", "coef_x_mm": "numbers", "coef_y_mm": "numbers",
        "coef_phi_deg": "numbers", "coef_q_mm": "numbers", "sd_x_mm": "number", "sd_y_mm": "number",
        "sd_phi_deg": "number", "sd_q_mm": "number",
    },
}

#: Model variants a description may give a measured accuracy for (model/catheter.py builds them).
MODEL_VARIANTS = ("improved", "simplified", "pcc")

#: Identity parameters of each effect (the effect switched off).
EFFECT_NEUTRAL: dict[str, dict[str, float]] = {
    "backlash": {"width_mm": 0.0},
    "compliance": {"mm_per_N": 0.0},
    "coupling": {"mm_per_N": 0.0},
    "tip_load": {"fx_N": 0.0, "fy_N": 0.0},
    "drift": {"rate_mm_per_s": 0.0},
    "camera_misalignment": {"rotation_deg": 0.0, "scale": 1.0, "offset_x_mm": 0.0, "offset_y_mm": 0.0},
}


@dataclass(frozen=True)
class Segment:
    """One tendon-driven segment: ``cells`` congruent cells of length ``length_mm / cells``."""

    name: str
    length_mm: float
    cells: int
    EI_Nm2: float
    mu: float
    extra: Mapping[str, float] = field(default_factory=dict)  # documented but unused numbers

    @property
    def l0_mm(self) -> float:
        return self.length_mm / self.cells


@dataclass(frozen=True)
class Limits:
    """Actuator limits (mm, deg, N, per second). ``tension_N`` has one entry per tendon."""

    q_mm: tuple[float, float]
    q_rate_mm_s: float
    tension_N: tuple[float, ...]
    rot_deg: tuple[float, float] = (-180.0, 180.0)
    rot_rate_deg_s: float = 90.0
    ins_mm: tuple[float, float] = (0.0, 0.0)
    ins_rate_mm_s: float = 0.0


@dataclass(frozen=True)
class Effect:
    """An effect beyond the nominal cell model. ``segment`` is 1 or 2, or None when global."""

    name: str
    segment: int | None
    params: Mapping[str, float]

    def key(self) -> str:
        return self.name if self.segment is None else f"{self.name}_{self.segment}"


@dataclass(frozen=True)
class Description:
    """A catheter: geometry, stiffness, friction, limits and effects. Lengths in mm."""

    name: str
    D0_mm: float
    bending_limit_deg: float
    segments: tuple[Segment, ...]
    limits: Limits
    effects: tuple[Effect, ...] = ()
    text: str = ""
    source: str = ""
    #: measured open-loop accuracy per model variant: variant -> (pos_mae_mm, ang_mae_deg)
    accuracy: Mapping[str, tuple[float, float]] = field(default_factory=dict)

    @property
    def n_segments(self) -> int:
        return len(self.segments)

    def q_bend_limit_mm(self) -> float:
        """Tendon displacement at the bending limit: q = D0 * theta (eq. 18)."""
        return self.D0_mm * math.radians(self.bending_limit_deg)

    def q_range_mm(self) -> tuple[float, float]:
        """The admissible tendon displacement (mm): the stroke, within the bending limit."""
        qb = self.q_bend_limit_mm()
        return max(self.limits.q_mm[0], -qb), min(self.limits.q_mm[1], qb)

    def with_effects(self, effects: tuple[Effect, ...], name: str | None = None) -> "Description":
        return replace(self, effects=tuple(effects), name=name or self.name)

    def with_friction(self, mu: tuple[float, ...]) -> "Description":
        segs = tuple(replace(s, mu=float(m)) for s, m in zip(self.segments, mu))
        return replace(self, segments=segs)


_TOP = {"name", "description", "catheter", "segment", "limits", "effect", "accuracy"}
_SEGMENT_OPT = {"backbone_mm", "tendon_mm", "spring_wire_mm", "pitch_mm"}

#: Physical ranges of a description's numbers (file units), each with its reason. A value outside
#: is refused by the loader: beyond them the model's numbers mean nothing (or its cost explodes).
CATHETER_RANGES: dict[str, Range] = {
    "D0_mm": Range(0.0, 10.0, "the tendons' moment arm: a catheter's radius, at most 10 mm (30 Fr)", low_open=True),
    "bending_limit_deg": Range(0.0, 180.0, "a segment's bending limit, at most 180 deg", low_open=True),
}
SEGMENT_RANGES: dict[str, Range] = {
    "length_mm": Range(0.1, 2000.0, "a segment from 0.1 mm to 2 m"),
    "cells": Range(1, 1000, "cells of the cell model; beyond 1000 the cost grows without a change of result"),
    "EI_Nm2": Range(1e-10, 100.0, "bending stiffness from a 10 um wire (1e-10 N m^2) to a 10 mm steel rod (100 N m^2)"),
    "mu": Range(0.0, 2.0, "a Coulomb friction coefficient of a tendon in its sheath: 0 (none) to 2"),
    "extra": Range(0.0, 100.0, "a wire, backbone or pitch size of a catheter, at most 100 mm", low_open=True),
}
LIMIT_RANGES: dict[str, Range] = {
    "q_mm": Range(-100.0, 100.0, "a tendon drive's stroke, at most 100 mm either way"),
    "q_rate_mm_s": Range(0.0, 1000.0, "a tendon drive's speed, at most 1 m/s", low_open=True),
    "tension_N": Range(0.0, 1000.0, "a tendon's rated tension, at most 1 kN", low_open=True),
    "rot_deg": Range(-720.0, 720.0, "a rotation stroke, at most two turns either way"),
    "rot_rate_deg_s": Range(0.0, 3600.0, "a rotation speed, at most 10 turns/s"),
    "ins_mm": Range(-5000.0, 5000.0, "an insertion stroke, at most 5 m"),
    "ins_rate_mm_s": Range(0.0, 1000.0, "an insertion speed, at most 1 m/s"),
}
#: (effect, parameter) -> its physical range; they contain the calibration's fit bounds
#: (calibration/candidates.FIT_SCALES), so that every calibrated description loads.
EFFECT_RANGES: dict[tuple[str, str], Range] = {
    ("backlash", "width_mm"): Range(0.0, 5.0, "a drive's play: not negative, at most 5 mm"),
    ("compliance", "mm_per_N"): Range(0.0, 100.0, "a tendon/sheath stretch per newton: not negative, at most 100 mm/N"),
    ("coupling", "mm_per_N"): Range(-100.0, 100.0, "a shift per newton of distal tension, at most 100 mm/N"),
    ("tip_load", "fx_N"): Range(-10.0, 10.0, "a tip force, at most 10 N"),
    ("tip_load", "fy_N"): Range(-10.0, 10.0, "a tip force, at most 10 N"),
    ("drift", "rate_mm_per_s"): Range(-10.0, 10.0, "a tendon zero's drift, at most 10 mm/s"),
    ("camera_misalignment", "rotation_deg"): Range(-180.0, 180.0, "a camera rotation, within one turn"),
    ("camera_misalignment", "scale"): Range(0.1, 10.0, "a camera's scale error, a factor of 0.1 to 10"),
    ("camera_misalignment", "offset_x_mm"): Range(-1000.0, 1000.0, "a camera offset, at most 1 m"),
    ("camera_misalignment", "offset_y_mm"): Range(-1000.0, 1000.0, "a camera offset, at most 1 m"),
}
ACCURACY_RANGES: dict[str, Range] = {
    "pos_mae_mm": Range(0.0, 1000.0, "a position error, at most 1 m", low_open=True),
    "ang_mae_deg": Range(0.0, 180.0, "a heading error, at most 180 deg", low_open=True),
}


def check_segment_value(path, key: str, name: str, v: Any) -> float:
    """One segment number (``name``: ``mu``, ``EI_Nm2``, ``length_mm``) checked against its physical range;
    plant files use it for their overrides."""
    return schema.number(path, key, v, SEGMENT_RANGES[name])


def parse_description(data: Mapping[str, Any], path: str = "<description>") -> Description:
    """Validate a parsed TOML table and build a :class:`Description`."""
    schema.keys(path, data, {"name", "catheter", "segment", "limits"}, _TOP - {"name", "catheter", "segment", "limits"})
    cat = data["catheter"]
    schema.keys(path, cat, CATHETER_RANGES, (), "catheter.")
    D0 = schema.number(path, "catheter.D0_mm", cat["D0_mm"], CATHETER_RANGES["D0_mm"])
    blim = schema.number(path, "catheter.bending_limit_deg", cat["bending_limit_deg"], CATHETER_RANGES["bending_limit_deg"])
    raw_segs = data["segment"]
    if not isinstance(raw_segs, list) or not 1 <= len(raw_segs) <= 2:
        raise DescriptionError(path, "segment", "must be one or two [[segment]] tables")
    segs = []
    for j, s in enumerate(raw_segs, start=1):
        w = f"segment[{j}]."
        schema.keys(path, s, {"name", "length_mm", "cells", "EI_Nm2", "mu"}, _SEGMENT_OPT, w)
        segs.append(
            Segment(
                name=schema.text(path, w + "name", s["name"]),
                length_mm=check_segment_value(path, w + "length_mm", "length_mm", s["length_mm"]),
                cells=schema.whole(path, w + "cells", s["cells"], SEGMENT_RANGES["cells"]),
                EI_Nm2=check_segment_value(path, w + "EI_Nm2", "EI_Nm2", s["EI_Nm2"]),
                mu=check_segment_value(path, w + "mu", "mu", s["mu"]),
                extra={k: schema.number(path, w + k, s[k], SEGMENT_RANGES["extra"]) for k in _SEGMENT_OPT if k in s},
            )
        )
    lim = data["limits"]
    schema.keys(path, lim, {"q_mm", "q_rate_mm_s", "tension_N"}, {"rot_deg", "rot_rate_deg_s", "ins_mm", "ins_rate_mm_s"},
                "limits.")
    tens = lim["tension_N"]
    if not isinstance(tens, list) or len(tens) != len(segs):
        raise DescriptionError(path, "limits.tension_N", f"must list one tension per segment ({len(segs)})")
    R = LIMIT_RANGES
    limits = Limits(
        q_mm=schema.pair(path, "limits.q_mm", lim["q_mm"], R["q_mm"]),
        q_rate_mm_s=schema.number(path, "limits.q_rate_mm_s", lim["q_rate_mm_s"], R["q_rate_mm_s"]),
        tension_N=schema.numbers(path, "limits.tension_N", tens, R["tension_N"]),
        rot_deg=schema.pair(path, "limits.rot_deg", lim.get("rot_deg", [-180.0, 180.0]), R["rot_deg"]),
        rot_rate_deg_s=schema.number(path, "limits.rot_rate_deg_s", lim.get("rot_rate_deg_s", 90.0), R["rot_rate_deg_s"]),
        ins_mm=schema.pair(path, "limits.ins_mm", lim.get("ins_mm", [0.0, 0.0]), R["ins_mm"]),
        ins_rate_mm_s=schema.number(path, "limits.ins_rate_mm_s", lim.get("ins_rate_mm_s", 0.0), R["ins_rate_mm_s"]),
    )
    raw_effects = schema.tables(path, data.get("effect", []), "effect")
    effects = tuple(parse_effect(e, path, i, len(segs)) for i, e in enumerate(raw_effects, 1))
    accuracy = {}
    for variant, table in schema.table(path, data.get("accuracy", {}), "accuracy").items():
        w = f"accuracy.{variant}."
        if variant not in MODEL_VARIANTS:
            raise DescriptionError(path, f"accuracy.{variant}", f"unknown model variant (known: {', '.join(MODEL_VARIANTS)})")
        if not isinstance(table, dict):
            raise DescriptionError(path, f"accuracy.{variant}", "must be a table with pos_mae_mm and ang_mae_deg")
        schema.keys(path, table, ACCURACY_RANGES, (), w)
        accuracy[variant] = tuple(schema.number(path, w + k, table[k], r) for k, r in ACCURACY_RANGES.items())
    keys = [e.key() for e in effects]
    if len(set(keys)) != len(keys):
        raise DescriptionError(path, "effect", f"an effect is listed twice: {keys}")
    return Description(
        name=schema.text(path, "name", data["name"]),
        D0_mm=D0,
        bending_limit_deg=blim,
        segments=tuple(segs),
        limits=limits,
        effects=effects,
        text=schema.text(path, "description", data.get("description", "")),
        source=str(path),
        accuracy=accuracy,
    )


def parse_effect(e: Mapping[str, Any], path: str, i: int, n_segments: int) -> Effect:
    """Validate one ``[[effect]]`` table against :data:`EFFECT_PARAMS`."""
    w = f"effect[{i}]."
    schema.table(path, e, w.rstrip("."))
    if "name" not in e:
        raise DescriptionError(path, w + "name", "missing")
    name = e["name"]
    if name in DATA_DRIVEN_EFFECTS:
        return _parse_data_driven(e, path, w, n_segments)
    if name not in EFFECT_PARAMS:
        known = ", ".join([*EFFECT_PARAMS, *DATA_DRIVEN_EFFECTS])
        raise DescriptionError(path, w + "name", f"unknown effect {name!r} (known: {known})")
    keys, per_segment = EFFECT_PARAMS[name]
    allowed = {"name", *keys} | ({"segment"} if per_segment else set())
    schema.keys(path, e, allowed, (), w)
    seg = None
    if per_segment:
        seg = e["segment"]
        if seg not in range(1, n_segments + 1):
            raise DescriptionError(path, w + "segment", f"must be 1..{n_segments}, got {seg!r}")
    if name == "coupling" and n_segments < 2:
        raise DescriptionError(path, w + "name", "coupling needs two segments")
    params = {k: schema.number(path, w + k, e[k], EFFECT_RANGES[name, k]) for k in keys}
    return Effect(name=name, segment=seg, params=params)


def _parse_data_driven(e: Mapping[str, Any], path: str, w: str, n_segments: int) -> Effect:
    """Validate a data-driven ``[[effect]]`` (``DATA_DRIVEN_EFFECTS``): keys, value kinds, then its model's check."""
    name = e["name"]
    spec = DATA_DRIVEN_EFFECTS[name]
    schema.keys(path, e, {"name", *spec}, (), w)
    params: dict[str, Any] = {}
    for k, kind in spec.items():
        v = e[k]
        if kind == "number":
            params[k] = schema.number(path, w + k, v)
        elif kind == "count":
            params[k] = schema.whole(path, w + k, v, Range(1, None))
        elif kind == "name":
            params[k] = schema.text(path, w + k, v)
        elif kind == "names":
            if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                raise DescriptionError(path, w + k, f"must be a list of names, got {v!r}")
            params[k] = list(v)
        elif kind == "numbers":
            if not isinstance(v, list):
                raise DescriptionError(path, w + k, f"must be a list of numbers, got {v!r}")
            params[k] = list(schema.numbers(path, w + k, v))
        else:  # pairs
            if not isinstance(v, list):
                raise DescriptionError(path, w + k, f"must be a list of [low, high] pairs, got {v!r}")
            params[k] = [list(schema.pair(path, w + k, x)) for x in v]
    why = residual_map.check(residual_map.from_params(params), n_segments)
    if why:
        raise DescriptionError(path, w + "name", f"{name}: {why}")
    return Effect(name=name, segment=None, params=params)


def read_toml(path: str | Path, what: str = "file") -> dict[str, Any]:
    """Parse a TOML file of the project (description, plant, sensors, task) or raise a
    :class:`DescriptionError` that names the file and says why it cannot be read."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise DescriptionError(path, "-", f"cannot read the {what}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        line = path.read_bytes()[: exc.start].count(b"\n") + 1
        raise DescriptionError(path, "-", f"line {line}: not UTF-8 text: the {what} must be a TOML file in UTF-8") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DescriptionError(path, "-", f"not valid TOML: {exc}") from None


def load_description(path: str | Path) -> Description:
    """Load and validate ``models/<name>.toml``."""
    return parse_description(read_toml(path), str(path))


def description_to_toml(desc: Description, header: str = "") -> str:
    """Serialise a description (with its effects) back to TOML, ``header`` as leading comments."""
    segs = []
    for s in desc.segments:
        d = {"name": s.name, "length_mm": s.length_mm, "cells": s.cells, "EI_Nm2": s.EI_Nm2, "mu": s.mu}
        d.update(dict(s.extra))
        segs.append(d)
    lim = desc.limits
    data: dict[str, Any] = {
        "name": desc.name,
        "description": desc.text,
        "catheter": {"D0_mm": desc.D0_mm, "bending_limit_deg": desc.bending_limit_deg},
        "segment": segs,
        "limits": {
            "q_mm": list(lim.q_mm),
            "q_rate_mm_s": lim.q_rate_mm_s,
            "tension_N": list(lim.tension_N),
            "rot_deg": list(lim.rot_deg),
            "rot_rate_deg_s": lim.rot_rate_deg_s,
            "ins_mm": list(lim.ins_mm),
            "ins_rate_mm_s": lim.ins_rate_mm_s,
        },
    }
    if desc.accuracy:
        data["accuracy"] = {v: {"pos_mae_mm": a[0], "ang_mae_deg": a[1]} for v, a in desc.accuracy.items()}
    if desc.effects:
        data["effect"] = [
            {"name": e.name, **({"segment": e.segment} if e.segment is not None else {}), **dict(e.params)}
            for e in desc.effects
        ]
    comment = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines())
    return comment + tomli_w.dumps(data)


def write_description(desc: Description, path: str | Path, header: str = "") -> Path:
    path = Path(path)
    path.write_text(description_to_toml(desc, header))
    return path
