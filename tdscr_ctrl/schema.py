"""One validator for the project's TOML files: keys, value kinds, units and physical ranges.

Descriptions, plant files, task files, rig files and sensor files all check their tables
with these functions, so that every refusal has the same form (a :class:`DescriptionError`
naming the file, the dotted key and the problem) and a physical range carries its reason:

.. code-block:: python

    MU = Range(0.0, 2.0, reason="a Coulomb friction coefficient (tendon in its sheath)")
    keys(path, table, required={"mu"}, optional={"note"}, where="segment[1].")
    mu = number(path, "segment[1].mu", table["mu"], MU)

A value outside its range is refused as ``must be within [0, 2] (a Coulomb friction
coefficient ...), got 1e+06``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields
from typing import Any

from .errors import DescriptionError, TdscrError


@dataclass(frozen=True)
class Range:
    """Admissible values of one number (file units). ``None``: unbounded on that side.

    ``low_open``/``high_open`` exclude the bound itself (a length must be > 0, not >= 0);
    ``reason`` says why the range is what it is and appears in the refusal.
    """

    low: float | None = None
    high: float | None = None
    reason: str = ""
    low_open: bool = False
    high_open: bool = False

    def problem(self, v: float) -> str | None:
        """Why ``v`` is outside the range, or None when it is inside."""
        below = self.low is not None and (v <= self.low if self.low_open else v < self.low)
        above = self.high is not None and (v >= self.high if self.high_open else v > self.high)
        if not (below or above):
            return None
        return f"must be {self.text()}{f' ({self.reason})' if self.reason else ''}, got {v:g}"

    def text(self) -> str:
        if self.low is not None and self.high is not None:
            return f"within {'(' if self.low_open else '['}{self.low:g}, {self.high:g}{')' if self.high_open else ']'}"
        if self.low is not None:
            return f"{'>' if self.low_open else '>='} {self.low:g}"
        if self.high is not None:
            return f"{'<' if self.high_open else '<='} {self.high:g}"
        return "finite"


POSITIVE = Range(0.0, None, low_open=True)
NON_NEGATIVE = Range(0.0, None)
PROBABILITY = Range(0.0, 1.0, reason="a probability")


def is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def number(path, key: str, v: Any, rng: Range | None = None) -> float:
    """A finite number inside ``rng``, as float; else a DescriptionError naming ``key``."""
    if not is_number(v):
        raise DescriptionError(path, key, f"must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise DescriptionError(path, key, f"must be finite, got {v}")
    why = rng.problem(v) if rng is not None else None
    if why:
        raise DescriptionError(path, key, why)
    return v


def whole(path, key: str, v: Any, rng: Range | None = None) -> int:
    """A whole number (a TOML integer) inside ``rng``."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise DescriptionError(path, key, f"must be a whole number, got {v!r}")
    why = rng.problem(v) if rng is not None else None
    if why:
        raise DescriptionError(path, key, why)
    return v


def flag(path, key: str, v: Any) -> bool:
    """A TOML boolean (``true`` / ``false``)."""
    if not isinstance(v, bool):
        raise DescriptionError(path, key, f"must be true or false, got {v!r}")
    return v


def text(path, key: str, v: Any, choices: Iterable[str] | None = None) -> str:
    """A string, one of ``choices`` when given."""
    if not isinstance(v, str):
        raise DescriptionError(path, key, f"must be a string, got {v!r}")
    if choices is not None and v not in tuple(choices):
        raise DescriptionError(path, key, f"must be one of {', '.join(choices)}, got {v!r}")
    return v


def numbers(path, key: str, v: Any, rng: Range | None = None, length: int | None = None) -> tuple[float, ...]:
    """A list of finite numbers inside ``rng`` (``length`` of them when given)."""
    if not isinstance(v, list) or (length is not None and len(v) != length):
        raise DescriptionError(path, key, f"must be a list of {length or 'some'} numbers, got {v!r}")
    return tuple(number(path, key, x, rng) for x in v)


def pair(path, key: str, v: Any, rng: Range | None = None) -> tuple[float, float]:
    """``[low, high]`` with low <= high, both inside ``rng``."""
    if not isinstance(v, list) or len(v) != 2:
        raise DescriptionError(path, key, f"must be [low, high], got {v!r}")
    lo, hi = (number(path, key, x, rng) for x in v)
    if lo > hi:
        raise DescriptionError(path, key, f"low {lo:g} above high {hi:g}")
    return lo, hi


def table(path, v: Any, key: str) -> Mapping[str, Any]:
    """``v`` must be a TOML table (``key``: where it is)."""
    if not isinstance(v, Mapping):
        raise DescriptionError(path, key or "-", f"must be a table, got {v!r}")
    return v


def tables(path, v: Any, key: str) -> list[Mapping[str, Any]]:
    """``v`` must be an array of tables (``[[key]]``)."""
    if not isinstance(v, list) or not all(isinstance(t, Mapping) for t in v):
        raise DescriptionError(path, key, f"must be [[{key}]] tables")
    return list(v)


def keys(path, data: Any, required: Iterable[str] = (), optional: Iterable[str] = (), where: str = "",
         what: str = "") -> None:
    """Refuse an unknown key, then a missing one (``where``: the dotted prefix, e.g. ``"segment[1]."``;
    ``what``: the kind of table, said in the refusal of an unknown key, e.g. ``"a solver fault"``)."""
    data = table(path, data, where.rstrip("."))
    required, allowed = set(required), set(required) | set(optional)
    for k in sorted(set(data) - allowed):
        raise DescriptionError(path, f"{where}{k}", f"unknown key{f' for {what}' if what else ''} "
                                                   f"(allowed: {', '.join(sorted(allowed))})")
    for k in sorted(required - set(data)):
        raise DescriptionError(path, f"{where}{k}", "missing")


def settings(path, data: Any, cls, ranges: Mapping[str, Range | None], where: str):
    """A settings dataclass (``cls()``: every field has a default) from a table of some of its fields:
    an unknown key is refused, each value must be of the kind of its field's default (true/false, a
    whole number, a number) and inside ``ranges[field]``; the dataclass's own checks are refused as
    one line naming the table. ``where``: the table's dotted prefix, e.g. ``"safety."``."""
    defaults = {f.name: getattr(cls(), f.name) for f in fields(cls)}
    keys(path, data, (), defaults, where)
    values: dict[str, Any] = {}
    for k, v in data.items():
        kind = flag if isinstance(defaults[k], bool) else whole if isinstance(defaults[k], int) else number
        values[k] = kind(path, f"{where}{k}", v) if kind is flag else kind(path, f"{where}{k}", v, ranges.get(k))
    try:
        return cls(**values)
    except DescriptionError as exc:
        raise DescriptionError(path, exc.key, exc.problem) from None
    except TdscrError as exc:  # the dataclass's own checks: one line, this file
        raise DescriptionError(path, where.rstrip("."), str(exc)) from None
