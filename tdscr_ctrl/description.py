"""Catheter descriptions: ``models/<name>.toml`` -> frozen dataclasses.

A description is data: geometry, stiffness, friction, actuator limits and (for a
calibrated model or a simulated plant's truth) the effects beyond the nominal cell
model, with their parameters. Units are in every key name. The loader rejects a
missing key, an unknown key, a non-positive length, a bending limit above 180 deg
and an unknown effect, naming the file, the key and the problem.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import tomli_w

from .errors import DescriptionError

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
#: name -> {key: kind of value}; model/residual_map.py gives each its evaluation.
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
_CATHETER = {"D0_mm", "bending_limit_deg"}
_SEGMENT_REQ = {"name", "length_mm", "cells", "EI_Nm2", "mu"}
_SEGMENT_OPT = {"backbone_mm", "tendon_mm", "spring_wire_mm", "pitch_mm"}
_LIMITS_REQ = {"q_mm", "q_rate_mm_s", "tension_N"}
_LIMITS_OPT = {"rot_deg", "rot_rate_deg_s", "ins_mm", "ins_rate_mm_s"}


def _need(path, table: Mapping[str, Any], keys: set[str], where: str) -> None:
    for k in sorted(keys - set(table)):
        raise DescriptionError(path, f"{where}{k}", "missing")


def _only(path, table: Mapping[str, Any], keys: set[str], where: str) -> None:
    for k in sorted(set(table) - keys):
        raise DescriptionError(path, f"{where}{k}", f"unknown key (allowed: {', '.join(sorted(keys))})")


def _num(path, key: str, v: Any, *, positive=False, nonneg=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise DescriptionError(path, key, f"must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise DescriptionError(path, key, f"must be finite, got {v}")
    if positive and v <= 0:
        raise DescriptionError(path, key, f"must be > 0, got {v}")
    if nonneg and v < 0:
        raise DescriptionError(path, key, f"must be >= 0, got {v}")
    return v


def _pair(path, key: str, v: Any) -> tuple[float, float]:
    if not isinstance(v, list) or len(v) != 2:
        raise DescriptionError(path, key, f"must be [low, high], got {v!r}")
    lo, hi = (_num(path, key, x) for x in v)
    if lo > hi:
        raise DescriptionError(path, key, f"low {lo} above high {hi}")
    return lo, hi


def parse_description(data: Mapping[str, Any], path: str = "<description>") -> Description:
    """Validate a parsed TOML table and build a :class:`Description`."""
    _only(path, data, _TOP, "")
    _need(path, data, {"name", "catheter", "segment", "limits"}, "")
    cat = data["catheter"]
    _only(path, cat, _CATHETER, "catheter.")
    _need(path, cat, _CATHETER, "catheter.")
    D0 = _num(path, "catheter.D0_mm", cat["D0_mm"], positive=True)
    blim = _num(path, "catheter.bending_limit_deg", cat["bending_limit_deg"], positive=True)
    if blim > 180.0:
        raise DescriptionError(path, "catheter.bending_limit_deg", f"{blim} deg is above 180 deg")
    raw_segs = data["segment"]
    if not isinstance(raw_segs, list) or not 1 <= len(raw_segs) <= 2:
        raise DescriptionError(path, "segment", "must be one or two [[segment]] tables")
    segs = []
    for j, s in enumerate(raw_segs, start=1):
        w = f"segment[{j}]."
        _only(path, s, _SEGMENT_REQ | _SEGMENT_OPT, w)
        _need(path, s, _SEGMENT_REQ, w)
        cells = s["cells"]
        if isinstance(cells, bool) or not isinstance(cells, int) or cells < 1:
            raise DescriptionError(path, w + "cells", f"must be a whole number >= 1, got {cells!r}")
        segs.append(
            Segment(
                name=str(s["name"]),
                length_mm=_num(path, w + "length_mm", s["length_mm"], positive=True),
                cells=cells,
                EI_Nm2=_num(path, w + "EI_Nm2", s["EI_Nm2"], positive=True),
                mu=_num(path, w + "mu", s["mu"], nonneg=True),
                extra={k: _num(path, w + k, s[k], positive=True) for k in _SEGMENT_OPT if k in s},
            )
        )
    lim = data["limits"]
    _only(path, lim, _LIMITS_REQ | _LIMITS_OPT, "limits.")
    _need(path, lim, _LIMITS_REQ, "limits.")
    tens = lim["tension_N"]
    if not isinstance(tens, list) or len(tens) != len(segs):
        raise DescriptionError(path, "limits.tension_N", f"must list one tension per segment ({len(segs)})")
    limits = Limits(
        q_mm=_pair(path, "limits.q_mm", lim["q_mm"]),
        q_rate_mm_s=_num(path, "limits.q_rate_mm_s", lim["q_rate_mm_s"], positive=True),
        tension_N=tuple(_num(path, "limits.tension_N", t, positive=True) for t in tens),
        rot_deg=_pair(path, "limits.rot_deg", lim.get("rot_deg", [-180.0, 180.0])),
        rot_rate_deg_s=_num(path, "limits.rot_rate_deg_s", lim.get("rot_rate_deg_s", 90.0), nonneg=True),
        ins_mm=_pair(path, "limits.ins_mm", lim.get("ins_mm", [0.0, 0.0])),
        ins_rate_mm_s=_num(path, "limits.ins_rate_mm_s", lim.get("ins_rate_mm_s", 0.0), nonneg=True),
    )
    effects = tuple(parse_effect(e, path, i, len(segs)) for i, e in enumerate(data.get("effect", []), 1))
    accuracy = {}
    for variant, table in data.get("accuracy", {}).items():
        w = f"accuracy.{variant}."
        if variant not in MODEL_VARIANTS:
            raise DescriptionError(path, f"accuracy.{variant}", f"unknown model variant (known: {', '.join(MODEL_VARIANTS)})")
        if not isinstance(table, dict):
            raise DescriptionError(path, f"accuracy.{variant}", "must be a table with pos_mae_mm and ang_mae_deg")
        _only(path, table, {"pos_mae_mm", "ang_mae_deg"}, w)
        _need(path, table, {"pos_mae_mm", "ang_mae_deg"}, w)
        accuracy[variant] = (
            _num(path, w + "pos_mae_mm", table["pos_mae_mm"], positive=True),
            _num(path, w + "ang_mae_deg", table["ang_mae_deg"], positive=True),
        )
    keys = [e.key() for e in effects]
    if len(set(keys)) != len(keys):
        raise DescriptionError(path, "effect", f"an effect is listed twice: {keys}")
    return Description(
        name=str(data["name"]),
        D0_mm=D0,
        bending_limit_deg=blim,
        segments=tuple(segs),
        limits=limits,
        effects=effects,
        text=str(data.get("description", "")),
        source=str(path),
        accuracy=accuracy,
    )


def parse_effect(e: Mapping[str, Any], path: str, i: int, n_segments: int) -> Effect:
    """Validate one ``[[effect]]`` table against :data:`EFFECT_PARAMS`."""
    w = f"effect[{i}]."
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
    _only(path, e, allowed, w)
    _need(path, e, allowed, w)
    seg = None
    if per_segment:
        seg = e["segment"]
        if seg not in range(1, n_segments + 1):
            raise DescriptionError(path, w + "segment", f"must be 1..{n_segments}, got {seg!r}")
    if name == "coupling" and n_segments < 2:
        raise DescriptionError(path, w + "name", "coupling needs two segments")
    params = {k: _num(path, w + k, e[k]) for k in keys}
    if name == "backlash":
        _num(path, w + "width_mm", params["width_mm"], nonneg=True)
    if name == "camera_misalignment":
        _num(path, w + "scale", params["scale"], positive=True)
    return Effect(name=name, segment=seg, params=params)


def _parse_data_driven(e: Mapping[str, Any], path: str, w: str, n_segments: int) -> Effect:
    """Validate a data-driven ``[[effect]]`` (``DATA_DRIVEN_EFFECTS``): keys, value kinds, then its model's check."""
    name = e["name"]
    spec = DATA_DRIVEN_EFFECTS[name]
    _only(path, e, {"name", *spec}, w)
    _need(path, e, {"name", *spec}, w)
    params: dict[str, Any] = {}
    for k, kind in spec.items():
        v = e[k]
        if kind == "number":
            params[k] = _num(path, w + k, v)
        elif kind == "count":
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise DescriptionError(path, w + k, f"must be a whole number >= 1, got {v!r}")
            params[k] = v
        elif kind == "name":
            if not isinstance(v, str):
                raise DescriptionError(path, w + k, f"must be a string, got {v!r}")
            params[k] = v
        elif kind == "names":
            if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                raise DescriptionError(path, w + k, f"must be a list of names, got {v!r}")
            params[k] = list(v)
        elif kind == "numbers":
            if not isinstance(v, list):
                raise DescriptionError(path, w + k, f"must be a list of numbers, got {v!r}")
            params[k] = [_num(path, w + k, x) for x in v]
        else:  # pairs
            if not isinstance(v, list):
                raise DescriptionError(path, w + k, f"must be a list of [low, high] pairs, got {v!r}")
            params[k] = [list(_pair(path, w + k, x)) for x in v]
    from .model import residual_map  # the term's own check (a leaf module: numpy only)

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
