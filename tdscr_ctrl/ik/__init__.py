"""Inverse kinematics of the two-segment catheter: in-plane (x, phi) -> (q1, q2), and 3-D.

Three solvers share one problem definition (:mod:`.problem`: residual rows, limits as a
box on the first-cell angles ``tau``, directions, result assembly) and the model's own
Functions::

    target (x_mm, phi_deg) ──make_problem──> Problem ──┬─ paper  (eq. 19 guess, FD Jacobian, eq. 21 Newton)
                                                       ├─ ipopt  (nlpsol, limits as constraints)
                                                       └─ fast   (compiled bounded LM loop, exact Jacobian)
                                   model.chain / jac_tau ┘
                                                       └──assemble──> IKResult (q, dirs, achieved pose,
                                                                      errors, reachable, status, time)
    3-D target (position, direction) ──spatial──> two rotations x two headings ──> best IK3DResult

Mode I moves both segments; mode II moves the distal one with the proximal tendon held
at ``q_held_mm`` (the heading is met, the lateral position is reported). Targets that
cannot be met return the closest pose within the limits with ``reachable=False``.
"""

from __future__ import annotations

from .fast import FastIK, fast_ik
from .ipopt import IpoptIK, ipopt_ik
from .paper import PaperIK, paper_ik
from .result import IK3DResult, IKResult
from .settings import (
    MODES,
    POSE_METRIC_MM_PER_DEG,
    SOLVERS,
    FastSettings,
    IKMode,
    IKSettings,
    IKSolverName,
    IpoptSettings,
    PaperSettings,
    check_settings,
)
from .solve import solve_ik, solve_ik_any_directions, solver_for
from .spatial import solve_ik_3d

__all__ = [
    "check_settings", "fast_ik", "ipopt_ik", "paper_ik",
    "FastIK", "FastSettings", "IK3DResult", "IKMode", "IKResult", "IKSettings", "IKSolverName", "IpoptIK",
    "IpoptSettings", "MODES", "POSE_METRIC_MM_PER_DEG", "PaperIK", "PaperSettings", "SOLVERS", "solve_ik",
    "solve_ik_3d", "solve_ik_any_directions", "solver_for",
]
