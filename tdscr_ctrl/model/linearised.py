"""The model linearised in the first-cell angles: ``lin_at_tau``, the Function the MPC
(:class:`tdscr_ctrl.mpc.Linearizer`) and the planner (:mod:`tdscr_ctrl.trajopt.qp`) evaluate
(compiled) to linearise the catheter at a tendon reading.

``lin_at_tau(tau, s, p) -> (pose, q, dpose_dtau, dq_dtau, tension, dT_dtau, total, dtotal_dtau)``:
SI units, every output dense and column-major; with ``dq_dtau`` the Jacobians in ``q`` follow by
the implicit function theorem (``d./dq = d./dtau (dq/dtau)^-1``).
"""

from __future__ import annotations

import casadi as ca

from ..errors import InputError
from .catheter import CatheterModel

#: Newton steps on ``q(tau) = q`` from first-cell angles solved for other friction directions, before
#: a reading is solved from scratch (``model.fk``): the flipped chain starts farther than a control
#: step's move (the paper path's reversals: residuals 80, 5, 1.8, 0.3, 0.012 mm, then 1e-12 mm: linear
#: for three steps, then quadratic), and a solve from scratch costs ~25 of these evaluations (~1.1 ms
#: against ~45 us compiled). The estimator's pose solver and the MPC's linearizer both use it.
FLIP_NEWTON_STEPS = 8
#: the outputs of :func:`lin_at_tau`, in order
LIN_AT_TAU_OUTPUTS = ("pose", "q", "dpose_dtau", "dq_dtau", "tension", "dT_dtau", "total", "dtotal_dtau")


def lin_at_tau(model: CatheterModel) -> ca.Function:
    """The ``lin_at_tau`` Function of a two-segment ``model`` (from its ``jac_tau``; built, not cached)."""
    if model.nseg != 2:
        raise InputError("the linearisation is written for the two-segment catheter")
    npar = len(model.layout.names)
    ts, s, p = ca.SX.sym("tau", 2), ca.SX.sym("s", 2), ca.SX.sym("p", npar)
    j = model.jac_tau(tau=ts, s=s, p=p)
    T, total = j["tension"], j["total_angle"]
    return ca.Function(
        "lin_at_tau", [ts, s, p],
        [ca.densify(v) for v in (j["pose"], j["q"], j["dpose_dtau"], j["dq_dtau"], T, ca.jacobian(T, ts), total,
                                 ca.jacobian(total, ts))],
        ["tau", "s", "p"], list(LIN_AT_TAU_OUTPUTS),
    )
