"""``tdscr bench`` section "control": the MPC step, its QP, and the trajectory optimisation.

The MPC step is timed in CPU time (``time.thread_time``: the machine is shared) on
consecutive control periods of the planned paper path's follow phase
(planners/paper_path.toml), at 1 kHz and at the demo's 250 Hz: the encoders are the
plan's inputs at each period, the estimate is the plan's tip reference plus a model
error of a few tenths of a mm and a slowly wandering filter error (what the filter
reports on the default plant), the reference and the feed-forward are the plan's over
the horizon, the last command is the MPC's own. Rows:

- the whole MPC step (linearisation when due + building the QP + the QP + the answer
  check), with the persistent OSQP problem (set up once, updated in place,
  warm-started), its p99 and how often the model was linearised; targets (issue 13):
  median < 0.5 ms, p99 < 2 ms;
- the linearisation alone: compiled C (the default) vs the CasADi VM;
- the same QPs solved by the persistent OSQP problem and by qpsolvers (which sets up a
  new OSQP problem on every call): the ratio is qpsolvers / persistent;
- the trajectory optimisation of the paper path (IK warm start + Opti/Ipopt rounds), warm
  (in this process, after a first plan);
- ``tdscr plan`` of the paper path in a new process (cold): CPU time until the trajectory is
  written, with the on-disk caches warm and with the Function cache off; the plot's time
  and the whole command's beside it.
"""

from __future__ import annotations

import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..description import load_description
from ..loop import mpc_settings_for
from ..model import build_model
from ..mpc import MPC, Linearizer, solve_with_qpsolvers
from ..tasks import load_task
from ..trajopt import TrajoptSettings, plan_path
from . import Row, timing_row

ROOT = Path(__file__).resolve().parents[2]
SECTION = "control"


def _states(model, plan, n: int, horizon_s, lead_s: float, rng):
    """(y_est, u_meas, dirs, u_prev, ref_y, ref_u, ref_dirs) at n knots of the follow phase."""
    tr = plan.trajectory
    fol = np.flatnonzero([p == "follow" for p in tr.phase])
    ks = fol[np.linspace(0, len(fol) - 2, n).astype(int)]
    out = []
    for k in ks:
        t = tr.t_s[k]
        u = tr.u[k]
        o = model.tip_pose(u[:2], tr.dirs[k])
        y = np.array([o["x_mm"], o["y_mm"] + u[3], o["phi_deg"]]) + rng.normal(0.0, [0.2, 0.2, 1.0])
        ry, ru = tr.sample(t + horizon_s + lead_s)
        out.append((y, u, tr.dirs[k], u, ry, ru, tr.dirs_at(t + horizon_s + lead_s)))
    return out


def _sequence(traj, mpc, rate_hz: float, duration_s: float, rng):
    """(y_est, u_meas, dirs, ref_y, ref_u, ref_dirs) at consecutive control periods of the follow phase."""
    t_start = traj.t_s[np.flatnonzero([p == "follow" for p in traj.phase])[0]]
    look = mpc.horizon_s + mpc.settings.lead_s
    bias, wander = np.array([0.2, -0.1, 1.0]), np.zeros(3)
    out = []
    for k in range(int(duration_s * rate_hz)):
        t = t_start + k / rate_hz
        ref, u = traj.sample(np.array([t]))
        wander = 0.99 * wander + rng.normal(0.0, [0.003, 0.003, 0.02])
        ry, ru = traj.sample(t + look)
        out.append((ref[0] + bias + wander, u[0], traj.dirs_at(np.array([t]))[0], ry, ru, traj.dirs_at(t + look)))
    return out


