"""A task file's ``[targets]`` table: figure key -> ``"op limit"`` (checked by tdscr_ctrl.verdict)."""

from __future__ import annotations

import re

from ..errors import InputError

#: one target: an operator and a number, or ``all`` (every ring / branch)
TARGET_RE = re.compile(r"^\s*(<=|>=|<|>)\s*([-+0-9.eE]+|all)\s*$")


def parse_targets(table, where: str = "[targets]") -> dict[str, str]:
    """Check a ``[targets]`` table (figure key -> "op limit"); returns it as strings (InputError if malformed)."""
    if not isinstance(table, dict):
        raise InputError(f"{where} must be a table of figure = \"< limit\" entries, got {type(table).__name__}")
    out = {}
    for k, v in table.items():
        if not isinstance(v, str) or not TARGET_RE.match(v):
            raise InputError(f"{where}.{k} = {v!r}: a target is a string like \"< 0.5\" or \">= 100\" "
                             f"(operators <, <=, >, >=)")
        out[str(k)] = v
    return out
