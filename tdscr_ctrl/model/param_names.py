"""Names of the model's parameters: the one place that makes them and parses them back.

The parameter vector ``p`` of every model Function is named (``model.layout.names``):

- ``mu_<j>``: friction coefficient of segment j (1-based, dimensionless);
- ``EI_<j>_Nm2``: bending stiffness of segment j (N m^2);
- ``<effect key>.<parameter key>``: a parameter of an effect, the key of
  :meth:`tdscr_ctrl.description.Effect.key` (``backlash_2.width_mm``,
  ``camera_misalignment.rotation_deg``).

Calibration, the estimator and the reports build and read names only through these
functions.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

_MU = re.compile(r"^mu_(\d+)$")
_EI = re.compile(r"^EI_(\d+)_Nm2$")


def mu(segment: int) -> str:
    """The friction coefficient of ``segment`` (1-based)."""
    return f"mu_{int(segment)}"


def EI(segment: int) -> str:
    """The bending stiffness (N m^2) of ``segment`` (1-based)."""
    return f"EI_{int(segment)}_Nm2"


def effect(effect_key: str, key: str) -> str:
    """A parameter of an effect: ``<effect key>.<parameter key>``."""
    return f"{effect_key}.{key}"


def nominal(n_segments: int) -> tuple[str, ...]:
    """The nominal parameters of a catheter in layout order: every mu_j, then every EI_j."""
    return tuple(mu(j) for j in range(1, n_segments + 1)) + tuple(EI(j) for j in range(1, n_segments + 1))


@dataclass(frozen=True)
class ParamName:
    """A parsed parameter name: ``kind`` mu / EI (with ``segment``) or effect (``effect_key``, ``key``)."""

    kind: Literal["mu", "EI", "effect"]
    segment: int | None = None
    effect_key: str | None = None
    key: str | None = None


def parse(name: str) -> ParamName:
    """The parts of a parameter name; ValueError for a name no function here makes."""
    m = _MU.match(name)
    if m:
        return ParamName("mu", segment=int(m.group(1)))
    m = _EI.match(name)
    if m:
        return ParamName("EI", segment=int(m.group(1)))
    head, dot, key = name.partition(".")
    if dot and head and key:
        return ParamName("effect", effect_key=head, key=key)
    raise ValueError(f"not a model parameter name: {name!r} (mu_<j>, EI_<j>_Nm2 or <effect>.<key>)")


def is_friction(name: str) -> bool:
    """True for a segment's friction coefficient ``mu_<j>``."""
    return _MU.match(name) is not None
