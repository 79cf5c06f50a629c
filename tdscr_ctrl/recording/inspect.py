"""Summary of a recorded run (task report, tracking per phase, solver, camera, safety) and CSV export.

The task report (its scores per phase, targets and verdict) is the one the command wrote
into the recording when the run ended (``/run/report``, :mod:`tdscr_ctrl.verdict`); every
other number is computed here from the arrays read back from the recording
(:func:`read.read_run`), over all steps and per phase of the report; :meth:`RunSummary.format`
prints them, :meth:`RunSummary.to_dict` gives them to machines.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..conventions import wrap_deg
from ..data import write_measured
from ..verdict import TaskReport
from .read import RunData, measured_data


@dataclass(frozen=True)
class ErrorStats:
    """Statistics of an error's magnitude over the steps that have it."""

    n: int
    mae: float  # mean |e|
    max: float  # max |e|
    p95: float  # 95th percentile of |e|
    rms: float

    @classmethod
    def of(cls, values: np.ndarray) -> "ErrorStats | None":
        a = np.abs(np.asarray(values, float))
        a = a[np.isfinite(a)]
        if a.size == 0:
            return None
        return cls(int(a.size), float(a.mean()), float(a.max()), float(np.percentile(a, 95)), float(np.sqrt(np.mean(a**2))))


@dataclass(frozen=True)
class PhaseStats:
    """The per-step error streams over the steps of one phase name (all its stretches together)."""

    name: str
    steps: int
    t0_s: float
    t1_s: float
    tip_error_mm: ErrorStats | None
    heading_error_deg: ErrorStats | None
    inside_corridor_pct: float | None

    def line(self) -> str:
        f = lambda v, d=3: "-" if v is None else f"{v:.{d}f}"  # noqa: E731
        parts = [f"  {self.name:<12} {self.steps:>6} steps  {self.t0_s:7.2f}-{self.t1_s:7.2f} s"]
        if self.tip_error_mm is not None:
            parts.append(f"tip error MAE {f(self.tip_error_mm.mae)} mm, max {f(self.tip_error_mm.max)} mm")
        if self.heading_error_deg is not None:
            parts.append(f"heading MAE {f(self.heading_error_deg.mae, 2)} deg, max {f(self.heading_error_deg.max, 2)} deg")
        if self.inside_corridor_pct is not None:
            parts.append(f"inside corridor {self.inside_corridor_pct:.2f} %")
        return "  ".join(parts)


