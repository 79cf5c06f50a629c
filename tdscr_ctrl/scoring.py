"""Scoring a closed-loop run on the simulation's TRUE tip: per task kind, and at pose dwells.

A scorer has ``step(t_s, truth_world) -> (tip error mm, heading error deg, inside)`` (the
record's error fields, per control step), ``static() -> dict`` (what the recording logs
once about the task) and ``report(run) -> list[str]`` (the lines ``tdscr follow``
prints). :func:`task_scorer` picks the scorer of a task kind; :func:`dwell_errors` scores
pose targets (``tdscr poses``, :func:`tdscr_ctrl.api.closed_loop` on IK targets).
World plane: x_mm, z_mm = y + ins, phi_deg (:func:`tdscr_ctrl.loop.world_from_base`).
"""

from __future__ import annotations

import numpy as np

from .conventions import wrap_deg
from .errors import InputError
from .tasks.aortic_arch import ArchScorer, ArchTask
from .tasks.path import PathTask, points_in_polygon, score_path
from .tasks.rings import RingsScorer, RingsTask
from .trajopt import TrajoptSettings
from .verdict import task_targets

#: the paper's operator result on the path (Fig. 10), printed beside ours
PAPER_PATH_LINE = "paper (operator, Fig. 10): 78.2 % inside, outside MAE 1.15 mm, max 2.96 mm"


SCORED_KINDS = (PathTask, RingsTask, ArchTask)  #: the task kinds :func:`task_scorer` scores


def task_scorer(task):
    """The scorer of a task kind (path, rings, aortic arch); InputError for any other kind."""
    if isinstance(task, PathTask):
        return PathScorer(task)
    if isinstance(task, RingsTask):
        return RingsScorer(task)
    if isinstance(task, ArchTask):
        return ArchScorer(task)
    raise InputError(f"tasks of kind {getattr(task, 'kind', type(task).__name__)!r} are not scored along a path "
                     "(pose targets are scored at their dwells: scoring.dwell_errors)")


