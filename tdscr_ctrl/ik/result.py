"""Results of the IK solvers: frozen, in user units (mm, deg), with the remaining error.

A result always holds a pose the catheter can take (limits respected). ``reachable``
is False when the target was not met within the solver's tolerances: the pose is then
the closest the solver found and ``pos_error_mm``/``ang_error_deg`` say how far it is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class IKResult:
    """In-plane IK result.

    ``q_mm`` (2,) tendon displacements; ``dirs`` (2,) tendon motion directions the shape
    assumes (+1 pulled, -1 released); ``tau`` (2,) first-cell (tendon) angles in rad;
    ``achieved`` (3,) = x_mm, y_mm, phi_deg of the model at ``q_mm``, ``dirs``;
    ``target`` (2,) = x_mm, phi_deg asked for. In mode II ``reachable`` means the heading
    is met with the proximal tendon held; ``pos_error_mm`` is then what the lateral
    position misses by.
    """

    q_mm: np.ndarray
    dirs: np.ndarray
    tau: np.ndarray
    achieved: np.ndarray
    pos_error_mm: float
    ang_error_deg: float
    reachable: bool
    status: str
    iterations: int
    solve_time_s: float
    solver: str
    target: np.ndarray
    mode: str = "I"
    tension_N: np.ndarray | None = None
    total_angle_deg: np.ndarray | None = None

    @property
    def x_mm(self) -> float:
        return float(self.achieved[0])

    @property
    def y_mm(self) -> float:
        return float(self.achieved[1])

    @property
    def phi_deg(self) -> float:
        return float(self.achieved[2])


@dataclass(frozen=True, eq=False)
class IK3DResult:
    """3-D IK result: tendons, rotation and insertion for a tip position and approach direction.

    ``achieved_position_mm`` (3,) and ``achieved_direction`` (3,, unit) in the 3-D frame
    (conventions.pose3d_from_planar); ``pos_error_mm`` is the 3-D distance to the target
    position, ``ang_error_deg`` the in-plane heading error, ``out_of_plane_deg`` the part
    of the target direction that leaves the bending plane (no joint can meet it).
    ``planar`` is the in-plane result behind it.
    """

    q_mm: np.ndarray
    dirs: np.ndarray
    rot_deg: float
    ins_mm: float
    achieved_position_mm: np.ndarray
    achieved_direction: np.ndarray
    pos_error_mm: float
    ang_error_deg: float
    out_of_plane_deg: float
    reachable: bool
    status: str
    solve_time_s: float
    planar: IKResult | None = None