@dataclass(frozen=True)
class RunSummary:
    path: str
    task_name: str
    status: str
    steps: int
    duration_s: float
    dt_s: float  # median step period (sim time)
    tip_error_mm: ErrorStats | None
    heading_error_deg: ErrorStats | None
    inside_corridor_pct: float | None  # None: the run has no corridor samples
    corridor_mm: float | None
    estimate_error_mm: ErrorStats | None  # |estimate - truth| in x, y (simulation)
    estimate_heading_error_deg: ErrorStats | None
    solver_steps: int
    solver_step_ms: tuple[float, float] | None  # (median, p95)
    solver_qp_ms: tuple[float, float] | None
    solver_iterations: tuple[float, int] | None  # (median, max)
    solver_status: dict[str, int]
    holds: int  # solver statuses "hold:..."
    camera_samples: int
    camera_valid: int
    camera_dropouts: int  # invalid frames (valid=False) among the samples
    camera_used: int  # the estimator's counters, summed over the steps
    camera_rejected: int
    estimate_not_ok: int
    estimate_steps: int
    safety_clipped_steps: int
    safety_clipped: dict[str, int]  # limit name -> steps where it was active
    safety_refused_steps: int
    safety_refused: dict[str, int]  # reason -> steps
    notes: tuple[str, ...]
    report: object = None  # tdscr_ctrl.verdict.TaskReport written by the command, None: not in the recording
    phases: tuple[PhaseStats, ...] = ()  # the streams per phase of the report
    task_kind: str = ""  # /settings/task kind ("path", "excitation", ...)

    def verdict_line(self) -> str:
        if self.report is None and self.task_kind in ("path", "rings", "aortic_arch", "pose_set", ""):
            return "targets: not recorded (no task report in this recording: an older or interrupted run)"
        if self.report is None:
            return f"targets: none for this run ({self.task_kind} runs have no task targets)"
        return self.report.verdict.line()

    def to_dict(self) -> dict:
        d = asdict(self)
        d["report"] = None if self.report is None else self.report.to_dict()
        d["verdict"] = self.verdict_line()
        return d

    def format(self) -> str:
        f = lambda v, d=3: "-" if v is None else f"{v:.{d}f}"  # noqa: E731

        def err(name: str, s: ErrorStats | None, unit: str) -> str:
            if s is None:
                return f"  {name:<22} (none)"
            return (f"  {name:<22} MAE {f(s.mae)} {unit}  max {f(s.max)}  p95 {f(s.p95)}  rms {f(s.rms)}  "
                    f"(n={s.n})")

        lines = [
            f"run      {self.path}",
            f"task     {self.task_name or '-'}   ended: {self.status}",
            f"steps    {self.steps}   duration {f(self.duration_s)} s   step {f(self.dt_s * 1e3, 2)} ms",
        ]
        if self.report is not None:
            lines.append("-- task report, as the run's command printed it (from /run/report) --")
            lines += list(self.report.lines) + list(self.report.alarm_lines())
            lines.append("-- the per-step streams, per phase --")
            scored = [p for p in self.phases if p.tip_error_mm or p.heading_error_deg or p.inside_corridor_pct is not None]
            lines += [p.line() for p in scored] or [
                f"  {len(self.phases)} phases ({self.phases[0].name} .. {self.phases[-1].name}), no per-step task "
                "errors recorded: the task is scored as reported above"]
        uniq = list(dict.fromkeys(p.name for p in self.phases))
        names = (", ".join(uniq) if len(uniq) <= 6 else f"{len(uniq)} phases: {', '.join(uniq[:3])}, .., {uniq[-1]}") \
            if uniq else "phases not recorded"
        lines += [
            f"tracking over ALL {self.steps} steps ({names})",
            err("tip error", self.tip_error_mm, "mm"),
            err("heading error", self.heading_error_deg, "deg"),
        ]
        if self.inside_corridor_pct is not None:
            cw = f" (half-width {f(self.corridor_mm)} mm)" if self.corridor_mm is not None else ""
            lines.append(f"  inside corridor        {self.inside_corridor_pct:.1f} % of samples{cw}")
        if self.estimate_error_mm is not None:
            lines += ["estimation (estimate vs simulated truth)",
                      err("position", self.estimate_error_mm, "mm"),
                      err("heading", self.estimate_heading_error_deg, "deg")]
        lines.append("solver")
        if self.solver_steps:
            lines.append(f"  step time              median {f(self.solver_step_ms[0])} ms  p95 {f(self.solver_step_ms[1])} ms")
            lines.append(f"  QP time                median {f(self.solver_qp_ms[0])} ms  p95 {f(self.solver_qp_ms[1])} ms")
            lines.append(f"  iterations             median {self.solver_iterations[0]:g}  max {self.solver_iterations[1]}")
            st = ", ".join(f"{k}: {v}" for k, v in sorted(self.solver_status.items(), key=lambda kv: -kv[1]))
            lines.append(f"  status                 {st}   (holds: {self.holds})")
        else:
            lines.append("  (no solver data)")
        filt = (f"  used by the filter {self.camera_used}  rejected as outliers {self.camera_rejected}"
                if self.estimate_steps else "  (no estimator in this run)")
        lines += ["camera", f"  samples {self.camera_samples}  valid {self.camera_valid}  "
                            f"dropouts {self.camera_dropouts}" + filt]
        if self.estimate_not_ok:
            lines.append(f"  estimate not usable in {self.estimate_not_ok} steps")
        lines.append("safety")
        clip = ", ".join(f"{k}: {v}" for k, v in sorted(self.safety_clipped.items())) or "-"
        ref = ", ".join(f"{k}: {v}" for k, v in sorted(self.safety_refused.items())) or "-"
        lines.append(f"  clipped in {self.safety_clipped_steps} steps ({clip})")
        lines.append(f"  refused in {self.safety_refused_steps} steps ({ref})")
        lines += [f"note: {n}" for n in self.notes]
        lines.append(self.verdict_line())
        return "\n".join(lines)


