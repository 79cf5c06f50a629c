"""The effect library as candidate model extensions, and the parameter table of a fit.

Every candidate is one entry of :data:`tdscr_ctrl.description.EFFECT_PARAMS` (per segment
where the effect is per tendon), so the search covers exactly what a description file can
hold and what ``model/effects.py`` and ``model/catheter.py`` give physics to. This module
adds only what a *fit* needs on top of the file format: for each parameter its neutral
value (the effect switched off, ``EFFECT_NEUTRAL``), a typical size (the optimiser's unit
and the yardstick of "identified") and physical bounds.

Parameter names are the model's (``model.layout.names``): ``mu_1``, ``EI_2_Nm2``,
``compliance_2.mm_per_N``, ``camera_misalignment.rotation_deg``, ... i.e.
``<effect key>.<parameter key>`` with the key of :meth:`Effect.key`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from ..description import EFFECT_NEUTRAL, EFFECT_PARAMS, Description, Effect
from ..model import param_names
from ..model.catheter import MECHANICAL_EFFECTS
from ..model.effects import DRIVE_EFFECTS, MEASUREMENT_EFFECTS

#: (effect, key) -> (typical size, lower bound, upper bound), file units.
#: Typical sizes: the smallest change that matters on a catheter of this scale (mm, N, deg);
#: bounds: what is physically possible (a play or a compliance cannot be negative).
FIT_SCALES: dict[tuple[str, str], tuple[float, float, float]] = {
    ("backlash", "width_mm"): (0.05, 0.0, 3.0),
    ("compliance", "mm_per_N"): (0.5, 0.0, 100.0),
    ("coupling", "mm_per_N"): (0.5, -100.0, 100.0),
    ("tip_load", "fx_N"): (1e-3, -0.05, 0.05),
    ("tip_load", "fy_N"): (1e-3, -0.05, 0.05),
    ("drift", "rate_mm_per_s"): (1e-3, -1.0, 1.0),
    ("camera_misalignment", "rotation_deg"): (0.5, -45.0, 45.0),
    ("camera_misalignment", "scale"): (0.01, 0.5, 2.0),
    ("camera_misalignment", "offset_x_mm"): (0.2, -500.0, 500.0),
    ("camera_misalignment", "offset_y_mm"): (0.2, -500.0, 500.0),
}
MU_SCALE = (0.05, 0.0, 1.0)  #: friction coefficient: typical change, bounds
EI_REL_SCALE = (0.05, 0.1, 10.0)  #: EI: typical change and bounds relative to the nominal value


@dataclass(frozen=True)
class ParamSpec:
    """One fit parameter: its name, where it acts, neutral value, typical size, bounds (file units)."""

    name: str
    where: str  # "nominal" | "mechanics" | "drive" | "camera"
    effect_key: str | None  # e.g. "backlash_2"; None for the nominal mu_j, EI_j
    neutral: float
    typical: float
    lower: float
    upper: float


@dataclass(frozen=True)
class Candidate:
    """One effect of the library at one place (``segment`` 1/2, or None when global)."""

    name: str
    segment: int | None

    @property
    def key(self) -> str:
        return self.name if self.segment is None else f"{self.name}_{self.segment}"

    @property
    def param_keys(self) -> tuple[str, ...]:
        return EFFECT_PARAMS[self.name][0]

    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(param_names.effect(self.key, k) for k in self.param_keys)

    @property
    def n_params(self) -> int:
        return len(self.param_keys)

    @property
    def where(self) -> str:
        if self.name in MECHANICAL_EFFECTS:
            return "mechanics"
        if self.name in DRIVE_EFFECTS:
            return "drive"
        if self.name in MEASUREMENT_EFFECTS:
            return "camera"
        raise KeyError(f"effect {self.name!r} acts nowhere known")  # a library entry without physics

    def effect(self, values: dict[str, float]) -> Effect:
        """The description entry of this candidate with parameters from ``values`` (full table)."""
        return Effect(self.name, self.segment, {k: float(values[param_names.effect(self.key, k)]) for k in self.param_keys})


def library(desc: Description) -> tuple[Candidate, ...]:
    """Every candidate effect for a description: per-tendon effects once per segment."""
    out = []
    for name, (_, per_segment) in EFFECT_PARAMS.items():
        if name == "coupling" and desc.n_segments < 2:
            continue
        if per_segment:
            out.extend(Candidate(name, j) for j in range(1, desc.n_segments + 1))
        else:
            out.append(Candidate(name, None))
    return tuple(out)


def candidate_of(effect: Effect) -> Candidate:
    return Candidate(effect.name, effect.segment)


def param_table(desc: Description) -> dict[str, ParamSpec]:
    """The full parameter table of a calibration: nominal parameters, then every candidate's."""
    specs: dict[str, ParamSpec] = {}
    for j, s in enumerate(desc.segments, start=1):
        typ, lo, hi = MU_SCALE
        specs[param_names.mu(j)] = ParamSpec(param_names.mu(j), "nominal", None, s.mu, typ, lo, hi)
    for j, s in enumerate(desc.segments, start=1):
        typ, lo, hi = EI_REL_SCALE
        specs[param_names.EI(j)] = ParamSpec(param_names.EI(j), "nominal", None, s.EI_Nm2, typ * s.EI_Nm2, lo * s.EI_Nm2, hi * s.EI_Nm2)
    for c in library(desc):
        for k, name in zip(c.param_keys, c.param_names):
            typ, lo, hi = FIT_SCALES[(c.name, k)]
            specs[name] = ParamSpec(name, c.where, c.key, EFFECT_NEUTRAL[c.name][k], typ, lo, hi)
    return specs


def initial_values(desc: Description) -> dict[str, float]:
    """Values of the whole table for a description: its mu, EI and effects; neutral elsewhere."""
    table = param_table(desc)
    values = {n: s.neutral for n, s in table.items()}
    for e in desc.effects:
        if e.name not in EFFECT_PARAMS:  # a data-driven term (residual_map): not a fit parameter
            continue
        for k, v in e.params.items():
            values[f"{e.key()}.{k}"] = float(v)
    return values


def description_with(desc: Description, values: dict[str, float], structure: tuple[Candidate, ...], name: str | None = None) -> Description:
    """``desc`` with friction/stiffness from ``values`` and exactly the effects of ``structure``."""
    nseg = desc.n_segments
    out = desc.with_friction(tuple(values[param_names.mu(j)] for j in range(1, nseg + 1)))
    segs = tuple(replace(s, EI_Nm2=float(values[param_names.EI(j)])) for j, s in enumerate(out.segments, start=1))
    out = replace(out, segments=segs)
    order = {c.key: i for i, c in enumerate(library(desc))}
    effects = tuple(c.effect(values) for c in sorted(structure, key=lambda c: order[c.key]))
    return out.with_effects(effects, name=name)

