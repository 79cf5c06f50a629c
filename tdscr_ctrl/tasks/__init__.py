"""Tasks: ``planners/*.toml`` -> paths, pose sets, ring sequences, superselection targets.

Every task file has a top-level ``kind``; :func:`load_task` dispatches to the module
``tdscr_ctrl.tasks.<kind>``, whose ``parse(data, path)`` returns a frozen dataclass
with a ``name``. Kinds: ``pose_set``, ``path``, ``rings``, ``aortic_arch``. An optional
``[targets]`` table sets the run's targets (tdscr_ctrl.verdict, docs/cli.md).
"""

from __future__ import annotations

import importlib
from pathlib import Path

from ..description import read_toml
from ..errors import DescriptionError
from .targets import parse_targets

KINDS = ("pose_set", "path", "rings", "aortic_arch")


def load_task(path: str | Path):
    path = Path(path)
    data = read_toml(path, "task file")
    kind = data.get("kind")
    if kind not in KINDS:
        raise DescriptionError(path, "kind", f"must be one of {', '.join(KINDS)}, got {kind!r}")
    if "targets" in data:  # the run's targets (tdscr_ctrl.verdict reads them); not part of the task itself
        parse_targets(data["targets"], f"{path}: [targets]")
        data = {k: v for k, v in data.items() if k != "targets"}
    return importlib.import_module(f"{__name__}.{kind}").parse(data, str(path))
