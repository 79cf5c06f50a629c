"""Offline trajectory optimisation: a task -> a time-stamped actuator trajectory the loop follows.

One concept per module; dependencies point down this list, never up::

    trajectory   the Trajectory type, its CSV file (write_trajectory, read_trajectory)
    settings     TrajoptSettings, PlanResult
    tip          the model's tip along a plan (ModelTip: model.fk compiled, the numbers of model.tip_pose)
    moves        minimum-jerk moves, tendon directions, the approach, going past a target and back
    time_law     arc length over time along a path (speed ramps, slower corners)
    reversals    where each tendon reverses along a path, placed where the tip's jump runs along it
    qp           the linearised trajectory QP (Opti + Ipopt), re-solved until the true model agrees
    path         plan_path: a path task (time law -> IK warm start -> QP -> approach, settle, follow, hold)
    waypoints    plan_waypoints: 3-D targets by the 3-D IK, joined in actuator space (rings, arch)
    poses        plan_poses: pose targets from rest, a dwell each, back to rest (pose sets, IK results)
    dispatch     plan_task: any task by its own ``plan``
    plot         plot_plan (PNG)

Every name is importable from ``tdscr_ctrl.trajopt``. The tasks (``tdscr_ctrl.tasks``)
call these planners; nothing here imports a task module.
"""

from .trajectory import PHASES, Trajectory, write_trajectory, read_trajectory, make_trajectory
from .settings import TrajoptSettings, PlanResult
from .tip import ModelTip
from .moves import (
    APPROACH_OVERSHOOT_MM,
    first_motion_directions,
    sequence_directions,
    min_jerk,
    move_duration_s,
    approach_via,
    model_reference,
    rates_of,
    approach,
)
from .time_law import corner_time_law, path_time_law
from .reversals import (
    REVERSAL_MIN_MOVE_MM,
    reversal_moves,
    direction_plan,
    reversal_jumps,
    place_reversals,
    monotone_projection,
)
from .qp import optimise_knots
from .path import ik_along, plan_path
from .waypoints import WaypointLeg, line_targets, plan_waypoints
from .poses import PoseTarget, pose_trajectory, dwell_spans, plan_poses
from .dispatch import plan_task
from .plot import plot_plan

__all__ = [
    "APPROACH_OVERSHOOT_MM", "ModelTip", "PHASES", "PlanResult", "PoseTarget", "REVERSAL_MIN_MOVE_MM",
    "Trajectory", "TrajoptSettings", "WaypointLeg", "approach", "approach_via", "corner_time_law", "direction_plan",
    "dwell_spans", "first_motion_directions", "ik_along", "line_targets", "make_trajectory", "min_jerk",
    "model_reference", "monotone_projection", "move_duration_s", "optimise_knots", "path_time_law", "place_reversals",
    "plan_path", "plan_poses", "plan_task", "plan_waypoints", "plot_plan", "pose_trajectory", "rates_of",
    "read_trajectory", "reversal_jumps", "reversal_moves", "sequence_directions", "write_trajectory",
]
