"""``calibrate``: measured data + a description -> fitted, diagnosed, extended description.

Steps (each reported through ``progress``):

1. usable rows: rows with a camera pose (the rest stay in the sequence: their encoder
   readings still set motion directions and the backlash state); too few -> DataError;
2. held-out blocks of time (``holdout.py``);
3. nominal fit of the identifiable parameters: ``mu_j`` always (separated by pull/release),
   ``EI_j`` only with tension readings (under displacement control the shape does not
   depend on EI), plus the parameters of effects the description already has; a
   parameter the data does not determine (sd above its limit) is fixed at its filed value;
4. effect search (``diagnose.py``) against the held-out residuals;
5. left-over structure -> ``unexplained`` (``structure.py``);
6. refit of the chosen structure on all usable rows -> the calibrated description, with
   uncertainties, correlations and what could not be identified.

``before`` is the description as given and ``after`` the chosen structure fitted on the
training blocks only, both scored on the held-out blocks, without the rows that the final
model marks as camera outliers (their count is reported).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..conventions import directions_from_sequence
from ..data import MeasuredData
from ..description import Description, Effect
from ..errors import DataError
from .. import residual_map as rm
from ..model import param_names
from ..sensor_spec import SensorSpec
from .candidates import Candidate, candidate_of, description_with, initial_values, library
from .diagnose import Progress, Search, SearchResult, SearchSettings, free_names, noise_of
from .evaluate import Evaluator
from .fit import FitResult, FitSettings, Noise, fit, residuals, robust_loss
from .holdout import Split, time_blocks
from .hysteresis_shape import ShapeTest, shape_test
from .library_first import library_takes
from .locate import InputTest, Location, locate
from .metrics import Metrics, metrics
from .noise_floor import NoiseFloor, noise_floor, verdict
from .reduce import reduce_for_calibration
from .residual_fit import (camera_capacity, choose_map, cv_map_correction, fit_map, fit_tendon_map, map_correction,
                           mappable, tendon_of)
from .sampling import Sampling, detect_sampling
from .structure import Gain, StructureTest, held_out_gain

MIN_ROWS = 60  #: usable rows (with a camera pose) a calibration needs at the least


@dataclass(frozen=True)
class CalibrationSettings:
    variant: str = "improved"
    min_rows: int = MIN_ROWS
    max_rows: int = 600  #: more usable rows (e.g. camera frames) are thinned evenly in time for all fits
    n_blocks: int = 12  #: time blocks; every ``holdout_every``-th is held out
    holdout_every: int = 4
    mu_sd_limit: float = 0.1  #: a friction coefficient known worse than this is not identified
    outlier_z: float = 6.0  #: rows this many sigmas off the final model are camera outliers (metrics)
    use_tension: bool = True  #: use T1_N, T2_N when the data has them
    sampling: Sampling | None = None  #: rows as settled poses or a stream (None: detect, see sampling.py)
    search: SearchSettings = field(default_factory=SearchSettings)
    sensors: SensorSpec | None = None  #: the camera's described noise (``--sensors FILE``), or None
    sensors_source: str = ""  #: where ``sensors`` came from (reported)


@dataclass(frozen=True)
class EffectReport:
    """One entry of report.json's ``effects``."""

    name: str
    segment: int | None
    params: dict[str, float]
    uncertainty: dict[str, float]
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = {"name": self.name, "segment": self.segment, "params": self.params, "uncertainty": self.uncertainty}
        d.update(self.extra)
        return d


@dataclass(frozen=True)
class CalibrationResult:
    description: Description  # calibrated (all usable rows)
    input_description: Description
    effects: tuple[EffectReport, ...]
    nominal: dict
    identifiability: dict
    before: Metrics
    after: Metrics
    stages: dict[str, Metrics]
    search: SearchResult
    final_fit: FitResult
    split: Split
    data_info: dict
    residuals: dict[str, np.ndarray]  # per stage: (N, 3) predicted - measured, NaN where unusable
    features: dict[str, np.ndarray]
    outlier_rows: np.ndarray
    seconds: float
    timings: dict[str, float]
    variant: str = "improved"
    sampling: str = "stream"
    noise_floor: NoiseFloor | None = None  #: the camera noise from the sensors and the data
    residual_vs_noise: dict = field(default_factory=dict)  #: held-out residual against the floor (noise_floor.verdict)


def _usable_rows(data: MeasuredData, settings: CalibrationSettings) -> tuple[np.ndarray, dict]:
    pose_ok = np.all(np.isfinite(data.pose()), axis=1)
    n = len(data)
    n_nan = int((~pose_ok).sum())
    info = {
        "source": data.source,
        "rows_read": n,
        "rows_skipped_nan": int(data.skipped_rows) + n_nan,
        "rows_nan_encoder_or_time": int(data.skipped_rows),
        "rows_nan_pose": n_nan,
        "rows_usable": int(pose_ok.sum()),
        "notes": list(data.notes),
    }
    usable = pose_ok.copy()
    if usable.sum() > settings.max_rows:
        idx = np.flatnonzero(usable)
        keep = idx[np.round(np.linspace(0, idx.size - 1, settings.max_rows)).astype(int)]
        usable[:] = False
        usable[keep] = True
        info["notes"].append(f"{pose_ok.sum()} usable rows thinned evenly in time to {settings.max_rows}")
    info["rows_used"] = int(usable.sum())
    return usable, info


