"""Typed settings of the three IK solvers (one frozen dataclass per solver).

Tolerances are in user units. ``pos_tol_mm``/``ang_tol_deg`` decide convergence (and
``reachable``); the closest-pose metric for targets that cannot be met weighs 1 deg of
heading error as :data:`POSE_METRIC_MM_PER_DEG` mm of position error, the ratio of the
paper's tolerances (0.1 mm : 0.5 deg), so every solver means the same by "closest".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ..errors import InputError

MAX_UNROLLED = 40  #: conditional LM steps in the fast IK's compiled loop (FastSettings.max_iterations <= this)

IKSolverName = Literal["ipopt", "paper", "fast"]
SOLVERS: tuple[IKSolverName, ...] = ("ipopt", "paper", "fast")
IKMode = Literal["I", "II"]
MODES: tuple[IKMode, ...] = ("I", "II")

#: Closest-pose metric: 1 deg of heading error counts as this many mm of position error.
POSE_METRIC_MM_PER_DEG = 0.2
#: Mode II: how exactly the held proximal tendon is kept at q_held (mm).
HOLD_TOL_MM = 1e-6


@dataclass(frozen=True)
class IKSettings:
    """Common settings: convergence tolerances (mm, deg) and the iteration cap."""

    pos_tol_mm: float = 1e-6
    ang_tol_deg: float = 1e-6
    max_iterations: int = 30

    def __post_init__(self):
        if not (self.pos_tol_mm > 0 and self.ang_tol_deg > 0):
            raise InputError(f"IK tolerances must be > 0, got {self.pos_tol_mm} mm, {self.ang_tol_deg} deg")
        if self.max_iterations < 1:
            raise InputError(f"max_iterations must be >= 1, got {self.max_iterations}")


@dataclass(frozen=True)
class PaperSettings(IKSettings):
    """The paper's method (sec. IV-B): stop at 0.1 mm / 0.5 deg or after N iterations.

    ``fd_step_rad`` is the increment Delta-alpha of the first-cell angles for the
    finite-difference Jacobian (eq. 20); the paper does not give its value.
    """

    pos_tol_mm: float = 0.1
    ang_tol_deg: float = 0.5
    max_iterations: int = 50
    fd_step_rad: float = 1e-7


@dataclass(frozen=True)
class FastSettings(IKSettings):
    """The compiled Levenberg-Marquardt loop (see :mod:`tdscr_ctrl.ik.fast`).

    ``compile``: generate C and build it with the machine's compiler (cached); False
    evaluates the same loop in the CasADi VM. ``initial_damping``: LM damping of the
    first step (relative to the diagonal of J^T J); 0 starts as pure Newton.
    """

    max_iterations: int = 40
    initial_damping: float = 1e-6
    compile: bool = True

    def __post_init__(self):
        super().__post_init__()
        if self.max_iterations > MAX_UNROLLED:
            raise InputError(f"fast IK: max_iterations is at most {MAX_UNROLLED}, got {self.max_iterations}")
        if self.initial_damping < 0:
            raise InputError("fast IK: initial_damping must be >= 0")


@dataclass(frozen=True)
class IpoptSettings(IKSettings):
    """CasADi ``nlpsol('ipopt')`` on the tolerance-scaled least-squares problem with the limits as constraints.

    ``tol`` is Ipopt's own convergence tolerance (on the scaled problem).
    """

    max_iterations: int = 200
    tol: float = 1e-12
    print_level: int = 0


def default_settings(solver: IKSolverName) -> IKSettings:
    if solver == "paper":
        return PaperSettings()
    if solver == "fast":
        return FastSettings()
    if solver == "ipopt":
        return IpoptSettings()
    raise InputError(f"unknown IK solver {solver!r}; choose one of {', '.join(SOLVERS)}")


_SETTINGS_TYPE = {"paper": PaperSettings, "fast": FastSettings, "ipopt": IpoptSettings}


def check_settings(solver: IKSolverName, settings: IKSettings | None) -> IKSettings:
    if settings is None:
        return default_settings(solver)
    want = _SETTINGS_TYPE.get(solver)
    if want is None:
        raise InputError(f"unknown IK solver {solver!r}; choose one of {', '.join(SOLVERS)}")
    if not isinstance(settings, want):
        raise InputError(f"solver {solver!r} takes {want.__name__}, got {type(settings).__name__}")
    return settings
