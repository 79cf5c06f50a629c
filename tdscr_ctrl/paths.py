"""The project's own files: ``models/`` (catheters, plants) and ``planners/`` (tasks) beside the package.

They sit at the repository root, next to ``tdscr_ctrl/`` (a checkout, or the editable
install ``make setup`` makes), and are found from this file, never from the current
directory. :func:`project_file` lets the public API (:mod:`tdscr_ctrl.api`) accept the
names the documentation uses (``models/paper_prototype.toml``, ``pose_grid``) from any
working directory.
"""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]  #: the repository root (holds models/, planners/, tdscr_ctrl/)
MODELS_DIR = ROOT / "models"
PLANTS_DIR = MODELS_DIR / "plants"
PLANNERS_DIR = ROOT / "planners"
DEFAULT_MODEL = MODELS_DIR / "paper_prototype.toml"  #: the paper prototype (CONVENTIONS)
DEFAULT_PLANT = PLANTS_DIR / "default.toml"  #: the default simulated plant


def project_file(path: str | Path, folder: Path | None = None) -> Path:
    """``path`` as given when it exists (or is absolute); else the project's own file of that
    name: ``ROOT/path`` (e.g. ``models/plants/default.toml``), then ``folder/path`` with
    ``.toml`` added when it has no suffix (e.g. ``pose_grid`` in :data:`PLANNERS_DIR`).
    A name found nowhere is returned as given, for the loader to report."""
    p = Path(path)
    if p.is_absolute() or p.exists():
        return p
    candidates = [ROOT / p]
    if folder is not None:
        candidates += [folder / p, folder / p.with_suffix(".toml")] if not p.suffix else [folder / p]
    for c in candidates:
        if c.is_file():
            return c
    return p