def _run_sequence(mpc, seq):
    """CPU seconds of every MPC step and of its QP (the QP's share timed inside the persistent solver)."""
    qp_cpu = []
    solve = mpc.osqp.solve

    def timed(qp, P, A):
        c0 = time.thread_time()
        ans = solve(qp, P, A)
        qp_cpu.append(time.thread_time() - c0)
        return ans

    mpc.osqp.solve = timed
    step_t, iters = [], []
    u_prev = seq[0][1]
    for y, u, d, ry, ru, rd in seq:
        c0 = time.thread_time()
        r = mpc.step(y_est=y, u_meas=u, dirs=d, u_prev=u_prev, ref_y=ry, ref_u=ru, ref_dirs=rd)
        step_t.append(time.thread_time() - c0)
        iters.append(r.iterations)
        u_prev = r.u
    mpc.osqp.solve = solve
    k = max(1, len(seq) // 10)  # the first tenth warms up (compiled code loaded, caches)
    return np.array(step_t[k:]), np.array(qp_cpu[k:]), np.array(iters[k:])


_PLANNED = re.compile(r"trajectory written ([0-9.]+) s CPU.*then the plot ([0-9.]+) s CPU")


def _cold_plan_rows(reps: int) -> list[Row]:
    """``tdscr plan planners/paper_path.toml`` as a user runs it, in a new process each time: the whole
    command's wall and CPU time (imports, model, plan, CSV, PNG) and, as the command reports them,
    its CPU time until the trajectory is written and the plot's after it. With the on-disk caches
    warm (an untimed run first: the model's Functions, the compiled IK and linearisation), and with
    the Function cache off (TDSCR_FUNCTION_CACHE=0: every Function built, as before the cache;
    compiled objects still found by their content)."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-c", "import sys; from tdscr_ctrl.cli import main; sys.exit(main(sys.argv[1:]))",
               "plan", str(ROOT / "planners" / "paper_path.toml"), "--out", f"{tmp}/plan.csv", "--quiet"]
        subprocess.run(cmd, check=True, capture_output=True)  # fills the caches
        for label, env in (("warm disk cache", {}), ("Function cache off", {"TDSCR_FUNCTION_CACHE": "0"})):
            times, cpu, planned, plot = [], [], [], []
            for _ in range(reps):
                c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
                t0 = time.perf_counter()
                out = subprocess.run(cmd, check=True, capture_output=True, text=True, env={**os.environ, **env}).stdout
                times.append(time.perf_counter() - t0)
                c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
                cpu.append(c1.ru_utime + c1.ru_stime - c0.ru_utime - c0.ru_stime)
                m = _PLANNED.search(out)
                planned.append(float(m.group(1)) if m else float("nan"))
                plot.append(float(m.group(2)) if m else float("nan"))
            rows.append(timing_row(
                SECTION, f"tdscr plan paper_path, a new process, {label}: until the trajectory is written (CPU)",
                np.array(planned), "s",
                note=f"imports, model, IK, optimisation, CSV; target < 3 s (issue 13); then the plot "
                     f"{np.median(plot):.2f} s CPU; whole command {np.median(times):.2f} s wall, "
                     f"{np.median(cpu):.2f} s CPU (user + sys)"))
    return rows


def run(quick: bool) -> list[Row]:
    rows: list[Row] = []
    desc = load_description(ROOT / "models" / "paper_prototype.toml")
    model = build_model(desc, "improved")
    task = load_task(ROOT / "planners" / "paper_path.toml")
    rng = np.random.default_rng(0)

    # trajectory optimisation of the paper path (the first call also builds the IK's compiled code)
    plan_path(task, model, TrajoptSettings())
    reps = 1 if quick else 3
    times, cpu, plan = [], [], None
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        plan = plan_path(task, model, TrajoptSettings())
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    rows.append(timing_row(SECTION, "trajectory optimisation, paper path (IK + Opti/Ipopt)", np.array(times), "s",
                           note=f"{plan.rounds} rounds, {plan.ipopt_iterations} Ipopt iterations, CPU median "
                                f"{np.median(cpu):.2f} s, target < 3 s (issue 13)"))
    rows += _cold_plan_rows(reps)

    # the MPC step on consecutive periods, persistent OSQP, CPU time
    n_states = 60 if quick else 300
    for rate in (1000.0, 250.0):
        mpc = MPC(model, mpc_settings_for(task), control_rate_hz=rate)
        seq = _sequence(plan.trajectory, mpc, rate, 1.5 if quick else 6.0, np.random.default_rng(0))
        step_t, qp_t, iters = _run_sequence(mpc, seq)
        share = float(np.median(qp_t) / np.median(step_t))
        lin_share = mpc.counts["linearisations"] / mpc.counts["steps"]
        rows.append(timing_row(SECTION, f"MPC step at {rate:g} Hz (linearisation when due + QP + check), CPU",
                               step_t, "ms",
                               note=f"target median < 0.5 ms, p99 < 2 ms; p99 {np.percentile(step_t, 99) * 1e3:.3f} ms; "
                                    f"linearised at {100 * lin_share:.0f} % of the steps; N = {mpc.settings.horizon}, "
                                    f"{mpc.structure.n} variables, {mpc.structure.m} constraints",
                               extra={"holds": int(mpc.counts["hold"]), "p99_ms": float(np.percentile(step_t, 99) * 1e3),
                                      "linearised_share": lin_share, "matrix_updates": int(mpc.osqp.matrix_updates)}))
        rows.append(timing_row(SECTION, "  of which the QP (OSQP update + warm-started solve), CPU", qp_t, "ms",
                               note=f"{100 * share:.0f} % of the step; OSQP iterations median {np.median(iters):.0f}"))
    states = _states(model, plan, n_states, mpc.horizon_s, mpc.settings.lead_s, rng)

    # linearisation alone: compiled vs CasADi VM
    lin_c = Linearizer(model, compile=True)
    lin_vm = Linearizer(model, compile=False)
    qs = [(s[1][:2], s[2]) for s in states]

    def sweep(lin):
        def f():
            for q, d in qs:
                lin(q, d, model.p_nominal)
        return f

    k = len(qs)
    t_c = np.array([t / k for t in _times(sweep(lin_c), 3 if quick else 10)])
    t_vm = np.array([t / k for t in _times(sweep(lin_vm), 3 if quick else 10)])
    rows.append(timing_row(SECTION, f"linearisation (jac_tau + Newton step), compiled C [{lin_c.backend}]", t_c, "ms",
                           ratio=float(np.median(t_vm) / np.median(t_c)), baseline="CasADi VM"))
    rows.append(timing_row(SECTION, "linearisation, CasADi VM", t_vm, "ms"))

    # persistent OSQP vs qpsolvers (a new problem per call) on the same QPs (the path's, as followed)
    qps = []
    mpc2 = MPC(model, mpc_settings_for(task), control_rate_hz=1000.0)
    for y, u, d, up, ry, ru, rd in states[: (30 if quick else 120)]:
        lin = mpc2.lin(u[:2], d, mpc2.p)
        qps.append(mpc2.build_qp(lin, y, u, up, ry, ru, rd))
    persistent = [mpc2.osqp.solve(qp, P, A) for qp, P, A in qps]  # warm-started along the sequence
    cold = [solve_with_qpsolvers(qp, mpc2.settings) for qp, _, _ in qps]
    n_p = sum(a.x is not None for a in persistent)
    n_q = sum(b.x is not None for b in cold)
    # agreement of the two answers where both solved
    diff = [float(np.max(np.abs(a.x[:4] - b.x[:4]))) for a, b in zip(persistent, cold)
            if a.x is not None and b.x is not None]
    t_p = np.array([a.qp_time_s for a in persistent[1:]])
    t_q = np.array([b.qp_time_s for b in cold[1:]])
    agree = f"first moves agree within {max(diff):.2e} mm/deg where both solved" if diff else "no QP solved by both"
    rows.append(timing_row(SECTION, "QP: persistent OSQP (update + warm start)", t_p, "ms",
                           ratio=float(np.median(t_q) / np.median(t_p)), baseline="qpsolvers (new problem per call)",
                           note=f"solved {n_p} of {len(qps)}"))
    rows.append(timing_row(SECTION, "QP: qpsolvers -> OSQP, set up every call", t_q, "ms",
                           note=f"solved {n_q} of {len(qps)} (cold start: max_iter {mpc2.settings.qpsolvers_max_iter}); {agree}"))
    return rows


def _times(fn, repeat: int) -> list[float]:
    fn()
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out