def check_enough(data: MeasuredData, usable: np.ndarray, settings: CalibrationSettings) -> None:
    n = int(usable.sum())
    if n < settings.min_rows:
        raise DataError(
            f"{data.source or 'the data'}: {n} usable rows (with a camera pose) of {len(data)} read"
            f" ({data.skipped_rows} skipped for NaN encoder/time values): a calibration needs at least"
            f" {settings.min_rows} usable rows spread over the workspace, with both tendons pulled and"
            f" released (about 240 poses make a good calibration)"
        )
    q = np.asarray(data.q_mm)[usable]
    span = np.ptp(q, axis=0)
    if np.all(span < 0.2):
        raise DataError(
            f"{data.source or 'the data'}: the tendons hardly move (range {np.round(span, 3)} mm): a calibration"
            f" needs the tendons moved over their range (at least 0.2 mm, ideally the full stroke)"
        )


def _held_out_loss(ev: Evaluator, values, split: Split, noise: Noise, fs: FitSettings) -> float:
    z, _ = residuals(ev, values, split.held_out, noise, fs)
    return float(robust_loss(z[:, :3], fs.f_scale, fs.loss).sum())


def _metrics_of(ev: Evaluator, values, rows) -> Metrics:
    pr = ev.predict(values, rows)
    return metrics(pr.pose, ev.measured[rows])


def _residual_all(ev: Evaluator, values, usable) -> np.ndarray:
    rows = np.flatnonzero(usable)
    out = np.full((ev.n_rows, 3), np.nan)
    out[rows] = ev.predict(values, rows).pose - ev.measured[rows]
    return out


