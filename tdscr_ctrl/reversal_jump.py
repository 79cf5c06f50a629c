"""The tip's jump at a planned tendon reversal, as a known disturbance of the MPC's prediction.

The friction-aware model (CONVENTIONS 8) switches each tendon's friction with its direction
of motion: when a tendon reverses, the tip jumps at the same tendon displacement, by up to a
few mm on the paper path. The linearised prediction ``y_i = y_est + G (u_i - u_meas)`` cannot
see that jump (it is a discontinuity of the model, not a slope), so without this term the
controller meets it unprepared and learns it only from the 30 Hz camera, 50 ms late.

While the plan reverses a tendon within the horizon and the estimator's model has not flipped
its friction yet (:attr:`~tdscr_ctrl.estimation.TipEstimator.model_directions`: the tendon
may still sit in an unknown drive play), every horizon step whose planned directions differ
from the model's carries the offset::

    d_i = share * (pose(q, s_planned_i) - pose(q, s_model))      (mm, mm, deg; world = base deltas)

at the encoder reading ``q``. The MPC then tracks ``r_i - d_i`` (:meth:`MPC.step`). When the
flip is at a known step, ``share = 1`` would put the tip on the path right after it; but when
the tendon leaves its play is not known to the controller (the play, the camera's latency),
so the default ``share = 0.5`` splits the jump's error across the path into half before and
half after it: the peak is halved against meeting it unprepared, whichever side the flip
falls. When the model has flipped, the filter's estimate carries the jump and the offsets end.

Each direction set keeps its own sibling of the MPC's :class:`~tdscr_ctrl.mpc.Linearizer` (the
same compiled Function, its own Newton start carried per branch: one model evaluation per step
and branch while a planned reversal is pending, none otherwise).
"""

from __future__ import annotations

from typing import Callable

import numpy as np


class ReversalJump:
    """Offsets of the MPC's reference for planned reversals the model has not made yet (module docstring).

    ``linearizer()``: a model linearizer of its own (called once per direction set met, e.g.
    ``Linearizer.sibling`` of the MPC's);
    ``p``: the model's parameters; ``share``: the fraction of the jump fed forward (0..1).
    :attr:`steps` counts the control steps that carried an offset.
    """

    def __init__(self, linearizer: Callable[[], object], p: np.ndarray, share: float = 0.5):
        if not (0.0 <= float(share) <= 1.0):
            raise ValueError(f"the jump share must be within [0, 1], got {share!r}")
        self._new = linearizer
        self.p = np.asarray(p, dtype=float)
        self.share = float(share)
        self._lins: dict[tuple[float, ...], object] = {}
        self.steps = 0
        self.last_mm: np.ndarray | None = None  # the full jump (x, y, phi) of the last offset step (diagnostics)

    def _pose(self, q_mm: np.ndarray, s: np.ndarray) -> np.ndarray:
        key = tuple(float(v) for v in s)
        lin = self._lins.get(key)
        if lin is None:
            lin = self._lins[key] = self._new()
        return lin(q_mm, s, self.p).pose

    def offsets(self, q_mm, model_dirs, ref_dirs) -> np.ndarray | None:
        """(N, 3) offsets d_i of the prediction (x_mm, z_mm, phi_deg), or None when the model's
        directions ``model_dirs`` (2,) agree with the planned ``ref_dirs`` (N, 2) over the horizon,
        or when the model cannot place a branch (then nothing is fed forward)."""
        if self.share <= 0.0 or model_dirs is None or ref_dirs is None:
            return None
        s0 = np.asarray(model_dirs, dtype=float)
        R = np.asarray(ref_dirs, dtype=float)
        differ = R != s0[None, :]
        if not differ.any():
            return None
        q = np.asarray(q_mm, dtype=float)
        out = np.zeros((R.shape[0], 3))
        try:
            base = self._pose(q, s0)
            jumps: dict[tuple[float, ...], np.ndarray] = {}
            for row in np.flatnonzero(differ.any(axis=1)):
                s = np.where(differ[row], R[row], s0)
                key = tuple(float(v) for v in s)
                if key not in jumps:  # (one evaluation per branch, not per step)
                    jumps[key] = self._pose(q, s) - base
                out[row] = self.share * jumps[key]
                self.last_mm = jumps[key]
        except Exception:  # (a SolverError or a non-finite branch: no feed-forward this step)
            return None
        if not np.all(np.isfinite(out)):
            return None
        self.steps += 1
        return out

    def reset(self) -> None:
        """Forget the branches' warm starts."""
        for lin in self._lins.values():
            lin.reset()
