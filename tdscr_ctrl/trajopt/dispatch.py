"""Plan any task kind: each task plans itself (its ``plan`` method calls the planner of its kind)."""

from __future__ import annotations

from typing import Callable

from ..errors import InputError
from ..model.catheter import CatheterModel
from .settings import PlanResult, TrajoptSettings


def plan_task(task, model: CatheterModel, settings: TrajoptSettings | None = None, *, p=None,
              progress: Callable[[str], None] | None = None) -> PlanResult:
    """Plan any task kind by its own ``plan(model, settings, p=, progress=)``: a path
    (:func:`~tdscr_ctrl.trajopt.path.plan_path`), a pose set (:func:`~tdscr_ctrl.trajopt.poses.plan_poses`),
    rings or aortic-arch targets (:func:`~tdscr_ctrl.trajopt.waypoints.plan_waypoints`)."""
    planner = getattr(task, "plan", None)
    if planner is None:
        raise InputError(f"no planner for tasks of kind {getattr(task, 'kind', type(task).__name__)!r}")
    return planner(model, settings or TrajoptSettings(), p=p, progress=progress)
