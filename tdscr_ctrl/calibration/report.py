"""report.json, report.md and the residual plots of a calibration.

report.json (schema ``tdscr-calibration-report/1``, documented in docs/calibration.md):
``effects`` is a list of ``{name, segment, params, uncertainty}`` (names from the library
or ``unexplained``; segment 1, 2 or null); ``before`` / ``after`` hold the held-out
``pos_mae_mm, ang_mae_deg, pos_max_mm, ang_max_deg``; the rest documents how the result
came about (nominal parameters, identifiability, the search's rounds, data, timing).
Plots use matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from pathlib import Path

import numpy as np

from .. import __version__ as version
from ..description import load_description, write_description
from ..errors import DescriptionError
from .metrics import reduction
from .pipeline import CalibrationResult

SCHEMA = "tdscr-calibration-report/1"
#: header line that records how the calibration read its rows (tdscr predict --rows auto follows it)
ROWS_TAG = "Rows of the calibration data read as:"


def _clean(v):
    """JSON-safe: NaN/inf -> None, numpy scalars -> float."""
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def report_dict(res: CalibrationResult, data_path: str, model_path: str, out_model: str) -> dict:
    m = lambda x: {k: v for k, v in x.as_dict().items() if k != "n_rows"}  # noqa: E731
    rounds = []
    for r in res.search.rounds:
        rounds.append({
            "round": r.index,
            "structure": list(r.structure),
            "noise": {"pos_mm": r.noise.pos_mm, "ang_deg": r.noise.ang_deg, "T_N": r.noise.T_N},
            "held_out_loss": r.held_out_loss,
            "held_out_rows": r.held_out_rows,
            "wild_rows": r.wild_rows,
            "explainable_structure": {"gain": r.explainable.gain, "share": r.explainable.relative,
                                      "t_stat": r.explainable.t_stat, "significant": r.explainable.significant},
            "moves": [mv.as_dict() for mv in r.moves],
            "accepted": list(r.accepted),
            "seconds": r.seconds,
        })
    return _clean({
        "schema": SCHEMA,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "data": {"path": str(data_path), **res.data_info},
        "model": {"input": str(model_path), "output": str(out_model), "variant": res.variant},
        "effects": [e.as_dict() for e in res.effects],
        "before": m(res.before),
        "after": m(res.after),
        "held_out": {
            "rows": res.before.n_rows,
            "outliers_excluded": res.data_info.get("held_out_outliers_excluded", 0),
            "blocks": res.split.describe(res.features["t_s"]),
            "reduction": reduction(res.before, res.after),
        },
        "stages": {k: m(v) for k, v in res.stages.items()},
        "nominal": res.nominal,
        "identifiability": res.identifiability,
        "noise": {"pos_mm": res.final_fit.noise.pos_mm, "ang_deg": res.final_fit.noise.ang_deg,
                  "T_N": res.final_fit.noise.T_N},
        "noise_floor": None if res.noise_floor is None else res.noise_floor.as_dict(),
        "residual_vs_noise": res.residual_vs_noise,
        "search": rounds,
        "dropped_by_backward_check": list(res.search.dropped),
        "timing_s": res.timings,
    })


# ---- plots -------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _feature_for(res: CalibrationResult, name: str, segment: int | None, extra: dict | None = None):
    """(x values, x label, channel index, channel label, colour values or None) that show an effect."""
    f = res.features
    dirs = f["dirs"]
    if name == "backlash":
        j = segment - 1
        return f[f"q{segment}_mm"], f"encoder q{segment} (mm)", 2, "heading residual (deg)", dirs[:, j], f"direction of tendon {segment}"
    if name in ("compliance", "coupling"):
        j = (segment - 1) if name == "compliance" else 1
        return f["T_N"][:, j], f"tension T{j + 1} (N, calibrated model)", 2, "heading residual (deg)", dirs[:, j], f"direction of tendon {j + 1}"
    if name == "drift":
        return f["t_s"], "time (s)", 2, "heading residual (deg)", None, ""
    if name == "tip_load":
        return f["q1_mm"], "encoder q1 (mm)", 0, "x residual (mm)", f.get("q2_mm"), "q2 (mm)"
    if name == "camera_misalignment":
        return None, "", 0, "", None, ""
    # unexplained: the input the structure test placed it in (locate.py)
    extra = extra or {}
    chans = extra.get("channels", {})
    ch = max(range(3), key=lambda i: chans.get(("x", "y", "phi")[i], 0.0)) if chans else 0
    label = ("x residual (mm)", "y residual (mm)", "heading residual (deg)")[ch]
    inputs = extra.get("inputs")
    if inputs:
        top = inputs[0]
        x = f["inputs"][top]
        if len(inputs) > 1:
            return x, top, ch, label, f["inputs"][inputs[1]], inputs[1]
        if extra.get("kind") == "hysteretic" and top.startswith("q"):
            j = int(top[1]) - 1
            return x, top, ch, label, dirs[:, j], f"direction of tendon {j + 1}"
        return x, top, ch, label, None, ""
    top = extra.get("correlates_with", ["q1"])[0]
    if top.startswith("dir"):
        j = int(top[3:]) - 1
        return f[f"q{j + 1}_mm"], f"encoder q{j + 1} (mm)", ch, label, dirs[:, j], f"direction of tendon {j + 1}"
    if top == "t":
        return f["t_s"], "time (s)", ch, label, None, ""
    if top == "q1*q2":
        return f["q1_mm"], "encoder q1 (mm)", ch, label, f.get("q2_mm"), "q2 (mm)"
    return f[f"{top}_mm"], f"encoder {top} (mm)", ch, label, None, ""


def plot_effect(res: CalibrationResult, name: str, segment: int | None, path: Path, extra: dict | None = None) -> Path:
    """Residuals of the calibrated model without this effect (left) and with it (right), against
    the feature that shows it; for ``unexplained``: the nominal fit and the calibrated model."""
    plt = _plt()
    key = name if segment is None else f"{name}_{segment}"
    fallback = "physics_only" if name == "unexplained" else "nominal_fit"
    before = res.residuals.get(f"without_{key}", res.residuals[fallback])
    after = res.residuals["calibrated"]
    left = f"without {key}" if f"without_{key}" in res.residuals else fallback.replace("_", " ")
    ok = np.all(np.isfinite(after), axis=1)
    held = np.zeros(ok.size, dtype=bool)
    held[res.split.held_out] = True
    if name == "camera_misalignment":
        fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
        X, Y = res.features["meas_x_mm"], res.features["meas_y_mm"]
        span = max(np.ptp(X[ok]), np.ptp(Y[ok]), 1.0)
        big = np.nanpercentile(np.hypot(before[ok, 0], before[ok, 1]), 95) or 1.0
        k = 0.08 * span / big  # arrows: the 95th percentile residual is 8 % of the workspace
        for ax, r, title in ((axes[0], before, left), (axes[1], after, "calibrated")):
            ax.quiver(X[ok], Y[ok], -r[ok, 0] * k, -r[ok, 1] * k, angles="xy", scale_units="xy", scale=1.0, width=0.003)
            ax.set_title(f"{title}: measured - predicted (x{k:.3g})")
            ax.set_xlabel("measured x (mm)")
            ax.set_aspect("equal", adjustable="box")
        axes[0].set_ylabel("measured y (mm)")
    else:
        fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharex=True, sharey=True)
        x, xlabel, ch, ylabel, colour, clabel = _feature_for(res, name, segment, extra)
        lim = np.nanpercentile(np.abs(before[ok, ch]), 99.5) * 1.15 or 1.0
        for ax, r, title in ((axes[0], before, left), (axes[1], after, "calibrated")):
            if colour is not None and clabel.startswith("direction"):
                for sgn, col, lab in ((1, "tab:red", "pulled"), (-1, "tab:blue", "released")):
                    sel = ok & (colour == sgn)
                    ax.scatter(x[sel], r[sel, ch], s=10, color=col, label=lab)
            elif colour is not None:
                sc = ax.scatter(x[ok], r[ok, ch], s=10, c=colour[ok], cmap="viridis")
                fig.colorbar(sc, ax=ax, label=clabel)
            else:
                ax.scatter(x[ok], r[ok, ch], s=10, color="tab:purple")
            ax.scatter(x[ok & held], r[ok & held, ch], s=28, facecolors="none", edgecolors="k", linewidths=0.5,
                       label="held out")
            ax.axhline(0.0, color="0.5", lw=0.8)
            ax.set_title(title)
            ax.set_xlabel(xlabel)
            ax.set_ylim(-lim, lim)
        axes[0].set_ylabel(ylabel)
        axes[1].legend(loc="upper right", fontsize=8, title=clabel if clabel.startswith("direction") else None)
    label = name if segment is None else f"{name} (segment {segment})"
    fig.suptitle(f"{label}: residuals (predicted - measured) against what shows it")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_errors(res: CalibrationResult, path: Path) -> Path:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    held = res.split.held_out
    keep = np.setdiff1d(held, res.outlier_rows)
    for stage, colour in (("as_given", "tab:red"), ("nominal_fit", "tab:orange"), ("calibrated", "tab:green")):
        r = res.residuals[stage][keep]
        r = r[np.all(np.isfinite(r), axis=1)]
        pos, ang = np.hypot(r[:, 0], r[:, 1]), np.abs(r[:, 2])
        axes[0].hist(pos, bins=30, histtype="step", color=colour, label=stage.replace("_", " "), lw=1.5)
        axes[1].hist(ang, bins=30, histtype="step", color=colour, label=stage.replace("_", " "), lw=1.5)
    axes[0].set_xlabel("held-out tip position error (mm)")
    axes[1].set_xlabel("held-out heading error (deg)")
    axes[0].set_ylabel("rows")
    axes[0].legend()
    fig.suptitle("held-out errors: the description as given, after the nominal fit, calibrated")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_time(res: CalibrationResult, path: Path) -> Path:
    plt = _plt()
    t = res.features["t_s"]
    fig, axes = plt.subplots(3, 1, figsize=(10, 6.5), sharex=True)
    held = np.zeros(t.size, dtype=bool)
    held[res.split.held_out] = True
    for a, (ch, lab) in enumerate(((0, "x (mm)"), (1, "y (mm)"), (2, "heading (deg)"))):
        for stage, colour in (("nominal_fit", "tab:orange"), ("calibrated", "tab:green")):
            r = res.residuals[stage][:, ch]
            axes[a].plot(t, r, ".", ms=3, color=colour, label=stage.replace("_", " "))
        for (i0, i1, h) in res.split.blocks:
            if h:
                axes[a].axvspan(t[i0], t[i1], color="0.9", zorder=0)
        axes[a].set_ylabel(lab)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time (s); grey: held-out blocks")
    fig.suptitle("residuals (predicted - measured) in time")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


# ---- markdown ----------------------------------------------------------------------------
def _fmt(v: float, sd: float | None = None) -> str:
    if v is None or not np.isfinite(v):
        return "-"
    s = f"{v:.4g}"
    if sd is not None and np.isfinite(sd):
        s += f" ± {sd:.2g}"
    return s


def _noise_lines(rep: dict) -> list[str]:
    nf, vs = rep.get("noise_floor"), rep.get("residual_vs_noise") or {}
    if nf is None:
        return []
    L = ["## Noise floor", "", "| estimate | position (mm, 1 sd per axis) | heading (deg) | from |", "|---|---|---|---|"]
    for k in ("sensor", "repeated_rows", "differences"):
        e = nf.get(k)
        if e is None:
            L.append(f"| {k.replace('_', ' ')} | - | - | not available from this data |" if k != "sensor"
                     else "| sensor | - | - | no sensor description given (--sensors FILE) |")
        else:
            L.append(f"| {k.replace('_', ' ')} | {_fmt(e['pos_mm'])} | {_fmt(e['ang_deg'])} | {e['note']} |")
    L.append("")
    if vs.get("text"):
        L.append(f"**Held-out residual against the noise floor:** {vs['text']}.")
        L.append("")
    return L


def report_markdown(rep: dict, figures: dict[str, str]) -> str:
    red = rep["held_out"]["reduction"]
    L = [f"# Calibration report: {Path(rep['data']['path']).name}", ""]
    L.append(f"Data `{rep['data']['path']}`: {rep['data']['rows_read']} rows read, {rep['data']['rows_used']} used,"
             f" {rep['data']['rows_skipped_nan']} skipped (NaN). Model `{rep['model']['input']}` -> `{rep['model']['output']}`."
             f" Tension readings {'used' if rep['data'].get('tension_used') else 'not available/used'}.")
    L.append("")
    L.append(f"## Held-out error ({rep['held_out']['rows']} rows in {sum(bl['held_out'] for bl in rep['held_out']['blocks'])}"
             f" time blocks; {rep['held_out']['outliers_excluded']} camera outliers excluded)")
    L.append("")
    L.append("| | position MAE (mm) | heading MAE (deg) | position max (mm) | heading max (deg) |")
    L.append("|---|---|---|---|---|")
    for k, v in rep["stages"].items():
        L.append(f"| {k.replace('_', ' ')} | {v['pos_mae_mm']:.4f} | {v['ang_mae_deg']:.4f} | {v['pos_max_mm']:.4f} | {v['ang_max_deg']:.4f} |")
    L.append(f"| reduction | {red['pos_mae_mm']:.0%} | {red['ang_mae_deg']:.0%} | {red['pos_max_mm']:.0%} | {red['ang_max_deg']:.0%} |")
    L.append("")
    L.append("`before` in report.json is *as given*, `after` is *calibrated* (fitted on the training blocks only).")
    L.append("")
    L.extend(_noise_lines(rep))
    L.append("## Effects found")
    L.append("")
    found = [e for e in rep["effects"] if e["name"] != "unexplained"]
    if not found:
        L.append("None: the data supports no effect of the library beyond the nominal model.")
    else:
        L.append("| effect | segment | parameters (± 1 sd) |")
        L.append("|---|---|---|")
        for e in found:
            ps = ", ".join(f"{k} = {_fmt(v, e['uncertainty'].get(k))}" for k, v in e["params"].items())
            L.append(f"| {e['name']} | {e['segment'] if e['segment'] is not None else '-'} | {ps} |")
        for e in found:
            if e.get("shape"):
                L.append("")
                L.append(f"Shape of {e['name']} {e['segment']}: **{e['shape']['shape']}**: {e['shape']['note']}.")
    un = [e for e in rep["effects"] if e["name"] == "unexplained"]
    for e in un:
        L.append("")
        per = f", period {e['period']:.4g} ({e['inputs'][0]})" if e.get("period") else ""
        L.append(f"**Unexplained structure** (no library effect explains it): **{e.get('kind', '?')}** in"
                 f" **{', '.join(e.get('inputs') or e['correlates_with'])}**{per}, held-out RMS"
                 f" {e['params']['pos_rms_mm']:.3f} mm / {e['params']['ang_rms_deg']:.3f} deg,"
                 f" {e['held_out_share']:.0%} of the held-out loss (t = {e['t_stat']:.1f}); channels (loss gain): "
                 + ", ".join(f"{k} {v:.1f}" for k, v in e["channels"].items()) + ".")
        ev = e.get("evidence", {})
        if ev.get("tests"):
            L.append("")
            L.append("| inputs | test | held-out gain | t | size (mm) | size (deg) | counts |")
            L.append("|---|---|---|---|---|---|---|")
            for t in ev["tests"]:
                L.append(f"| {', '.join(t['inputs'])} | {t['kind']} | {_fmt(t['gain'])} | {_fmt(t['t_stat'])} |"
                         f" {_fmt(t['size_mm'])} | {_fmt(t['size_deg'])} | {'yes' if t['significant'] else 'no'} |")
    dd = rep["data"].get("residual_map") or {}
    if dd.get("kept"):
        L.append("")
        u = dd.get("uncertainty", {})
        L.append(f"**Data-driven term** `residual_map` (not a physical effect): a {dd['kind']} function of"
                 f" {', '.join(dd['inputs'])} over {dd['range']}, {dd['n_coefficients']} coefficients, acting on the"
                 f" {dd.get('acts_on', 'camera')} (model.toml); held-out loss gain {dd['held_out_gain']:.1f} (t = {dd['t_stat']:.1f});"
                 + (f" uncertainty (RMS 1 sd) {u.get('x_mm', float('nan')):.3g} / {u.get('y_mm', float('nan')):.3g} mm,"
                    f" {u.get('phi_deg', float('nan')):.3g} deg;" if "q_mm" not in u else
                    f" a shift of {dd['acts_on']}'s displacement (drive side), uncertainty (RMS 1 sd) {u['q_mm']:.3g} mm;")
                 + " zero outside the range the data covered."
                 f" Effects found with the structure removed: {', '.join(dd['search_with_structure_removed']) or 'none'}"
                 f" (first search: {', '.join(dd['search_as_first_run']) or 'none'}).")
    elif dd.get("reason"):
        L.append("")
        L.append(f"No data-driven term: {dd['reason']}.")
    L.append("")
    L.append("## Nominal parameters")
    L.append("")
    L.append("| parameter | filed | calibrated (± 1 sd) | note |")
    L.append("|---|---|---|---|")
    nom = rep["nominal"]
    for k, v in nom["params"].items():
        note = nom["fixed"].get(k, "fitted")
        L.append(f"| {k} | {_fmt(nom['filed'][k])} | {_fmt(v, nom['uncertainty'].get(k))} | {note} |")
    L.append("")
    L.append("## Identifiability")
    L.append("")
    L.append(f"Condition number of J^T J (parameters in typical-size units): {rep['identifiability']['condition_number']:.3g}.")
    for n in rep["identifiability"]["notes"]:
        L.append(f"- {n}")
    L.append("")
    L.append("## Search")
    L.append("")
    L.append("Each round: linearised screening of every candidate, full fits of the promising ones on the"
             " training blocks, scored on the held-out blocks (criterion n ln(S/S') - k ln n > 0, paired t >= "
             "t_min, share of the explainable structure >= alpha).")
    for r in rep["search"]:
        L.append("")
        es = r["explainable_structure"]
        L.append(f"**Round {r['round']}** (structure: {', '.join(r['structure']) or 'nominal'}; noise"
                 f" {r['noise']['pos_mm']:.3g} mm / {r['noise']['ang_deg']:.3g} deg; held-out loss {r['held_out_loss']:.1f};"
                 f" explainable {es['gain']:.1f}{' (significant)' if es['significant'] else ''}; {r['seconds']:.1f} s):"
                 f" accepted {' + '.join(r['accepted']) or 'nothing'}")
        L.append("")
        L.append("| move | k | linearised gain | held-out gain | criterion | t | share | decision |")
        L.append("|---|---|---|---|---|---|---|---|")
        for mv in r["moves"][:10]:
            L.append(f"| {' + '.join(mv['keys'])} | {mv['n_params']} | {_fmt(mv['linear_gain'])} | {_fmt(mv['gain'])} |"
                     f" {_fmt(mv['criterion'])} | {_fmt(mv['t_stat'])} | {_fmt(mv['share'])} | {mv['reason']} |")
    L.append("")
    L.append("## Figures")
    for title, f in figures.items():
        L.append("")
        L.append(f"### {title}")
        L.append("")
        L.append(f"![{title}]({f})")
    t = rep["timing_s"]
    L.append("")
    L.append(f"Run time {t['total_s']:.1f} s (build {t.get('build_s', 0):.1f} s, nominal fit {t.get('nominal_fit_s', 0):.1f} s,"
             f" search {t.get('search_s', 0):.1f} s, final fit {t.get('final_fit_s', 0):.1f} s).")
    L.append("")
    return "\n".join(L)


def write_report(res: CalibrationResult, out_dir: Path, data_path: str, model_path: str,
                 final_dir: Path | None = None) -> dict[str, Path]:
    """Write report.json, report.md and the figures into ``out_dir``; returns their paths.

    ``final_dir``: where the files will end up when ``out_dir`` is a staging directory
    (the report names the calibrated model there)."""
    out_dir = Path(out_dir)
    rep = report_dict(res, data_path, model_path, str(Path(final_dir or out_dir) / "model.toml"))
    figures: dict[str, str] = {}
    paths: dict[str, Path] = {}
    paths["errors"] = plot_errors(res, out_dir / "errors.png")
    figures["Held-out errors before and after"] = "errors.png"
    for e in res.effects:
        key = e.name if e.segment is None else f"{e.name}_{e.segment}"
        p = plot_effect(res, e.name, e.segment, out_dir / f"residuals_{key}.png", e.extra)
        paths[key] = p
        label = e.name + (f" (segment {e.segment})" if e.segment is not None else "")
        figures[f"Residuals against what explains {label}"] = p.name
    paths["time"] = plot_time(res, out_dir / "residuals_time.png")
    figures["Residuals in time"] = "residuals_time.png"
    (out_dir / "report.json").write_text(json.dumps(rep, indent=2))
    (out_dir / "report.md").write_text(report_markdown(rep, figures))
    paths["report.json"] = out_dir / "report.json"
    paths["report.md"] = out_dir / "report.md"
    return paths


def model_header(res: CalibrationResult, data_path: str, model_path: str) -> str:
    """Provenance comment of the calibrated description (what, from which data, how good)."""
    try:
        digest = hashlib.sha256(Path(data_path).read_bytes()).hexdigest()[:16]
    except OSError:
        digest = "unavailable"
    info = res.data_info
    lines = [
        f"Calibrated description written by `tdscr calibrate` (tdscr-ctrl {version}),"
        f" {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.",
        f"Data: {data_path} (sha256 {digest}...), {info['rows_used']} of {info['rows_read']} rows used,"
        f" {info['rows_skipped_nan']} skipped (NaN).",
        f"Starting description: {model_path} (variant {res.variant}).",
        f"{ROWS_TAG} {res.sampling}",
    ]
    nom = res.nominal
    parts = []
    for k, v in nom["params"].items():
        if k in nom["fixed"]:
            parts.append(f"{k} = {v:.6g} (filed; not identified)")
        else:
            parts.append(f"{k} = {v:.6g} +- {nom['uncertainty'].get(k, float('nan')):.2g}")
    lines.append("Nominal parameters (calibrated on this data): " + "; ".join(parts) + ".")
    found = [e for e in res.effects if e.name != "unexplained"]
    if found:
        for e in found:
            where = f" (segment {e.segment})" if e.segment is not None else ""
            ps = ", ".join(f"{k} = {v:.6g} +- {e.uncertainty.get(k, float('nan')):.2g}" for k, v in e.params.items())
            lines.append(f"Effect found: {e.name}{where}: {ps}.")
    else:
        lines.append("Effects found: none (the data supports no effect of the library).")
    for e in res.effects:
        if e.name == "unexplained":
            kept = e.extra.get("residual_map", {}).get("kept")
            lines.append(
                f"Unexplained residual structure: {e.extra.get('kind')} in {', '.join(e.extra.get('inputs', []))},"
                f" held-out RMS {e.params['pos_rms_mm']:.3g} mm / {e.params['ang_rms_deg']:.3g} deg;"
                + (" modelled by the data-driven residual_map below (not a physical effect)." if kept
                   else " not modelled in this file.")
            )
    b, a = res.before, res.after
    lines.append(
        f"Held-out error (rows the fit never saw): position MAE {b.pos_mae_mm:.4g} -> {a.pos_mae_mm:.4g} mm,"
        f" heading MAE {b.ang_mae_deg:.4g} -> {a.ang_mae_deg:.4g} deg."
    )
    lines.append("Full report: report.md and report.json beside this file.")
    return "\n".join(lines)


def write_model(res: CalibrationResult, path: Path, data_path: str, model_path: str) -> Path:
    """Write the calibrated description and check that it loads back as the same description."""
    path = Path(path)
    write_description(res.description, path, model_header(res, data_path, model_path))
    back = load_description(path)
    if back.effects != res.description.effects or back.segments != res.description.segments:
        raise DescriptionError(path, "-", "the written description does not read back as written")
    return path
