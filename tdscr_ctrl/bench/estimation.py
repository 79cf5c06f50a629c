"""``tdscr bench`` section "estimation": how well and how fast the tip estimator works.

For each simulated plant (models/plants/*.toml, one plant effect each, plus the default
and the ideal plant) the plant is driven through the safety layer along a smooth
sinusoidal path in q (both tendons, both directions, over most of their range, at most
80 % of the rate limit) and three tip estimates are compared with the plant's truth at
every control step:

- ``model``: the model alone, at the raw encoder readings with the directions of CONVENTIONS
  rule 8 (an estimator fed no camera sample, reversal confirmation off: its
  ``Estimate.model_pose``; the filter's own input differs from it at reversals, where it
  waits for the camera);
- ``camera``: the camera alone, the last valid sample held until the next one arrives
  (mapped to the base frame with the same camera calibration as the filter);
- ``filter``: the :class:`~tdscr_ctrl.estimation.TipEstimator` as :func:`filter_settings_for`
  sets it up;
- ``filter_fit`` (printed with the filter): the same with the sub-count fit of the encoder
  readings on (``encoder_fit_steps`` = ENCODER_FIT_STEPS; off by default), and ``model_fit``
  the model alone with it, so that what of that gain the camera brings shows.

Errors: position = Euclidean distance in the bending plane (mm), heading = |delta phi|
(deg); MAE and max over the steps after ``warmup_s``. Consistency: the normalised
estimation error squared of the filter's pose (3 dof) and the share of steps inside the
two-sided 95 % chi-square bounds. The cost of one filter step is timed in the same runs.

The filter is given the controller's knowledge only: the nominal description's model
and the plant file's sensor description. For the camera-misalignment plant it is run
twice: with the camera frame as filed (identity: uncalibrated) and with the camera frame
that :func:`~tdscr_ctrl.calibration.calibrate` finds on :data:`CAMERA_CALIBRATION_POSES`
excitation poses of the same plant (:func:`calibrated_camera_effects`; the run prints it).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from ..actuator import SafeActuator
from ..calibration import CalibrationSettings, calibrate
from ..conventions import directions_from_sequence
from ..estimation import ENCODER_FIT_STEPS, TipEstimator, filter_settings_for
from ..model.effects import base_from_camera
from ..plant import load_plant
from ..plant.excitation import simulate_excitation
from ..sensor_spec import believed_sensors
from ..signals import Setpoint
from . import Row

PLANTS_DIR = Path(__file__).resolve().parents[2] / "models" / "plants"
#: plants in print order; camera_misalignment is also run with a calibrated camera frame
PLANTS = ("ideal", "default", "backlash", "compliance", "coupling", "tip_load", "drift", "camera_misalignment")
#: excitation poses (and their seed) the camera frame of the calibrated-camera case is calibrated on
CAMERA_CALIBRATION_POSES, CAMERA_CALIBRATION_SEED = 120, 11


@dataclass(frozen=True)
class ErrorStats:
    """Tip-estimate errors of one estimator over one run."""

    pos_mae_mm: float
    pos_max_mm: float
    phi_mae_deg: float
    phi_max_deg: float

    @classmethod
    def of(cls, est: np.ndarray, truth: np.ndarray) -> "ErrorStats":
        d = est - truth
        pos = np.hypot(d[:, 0], d[:, 1])
        phi = np.abs(d[:, 2])
        return cls(float(np.mean(pos)), float(np.max(pos)), float(np.mean(phi)), float(np.max(phi)))


@dataclass(frozen=True)
class EvaluationCase:
    """One plant, one run: errors of the three estimators, consistency and cost of the filter."""

    plant: str
    camera_calibrated: bool
    model: ErrorStats
    model_fit: ErrorStats  # the model alone with the sub-count fit of the encoders (ablation)
    filter_fit: ErrorStats  # the filter with the sub-count fit (ablation)
    camera: ErrorStats
    filter: ErrorStats
    nees_inside_95: float  # share of usable steps whose NEES lies inside the two-sided 95 % chi-square(3) bounds
    nees_mean: float  # 3 for a consistent filter
    nees_below_95: float  # share below the lower bound: the covariance too large (conservative)
    nees_above_95: float  # share above the upper bound: the covariance too small (overconfident)
    nees_inside_near_turns: float  # share inside, over the steps from 0.05 s before to 0.25 s after a drive turns
    nees_inside_away: float  # share inside, over the other steps
    near_turns_share: float  # share of the usable steps that are near a turn
    steps: int
    duration_s: float
    control_rate_hz: float
    camera_used: int
    camera_rejected: int
    camera_dropouts: int
    reacquisitions: int
    not_ok: int  # steps whose estimate was not usable
    step_time_s: np.ndarray  # wall time of each filter step
    step_cpu_s: float = math.nan  # CPU time of the filter's steps over the run, per step
    series: dict | None = None  # t_s, truth, model, camera, filter, std (each (n, 3)) when kept
    camera_frame: tuple[float, float, float, float] = (0.0, 1.0, 0.0, 0.0)  # the filter's: rot, scale, offsets

    @property
    def label(self) -> str:
        return self.plant + (" (camera calibrated)" if self.camera_calibrated else "")

    @property
    def filter_beats_both(self) -> bool:
        """The filter's position and heading MAE are below both the model's and the camera's."""
        f, m, c = self.filter, self.model, self.camera
        return f.pos_mae_mm < min(m.pos_mae_mm, c.pos_mae_mm) and f.phi_mae_deg < min(m.phi_mae_deg, c.phi_mae_deg)


