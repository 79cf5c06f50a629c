"""The paper's IK method (sec. IV-B, Fig. 5) as the baseline, faithful and without handicaps.

1. Initial guess: eq. (19) (two PCC arcs) solved for the segment angles theta_I, theta_II
   (:mod:`tdscr_ctrl.ik.guess`); first-cell angles p^0 = theta / n.
2. Iterate on the first-cell angles p^k: the tip pose psi^k = (x, phi) from the forward
   kinematics (the model's explicit chain in first-cell angles, the paper's FKM); stop
   when |x - x_t| <= 0.1 mm and |phi - phi_t| <= 0.5 deg or after N iterations.
3. Jacobian by finite differences: each first-cell angle increased by Delta-alpha, the
   tip poses of the perturbed inputs computed (eq. 20).
4. Newton update (eq. 21) with psi^{k+1} set to the target:
   p^{k+1} = p^k + J^-1 (psi_t - psi^k).

The one addition (also what keeps commands safe): each update is clipped to the box of
the bending, stroke and tension limits (:class:`~tdscr_ctrl.ik.problem.LimitBox`); the
paper limits each segment to 150 deg. A target the iteration cannot meet ends flagged
after N iterations (the paper's method has no notion of a closest pose: the returned
pose is the last iterate, within the limits). Mode II iterates the distal first-cell
angle alone with the proximal one fixed by the held tendon.

Model evaluations go through the model's own CasADi Functions (the VM), one call per
pose, as any user of the model calls them; ``compiled_fkm=True`` evaluates the same
Functions as compiled C instead (the benchmark reports both, to separate what
compilation gains from what the fast solver's algorithm gains). The PCC guess is the
small compiled eq. (19) solver in both cases, so that the baseline does not pay a VM
call for it.
"""

from __future__ import annotations

import weakref

import casadi as ca
import numpy as np

from ..conventions import MM_PER_M, deg_to_rad
from .compiled import CompiledFunction, compile_function
from .guess import compiled_pcc_guess, first_cell_angles
from .problem import LimitBox, Problem, RawSolution, solve_from_start
from .result import IKResult
from .settings import IKMode, PaperSettings


FKM_OUTPUTS = ("pose", "q", "tension", "total_angle")  #: outputs of the FKM (the model's chain, at the tip)


class PaperIK:
    """The paper's Newton iteration with a finite-difference Jacobian on the first-cell angles."""

    def __init__(self, model, settings: PaperSettings | None = None, compiled_fkm: bool = False):
        self.model = model
        self.settings = settings or PaperSettings()
        self.compiled_fkm = compiled_fkm
        self.limits = LimitBox(model)
        self.limits.prepare(model.p_nominal)
        tau, s, p = ca.SX.sym("tau", 2), ca.SX.sym("s", 2), ca.SX.sym("p", len(model.p_nominal))
        c = model.chain(tau=tau, s=s, p=p)  # outputs by name
        tip = [c[n] for n in FKM_OUTPUTS]
        #: the forward kinematics in first-cell angles: the model's chain, tip outputs only
        fkm = ca.Function("paper_fkm", [tau, s, p], tip, ["tau", "s", "p"], list(FKM_OUTPUTS))
        if compiled_fkm:  # one compiled function serves both (the extra outputs cost little in C)
            cf = compile_function(ca.Function("paper_fkm_c", [tau, s, p], tip, ["tau", "s", "p"], list(FKM_OUTPUTS),
                                              {"cse": True}), purpose=f"paper IK forward kinematics of {model.desc.name}")
            fkm_pose = cf
        else:  # the CasADi VM; the perturbed poses of eq. (20) from a Function of the pose alone
            cf = CompiledFunction(fkm, None)
            fkm_pose = CompiledFunction(ca.Function("paper_fkm_pose", [tau, s, p], [c["pose"]], ["tau", "s", "p"],
                                                    ["pose"]), None)
        #: (tau, s, p) -> the FKM_OUTPUTS (buffers reused by the next call); the pose alone
        self.fkm = cf.outputs(*FKM_OUTPUTS)
        self.fkm_pose = fkm_pose.outputs("pose")
        desc = model.desc
        self.guess = compiled_pcc_guess(desc).outputs("theta")
        self._cells = np.array([seg.cells for seg in desc.segments], dtype=float)

    def initial_guess(self, x_mm: float, phi_deg: float) -> np.ndarray:
        """Eq. (19) solved for (theta_I, theta_II), as first-cell angles theta / n (rad)."""
        (theta,) = self.guess(x_mm, phi_deg)
        return first_cell_angles(theta, self._cells)

    def solve(self, x_mm, phi_deg, *, warm=None, dirs=None, mode: IKMode = "I", q_held_mm=None, p=None,
              settings: PaperSettings | None = None) -> IKResult:
        return solve_from_start(self, x_mm, phi_deg, warm, dirs, mode, q_held_mm, p, settings, self._newton, "paper")

    def _newton(self, prob: Problem, s, p, tau0, st: PaperSettings) -> RawSolution:
        lo, hi = self.limits.box(s, p)
        fkm = self.fkm
        tgt = np.array([prob.x_mm / MM_PER_M, float(deg_to_rad(prob.phi_deg))])
        tol = np.array([st.pos_tol_mm / MM_PER_M, float(deg_to_rad(st.ang_tol_deg))])
        h = st.fd_step_rad
        pk = np.clip(np.asarray(tau0, dtype=float), lo, hi)
        if prob.mode == "II":
            # proximal first-cell angle fixed by the held tendon (displacement-control FK)
            q = np.array([prob.q_held_mm / MM_PER_M, 0.0])
            pk[0] = float(np.asarray(self.model.fk(q=q, s=s, p=p)["tau"]).ravel()[0])
        k = 0
        while True:
            pose, q, tension, total = (np.array(v, dtype=float).ravel() for v in fkm(pk, s, p))  # copies
            psi = np.array([pose[0], pose[2]])
            err = tgt - psi
            if prob.mode == "I":
                done = abs(err[0]) <= tol[0] and abs(err[1]) <= tol[1]
            else:
                done = abs(err[1]) <= tol[1]
            if done or k >= st.max_iterations:
                stop = "converged" if done else "max_iterations"
                return RawSolution(pk.copy(), pose, q, tension, total, k, stop)
            if prob.mode == "I":
                J = np.empty((2, 2))
                for j in range(2):
                    pj = pk.copy()
                    pj[j] += h
                    (pose_j,) = self.fkm_pose(pj, s, p)
                    J[:, j] = (np.array([pose_j[0], pose_j[2]]) - psi) / h
                try:
                    step = np.linalg.solve(J, err)
                except np.linalg.LinAlgError:
                    step = np.linalg.lstsq(J, err, rcond=None)[0]
                pk = np.clip(pk + step, lo, hi)
            else:
                pj = pk.copy()
                pj[1] += h
                dphi = (float(self.fkm_pose(pj, s, p)[0][2]) - psi[1]) / h
                if dphi != 0.0:
                    pk[1] = float(np.clip(pk[1] + err[1] / dphi, lo[1], hi[1]))
            k += 1


_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def paper_ik(model) -> PaperIK:
    f = _CACHE.get(model)
    if f is None:
        f = _CACHE[model] = PaperIK(model)
    return f
