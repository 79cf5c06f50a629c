"""``tdscr bench`` section "control": the MPC step, its QP, and the trajectory optimisation.

The MPC step and the filter step are timed where the closed loop calls them: the paper path
(planners/paper_path.toml, planned here) followed on the default plant in simulated time, not
recorded, at the demo's 250 Hz (the full bench also at 1 kHz), each call timed in CPU time
(``time.thread_time``: the machine is shared) and wall time (:class:`_StepTimes`). The whole
path, not a window of it: the model is linearised anew at ~1/3 of its steps, and on the arc
the contouring weights turn at every step (P built anew, OSQP refactors), which the first
seconds of the follow phase do not show. Rows:

- the whole MPC step (linearisation when due + building the QP + the QP + the answer
  check), with the persistent OSQP problem (set up once, updated in place,
  warm-started): median, p99, and the share and median/p99 of its three kinds of step
  (plain, P built anew, linearised anew); targets (issue 13): median < 0.5 ms, p99 < 2 ms;
  the loop's ``MPC.prepare`` between steps (after send: the next step's model evaluations that
  need no new reading) is timed apart and given beside it;
- the filter step of the same run (encoder prediction + camera updates), split by whether
  a camera sample came with it; target (issue 15): the stage's p99 < 2 ms;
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

from ..api import closed_loop  # (bench/control.py is imported only when its section runs)
from ..description import load_description
from ..loop import mpc_settings_for
from ..model import build_model
from ..estimation import TipEstimator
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


class _StepTimes:
    """Every ``MPC.step`` and ``TipEstimator.step`` of a closed-loop run timed where the loop calls
    them (``perf_counter`` wall and ``thread_time`` CPU around the call; the methods are wrapped at
    class level while the context is open and restored after it). Each MPC step is classed by
    what it did: ``relinearised`` (the model linearised anew: :attr:`MPC.counts` "linearisations"),
    ``rebuilt P`` (the standing linearisation, but a new P: the contouring weights turned,
    "P_builds") or ``plain`` (the same P and A: OSQP keeps its factorisation); each filter step by
    whether a camera sample arrived with it."""

    KINDS = ("plain", "rebuilt P", "relinearised")

    def __init__(self):
        self.mpc: list[tuple[float, float, int]] = []  # (wall s, CPU s, kind index)
        self.est: list[tuple[float, float, bool]] = []  # (wall s, CPU s, camera sample(s) this step)
        self.prepare: list[tuple[float, float]] = []  # (wall s, CPU s) of each MPC.prepare between steps
        self.est_prepare: list[float] = []  # CPU s of each TipEstimator.prepare between steps

    def __enter__(self):
        self._orig = MPC.step, TipEstimator.step, MPC.prepare, TipEstimator.prepare
        mpc_step, est_step, mpc_prepare, est_prepare = self._orig
        log_mpc, log_est, log_prep = self.mpc.append, self.est.append, self.prepare.append
        clock, cpu = time.perf_counter, time.thread_time

        def timed_mpc(mpc, **kw):
            n_lin, n_p = mpc.counts["linearisations"], mpc.counts["P_builds"]
            c0, t0 = cpu(), clock()
            out = mpc_step(mpc, **kw)
            t1, c1 = clock(), cpu()
            log_mpc((t1 - t0, c1 - c0, 2 if mpc.counts["linearisations"] > n_lin else int(mpc.counts["P_builds"] > n_p)))
            return out

        def timed_est(est, encoder, camera):
            c0, t0 = cpu(), clock()
            out = est_step(est, encoder, camera)
            t1, c1 = clock(), cpu()
            log_est((t1 - t0, c1 - c0, bool(camera)))
            return out

        def timed_prepare(mpc):
            c0, t0 = cpu(), clock()
            mpc_prepare(mpc)
            t1, c1 = clock(), cpu()
            log_prep((t1 - t0, c1 - c0))

        def timed_est_prepare(est):
            c0 = cpu()
            est_prepare(est)
            self.est_prepare.append(cpu() - c0)

        MPC.step, TipEstimator.step, MPC.prepare, TipEstimator.prepare = timed_mpc, timed_est, timed_prepare, timed_est_prepare
        return self

    def __exit__(self, *exc):
        MPC.step, TipEstimator.step, MPC.prepare, TipEstimator.prepare = self._orig
        return None


def _split(values_s: np.ndarray, groups: np.ndarray, names) -> str:
    """'name share % median/p99 ms' of each group of step times (CPU)."""
    parts = []
    for k, name in enumerate(names):
        v = values_s[groups == k] * 1e3
        if v.size:
            parts.append(f"{name} {100.0 * v.size / values_s.size:.1f} % {np.median(v):.3f}/{np.percentile(v, 99):.3f}")
    return "; ".join(parts)


def _closed_loop_rows(model, plan, task, rate_hz: float, duration_s: float | None, what: str) -> list[Row]:
    """The MPC step and the filter step as the closed loop runs them: the paper path followed on the
    default plant (simulated time, not recorded), every step timed inside the loop (:class:`_StepTimes`)."""
    c0 = time.process_time()
    with _StepTimes() as log:
        res = closed_loop(model, plan, task=task, record=False, control_rate_hz=rate_hz, duration_s=duration_s)
    cpu_run = time.process_time() - c0
    m, e = np.array(log.mpc), np.array(log.est)
    pr = np.array(log.prepare).reshape(-1, 2)
    ep = np.array(log.est_prepare)
    kind, cam = m[:, 2].astype(int), e[:, 2].astype(int)
    score = res.path_score
    load = os.getloadavg()
    where = (f"{what} at {rate_hz:g} Hz on the default plant ({len(m)} steps, simulated time; run {cpu_run:.0f} s CPU, "
             f"load {load[0]:.1f}/{load[1]:.1f}" + (f"; peak {score.centre_max_mm:.3f} mm, {score.inside_pct:.2f} % inside"
                                                    if score is not None else "") + ")")
    p99 = lambda v: float(np.percentile(v, 99) * 1e3)  # noqa: E731
    qp = np.asarray(res.run.qp_time_s)
    rows = [
        timing_row(SECTION, f"MPC step in the closed loop, {rate_hz:g} Hz, CPU", m[:, 1], "ms",
                   note=f"{where}; target median < 0.5 ms, p99 < 2 ms (issue 13): p99 {p99(m[:, 1]):.3f} ms; "
                        f"plain / rebuilt P / relinearised share, CPU median/p99 ms: {_split(m[:, 1], kind, _StepTimes.KINDS)}; "
                        f"wall median {np.median(m[:, 0]) * 1e3:.3f}, p99 {p99(m[:, 0]):.3f} ms; "
                        f"QP (OSQP's update + solve, wall) median {np.median(qp) * 1e3:.3f} ms; "
                        + (f"MPC.prepare between steps (the next step's evaluations that need no reading, after send; "
                           f"not in the step) CPU median {np.median(pr[:, 1]) * 1e3:.3f}, p99 {p99(pr[:, 1]):.3f} ms, "
                           f"mean {np.mean(pr[:, 1]) * 1e3:.3f} ms" if len(pr) else "no MPC.prepare"),
                   extra={"p99_ms": p99(m[:, 1]), "wall_median_ms": float(np.median(m[:, 0]) * 1e3),
                          "wall_p99_ms": p99(m[:, 0]), "steps": int(len(m)), "run_cpu_s": cpu_run,
                          "load_average": load[0],
                          "prepare_median_ms": float(np.median(pr[:, 1]) * 1e3) if len(pr) else None,
                          "prepare_p99_ms": p99(pr[:, 1]) if len(pr) else None,
                          **{f"{n.replace(' ', '_')}_share": float(np.mean(kind == k))
                             for k, n in enumerate(_StepTimes.KINDS)}}),
        timing_row(SECTION, f"filter step in the closed loop, {rate_hz:g} Hz, CPU", e[:, 1], "ms",
                   note=f"the same run; p99 {p99(e[:, 1]):.3f} ms; without / with a camera sample, CPU median/p99 ms: "
                        f"{_split(e[:, 1], cam, ('no sample', 'camera'))}; wall median "
                        f"{np.median(e[:, 0]) * 1e3:.3f}, p99 {p99(e[:, 0]):.3f} ms"
                        + (f"; TipEstimator.prepare between steps (after send; not in the step) CPU median "
                           f"{np.median(ep) * 1e3:.3f}, p99 {p99(ep):.3f} ms" if len(ep) else "; no TipEstimator.prepare"),
                   extra={"p99_ms": p99(e[:, 1]), "wall_p99_ms": p99(e[:, 0]), "camera_share": float(np.mean(cam))}),
    ]
    return rows


_PLANNED = re.compile(r"trajectory written ([0-9.]+) s CPU.*then the plot ([0-9.]+) s CPU")


def _cold_plan_rows(reps: int) -> list[Row]:
    """``tdscr plan planners/paper_path.toml`` as a user runs it, in a new process each time: the whole
    command's wall and CPU time (imports, model, plan, CSV, PNG) and, as the command reports them,
    its CPU time until the trajectory is written and the plot's after it. With the on-disk caches
    warm (an untimed run first: the model's Functions, the compiled IK, linearisation and fk), and
    with the Function cache off (TDSCR_FUNCTION_CACHE=0: every Function built, as before the cache;
    the compiled IK and linearisation found by their content, fk in the CasADi VM). CPU time, with
    the load average while timed beside it (other work on the machine inflates CPU time too)."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-c", "import sys; from tdscr_ctrl.cli import main; sys.exit(main(sys.argv[1:]))",
               "plan", str(ROOT / "planners" / "paper_path.toml"), "--out", f"{tmp}/plan.csv", "--quiet"]
        subprocess.run(cmd, check=True, capture_output=True)  # fills the caches
        for label, env in (("warm disk cache", {}), ("Function cache off", {"TDSCR_FUNCTION_CACHE": "0"})):
            times, cpu, planned, plot = [], [], [], []
            load0 = os.getloadavg()[0]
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
                note=f"imports, model, IK, optimisation, CSV; target < 3 s (issue 13); min {np.min(planned):.2f} s; "
                     f"then the plot {np.median(plot):.2f} s CPU; whole command {np.median(times):.2f} s wall, "
                     f"{np.median(cpu):.2f} s CPU (user + sys); load average {load0:.1f} -> {os.getloadavg()[0]:.1f} "
                     f"on {os.cpu_count()} cores",
                extra={"min_s": float(np.min(planned)), "load_avg": [load0, os.getloadavg()[0]]}))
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

    # the MPC step and the filter step inside the closed loop along the whole paper path, CPU time (also
    # --quick: a shorter stretch is not representative, the contouring weights turn on the arc at its
    # end); the full bench also at 1 kHz
    for rate in ((250.0,) if quick else (250.0, 1000.0)):
        rows += _closed_loop_rows(model, plan, task, rate, None, "the whole paper path")
    n_states = 60 if quick else 300
    mpc = MPC(model, mpc_settings_for(task), control_rate_hz=1000.0)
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