def sinusoid_setpoint(desc, t_s: float, amplitude_fraction: float = 0.8, rate_fraction: float = 0.8) -> Setpoint:
    """The evaluation path: q_j = A_j sin(2 pi f_j t + phase_j), from the straight catheter.

    ``A_j`` is ``amplitude_fraction`` of the admissible range (stroke and bending limit);
    the frequencies keep the peak speed at ``rate_fraction`` of the rate limit, the distal
    tendon 1.5 times faster than the proximal one so that the two reverse at different times.
    """
    lim = desc.limits
    amp = amplitude_fraction * min(desc.q_bend_limit_mm(), -lim.q_mm[0], lim.q_mm[1])
    f1 = rate_fraction * lim.q_rate_mm_s / (2.0 * math.pi * amp) / 1.5
    q1 = amp * math.sin(2.0 * math.pi * f1 * t_s)
    q2 = 0.75 * amp * math.sin(2.0 * math.pi * 1.5 * f1 * t_s) if desc.n_segments > 1 else 0.0
    return Setpoint((q1, q2))


#: the window around a drive turn (s before, s after) that the NEES is also reported over
NEES_TURN_WINDOW_S = (0.05, 0.25)


def _near_turns(t_s: np.ndarray, q_mm: np.ndarray, deadband_mm: float) -> np.ndarray:
    """Which steps lie within NEES_TURN_WINDOW_S of a turn of either drive (CONVENTIONS rule 8 on the
    encoder readings, with the filter's direction deadband)."""
    dirs = directions_from_sequence(q_mm, deadband_mm)
    turns = t_s[1:][np.any(dirs[1:] != dirs[:-1], axis=1)]
    near = np.zeros(t_s.shape, dtype=bool)
    for tt in turns:
        near |= (t_s > tt - NEES_TURN_WINDOW_S[0]) & (t_s < tt + NEES_TURN_WINDOW_S[1])
    return near