def calibrate(
    data: MeasuredData,
    desc: Description,
    settings: CalibrationSettings = CalibrationSettings(),
    progress: Progress | None = None,
) -> CalibrationResult:
    """Fit, diagnose and extend ``desc`` from ``data`` (see the module docstring)."""
    say = progress or (lambda msg: None)
    t_start = time.perf_counter()
    data_in = data  # the noise floor reads the whole run
    data, settings = reduce_for_calibration(data, settings, say)  # a long recorded run -> its informative rows
    timings: dict[str, float] = {}
    usable, info = _usable_rows(data, settings)
    check_enough(data, usable, settings)
    floor = noise_floor(data_in, settings.sensors, settings.sensors_source)
    say(f"data: {info['rows_read']} rows, {info['rows_usable']} with a camera pose"
        f" ({info['rows_skipped_nan']} skipped: NaN)")
    split = time_blocks(usable, settings.n_blocks, settings.holdout_every)
    say(f"held out {split.held_out.size} rows in {sum(b[2] for b in split.blocks)} time blocks,"
        f" training on {split.train.size}")
    has_T = data.T_N is not None and settings.use_tension and bool(np.all(np.isfinite(np.asarray(data.T_N)[usable])))
    if data.T_N is not None and settings.use_tension and not has_T:
        info["notes"].append("tension columns have NaN values on usable rows: tensions not used")
    info["tension_used"] = has_T
    fs = settings.search.fit
    fs = replace(fs, use_tension=has_T)
    search_settings = SearchSettings(**{**settings.search.__dict__, "fit": fs})

    t0 = time.perf_counter()
    say("building the model's Functions ...")
    sampling = settings.sampling or detect_sampling(data)
    info["sampling"] = sampling
    values0 = initial_values(desc)
    ev = Evaluator(desc, data, settings.variant, sampling)
    unident = _unidentifiable(desc, data, usable, ev, values0, settings)
    excluded = frozenset(unident["effects"])
    if excluded:  # (else the evaluator goes on from the solutions of its first prediction)
        ev = Evaluator(desc, data, settings.variant, sampling, excluded)
    if unident["frozen_camera"]:
        say("   " + unident["frozen_camera"])
    structure0: tuple[Candidate, ...] = tuple(candidate_of(e) for e in desc.effects if e.name != rm.NAME)
    if len(structure0) < len(desc.effects):
        info["notes"].append("the description's residual_map is not a starting point: refitted from this data")
        desc = desc.with_effects(tuple(e for e in desc.effects if e.name != rm.NAME))
    ev.predict(values0, split.train)
    timings["build_s"] = time.perf_counter() - t0

    # -- 1. nominal fit of the identifiable parameters
    t0 = time.perf_counter()
    nseg = desc.n_segments
    nominal_free = [param_names.mu(j) for j in range(1, nseg + 1)]
    fixed: dict[str, str] = {}
    if has_T:
        nominal_free += [param_names.EI(j) for j in range(1, nseg + 1)]
    else:
        for j in range(1, nseg + 1):
            fixed[param_names.EI(j)] = (
                "not identifiable from tip poses under displacement control (the shape does not depend on EI);"
                " tension readings (T1_N, T2_N) make it identifiable; kept at the filed value"
            )
    for name, why in unident["nominal"].items():  # what this data cannot identify: filed value, and why
        fixed[name] = why
        if name in nominal_free:
            nominal_free.remove(name)
    noise0 = noise_of(ev, values0, split.train, fs)
    say(f"1. nominal fit of {', '.join(nominal_free) or 'nothing'} ...")
    fr = fit(ev, values0, free_names(tuple(nominal_free), structure0), split.train, noise0, fs)
    fr = fit(ev, fr.values, fr.free, split.train, noise_of(ev, fr.values, split.train, fs), fs)
    # fixed only when the data cannot determine it even with a right model (conditioning at the
    # noise level); whether the data then did determine it is checked again after the search
    for j in range(1, nseg + 1):
        name = param_names.mu(j)
        sd = fr.sd_conditioning.get(name, 0.0)
        if not sd <= settings.mu_sd_limit:
            fixed[name] = _mu_note(j, sd, settings.mu_sd_limit)
            nominal_free.remove(name)
    if any(n not in nominal_free for n in fr.free if param_names.is_friction(n)):
        v = dict(fr.values)
        for n in fixed:
            v[n] = values0[n]
        fr = fit(ev, v, free_names(tuple(nominal_free), structure0), split.train, fr.noise, fs)
    nominal_fit = fr
    say("   " + ", ".join(f"{n} = {fr.values[n]:.4g} +- {fr.sd[n]:.2g}" for n in nominal_free))
    timings["nominal_fit_s"] = time.perf_counter() - t0

    # -- 2-4. effect search on the held-out residuals
    t0 = time.perf_counter()
    say("2-4. effect search (held-out blocks score every candidate) ...")
    filed = {n: values0[n] for n in values0 if param_names.is_friction(n)}
    search = Search(ev, split, tuple(nominal_free), search_settings, say, filed).run(structure0, nominal_fit)
    if settings.sampling is None and sampling == "settled" and any(c.name == "drift" for c in search.structure):
        # Whether a drifting tendon's friction follows its creep at a settled row is a question of
        # the catheter (a Coulomb contact reverses on any motion; a real one after some pre-slide):
        # the data decides, on the held-out blocks.
        say("   a drift at settled rows: trying the rows as a stream too (friction not following the creep) ...")
        ev2 = Evaluator(desc, data, settings.variant, "stream", excluded)
        search2 = Search(ev2, split, tuple(nominal_free), search_settings, say, filed).run(
            structure0, fit(ev2, nominal_fit.values, nominal_fit.free, split.train, nominal_fit.noise, fs))
        common = search.noise
        S1 = _held_out_loss(ev, search.fit.values, split, common, fs)
        S2 = _held_out_loss(ev2, search2.fit.values, split, common, fs)
        info["sampling_held_out_loss"] = {"settled": S1, "stream": S2}
        if S2 < S1:
            say(f"   rows read as a stream fit better (held-out loss {S2:.1f} < {S1:.1f})")
            ev, search, sampling = ev2, search2, "stream"
            info["sampling"] = sampling
            info["notes"].append("rows look settled, but a stream reading fits the drift better:"
                                 " predict with --rows stream (tdscr predict reads this from model.toml)")
    timings["search_s"] = time.perf_counter() - t0

    # -- 5. where the residual lives; the search again with it removed; the data-driven term
    t0 = time.perf_counter()
    floor_pos = floor.floor.pos_mm if floor.floor is not None else search.noise.pos_mm
    ev_orig = ev
    loc = _locate(ev, data, search.fit.values, split, search.noise, fs, floor_pos, settings)
    if unident["frozen_camera"]:
        loc = Location((), None, 0.0)
    rmap, map_info = None, {"kept": False, "reason": mappable(loc.best) or ""}
    start2, nominal_start = structure0, nominal_fit  # where the search with the structure removed starts
    if loc.best is not None:
        b = loc.best
        say(f"5. residual structure: {b.kind} in {', '.join(b.inputs)}, {b.size_mm:.3g} mm"
            + (f", period {b.period:.4g}" if b.period else ""))
    if loc.best is not None and mappable(loc.best) is None:  # a library effect before a map (library_first.py)
        took = library_takes(ev, search, loc, split, tuple(nominal_free), fs, search_settings.t_min,
                             lambda v: _locate(ev, data, v, split, search.noise, fs, floor_pos, settings),
                             Search(ev, split, tuple(nominal_free), search_settings, say, filed)._mu_variants, say)
        if took is not None:
            c = took.candidate
            say(f"   {c.key} explains it (every block: gain {took.gain.gain:.1f}, t {took.gain.t_stat:.1f}):"
                f" taken before any map")
            info["library_before_map"] = took.as_dict()
            search = replace(search, structure=search.structure + (c,), fit=took.fit)
            loc = took.location
            map_info = {"kept": False, "reason": mappable(loc.best) or ""}
            # the search goes on from there (bounded by its max_rounds): effects the located structure
            # hid behind it (the other tendon's) may pay for themselves now
            say("   the effect search continues with it ...")
            cont = Search(ev, split, tuple(nominal_free), search_settings, say, filed).run(search.structure, took.fit)
            added = [k.key for k in cont.structure if k not in search.structure]
            info["library_before_map"]["search_continued"] = added
            if added:
                say(f"   the search with {c.key} added {', '.join(added)}")
                search = replace(cont, rounds=search.rounds + cont.rounds)
                loc = _locate(ev, data, search.fit.values, split, search.noise, fs, floor_pos, settings)
                map_info = {"kept": False, "reason": mappable(loc.best) or ""}
            taken = (c,) + tuple(k for k in search.structure if k.key in added)
            v = dict(nominal_fit.values)
            v.update({n: search.fit.values[n] for k in taken for n in k.param_names})
            start2 = structure0 + taken
            nominal_start = fit(ev, v, free_names(tuple(nominal_free), start2), split.train, nominal_fit.noise, fs)
    if loc.best is not None and mappable(loc.best) is None:
        say("   effect search again with that structure removed ...")
        sigma = search.noise.vector(False, nseg)
        d_enc = search_dirs(ev)
        r1, J1 = -_residual_all(ev, search.fit.values, usable), ev.pose_q_jacobian(search.fit.values)
        blocks = split.block_rows(held_out=False)
        target, kind_test, cv = choose_map(loc.tests, loc.best, nseg, ev.q_enc_mm, d_enc, _dirs(ev, search.fit.values),
                                           r1, J1, ev.predict(search.fit.values).pose, blocks, sigma)
        say(f"   the map that predicts best (leave-one-training-block-out): {target} {kind_test.kind}"
            f" ({', '.join(f'{k} {v:.0f}' for k, v in cv.items())})")
        j_t = tendon_of(kind_test, nseg) if target == "tendon" else None
        if (kind_test.kind, kind_test.period) != (loc.best.kind, loc.best.period):  # a tendon map's period is
            # the one its own fit scanned (choose_map), not the periodogram's of the pose channels
            loc = replace(loc, best=replace(loc.best, kind=kind_test.kind, period=kind_test.period))
        loc = replace(loc, extras={**loc.extras, "map_choice": {"target": target, "cv_error": cv}})
        if j_t is not None:  # in one tendon's reading: a drive-side shift of that tendon, through the model
            m1 = fit_tendon_map(loc.best, j_t, ev.q_enc_mm, d_enc, r1, J1, split.train, sigma)
            ev1 = _with_tendon_map(desc, data, m1, settings.variant, sampling, excluded)
            nominal1 = fit(ev1, nominal_start.values, nominal_start.free, split.train, nominal_fit.noise, fs)
            search2 = Search(ev1, split, tuple(nominal_free), search_settings, say, filed).run(start2, nominal1)
            m2 = fit_tendon_map(loc.best, j_t, ev.q_enc_mm, d_enc, -_residual_all(ev1, search2.fit.values, usable),
                                ev1.pose_q_jacobian(search2.fit.values), split.train, sigma, previous=m1)
            ev2 = _with_tendon_map(desc, data, m2, settings.variant, sampling, excluded)
            search2 = replace(search2, fit=fit(ev2, search2.fit.values, search2.fit.free, split.train, search2.noise, fs))
            loc2 = loc  # the structure as placed and as the tendon map fitted it
            test_m = loc.best
        else:  # in the pose or in both readings: a camera-side correction
            pose1 = ev.predict(search.fit.values).pose
            dirs1 = _dirs(ev, search.fit.values)
            cap1 = camera_capacity(loc.best, ev.q_enc_mm, dirs1, r1, pose1, blocks, sigma)
            m1 = fit_map(loc.best, ev.q_enc_mm, dirs1, r1, split.train, cap1.channels, pose1, cap1.degree, cap1.ridge)
            ev1 = _with_map(desc, data, m1, _dirs(ev, search.fit.values), settings.variant, sampling, excluded, pose1)
            nominal1 = fit(ev1, nominal_start.values, nominal_start.free, split.train, nominal_fit.noise, fs)
            search2 = Search(ev1, split, tuple(nominal_free), search_settings, say, filed).run(start2, nominal1)
            loc2 = _locate(ev, data, search2.fit.values, split, search.noise, fs, floor_pos, settings)
            test2 = loc2.best if (loc2.best is not None and mappable(loc2.best) is None) else loc.best
            dirs2 = _dirs(ev, search2.fit.values)
            pose2 = ev.predict(search2.fit.values).pose
            r2 = -_residual_all(ev, search2.fit.values, usable)
            cap2 = camera_capacity(test2, ev.q_enc_mm, dirs2, r2, pose2, blocks, sigma)
            m2 = fit_map(test2, ev.q_enc_mm, dirs2, r2, split.train, cap2.channels, pose2, cap2.degree, cap2.ridge)
            capacity = {"degree": list(cap2.degree), "ridge": list(cap2.ridge),
                        "channels": [c for c, u in zip(("x", "y", "phi"), cap2.channels) if u]}
            ev2 = _with_map(desc, data, m2, dirs2, settings.variant, sampling, excluded, pose2)
            test_m = test2
        g = _map_gain(ev, search.fit.values, search2.fit.values, m2, test_m, split, search.noise, fs, search_settings)
        map_info = {"kept": bool(g.significant), "held_out_gain": g.gain, "held_out_share": g.relative,
                    "t_stat": g.t_stat, "acts_on": m2.acts_on, "choice_cv_error": cv,
                    "search_with_structure_removed": [c.key for c in search2.structure],
                    "search_as_first_run": [c.key for c in search.structure]}
        if m2.tendon is None:  # the camera map's capacity, chosen leave-one-training-block-out
            map_info["capacity"] = capacity
        if g.significant:
            say(f"   residual_map on the {m2.acts_on} kept (held-out loss gain {g.gain:.1f}, t {g.t_stat:.1f});"
                f" effects with it: {', '.join(c.key for c in search2.structure) or 'none'}")
            ev, search, rmap = ev2, search2, m2
            loc = loc2 if loc2.best is not None else loc
            map_info["reason"] = "lowers the held-out error"
        else:
            map_info["reason"] = f"does not lower the held-out error (gain {g.gain:.1f}, t {g.t_stat:.1f})"
            say(f"   residual_map not kept: {map_info['reason']}")
    timings["structure_s"] = time.perf_counter() - t0
    search = _free_stiffness_ratio(ev, search, split, nominal_free, fixed, has_T, unident, fs, info, say)
    structure = search.structure
    shapes = _hysteresis_shapes(ev, search, split, usable, fs, settings, say)

    # -- 6. refit on all usable rows
    t0 = time.perf_counter()
    rows_all = np.flatnonzero(usable)
    free = free_names(tuple(nominal_free), structure)
    say(f"6. refit of {len(free)} parameters on all {rows_all.size} usable rows ...")
    fs_final = replace(fs, max_nfev=min(fs.max_nfev, 15))
    final = fit(ev, search.fit.values, free, rows_all, noise_of(ev, search.fit.values, rows_all, fs), fs_final)
    unsure = [n for n in nominal_free if param_names.is_friction(n) and not final.sd.get(n, 0.0) <= settings.mu_sd_limit]
    if unsure:
        v = dict(final.values)
        for n in unsure:
            fixed[n] = _mu_note(int(n[3:]), final.sd[n], settings.mu_sd_limit)
            nominal_free.remove(n)
            v[n] = values0[n]
        free = free_names(tuple(nominal_free), structure)
        say(f"   {', '.join(unsure)} not identified by the data: kept at the filed value, refit")
        final = fit(ev, v, free, rows_all, final.noise, fs)
    final_map = None
    if rmap is not None and rmap.tendon is not None:  # one more step of the tendon map on all rows
        final_map = fit_tendon_map(_test_of(rmap), rmap.tendon, ev_orig.q_enc_mm, search_dirs(ev_orig),
                                   -_residual_all(ev, final.values, usable), ev.pose_q_jacobian(final.values),
                                   rows_all, final.noise.vector(False, nseg), previous=rmap)
    elif rmap is not None:  # the map again on all usable rows, with the final physics
        d_all = _dirs(ev_orig, final.values)
        final_map = fit_map(loc.best if mappable(loc.best) is None else _test_of(rmap), ev_orig.q_enc_mm, d_all,
                            -_residual_all(ev_orig, final.values, usable), rows_all,
                            channels=np.any(np.asarray(rmap.coef) != 0, axis=0),
                            pose=ev_orig.predict(final.values).pose, degree=rmap.channel_degrees or rmap.degree,
                            ridge=rmap.ridge or None)
    timings["final_fit_s"] = time.perf_counter() - t0
    name = desc.name if desc.name.endswith("_calibrated") else f"{desc.name}_calibrated"
    calibrated = description_with(desc, final.values, structure, name=name)
    if final_map is not None:
        calibrated = calibrated.with_effects(calibrated.effects + (Effect(rm.NAME, None, rm.to_params(final_map)),))
    src = data.source or "measured data"
    calibrated = replace(calibrated, text=f"{desc.text} - calibrated on {src}".strip(" -"))

    # -- outliers (for the error figures), before/after on the held-out blocks
    z_h, _ = residuals(ev, search.fit.values, split.held_out, search.noise, fs)
    wild = np.any(np.abs(z_h[:, :3]) > settings.outlier_z, axis=1)
    held_ok = split.held_out[~wild]
    z_all, _ = residuals(ev, final.values, rows_all, final.noise, fs)
    outlier_rows = rows_all[np.any(np.abs(z_all[:, :3]) > settings.outlier_z, axis=1)]
    before = _metrics_of(ev_orig, values0, held_ok)
    after = _metrics_of(ev, search.fit.values, held_ok)
    stages = {"as_given": before, "nominal_fit": _metrics_of(ev_orig, nominal_fit.values, held_ok)}
    if rmap is not None:
        stages["calibrated_physics_only"] = _metrics_of(ev_orig, search.fit.values, held_ok)
    stages["calibrated"] = after
    info["held_out_rows"] = int(split.held_out.size)
    info["held_out_outliers_excluded"] = int(wild.sum())

    effects = _effect_reports(structure, final, search.final_test, search.noise, loc, map_info, shapes)
    if final_map is not None:
        map_info.update(inputs=list(final_map.inputs), kind=final_map.kind, range=[list(r) for r in final_map.range],
                        period=final_map.period or None, n_coefficients=int(np.asarray(final_map.coef).size),
                        acts_on=final_map.acts_on,
                        uncertainty=({"x_mm": final_map.sd[0], "y_mm": final_map.sd[1], "phi_deg": final_map.sd[2]}
                                     if final_map.tendon is None else {"q_mm": final_map.sd[0]}))
    info["residual_map"] = map_info
    nominal = {
        "params": {n: final.values[n] for n in ev.table if ev.table[n].where == "nominal"},
        "uncertainty": {n: final.sd[n] for n in final.free if ev.table[n].where == "nominal"},
        "fixed": fixed,
        "filed": {n: values0[n] for n in ev.table if ev.table[n].where == "nominal"},
    }
    ident = _identifiability(final, structure, has_T, fixed)
    ident["not_identifiable_effects"] = dict(unident["effects"])
    if unident["frozen_camera"]:
        ident["notes"].insert(0, unident["frozen_camera"])
    features = {"t_s": ev.t_s, "q1_mm": ev.q_enc_mm[:, 0], "dirs": search_dirs(ev),
                "inputs": loc.extras.get("inputs", {}),
                "meas_x_mm": ev.measured[:, 0], "meas_y_mm": ev.measured[:, 1]}
    if nseg > 1:
        features["q2_mm"] = ev.q_enc_mm[:, 1]
    pr_final = ev.predict(final.values, rows_all)
    T_pred = np.full((ev.n_rows, nseg), np.nan)
    T_pred[rows_all] = pr_final.T_N
    features["T_N"] = T_pred
    res = {
        "as_given": _residual_all(ev_orig, values0, usable),
        "nominal_fit": _residual_all(ev_orig, nominal_fit.values, usable),
        "calibrated": _residual_all(ev, search.fit.values, usable),
        "physics_only": _residual_all(ev_orig, search.fit.values, usable),
    }
    for c in structure:  # what each effect explains: the calibrated model with it switched off
        v = dict(search.fit.values)
        for n in c.param_names:
            v[n] = ev.table[n].neutral
        res[f"without_{c.key}"] = _residual_all(ev, v, usable)
    vs_noise = verdict(res["calibrated"][held_ok], floor.floor, (final.noise.pos_mm, final.noise.ang_deg))
    say("   " + vs_noise["text"])
    timings["total_s"] = time.perf_counter() - t_start
    info["evaluations"] = ev.evaluations
    info["jacobian_evaluations"] = ev.jacobian_evaluations
    say(f"done in {timings['total_s']:.1f} s: held-out position MAE {before.pos_mae_mm:.3f} -> {after.pos_mae_mm:.3f} mm,"
        f" heading MAE {before.ang_mae_deg:.3f} -> {after.ang_mae_deg:.3f} deg")
    return CalibrationResult(
        calibrated, desc, effects, nominal, ident, before, after, stages, search, final, split, info, res, features,
        outlier_rows, timings["total_s"], timings, settings.variant, sampling, floor, vs_noise,
    )


