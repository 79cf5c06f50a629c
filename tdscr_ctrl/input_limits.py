"""The input limits a controller or a planner stays inside: the stroke box, the rates and the
model's tension and bending limits of a description, scaled by a margin (:class:`InputLimits`).

The MPC (:mod:`tdscr_ctrl.mpc`) enforces them at every step; the planner (:mod:`tdscr_ctrl.trajopt`)
keeps its approach moves inside them. Numbers only (no model, no solver), so that both import it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .description import Description


@dataclass(frozen=True)
class InputLimits:
    """Box, rate and model limits the MPC enforces (already scaled by the margin)."""

    lo: np.ndarray  # (4,) q1_mm, q2_mm, rot_deg, ins_mm
    hi: np.ndarray  # (4,)
    rate: np.ndarray  # (4,) per second
    tension_N: np.ndarray  # (2,) |T_j| <= this
    bend_deg: float

    @classmethod
    def of(cls, desc: Description, margin: float, stroke_margin: float = 0.5) -> "InputLimits":
        """The description's limits times ``margin``; the rotation and insertion strokes shrunk by
        ``stroke_margin`` (deg, mm) at each end."""
        lim = desc.limits
        qlo, qhi = (v * margin for v in desc.q_range_mm())

        def shrink(lo, hi):
            c, h = 0.5 * (lo + hi), max(0.0, 0.5 * (hi - lo) - stroke_margin)
            return c - h, c + h

        rlo, rhi = shrink(*lim.rot_deg)
        ilo, ihi = shrink(*lim.ins_mm)
        return cls(
            lo=np.array([qlo, qlo, rlo, ilo]),
            hi=np.array([qhi, qhi, rhi, ihi]),
            rate=np.array([lim.q_rate_mm_s, lim.q_rate_mm_s, lim.rot_rate_deg_s, lim.ins_rate_mm_s]) * margin,
            tension_N=np.asarray(lim.tension_N[:2], dtype=float) * margin,
            bend_deg=desc.bending_limit_deg * margin,
        )
