"""Replay: feed a recording's raw sensor streams back through the estimator.

Per recorded step, in the loop's order: the encoder reading, then the camera samples
that arrived in that step (``RunData.camera_samples``), into ``estimator.step`` — what
the loop did. The model is rebuilt from the recorded description (TOML) with the
variant in the recorded filter (or controller) settings, default "improved", and the
recorded ``model_p`` when there is one. With the recorded settings the estimates come out
bit for bit as recorded (tests/test_replay.py); with other settings they show what those
settings would have done on the same data. The new recording copies every other stream
of the original and replaces the estimates.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Protocol, Sequence

import numpy as np
from tqdm import tqdm

from ..errors import DataError, InputError
from ..estimation import FilterSettings, TipEstimator, prepare_between_steps
from ..model import build_model
from ..signals import CameraSample, EncoderState, Estimate
from .read import RunData, read_run
from .sink import RunRecorder

DEFAULT_VARIANT = "improved"


class Estimator(Protocol):
    def step(self, encoder: EncoderState, camera: Sequence[CameraSample]) -> Estimate: ...


#: (run, filter settings dict) -> a fresh estimator
EstimatorFactory = Callable[[RunData, dict | None], Estimator]

_EST_FIELDS = ("pose", "std", "model_pose", "bias")
_EST_COUNTS = ("camera_used", "camera_rejected", "camera_dropouts")


@dataclass(frozen=True)
class ReplayResult:
    source: Path
    out: Path | None
    steps: int
    compared: int  # steps where both the recording and the replay have an estimate
    identical: bool  # every compared field bit for bit equal (float64 bits, counters, ok, t_s)
    max_abs_diff: dict  # field -> max |replayed - recorded| (per component for pose: x, y, phi)
    settings: dict | None
    overrides: dict
    estimates: tuple  # the replayed Estimate of every step

    def format(self) -> str:
        lines = [f"replayed {self.steps} steps of {self.source}"]
        if self.overrides:
            lines.append("settings changed: " + ", ".join(f"{k}={v!r}" for k, v in self.overrides.items()))
        if self.compared:
            verdict = "identical to the recording (bit for bit)" if self.identical else "differ from the recording"
            lines.append(f"estimates over {self.compared} steps {verdict}")
            for k, v in self.max_abs_diff.items():
                lines.append(f"  max |replayed - recorded| {k:<12} " + "  ".join(f"{x:.3g}" for x in np.atleast_1d(v)))
        else:
            lines.append("the recording has no estimates to compare with")
        if self.out is not None:
            lines.append(f"wrote {self.out}")
        return "\n".join(lines)


def parse_override(text: str) -> tuple[str, object]:
    """``key=value`` with a TOML value (``1.5``, ``[0.1, 0.1, 0.5]``, ``"pcc"``); a bare word is a string."""
    key, sep, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not sep or not key or not raw:
        raise InputError(f"setting override {text!r}: write it as key=value, e.g. gate_probability=0.999")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def settings_with(recorded: dict | None, overrides: dict) -> dict | None:
    """The recorded filter settings with ``overrides`` applied (unknown keys raise InputError)."""
    if not overrides:
        return recorded
    if recorded is None:
        raise InputError("the recording has no filter settings, so there is nothing to override")
    unknown = sorted(set(overrides) - set(recorded))
    if unknown:
        raise InputError(f"unknown filter setting(s) {', '.join(unknown)}; the recorded settings are: "
                         f"{', '.join(sorted(recorded))}")
    return {**recorded, **overrides}


def model_variant(run: RunData, settings: dict | None) -> str:
    for d in (settings, run.controller_settings):
        if d:
            for key in ("variant", "model_variant"):
                if isinstance(d.get(key), str):
                    return d[key]
    return DEFAULT_VARIANT


def tip_estimator(run: RunData, settings: dict | None) -> Estimator:
    """The project's estimator (tdscr_ctrl.estimation.TipEstimator) as the recording describes it."""
    if settings is None:
        raise DataError(f"{run.path}: the recording has no filter settings (log_static(filter_settings=...)), "
                        "so the estimator cannot be rebuilt")
    model = build_model(run.description(), model_variant(run, settings))
    return TipEstimator(model, FilterSettings.from_dict(settings), run.model_p)