def _dirs(ev: Evaluator, values) -> np.ndarray:
    """Motion directions of the tendons at every row under ``values`` (what predict_measured uses)."""
    return ev.tendon_mm(values, with_dirs=True)[1]


def _with_map(desc: Description, data: MeasuredData, m, dirs, variant: str, sampling,
              excluded: frozenset[str] = frozenset(), pose: np.ndarray | None = None) -> Evaluator:
    """An evaluator on ``data`` with the map's correction subtracted from the camera pose: its
    residuals are those of the physics plus the map (the map depends on the readings, or on the
    model's camera pose ``pose`` (n, 3) at the current fit, which the physics then barely moves)."""
    corr = map_correction(m, np.asarray(data.q_mm, float)[:, : desc.n_segments], dirs, pose=pose)
    shifted = replace(data, x_mm=data.x_mm - corr[:, 0], y_mm=data.y_mm - corr[:, 1], phi_deg=data.phi_deg - corr[:, 2])
    return Evaluator(desc, shifted, variant, sampling, excluded)


def _with_tendon_map(desc: Description, data: MeasuredData, m, variant: str, sampling,
                     excluded: frozenset[str] = frozenset()) -> Evaluator:
    """An evaluator whose drive side shifts a tendon by the map (``Evaluator.fixed_drive``)."""
    return Evaluator(desc, data, variant, sampling, excluded, (Effect(rm.NAME, None, rm.to_params(m)),))


