"""Shared fixtures: descriptions and built models (built once per session: CasADi graphs take seconds)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("RERUN_ANALYTICS", "false")
os.environ.setdefault("MPLBACKEND", "Agg")
# CasADi Functions run in its VM in the tests (same numbers; tests/test_compiled.py checks the compiled
# path against it): on a fresh machine the compiler cache is cold and gcc -O2 of the fast IK, the MPC
# linearisation and the estimator's model took ~150 s of the suite's CPU time. Runs outside the tests compile.
os.environ.setdefault("TDSCR_NO_COMPILE", "1")

# The property tests (hypothesis): the same examples on every clone and every run by default ("ci": a
# fresh clone reproduces the suite's result); TDSCR_HYPOTHESIS=explore (make test-explore) draws new
# ones each run, to look for what the fixed ones miss (a failing one is then kept as an @example).
from hypothesis import settings as _hypothesis_settings  # noqa: E402

_hypothesis_settings.register_profile("ci", derandomize=True, database=None)
_hypothesis_settings.register_profile("explore", derandomize=False)
_hypothesis_settings.load_profile(os.environ.get("TDSCR_HYPOTHESIS", "ci"))

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"  # vendored test data (provenance in tests/data/README.md)
MODELS = ROOT / "models"


@pytest.fixture(scope="session")
def paper_desc():
    from tdscr_ctrl.description import load_description

    return load_description(MODELS / "paper_prototype.toml")


@pytest.fixture(scope="session")
def paper_model(paper_desc):
    from tdscr_ctrl.model import build_model

    return build_model(paper_desc, "improved")


@pytest.fixture(scope="session")
def reference_csv():
    """The independent reference table (computed from the paper's equations; see tests/data/README.md)."""
    p = DATA / "paper_prototype_improved_poses.csv"
    if not p.exists():
        pytest.fail(f"reference file missing: {p} (it is part of the repository; see tests/data/README.md)")
    return p