def _median_p95(a: np.ndarray) -> tuple[float, float] | None:
    a = a[np.isfinite(a)]
    return None if a.size == 0 else (float(np.median(a)), float(np.percentile(a, 95)))


def _task_report(run: RunData):
    if run.report is None:
        return None

    return TaskReport.from_dict(run.report)


def phase_stats(run: RunData, report) -> tuple[PhaseStats, ...]:
    """The error streams per phase name of the report (steps first_step..last_step of each stretch)."""
    if report is None or not report.phases:
        return ()
    out = []
    for name in dict.fromkeys(p.name for p in report.phases):
        m = np.zeros(len(run), dtype=bool)
        for p in report.phases:
            if p.name == name:
                m |= (run.step >= p.first_step) & (run.step <= p.last_step)
        if not m.any():
            continue
        ins = m & run.has_inside_corridor
        out.append(PhaseStats(
            name=name, steps=int(m.sum()), t0_s=float(run.t_s[m][0]), t1_s=float(run.t_s[m][-1]),
            tip_error_mm=ErrorStats.of(run.tip_error_mm[m & run.has_tip_error]),
            heading_error_deg=ErrorStats.of(run.heading_error_deg[m & run.has_heading_error]),
            inside_corridor_pct=100.0 * float(np.mean(run.inside_corridor[ins])) if ins.any() else None,
        ))
    return tuple(out)


def summarize(run: RunData) -> RunSummary:
    """Compute the run's summary from its arrays (and read its task report)."""
    n = len(run)
    t = run.t_s
    duration = float(t[-1] - t[0]) if n > 1 else 0.0
    dt = float(np.median(np.diff(t))) if n > 1 else 0.0
    inside = (100.0 * float(np.mean(run.inside_corridor[run.has_inside_corridor]))
              if run.has_inside_corridor.any() else None)
    both = run.has_estimate & run.has_truth
    est_err = est_head = None
    if both.any():
        d = run.estimate_pose[both] - run.truth[both]
        est_err = ErrorStats.of(np.hypot(d[:, 0], d[:, 1]))
        est_head = ErrorStats.of(wrap_deg(d[:, 2]))
    sol = run.has_solver
    statuses = Counter(s for s, h in zip(run.solver_status, sol) if h)
    clipped = Counter(name for c in run.safety_clipped for name in c)
    refused = Counter(r for r in run.safety_refused if r)
    iters = run.solver_iterations[sol]
    report = _task_report(run)
    return RunSummary(
        path=str(run.path), task_name=run.task_name, status=run.status, steps=n, duration_s=duration, dt_s=dt,
        tip_error_mm=ErrorStats.of(run.tip_error_mm[run.has_tip_error]),
        heading_error_deg=ErrorStats.of(run.heading_error_deg[run.has_heading_error]),
        inside_corridor_pct=inside, corridor_mm=run.corridor_mm,
        estimate_error_mm=est_err, estimate_heading_error_deg=est_head,
        solver_steps=int(sol.sum()),
        solver_step_ms=_median_p95(run.solver_step_time_ms[sol]),
        solver_qp_ms=_median_p95(run.solver_qp_time_ms[sol]),
        solver_iterations=(float(np.median(iters)), int(iters.max())) if iters.size else None,
        solver_status=dict(statuses), holds=sum(v for k, v in statuses.items() if k.startswith("hold")),
        camera_samples=int(run.camera_step.size), camera_valid=int(run.camera_valid.sum()),
        camera_dropouts=int((~run.camera_valid).sum()),
        camera_used=int(run.camera_used[run.has_estimate].sum()),
        camera_rejected=int(run.camera_rejected[run.has_estimate].sum()),
        estimate_not_ok=int((run.has_estimate & ~run.estimate_ok).sum()), estimate_steps=int(run.has_estimate.sum()),
        safety_clipped_steps=sum(1 for c in run.safety_clipped if c), safety_clipped=dict(clipped),
        safety_refused_steps=sum(1 for r in run.safety_refused if r), safety_refused=dict(refused),
        notes=run.notes, report=report, phases=phase_stats(run, report),
        task_kind=str((run.task or {}).get("kind", "")),
    )


def export_csv(run: RunData | str | Path, out: str | Path) -> Path:
    """Write the run's measured data (CONVENTIONS format) to ``out``; returns the path."""
    return write_measured(out, measured_data(run), float_format="%.12g")