def _test_of(m) -> InputTest:
    return InputTest(m.inputs, m.kind, Gain(0.0, 0.0, 0.0, 0), 0.0, 0.0, True, m.period or None)


def _locate(ev: Evaluator, data: MeasuredData, values, split: Split, noise: Noise, fs: FitSettings,
            floor_pos_mm: float, settings: CalibrationSettings) -> Location:
    """The residual of ``values`` tested against every input of the data (``locate.py``)."""
    blocks = split.block_rows()
    rows = np.concatenate(blocks)
    z = np.full((ev.n_rows, 3), np.nan)
    z[rows] = residuals(ev, values, rows, noise, fs)[0][:, :3]
    scored = np.zeros(ev.n_rows, bool)
    scored[rows] = np.all(np.abs(z[rows]) <= settings.search.wild_z, axis=1)  # wild camera points: not scored
    pr = ev.predict(values)
    dirs = pr.dirs
    inputs: dict[str, np.ndarray] = {}
    directions: dict[str, np.ndarray] = {}
    for j in range(ev.nseg):
        inputs[f"q{j + 1}_mm"] = ev.q_enc_mm[:, j]
        directions[f"q{j + 1}_mm"] = dirs[:, j]
    for name, col in (("rot_deg", data.rot_deg), ("ins_mm", data.ins_mm)):
        if col is not None and np.ptp(np.asarray(col, float)[np.isfinite(col)]) > 0:
            inputs[name] = np.asarray(col, float)
    inputs["t_s"] = ev.t_s
    T = ev.T_measured if ev.T_measured is not None and np.all(np.isfinite(ev.T_measured[rows])) else pr.T_N
    for j in range(ev.nseg):
        inputs[f"T{j + 1}_N"] = np.asarray(T, float)[:, j]
    for i, name in enumerate(("x_mm", "y_mm", "phi_deg")):
        inputs[name] = ev.measured[:, i]
    sigma = noise.vector(False, ev.nseg)
    loc = locate(inputs, directions, z, blocks, sigma, floor_pos_mm, fs.f_scale, fs.loss, settings.search.t_min,
                 settings.search.min_relative, scored)
    return replace(loc, extras={"inputs": inputs})  # the report plots the residual against its input