def evaluate_plant(
    plant_name_or_path: str | Path,
    *,
    duration_s: float = 6.0,
    control_rate_hz: float = 250.0,
    seed: int | None = None,
    calibrated_camera: bool = False,
    warmup_s: float = 0.5,
    keep_series: bool = False,
    sensors=None,
) -> EvaluationCase:
    """Drive one plant along :func:`sinusoid_setpoint` and score model, camera and filter.
    ``sensors``: what the filter believes about the sensors (sensor_spec.believed_sensors; None:
    the plant file's own tables)."""

    path = Path(plant_name_or_path)
    if not path.suffix:
        path = PLANTS_DIR / f"{path}.toml"
    plant = load_plant(path, seed=seed, control_rate_hz=control_rate_hz)
    nominal = plant.nominal
    filter_desc = nominal
    if calibrated_camera:
        filter_desc = nominal.with_effects(nominal.effects + calibrated_camera_effects(path))
    model = plant.nominal_model
    believed = believed_sensors(sensors, plant.sensors)
    settings = filter_settings_for(filter_desc, believed, control_rate_hz=control_rate_hz, variant=model.variant)
    est = TipEstimator(model, settings)
    # the model alone: at the raw encoder readings with rule 8 (no camera, no sub-count fit)
    alone = TipEstimator(model, replace(settings, reversal_play_max_mm=(), encoder_fit_steps=0))
    alone_fit = TipEstimator(model, replace(settings, reversal_play_max_mm=(), encoder_fit_steps=ENCODER_FIT_STEPS))
    est_fit = TipEstimator(model, replace(settings, encoder_fit_steps=ENCODER_FIT_STEPS))
    safe = SafeActuator(plant.actuator, nominal, model=model)

    n = int(round(duration_s * control_rate_hz))
    dt = 1.0 / control_rate_hz
    truth = np.empty((n, 3))
    E = np.empty((n, 3))
    M = np.empty((n, 3))
    MF = np.empty((n, 3))
    EF = np.empty((n, 3))
    Cam = np.full((n, 3), np.nan)
    nees = np.empty(n)
    times = np.empty(n)
    T = np.empty(n)
    Sd = np.empty((n, 3))
    Q = np.empty((n, 2))
    held = None
    frame = settings.camera_frame
    cpu = 0.0
    for k in range(n):
        enc = safe.read()
        samples = plant.camera.poll(enc.t_s)
        c0, t0 = time.process_time(), time.perf_counter()
        e = est.step(enc, samples)
        times[k], cpu = time.perf_counter() - t0, cpu + time.process_time() - c0
        truth[k] = plant.truth_pose()
        E[k], M[k], T[k], Sd[k] = e.pose, alone.step(enc, ()).model_pose, enc.t_s, e.std
        Q[k] = enc.q_mm
        MF[k] = alone_fit.step(enc, ()).model_pose
        EF[k] = est_fit.step(enc, samples).pose
        for smp in samples:
            if smp.valid:
                x, y, phi = base_from_camera(smp.x_mm, smp.y_mm, smp.phi_deg, *frame)
                held = np.array([float(x), float(y), float(phi)])
        if held is not None:
            Cam[k] = held
        err = truth[k] - e.pose
        nees[k] = float(err @ np.linalg.solve(est.pose_cov, err)) if e.ok else np.nan
        safe.send(sinusoid_setpoint(nominal, (k + 1) * dt))
        safe.wait_until((k + 1) * dt)
    sl = slice(int(round(warmup_s * control_rate_hz)), n)
    lo, hi = chi2.ppf([0.025, 0.975], 3)
    ne = nees[sl]
    ok = np.isfinite(ne)
    nf = ne[ok]  # the steps with a usable estimate (the others are counted in not_ok)
    near = _near_turns(T, Q, settings.direction_deadband_mm)[sl][ok]
    inside = (nf > lo) & (nf < hi)
    c = est.counts
    return EvaluationCase(
        plant=plant.name,
        camera_calibrated=calibrated_camera,
        model=ErrorStats.of(M[sl], truth[sl]),
        model_fit=ErrorStats.of(MF[sl], truth[sl]),
        filter_fit=ErrorStats.of(EF[sl], truth[sl]),
        camera=ErrorStats.of(Cam[sl], truth[sl]),
        filter=ErrorStats.of(E[sl], truth[sl]),
        nees_inside_95=float(np.mean(inside)),
        nees_inside_near_turns=float(np.mean(inside[near])) if near.any() else math.nan,
        nees_inside_away=float(np.mean(inside[~near])) if (~near).any() else math.nan,
        near_turns_share=float(np.mean(near)),
        nees_mean=float(np.mean(nf)),
        nees_below_95=float(np.mean(nf <= lo)),
        nees_above_95=float(np.mean(nf >= hi)),
        steps=n,
        duration_s=float(duration_s),
        control_rate_hz=float(control_rate_hz),
        camera_used=c.camera_used,
        camera_rejected=c.camera_rejected,
        camera_dropouts=c.camera_dropouts,
        reacquisitions=c.reacquisitions,
        not_ok=c.not_ok,
        step_time_s=times,
        step_cpu_s=cpu / n,
        series=dict(t_s=T, truth=truth, model=M, camera=Cam, filter=E, std=Sd) if keep_series else None,
        camera_frame=tuple(float(v) for v in frame),
    )