def replay_estimates(run: RunData, estimator: Estimator, progress: bool = False) -> tuple[list[Estimate], list[tuple]]:
    """Run ``estimator`` over the recorded encoder and camera streams, step by step.

    Returns the estimates and, per step, the ``t_taken_s`` of the samples the estimator
    rejected in that step (when it reports them as ``rejected_t_taken_s``).
    """
    steps = range(len(run))
    if progress:
        steps = tqdm(steps, desc="replay", unit="step", leave=False)
    out, rejected = [], []
    seen = 0
    for i in steps:
        out.append(estimator.step(run.encoder_state(i), run.camera_samples(i)))
        rej = tuple(getattr(estimator, "rejected_t_taken_s", ()))
        rejected.append(rej[seen:])
        seen = len(rej)
        prepare_between_steps(estimator, camera=not run.camera_held[i])  # (as the loop, after the step's record)
    return out, rejected


def _bits(a) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, dtype=np.float64)).view(np.uint64)


def compare_estimates(run: RunData, estimates: list[Estimate | None]) -> tuple[int, bool, dict]:
    """(steps compared, bit-identical?, max abs differences per field) of replayed vs recorded."""
    both = [i for i, e in enumerate(estimates) if e is not None and run.has_estimate[i]]
    if not both:
        return 0, False, {}
    idx = np.array(both)
    new = {f: np.array([np.asarray(getattr(estimates[i], f), float).reshape(-1) for i in both]) for f in _EST_FIELDS}
    old = {"pose": run.estimate_pose[idx], "std": run.estimate_std[idx], "model_pose": run.estimate_model_pose[idx],
           "bias": run.estimate_bias[idx]}
    identical = True
    diffs = {}
    for f in _EST_FIELDS:
        if new[f].shape != old[f].shape:
            identical = False
            diffs[f] = np.inf
            continue
        identical &= bool(np.array_equal(_bits(new[f]), _bits(old[f])))
        d = np.abs(new[f] - old[f])
        diffs[f] = np.nanmax(d, axis=0) if d.size else np.zeros(0)
    t_new = np.array([estimates[i].t_s for i in both], float)
    identical &= bool(np.array_equal(_bits(t_new), _bits(run.estimate_t_s[idx])))
    for f in _EST_COUNTS:
        identical &= bool(np.array_equal(np.array([getattr(estimates[i], f) for i in both]), getattr(run, f)[idx]))
    identical &= bool(np.array_equal(np.array([bool(estimates[i].ok) for i in both]), run.estimate_ok[idx]))
    return len(both), identical, diffs


def replay_run(
    path: str | Path | RunData,
    *,
    out: str | Path | None = None,
    overrides: dict | None = None,
    make_estimator: EstimatorFactory = tip_estimator,
    write: bool = True,
    progress: bool = False,
) -> ReplayResult:
    """Replay a recording through the estimator; write the result as a new recording.

    ``out`` defaults to ``<recording dir>/<UTC time>_<task>_replay.rrd``; ``overrides``
    changes filter settings by name; ``make_estimator(run, settings)`` builds the
    estimator (default: the project's TipEstimator). ``write=False`` only compares.
    """
    run = path if isinstance(path, RunData) else read_run(path)
    overrides = dict(overrides or {})
    settings = settings_with(run.filter_settings, overrides)
    estimator = make_estimator(run, settings)
    estimates, rejected = replay_estimates(run, estimator, progress=progress)
    compared, identical, diffs = compare_estimates(run, estimates)
    written = None
    if write:
        desc = run.description()
        extra = {**(run.extra or {}), "replay_of": str(run.path), "replay_overrides": overrides}
        with RunRecorder(f"{run.task_name or 'run'}_replay", run.path.parent, path=out,
                         application_id=str(run.run_info.get("application_id", "tdscr-ctrl"))) as rec:
            rec.log_static(desc, task=run.task, filter_settings=settings, controller_settings=run.controller_settings,
                           plant=run.plant, reference_path_mm=run.reference_path_mm, corridor_mm=run.corridor_mm,
                           model_p=run.model_p, model_p_names=run.model_p_names, extra=extra)
            for i, est in enumerate(estimates):
                r = run.step_record(i, estimate=est)
                rec.log_step(_with_rejected(r, rejected[i]))
        written = rec.path
    return ReplayResult(run.path, written, len(run), compared, identical, diffs, settings, overrides, tuple(estimates))


def _with_rejected(rec, rejected: tuple):
    return replace(rec, camera_rejected_t_taken_s=tuple(rejected))
