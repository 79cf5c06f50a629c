"""Settings and result of the planners (mm, deg, s)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from ..errors import InputError
from .trajectory import Trajectory


@dataclass(frozen=True)
class TrajoptSettings:
    """Settings of the planner (mm, deg, s). Acceleration limits are not in the description:
    they are ASSUMED here (a small lead-screw servo), and so are the fractions of the rate limits."""

    knot_dt_s: float = 0.1
    weight_position: float = 1.0  # 1/mm^2
    weight_heading: float = 1e-4  # 1/deg^2: 1 deg counts as 0.01 mm (the heading is soft, the corridor is not)
    weight_tangential: float = 0.05  # 1/mm^2, paths only: error along the path tangent (weight_position: across it)
    weight_acceleration: float = 1e-6  # 1/(unit/s^2)^2 of q, rot, ins
    q_acc_mm_s2: float = 25.0  # ASSUMED
    rot_acc_deg_s2: float = 300.0  # ASSUMED
    ins_acc_mm_s2: float = 100.0  # ASSUMED
    rate_fraction: float = 0.9  # of the description's rate limits
    limit_margin: float = 0.95  # of the description's tendon stroke, bending and tension limits
    stroke_margin: float = 1.0  # mm (ins) / deg (rot) kept from the ends of the insertion and rotation strokes
    corner_blend_mm: float = 6.0  # the heading reference ramps over this length at a corner
    corner_slow_per_90deg: float = 0.5  # speed lowered by this fraction per 90 deg of corner (0: constant speed)
    corner_slow_width_mm: float = 6.0  # ... recovering over about this length of path either side
    ramp_s: float = 0.5  # speed ramps at the start and end of the path
    approach_rate_fraction: float = 0.4  # mean speed of the approach, as a fraction of the rates
    settle_s: float = 1.5  # dwell at the path's start before following (the filter converges)
    hold_s: float = 0.5  # dwell at the end
    trust_mm: float = 5.0  # trust region of one linearisation round (tendon mm; ins: 5 x)
    min_run_mm: float = 60.0  # a tendon keeps its direction for at least this much path (shorter runs are merged)
    reversal_window_mm: float = 30.0  # a reversal may move this far along the path to where its jump is smallest
    reversal_drop_mm: float = 1.0  # a reversal whose smallest jump across the path is larger is not made (tendon held)
    reversal_refine: bool = True  # place the reversals again at the optimised plan (and optimise again if one moves)
    max_rounds: int = 6
    agree_tol_mm: float = 1e-3  # stop when the true model agrees with the linear prediction
    ipopt_max_iter: int = 300
    ipopt_tol: float = 1e-8
    print_level: int = 0

    def __post_init__(self) -> None:
        for name in ("knot_dt_s", "weight_position", "q_acc_mm_s2", "rot_acc_deg_s2", "ins_acc_mm_s2",
                     "rate_fraction", "limit_margin", "trust_mm", "agree_tol_mm", "approach_rate_fraction"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"TrajoptSettings.{name} must be > 0, got {v!r}")
        if self.rate_fraction > 1 or self.limit_margin > 1 or self.approach_rate_fraction > 1:
            raise InputError("TrajoptSettings: fractions of limits must be <= 1")
        if self.max_rounds < 1:
            raise InputError("TrajoptSettings.max_rounds must be >= 1")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True, eq=False)
class PlanResult:
    """Result of a plan: the trajectory, how the solver did, and the true model's errors over the follow phase."""

    trajectory: Trajectory
    status: str
    rounds: int
    ipopt_iterations: int
    solve_time_s: float  # whole plan: IK warm start + optimisation + exact evaluation
    ik_time_s: float
    opt_time_s: float
    max_position_error_mm: float  # planned tip (true model) vs the reference point
    max_centre_distance_mm: float  # planned tip vs the path's centre line (path tasks)
    max_heading_error_deg: float
    rms_heading_error_deg: float
    ik_unreachable: int
    notes: tuple[str, ...] = ()
    task: object = None  # the task planned (tdscr_ctrl.api.plan sets it; the loop scores and follows by it)