def calibrated_camera_effects(plant_path) -> tuple:
    """The ``camera_misalignment`` effect :func:`~tdscr_ctrl.calibration.calibrate` finds on
    CAMERA_CALIBRATION_POSES excitation poses of the plant (its nominal description to start
    from): what a lab would put into the description before running the filter. Empty if the
    calibration finds none."""

    plant = load_plant(plant_path, seed=CAMERA_CALIBRATION_SEED, control_rate_hz=200.0)
    data = simulate_excitation(plant, CAMERA_CALIBRATION_POSES, seed=CAMERA_CALIBRATION_SEED)
    res = calibrate(data, plant.nominal, CalibrationSettings())
    return tuple(e for e in res.description.effects if e.name == "camera_misalignment")


def evaluate(quick: bool = False, plants: tuple[str, ...] = PLANTS, progress=None) -> list[EvaluationCase]:
    """All plants (camera_misalignment twice: as filed and calibrated)."""
    kw = dict(duration_s=3.0, control_rate_hz=200.0) if quick else dict(duration_s=8.0, control_rate_hz=250.0)
    out = []
    for name in plants:
        for calibrated in ((False, True) if name == "camera_misalignment" else (False,)):
            if progress is not None:
                progress(f"estimation: {name}{' (camera calibrated)' if calibrated else ''} ...")
            out.append(evaluate_plant(name, calibrated_camera=calibrated, **kw))
    return out