def _map_gain(ev: Evaluator, physics_values, values_with_map, m, test: InputTest, split: Split, noise: Noise,
              fs: FitSettings, search_settings: SearchSettings):
    """Physics + map against the physics alone, every time block scored (``structure.held_out_gain``):
    the physics alone at ``physics_values`` and, with the map, the physics at ``values_with_map`` plus a
    map of ``m``'s kind and target fitted on the other blocks (``residual_fit.cv_map_correction``). Both
    physics are fitted on the search's training blocks (their few parameters barely shrink those rows'
    residuals); the map, which has many, never predicts a block it saw."""
    blocks = split.block_rows()
    rows = np.concatenate(blocks)
    usable = np.zeros(ev.n_rows, bool)
    usable[rows] = True
    sigma = noise.vector(False, ev.nseg)
    r2 = -_residual_all(ev, values_with_map, usable)  # measured - predicted, the physics alone
    d_enc = search_dirs(ev)
    dirs = d_enc if m.tendon is not None else _dirs(ev, values_with_map)
    corr = cv_map_correction(m, test, ev.q_enc_mm, dirs, r2, ev.pose_q_jacobian(values_with_map),
                             ev.predict(values_with_map).pose, blocks, sigma)
    z_without = _residual_all(ev, physics_values, usable)[rows] / sigma
    z_with = (corr[rows] - r2[rows]) / sigma
    return held_out_gain(z_without, z_with, fs.f_scale, fs.loss, ("x", "y", "phi"), search_settings.t_min, 0.0)