class PathScorer:
    """Scores a path run: per step (distance to the centre line, heading error, inside) and over the follow phase."""

    def __init__(self, task: PathTask):
        self.task = task
        self.blend_mm = TrajoptSettings().corner_blend_mm  # the heading reference the plan was made with
        self._poly = task.corridor_polygon()

    def step(self, t_s: float, truth_world: np.ndarray):
        xz = truth_world[None, :2]
        if not np.all(np.isfinite(xz)):
            return None, None, None
        d, s = self.task.nearest(xz)
        h = float(self.task.heading_reference(s, self.blend_mm)[0])
        he = float(wrap_deg(truth_world[2] - h))
        return float(d[0]), he, bool(points_in_polygon(xz, self._poly)[0])

    def step_many(self, t_s, truth_world) -> list[tuple]:
        """:meth:`step` of n steps at once (``truth_world`` (n, 3)): a (tip error mm, heading error deg,
        inside) per step, (None, None, None) where the truth is not finite. The recording writer
        scores a batch of steps with it (rig/writer_process.py)."""
        tw = np.asarray(truth_world, dtype=float).reshape(-1, 3)
        ok = np.all(np.isfinite(tw[:, :2]), axis=1)
        out: list[tuple] = [(None, None, None)] * len(tw)
        if ok.any():
            xz = tw[ok, :2]
            d, s = self.task.nearest(xz)
            he = wrap_deg(tw[ok, 2] - self.task.heading_reference(s, self.blend_mm))
            inside = points_in_polygon(xz, self._poly)
            for i, k in enumerate(np.flatnonzero(ok)):
                out[k] = (float(d[i]), float(he[i]), bool(inside[i]))
        return out

    def static(self) -> dict:
        c = self.task.centre_line(1.0)
        return {"task": {"kind": "path", "name": self.task.name, "source": self.task.source,
                         "length_mm": self.task.length_mm, "corridor_width_mm": self.task.corridor_width_mm,
                         "speed_mm_s": self.task.speed_mm_s, "layout": self.task.layout},
                "reference_path_mm": c, "corridor_mm": self.task.half_width_mm}

    def score(self, run):
        """:class:`tdscr_ctrl.tasks.path.PathScore` of the follow phase, or None when no step of it ran."""
        fol = np.array([p == "follow" for p in run.phase], dtype=bool)
        if not fol.any():
            return None
        tw = np.asarray(run.truth_world)[fol]
        return score_path(self.task, tw[:, :2], tw[:, 2], self.blend_mm)

    def report(self, run) -> list[str]:
        sc = self.score(run)
        if sc is None:
            return ["no step of the follow phase ran (the run was cut short?)"]
        t = np.asarray(run.t_s)[np.array([p == "follow" for p in run.phase], dtype=bool)]
        lines = [f"follow phase: {t.size} control steps, {float(t[-1] - t[0]):.1f} s"]
        lines += sc.lines()
        targets = ", ".join(f"{k} {v}" for k, v in task_targets("path", self.task.source).items())
        lines.append(f"{PAPER_PATH_LINE}; targets here (follow phase): {targets}")
        return lines

    def plot(self, run, out_png):
        """The true tip in the corridor, and its distance to the centre line / heading error along the path."""
        import matplotlib  # optional for scoring: only plots need it

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fol = np.array([p == "follow" for p in run.phase], dtype=bool)
        tw = np.asarray(run.truth_world)
        d, s = self.task.nearest(tw[fol, :2])
        href = self.task.heading_reference(s, self.blend_mm)
        fig, ax = plt.subplots(1, 2, figsize=(14, 5.5))
        poly = self.task.corridor_polygon()
        ax[0].fill(poly[:, 0], poly[:, 1], color="0.85", label=f"corridor {self.task.corridor_width_mm:g} mm")
        c = self.task.centre_line()
        ax[0].plot(c[:, 0], c[:, 1], "k-", lw=0.6, label="centre line")
        ax[0].plot(tw[fol, 0], tw[fol, 1], "r-", lw=0.8, label="true tip (follow phase)")
        ax[0].set_aspect("equal")
        ax[0].set_xlabel("x (mm)")
        ax[0].set_ylabel("z = y + ins (mm)")
        ax[0].legend(fontsize=8)
        ax[0].set_title(f"{self.task.name}: closed loop on the simulated plant")
        ax[1].plot(s, d, "r-", lw=0.8, label="distance to the centre line (mm)")
        ax[1].axhline(self.task.half_width_mm, color="k", ls="--", lw=0.8, label="corridor edge")
        target = task_targets("path", self.task.source).get("centre_max_mm")  # e.g. "< 0.5"
        if target:
            limit_mm = float(target.lstrip("<>= "))
            ax[1].axhline(limit_mm, color="tab:green", ls=":", lw=0.8, label=f"target: centre line {target} mm")
        ax2 = ax[1].twinx()
        ax2.plot(s, wrap_deg(tw[fol, 2] - href), color="tab:blue", lw=0.6, alpha=0.7)
        ax2.set_ylabel("heading error (deg)", color="tab:blue")
        ax[1].set_xlabel("arc length s (mm)")
        ax[1].set_ylabel("mm")
        ax[1].legend(fontsize=8, loc="upper left")
        fig.tight_layout()
        fig.savefig(out_png, dpi=110)
        plt.close(fig)
        return out_png


def dwell_errors(t_s, truth_world, dwells, targets, average_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean true tip over the last ``average_s`` of each dwell vs its target: lateral |dx| (mm), |dphi| (deg).

    ``dwells``: (start, end) times (s) of each dwell; ``targets``: (x_mm, phi_deg) per dwell.
    A dwell with no step in its averaging window (a run cut short) is left out.
    """
    t = np.asarray(t_s, dtype=float)
    tw = np.asarray(truth_world, dtype=float)
    ex, ep = [], []
    for (_, end), (x_t, phi_t) in zip(dwells, targets):
        m = (t >= end - average_s) & (t < end)
        if not m.any():
            continue
        pose = tw[m].mean(axis=0)
        ex.append(abs(pose[0] - x_t))
        ep.append(abs(float(wrap_deg(pose[2] - phi_t))))
    return np.array(ex), np.array(ep)


def run_dwell_spans(t_s, phase) -> list[tuple[float, float]]:
    """(start, end) times (s) of the dwells of a run along a pose trajectory, in the run's own time:
    the steps whose phase is ``pose<i> dwell`` (a supervisor that slows the reference stretches them),
    end = the last such step + one period. In pose order."""
    t = np.asarray(t_s, dtype=float)
    dt = float(t[1] - t[0]) if t.size > 1 else 0.0
    spans: dict[str, list[float]] = {}
    for ti, ph in zip(t, phase):
        if ph.endswith(" dwell"):
            spans.setdefault(ph, [ti, ti])[1] = ti
    return [(a, b + dt) for a, b in spans.values()]

