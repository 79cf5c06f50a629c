"""A run's task report: its phases, the task's own scores per phase, its targets met or not, its alarms.

``tdscr follow`` and ``tdscr poses`` build a :class:`TaskReport` when a run ends, print it and
write it into the run's recording (``/run/report``, JSON); ``tdscr inspect`` reads it back
(:meth:`TaskReport.from_dict`) and prints the same lines and the same one-line verdict.

Scores come from the task's scorer (:mod:`tdscr_ctrl.scoring`, the tasks' own ``results``);
this module only names them, attaches the phase they cover and checks them against the
targets: the task kind's defaults (:data:`DEFAULT_TARGETS`), replaced per figure by the task
file's ``[targets]`` table (``centre_max_mm = "< 0.3"``; operators ``<``, ``<=``, ``>``, ``>=``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from .description import read_toml
from .tasks.aortic_arch import ArchTask
from .tasks.path import PathTask
from .tasks.pose_set import PoseSet
from .tasks.rings import RingsTask
from .tasks.targets import TARGET_RE, parse_targets

REPORT_SCHEMA = "tdscr-task-report/1"
_OPS = {"<": lambda v, x: v < x, "<=": lambda v, x: v <= x, ">": lambda v, x: v > x, ">=": lambda v, x: v >= x}
_NEGATION = {"<": ">=", "<=": ">", ">": "<=", ">=": "<"}

#: the targets of each task kind (figure key -> "op limit"); "all" as a limit: every ring / branch
DEFAULT_TARGETS: dict[str, dict[str, str]] = {
    "path": {"inside_pct": ">= 100", "centre_max_mm": "< 0.5"},  # ours: 100 % inside, < 0.5 mm off the centre line
    "rings": {"rings_passed": ">= all"},
    "aortic_arch": {"branches_entered": ">= all"},
    "pose_set": {"pos_mae_mm": "< 0.2", "ori_mae_deg": "< 0.5"},  # ours, closed loop (paper Table I: 0.2 / 0.5)
}


@dataclass(frozen=True)
class Score:
    """One figure of a run: ``value`` in ``unit``, over the steps of ``phase`` (a phase name or a description)."""

    key: str
    label: str
    value: float
    unit: str
    phase: str

    def text(self) -> str:
        return f"{self.label} {_num(self.value)}{_unit(self.unit)}"


@dataclass(frozen=True)
class Target:
    """``key op limit``: the score ``key`` must satisfy it (a NaN or missing score does not)."""

    key: str
    op: str
    limit: float

    def met(self, value: float | None) -> bool:
        return value is not None and math.isfinite(value) and bool(_OPS[self.op](value, self.limit))


@dataclass(frozen=True)
class Check:
    target: Target
    score: Score | None
    met: bool

    def text(self) -> str:
        """``max distance to the centre line 0.596 mm >= 0.5 mm`` (the relation that holds)."""
        t, s = self.target, self.score
        if s is None:
            return f"{t.key}: no such figure in this run (target {t.op} {_num(t.limit)})"
        op = t.op if self.met else _NEGATION[t.op]
        if not math.isfinite(s.value):
            return f"{s.label}: n/a (target {t.op} {_num(t.limit)}{_unit(s.unit)})"
        return f"{s.label} {_num(s.value)}{_unit(s.unit)} {op} {_num(t.limit)}{_unit(s.unit)} ({s.phase})"


@dataclass(frozen=True)
class Verdict:
    checks: tuple[Check, ...]

    @property
    def met(self) -> int:
        return sum(c.met for c in self.checks)

    @property
    def ok(self) -> bool:
        return all(c.met for c in self.checks)

    def line(self) -> str:
        """``targets: 2 of 2 met`` or ``NOT MET: <each missed target>`` (``targets: none for this run`` without any)."""
        if not self.checks:
            return "targets: none for this run"
        if self.ok:
            return f"targets: {self.met} of {len(self.checks)} met"
        return "NOT MET: " + "; ".join(c.text() for c in self.checks if not c.met) + \
            f" ({self.met} of {len(self.checks)} targets met)"


@dataclass(frozen=True)
class Phase:
    """A run of consecutive steps with one trajectory phase: steps ``first_step..last_step``, times in s."""

    name: str
    first_step: int
    last_step: int
    t0_s: float
    t1_s: float

    @property
    def steps(self) -> int:
        return self.last_step - self.first_step + 1


@dataclass(frozen=True)
class TaskReport:
    """Everything a run says about its task; ``lines`` are the result lines the command printed."""

    task: dict
    phases: tuple[Phase, ...]
    scores: tuple[Score, ...]
    verdict: Verdict
    alarms: tuple[str, ...]
    lines: tuple[str, ...]

    def alarm_lines(self, most: int = 5) -> tuple[str, ...]:
        """``alarms: N`` and the first ``most`` of them (none without alarms)."""
        if not self.alarms:
            return ()
        more = (f"  ... {len(self.alarms) - most} more (in the recording: /log/alarm)",) if len(self.alarms) > most else ()
        return (f"alarms: {len(self.alarms)}", *(f"  {a}" for a in self.alarms[:most]), *more)

    def format(self) -> str:
        return "\n".join([*self.lines, *self.alarm_lines(), self.verdict.line()])

    def score(self, key: str) -> Score | None:
        return next((s for s in self.scores if s.key == key), None)

    def to_dict(self) -> dict:
        return {
            "schema": REPORT_SCHEMA, "task": self.task,
            "phases": [asdict(p) for p in self.phases],
            "scores": [asdict(s) for s in self.scores],
            "targets": [{**asdict(c.target), "met": c.met} for c in self.verdict.checks],
            "verdict": {"line": self.verdict.line(), "met": self.verdict.met, "total": len(self.verdict.checks),
                        "ok": self.verdict.ok},
            "alarms": list(self.alarms), "lines": list(self.lines),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "TaskReport":
        scores = tuple(Score(**{f.name: s[f.name] for f in fields(Score)}) for s in d["scores"])
        by_key = {s.key: s for s in scores}
        checks = tuple(Check(Target(t["key"], t["op"], float(t["limit"])), by_key.get(t["key"]), bool(t["met"]))
                       for t in d["targets"])
        return cls(task=dict(d["task"]), phases=tuple(Phase(**p) for p in d["phases"]), scores=scores,
                   verdict=Verdict(checks), alarms=tuple(d.get("alarms", ())), lines=tuple(d["lines"]))


def _num(v: float) -> str:
    if not math.isfinite(v):
        return "n/a"
    if float(v).is_integer() and abs(v) < 1e6:
        return f"{int(v)}"
    return f"{v:.3f}" if abs(v) >= 0.01 else f"{v:.3g}"


def _unit(u: str) -> str:
    return "" if not u else (f" {u}" if u != "%" else " %")


# --- targets ---------------------------------------------------------------------------------
def task_targets(kind: str, source: str | Path | None) -> dict[str, str]:
    """The targets of a task: its kind's defaults, updated by its file's ``[targets]`` table."""
    out = dict(DEFAULT_TARGETS.get(kind, {}))
    if source and Path(source).is_file():
        data = read_toml(Path(source), "task file")
        if "targets" in data:
            out.update(parse_targets(data["targets"], f"{source}: [targets]"))
    return out


def check(scores: tuple[Score, ...], targets: dict[str, str], counts: dict[str, int] | None = None) -> Verdict:
    """Check ``scores`` against ``targets``; a limit ``all`` is ``counts[key]`` (e.g. the number of rings)."""
    by_key = {s.key: s for s in scores}
    out = []
    for key, spec in targets.items():
        op, lim = TARGET_RE.match(spec).groups()
        limit = float((counts or {}).get(key, math.nan)) if lim == "all" else float(lim)
        s = by_key.get(key)
        t = Target(key, op, limit)
        out.append(Check(t, s, t.met(None if s is None else s.value)))
    return Verdict(tuple(out))


# --- phases and scores of the task kinds ---------------------------------------------------------
def phases_of(phase_per_step, t_s) -> tuple[Phase, ...]:
    """Consecutive runs of one phase name over the steps (step k = index k)."""
    names = list(phase_per_step)
    t = np.asarray(t_s, dtype=float)
    out, start = [], 0
    for k in range(1, len(names) + 1):
        if k == len(names) or names[k] != names[start]:
            out.append(Phase(str(names[start]), start, k - 1, float(t[start]), float(t[k - 1])))
            start = k
    return tuple(out)


def _unit_of(name: str) -> str:
    for suffix, unit in (("_pct", "%"), ("_mm", "mm"), ("_deg", "deg"), ("_s", "s")):
        if name.endswith(suffix):
            return unit
    return "samples" if name.endswith("samples") else ""


_PATH_LABELS = {
    "samples": "tip samples", "inside_pct": "inside the corridor", "outside_samples": "samples outside",
    "outside_mae_mm": "beyond the edge MAE", "outside_max_mm": "beyond the edge max",
    "outside_centre_mae_mm": "outside samples' distance to the centre line MAE",
    "centre_mae_mm": "distance to the centre line MAE", "centre_max_mm": "max distance to the centre line",
    "heading_mae_deg": "heading error MAE", "heading_max_deg": "heading error max",
    "heading_rms_deg": "heading error RMS",
}


def path_scores(path_score, phase: str = "follow") -> tuple[Score, ...]:
    """The fields of a :class:`tdscr_ctrl.tasks.path.PathScore` as scores of ``phase``."""
    if path_score is None:
        return ()
    return tuple(Score(f.name, _PATH_LABELS.get(f.name, f.name.replace("_", " ")), float(getattr(path_score, f.name)),
                       _unit_of(f.name), phase) for f in fields(path_score))


def count_scores(results: list[dict], key: str, flag: str, label: str, unit: str, phase: str) -> tuple[Score, ...]:
    """``key`` = how many of ``results`` have ``flag`` (rings passed, branches entered)."""
    n = sum(bool(r[flag]) for r in results)
    return (Score(key, label, float(n), unit, phase),)


def task_report(task, scorer, run, *, lines: list[str], extra_scores: tuple[Score, ...] = (),
                alarms: tuple[str, ...] = ()) -> TaskReport:
    """The report of a followed task (path, rings, aortic arch) from its scorer and the finished loop run."""
    kind = _kind(task)
    phases = phases_of(run.phase, run.t_s)
    counts: dict[str, int] = {}
    details: dict = {}
    if kind == "path":
        scores = path_scores(scorer.score(run))
    elif kind == "rings":
        res = scorer.results(run)
        scores = count_scores(res, "rings_passed", "passed", "rings passed", "", "whole run")
        counts["rings_passed"] = len(res)
        details["rings"] = res
    elif kind == "aortic_arch":
        res = scorer.results(run)
        scores = count_scores(res, "branches_entered", "entered", "branches entered", "", "whole run")
        counts["branches_entered"] = len(res)
        details["branches"] = res
    else:
        scores = ()
    scores = tuple(scores) + tuple(extra_scores)
    verdict = check(scores, task_targets(kind, getattr(task, "source", None)), counts)
    info = {"kind": kind, "name": getattr(task, "name", ""), "source": str(getattr(task, "source", "")), **details}
    return TaskReport(info, phases, scores, verdict, tuple(alarms), tuple(lines))


def pose_report(task, name: str, ex_mm, ep_deg, poses, *, phase: str, lines: list[str], phases=(),
                alarms: tuple[str, ...] = (), targets: bool = True) -> TaskReport:
    """The report of a pose-grid run: MAE / max over the poses and each pose's errors (|dx| mm, |dphi| deg)."""
    ex, ep = np.asarray(ex_mm, float), np.asarray(ep_deg, float)
    scores = [Score("pos_mae_mm", "position MAE", float(ex.mean()) if ex.size else math.nan, "mm", phase),
              Score("pos_max_mm", "position max", float(ex.max()) if ex.size else math.nan, "mm", phase),
              Score("ori_mae_deg", "orientation MAE", float(ep.mean()) if ep.size else math.nan, "deg", phase),
              Score("ori_max_deg", "orientation max", float(ep.max()) if ep.size else math.nan, "deg", phase)]
    for i, ((x, phi), a, b) in enumerate(zip(poses, ex, ep), start=1):
        scores.append(Score(f"pose{i}_pos_err_mm", f"pose {i} (x {x:g} mm, phi {phi:g} deg) position error",
                            float(a), "mm", phase))
        scores.append(Score(f"pose{i}_ori_err_deg", f"pose {i} (x {x:g} mm, phi {phi:g} deg) orientation error",
                            float(b), "deg", phase))
    tg = task_targets("pose_set", getattr(task, "source", None)) if targets else {}
    verdict = check(tuple(scores), tg)
    info = {"kind": "pose_set", "name": name, "source": str(getattr(task, "source", ""))}
    return TaskReport(info, tuple(phases), tuple(scores), verdict, tuple(alarms), tuple(lines))


def _kind(task) -> str:
    for cls, kind in ((PathTask, "path"), (RingsTask, "rings"), (ArchTask, "aortic_arch"), (PoseSet, "pose_set")):
        if isinstance(task, cls):
            return kind
    return getattr(task, "kind", type(task).__name__)


def alarms_of(run) -> tuple[str, ...]:
    """The alarms a loop run raised (``LoopRun.alarms``: (step, text) pairs), as ``step k: text``."""
    a = getattr(run, "alarms", None)
    if a is None:
        a = getattr(getattr(run, "timing", None), "alarms", None)
    return tuple(f"step {x[0]}: {x[1]}" if isinstance(x, (tuple, list)) and len(x) == 2 else str(x)
                 for x in (a or ()))