def format_table(cases: list[EvaluationCase]) -> str:
    """The evaluation as a Markdown table (README.md)."""
    head = (
        "| plant | model pos MAE / max (mm) | camera pos MAE / max (mm) | filter pos MAE / max (mm) "
        "| model phi MAE / max (deg) | camera phi MAE / max (deg) | filter phi MAE / max (deg) "
        "| sub-count fit on: filter / model phi MAE (deg) | NEES in 95 % (below / above) | NEES mean "
        "| filter beats both |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for c in cases:
        f = lambda s: f"{s.pos_mae_mm:.4f} / {s.pos_max_mm:.2f}"  # noqa: E731
        g = lambda s: f"{s.phi_mae_deg:.4f} / {s.phi_max_deg:.2f}"  # noqa: E731
        lines.append(
            f"| {c.label} | {f(c.model)} | {f(c.camera)} | {f(c.filter)} | {g(c.model)} | {g(c.camera)} | {g(c.filter)} "
            f"| {c.filter_fit.phi_mae_deg:.4f} / {c.model_fit.phi_mae_deg:.4f} "
            f"| {100 * c.nees_inside_95:.0f} % ({100 * c.nees_below_95:.0f} / {100 * c.nees_above_95:.0f}) "
            f"| {c.nees_mean:.3g} | {'yes' if c.filter_beats_both else 'NO'} |"
        )
    return head + "\n".join(lines)


def run(quick: bool) -> list[Row]:
    cases = evaluate(quick, progress=lambda msg: print(f"  {msg}", file=sys.stderr, flush=True))
    rows: list[Row] = []
    sec = "estimation"
    all_times = np.concatenate([c.step_time_s for c in cases])
    p99, cpu = float(np.percentile(all_times, 99) * 1e3), float(np.mean([c.step_cpu_s for c in cases]) * 1e3)
    rows.append(Row(sec, "filter step (encoder predict + camera updates)", float(np.median(all_times) * 1e3), "ms",
                    float(np.percentile(all_times, 95) * 1e3), int(all_times.size),
                    note=f"{len(cases)} runs at {cases[0].control_rate_hz:.0f} Hz; wall p99 {p99:.3g} ms; CPU "
                         f"{cpu:.3g} ms per step (process time over the runs: what load from other processes "
                         f"does not inflate)", extra={"p99_ms": p99, "cpu_ms_per_step": cpu}))
    for c in cases:
        for what, unit in (("pos_mae_mm", "mm"), ("phi_mae_deg", "deg")):
            fv, mv, cv = getattr(c.filter, what), getattr(c.model, what), getattr(c.camera, what)
            mf, ff = getattr(c.model_fit, what), getattr(c.filter_fit, what)
            short = "pos MAE" if what.startswith("pos") else "phi MAE"
            rows.append(Row(sec, f"{c.label}: filter {short}", fv, unit,
                            note=f"model {mv:.3g}, camera {cv:.3g}{'' if fv < min(mv, cv) else '  NOT BEATEN'}; "
                                 f"sub-count fit on: filter {ff:.3g}, model {mf:.3g}",
                            extra={"model": mv, "camera": cv, "filter_fit": ff, "model_fit": mf}))
        rows.append(Row(sec, f"{c.label}: filter pos max / phi max", c.filter.pos_max_mm, "mm",
                        note=f"phi max {c.filter.phi_max_deg:.3g} deg; model {c.model.pos_max_mm:.3g} mm, camera {c.camera.pos_max_mm:.3g} mm"))
        if c.camera_calibrated:
            rot, scale, ox, oy = c.camera_frame
            rows.append(Row(sec, f"{c.label}: camera frame found by calibration", rot, "deg",
                            note=f"scale {scale:.5f}, offset ({ox:.4f}, {oy:.4f}) mm; {CAMERA_CALIBRATION_POSES} "
                                 f"excitation poses, seed {CAMERA_CALIBRATION_SEED}"))
        rows.append(Row(sec, f"{c.label}: NEES inside 95 % bounds", 100.0 * c.nees_inside_95, "%",
                        note=f"below {100 * c.nees_below_95:.1f} % (conservative), above {100 * c.nees_above_95:.1f} % "
                             f"(overconfident); inside {100 * c.nees_inside_near_turns:.0f} % near drive turns "
                             f"({100 * c.near_turns_share:.0f} % of the steps), {100 * c.nees_inside_away:.0f} % away; "
                             f"mean NEES {c.nees_mean:.3g} (3 if consistent); used {c.camera_used}, rejected "
                             f"{c.camera_rejected}, dropouts {c.camera_dropouts}, re-acquired {c.reacquisitions}"))
    return rows


def plot_case(case: EvaluationCase, path: str | Path) -> Path:
    """Errors over time of model, camera and filter (and the filter's 2-sigma) for one run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if case.series is None:
        raise ValueError("evaluate_plant(..., keep_series=True) keeps what plot_case draws")
    s = case.series
    t = s["t_s"]
    fig, ax = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for i, (name, unit) in enumerate((("x", "mm"), ("y", "mm"), ("phi", "deg"))):
        for key, style in (("camera", dict(color="0.6", lw=0.8)), ("model", dict(color="tab:orange", lw=1.0)),
                           ("filter", dict(color="tab:blue", lw=1.2))):
            ax[i].plot(t, s[key][:, i] - s["truth"][:, i], label=f"{key} alone" if key != "filter" else "filter", **style)
        ax[i].fill_between(t, -2 * s["std"][:, i], 2 * s["std"][:, i], color="tab:blue", alpha=0.15, label="filter 2 sigma")
        lim = 3.0 * max(np.percentile(np.abs(s["filter"][:, i] - s["truth"][:, i]), 95), 1e-3)
        ax[i].set_ylim(-lim, lim)
        ax[i].set_ylabel(f"{name} error ({unit})")
    ax[0].legend(loc="upper right", ncol=4, fontsize=8)
    ax[0].set_title(f"tip-estimate error, plant '{case.label}' ({case.control_rate_hz:.0f} Hz, camera "
                    f"{case.camera_used} used / {case.camera_rejected} rejected / {case.camera_dropouts} dropouts)")
    ax[-1].set_xlabel("t (s)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


if __name__ == "__main__":  # python -m tdscr_ctrl.bench.estimation [plant] [figure.png]
    name = sys.argv[1] if len(sys.argv) > 1 else "default"
    out = sys.argv[2] if len(sys.argv) > 2 else f"estimation_{name}.png"
    c = evaluate_plant(name, duration_s=8.0, control_rate_hz=250.0, keep_series=True)
    print(format_table([c]))
    print(f"figure: {plot_case(c, out)}")