def _free_stiffness_ratio(ev: Evaluator, search: SearchResult, split: Split, nominal_free: list[str], fixed: dict,
                          has_T: bool, unident: dict, fs: FitSettings, info: dict, say: Progress) -> SearchResult:
    """A tip load makes EI_2 / EI_1 identifiable under displacement control (the poses see F/EI_1 and
    the ratio; the common scale of F and EI stays unseen): free EI_2, keep it if the held-out criterion
    ``n ln(S/S') > ln n`` says so. Updates ``nominal_free`` and ``fixed``."""
    if has_T or ev.nseg < 2 or not any(c.name == "tip_load" for c in search.structure) or "EI_2_Nm2" in unident["nominal"]:
        return search
    say("   a tip load: freeing EI_2 (the stiffness ratio EI_2/EI_1 is then seen) ...")
    free = free_names(tuple(nominal_free) + ("EI_2_Nm2",), search.structure)
    fr = fit(ev, search.fit.values, free, split.train, search.noise, fs)
    S0 = _held_out_loss(ev, search.fit.values, split, search.noise, fs)
    S1 = _held_out_loss(ev, fr.values, split, search.noise, fs)
    n_res = 3 * split.held_out.size
    crit = n_res * math.log(max(S0, 1e-300) / max(S1, 1e-300)) - math.log(n_res)
    info["stiffness_ratio"] = {"held_out_loss_fixed": S0, "held_out_loss_free": S1, "criterion": crit,
                               "EI_2_Nm2": fr.values["EI_2_Nm2"], "kept": bool(crit > 0)}
    if not crit > 0:
        fixed["EI_2_Nm2"] = ("identifiable relative to EI_1 through the tip load, but freeing it does not lower the"
                             f" held-out error (criterion {crit:.1f} <= 0); kept at the filed value")
        return search
    nominal_free.append("EI_2_Nm2")
    fixed.pop("EI_2_Nm2", None)
    fixed["EI_1_Nm2"] = ("kept at the filed value as the scale: with a tip load and no tension readings the poses"
                         " see EI_2/EI_1 and F/EI_1 only (EI_2 and the load are fitted relative to it)")
    say(f"   EI_2 freed: {fr.values['EI_2_Nm2']:.4g} N m^2 (held-out criterion {crit:.1f})")
    return replace(search, fit=fr)


HELD_STILL_SHARE = 0.1  #: a tendon moved over less than this share of its admissible range is "held still"
FROZEN_SHARE = 0.02  #: a camera whose pose spans less than this share of the predicted span is "frozen"


def _unidentifiable(desc: Description, data: MeasuredData, usable: np.ndarray, ev: Evaluator, values0,
                    settings: CalibrationSettings) -> dict:
    """What this data cannot identify, and why: the parameters and effects of a tendon held still
    (or moved over too small a range), everything when the camera is frozen."""
    nseg = desc.n_segments
    rows = np.flatnonzero(usable)
    lo, hi = desc.q_range_mm()
    span = np.ptp(ev.q_enc_mm[rows], axis=0)
    nominal: dict[str, str] = {}
    effects: dict[str, str] = {}
    for j in range(nseg):
        if span[j] < HELD_STILL_SHARE * (hi - lo):
            why = (f"not identifiable from this data: tendon {j + 1} moved over {span[j]:.3g} mm only"
                   f" (< {HELD_STILL_SHARE:.0%} of its {hi - lo:.3g} mm range); kept at the filed value")
            nominal[param_names.mu(j + 1)] = why
            nominal[param_names.EI(j + 1)] = why
            for name in ("backlash", "compliance"):
                effects[f"{name}_{j + 1}"] = why
            if j == 1:
                effects["coupling"] = why
    meas = ev.measured[rows, :2]
    pred = ev.predict(values0, rows).pose[:, :2]
    meas_span, pred_span = float(np.max(np.ptp(meas, axis=0))), float(np.max(np.ptp(pred, axis=0)))
    frozen = ""
    if pred_span > 0 and meas_span < FROZEN_SHARE * pred_span:
        frozen = (f"not identifiable from this data: the camera pose spans {meas_span:.3g} mm while the model"
                  f" predicts {pred_span:.3g} mm for these readings (a frozen camera); every parameter kept at"
                  f" its filed value, no effect searched")
        for j in range(1, nseg + 1):
            nominal[param_names.mu(j)] = frozen
            nominal[param_names.EI(j)] = frozen
        for c in library(desc):
            effects[c.key] = frozen
    return {"nominal": nominal, "effects": effects, "frozen_camera": frozen}


