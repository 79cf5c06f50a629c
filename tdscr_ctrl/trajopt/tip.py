"""The model's tip along a plan: ``model.fk`` compiled to C, one row at a time (:class:`ModelTip`).

The same numbers as :meth:`~tdscr_ctrl.model.catheter.CatheterModel.tip_pose` (the same graph:
C compiled without -ffast-math performs its operations as CasADi's VM does), at about half the
VM's cost a row; and a later process loads the compiled object by the model's recipe instead of
``fk``'s serialised form (~8 MB, the largest of the model's Functions). Where nothing is
compiled (no C compiler, ``TDSCR_NO_COMPILE``, ``TDSCR_FUNCTION_CACHE=0``) it is
``model.tip_pose`` itself.
"""

from __future__ import annotations

import weakref

import numpy as np

from ..conventions import m_to_mm, mm_to_m, rad_to_deg
from ..function_cache import key_of
from ..ik.compiled import compile_cached
from ..model.catheter import CatheterModel

#: gcc's level for ``fk`` (94k operations): -O1 compiles in ~20 s and runs within ~10 % of -O2 (minutes)
FK_OPTIMISE = "-O1"

_TIPS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def one_per_model(table: "weakref.WeakKeyDictionary", model: CatheterModel, make):
    """``table[model]``, made by ``make(model)`` on first use (kept as long as the model is)."""
    obj = table.get(model)
    if obj is None:
        obj = table[model] = make(model)
    return obj


class ModelTip:
    """``model.fk`` of one model, compiled (cached by the model's recipe), in planner units."""

    def __init__(self, model: CatheterModel):
        self.model = model
        self.fk = compile_cached(lambda: model.fk, name="fk", key=key_of("fk", model.cache_key),
                                 purpose="the model's tip pose (planner)", optimise=FK_OPTIMISE, vm_without_cache=True)
        self._out = self.fk.outputs("pose", "tension", "tau", "total_angle", "q_residual")

    @classmethod
    def of(cls, model: CatheterModel) -> "ModelTip":
        """One per model (its compiled object is loaded once per process)."""
        return one_per_model(_TIPS, model, cls)

    @property
    def compiled(self) -> bool:
        return self.fk.backend == "c"

    def solve(self, q_m: np.ndarray, s: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, ...]:
        """``model.fk(q_m, s, p)`` of one row (SI): copies of (pose, tension, tau, total_angle, q_residual)."""
        if not self.compiled:
            o = self.model.fk(q=q_m, s=s, p=p)
            return tuple(np.asarray(o[k], dtype=float).ravel() for k in ("pose", "tension", "tau", "total_angle",
                                                                          "q_residual"))
        return tuple(v.copy() for v in self._out(q_m, s, p))

    def pose(self, q_mm, dirs, p=None) -> dict[str, np.ndarray]:
        """``model.tip_pose(q_mm, dirs, p)`` for rows (N, nseg) and one parameter vector: the same dict
        and numbers (``model.tip_pose`` itself where nothing is compiled or the input is refused)."""
        q = np.asarray(q_mm, dtype=float)
        pp = self.model.p_nominal if p is None else np.asarray(p, dtype=float)
        if not self.compiled or pp.ndim != 1 or q.ndim != 2 or q.shape[1] != self.model.nseg:
            return self.model.tip_pose(q_mm, dirs, p)
        d = np.broadcast_to(np.atleast_2d(np.asarray(dirs, dtype=float)), q.shape)
        if not (np.all(np.isfinite(q)) and np.all(np.isin(d, (-1, 1)))):
            return self.model.tip_pose(q_mm, dirs, p)  # (its own checks and messages)
        n = len(q)
        qm = mm_to_m(q)
        pose, tension, total, res = (np.empty((n, 3)), np.empty((n, self.model.nseg)), np.empty((n, self.model.nseg)),
                                     np.empty((n, self.model.nseg)))
        for k in range(n):
            o = self._out(qm[k], d[k], pp)
            pose[k], tension[k], total[k], res[k] = o[0], o[1], o[3], o[4]
        return {"x_mm": m_to_mm(pose[:, 0]), "y_mm": m_to_mm(pose[:, 1]), "phi_deg": rad_to_deg(pose[:, 2]),
                "T_N": tension, "total_angle_deg": rad_to_deg(total), "q_residual_mm": m_to_mm(res)}