def _mu_note(j: int, sd: float, limit: float) -> str:
    return (f"not identified by this data (sd {sd:.3g} > {limit}): it needs tendon {j} pulled and released"
            f" at several bends; kept at the filed value")


def search_dirs(ev: Evaluator) -> np.ndarray:
    return directions_from_sequence(ev.q_enc_mm, deadband_mm=1e-9)


def _hysteresis_shapes(ev: Evaluator, search: SearchResult, split: Split, usable: np.ndarray, fs: FitSettings,
                       settings: CalibrationSettings, say: Progress) -> dict[str, ShapeTest]:
    """For every backlash found: a play, or a smooth (Dahl-like) hysteresis? (``hysteresis_shape.py``)"""
    out: dict[str, ShapeTest] = {}
    r_on = _residual_all(ev, search.fit.values, usable)
    for c in search.structure:
        if c.name != "backlash":
            continue
        j = c.segment - 1
        off = dict(search.fit.values)
        for n in c.param_names:
            off[n] = ev.table[n].neutral
        r_off = _residual_all(ev, off, usable)
        sigma = search.noise.vector(False, ev.nseg)
        rows = np.flatnonzero(usable)  # wild points: off the calibrated model (with the backlash)
        rows = rows[np.all(np.abs(r_on[rows] / sigma) <= settings.search.wild_z, axis=1)]
        blocks = [rows[(rows >= a) & (rows <= b)] for a, b, _ in split.blocks]
        u = ev.tendon_mm(off)[:, j]
        J = ev.pose_q_jacobian(off)[:, :, j]
        out[c.key] = shape_test(u, r_off, J, sigma, [b for b in blocks if b.size], search.fit.values[c.param_names[0]],
                                c.segment, fs.f_scale, fs.loss, settings.search.t_min)
        say(f"   {c.key}: {out[c.key].note()}")
    return out


def _effect_reports(structure, final: FitResult, test: StructureTest, noise: Noise, loc: Location | None = None,
                    map_info: dict | None = None, shapes: dict | None = None) -> tuple[EffectReport, ...]:
    out = []
    for c in structure:
        params = {k: float(final.values[n]) for k, n in zip(c.param_keys, c.param_names)}
        unc = {k: float(final.sd.get(n, math.nan)) for k, n in zip(c.param_keys, c.param_names)}
        extra = {"shape": shapes[c.key].as_dict()} if shapes and c.key in shapes else {}
        out.append(EffectReport(c.name, c.segment, params, unc, extra))
    if loc is not None and loc.best is not None:
        short = [n.split("_")[0] for n in loc.best.inputs]
        corr = (test.correlates_with() if test is not None and test.all.significant else []) or short
        extra = {
            "correlates_with": corr,
            **loc.unexplained_entry(),
            "held_out_gain": loc.best.gain.gain,
            "held_out_share": loc.best.gain.relative,
            "t_stat": loc.best.gain.t_stat,
            "channels": dict(loc.best.gain.per_channel),
            "residual_map": dict(map_info or {}),
            "note": "residual structure no effect of the library explains; see report.md",
        }
        if test is not None:
            extra["groups"] = {k: {"gain": g.gain, "share": g.relative, "t_stat": g.t_stat, "significant": g.significant}
                               for k, g in test.groups.items()}
        out.append(EffectReport("unexplained", None, {"pos_rms_mm": loc.best.size_mm, "ang_rms_deg": loc.best.size_deg},
                                {}, extra))
    return tuple(out)


def _identifiability(final: FitResult, structure, has_T: bool, fixed: dict) -> dict:
    notes = []
    if not has_T:
        for c in structure:
            if c.name in ("compliance", "coupling", "tip_load"):
                seg = {"compliance": c.segment, "coupling": 2, "tip_load": None}[c.name]
                on = f"EI_{seg}" if seg else "EI"
                notes.append(
                    f"{c.key}: without tension readings the chain sees its parameters only relative to {on}"
                    f" (c*EI or F/EI); the value holds for the filed {on}"
                )
    pairs = [{"a": a, "b": b, "correlation": r} for a, b, r in final.strongly_correlated(0.95)]
    for p in pairs:
        notes.append(f"{p['a']} and {p['b']} are correlated {p['correlation']:+.3f}: the data separates them poorly")
    return {
        "fixed": fixed,
        "condition_number": final.condition,
        "strong_correlations": pairs,
        "notes": notes,
        "free": list(final.free),
    }
