"""The data-driven residual term ``residual_map``: a smooth correction of the measured tip pose.

Not physics: where calibration finds residual structure that no effect of the library
explains (``calibration/locate.py``), it may add this term, an additive correction of what
the camera reports (x_mm, y_mm, phi_deg), fitted to the residuals as a smooth function of
the inputs the structure test named. The description file holds it as one ``[[effect]]``
with ``name = "residual_map"`` (keys: ``description.DATA_DRIVEN_EFFECTS``); this module is
its one evaluation, used by ``effects.predict_measured`` (prediction, the calibration's
evaluator, ``tdscr predict``) and by :func:`correction` for the plant and the controller.

Basis (inputs scaled to [-1, 1] over the range the data covered, ``range``):

- ``periodic`` (one input u): sine and cosine of ``2 pi h u / period``, h = 1..``harmonics``,
  each times ``[1, q1, q2]`` (scaled readings): a periodic error whose effect on the pose
  depends smoothly on the pose;
- ``smooth``: Legendre polynomials P1..P``degree`` of each input, and for one input its
  products P1, P2 with the other readings; for two inputs all products up to ``degree``;
- ``hysteretic`` (one tendon reading): the smooth basis plus ``dir * [P0..P3]`` of it and
  ``dir`` times the other readings, with ``dir`` that tendon's motion direction.

Coefficients per channel: ``coef_x_mm``, ``coef_y_mm``, ``coef_phi_deg`` (one per column);
``sd_*`` their RMS prediction uncertainty over the data. Outside the covered range
(``range`` widened by ``RANGE_MARGIN``) the correction is zero, with a
:class:`ResidualMapWarning`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from numpy.polynomial import legendre

NAME = "residual_map"
#: what the correction can depend on (all known wherever a pose is predicted): encoder readings,
#: the model's entry tensions and the model's camera pose before the correction
INPUTS = ("q1_mm", "q2_mm", "T1_N", "T2_N", "x_mm", "y_mm", "phi_deg")
KINDS = ("periodic", "smooth", "hysteretic")
CHANNELS = ("x_mm", "y_mm", "phi_deg")
RANGE_MARGIN = 0.02  #: share of each input's span the map still covers beyond the data


class ResidualMapWarning(UserWarning):
    """Rows outside the range the residual map was fitted on: its correction is zero there."""


@dataclass(frozen=True)
class ResidualMap:
    """One fitted residual map (see the module docstring); arrays in file units."""

    inputs: tuple[str, ...]
    kind: str
    range: tuple[tuple[float, float], ...]  # per input: (lo, hi) the data covered
    q_range_mm: tuple[tuple[float, float], ...]  # per tendon reading: (lo, hi) for the modulation
    period: float = 0.0
    harmonics: int = 2
    degree: int = 6
    coef: np.ndarray | None = None  # (n_basis, 3)
    sd: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def n_basis(self) -> int:
        dummy = {n: np.zeros(1) for n in INPUTS}
        return basis(self, dummy, np.ones((1, len(self.q_range_mm)))).shape[1]


def _scale(u, lo_hi):
    lo, hi = lo_hi
    return 2.0 * (np.asarray(u, float) - lo) / (hi - lo) - 1.0 if hi > lo else np.zeros_like(np.asarray(u, float))


def _P(x, deg):
    return legendre.legvander(np.clip(x, -1.5, 1.5), deg)[:, 1:]


def basis(m: ResidualMap, values: dict[str, np.ndarray], dirs: np.ndarray) -> np.ndarray:
    """Basis columns (n, k) at rows whose inputs are ``values`` (name -> (n,)) and directions (n, nseg)."""
    q = [_scale(values[f"q{j + 1}_mm"], r) for j, r in enumerate(m.q_range_mm)]
    u = [_scale(values[n], r) for n, r in zip(m.inputs, m.range)]
    n = u[0].size
    if m.kind == "periodic":
        raw = np.asarray(values[m.inputs[0]], float)
        mod = np.column_stack([np.ones(n)] + q)
        cols = []
        for h in range(1, m.harmonics + 1):
            a = 2 * np.pi * h * raw / m.period
            for f in (np.sin(a), np.cos(a)):
                cols.append(f[:, None] * mod)
        return np.column_stack(cols)
    if len(u) == 2:
        P1, P2 = legendre.legvander(np.clip(u[0], -1.5, 1.5), m.degree), legendre.legvander(np.clip(u[1], -1.5, 1.5), m.degree)
        return np.column_stack([P1[:, a] * P2[:, b] for a in range(m.degree + 1) for b in range(m.degree + 1)
                                if 0 < a + b <= m.degree])
    cols = [_P(u[0], m.degree)]
    own = m.inputs[0]
    for j, qj in enumerate(q):
        if own != f"q{j + 1}_mm":
            cols.append(_P(u[0], 2) * qj[:, None])
    if m.kind == "hysteretic":
        j = int(own[1]) - 1
        d = np.asarray(dirs, float)[:, j]
        cols.append(legendre.legvander(np.clip(u[0], -1.5, 1.5), 3) * d[:, None])
        cols += [(d * qj)[:, None] for k, qj in enumerate(q) if k != j]
    return np.column_stack(cols)


def inside(m: ResidualMap, values: dict[str, np.ndarray]) -> np.ndarray:
    """Rows whose inputs lie in the covered range (widened by RANGE_MARGIN of its span)."""
    ok = np.ones(np.asarray(values[m.inputs[0]]).size, dtype=bool)
    for name, (lo, hi) in zip(m.inputs, m.range):
        pad = RANGE_MARGIN * (hi - lo)
        v = np.asarray(values[name], float)
        ok &= (v >= lo - pad) & (v <= hi + pad)
    return ok


def evaluate(m: ResidualMap, values: dict[str, np.ndarray], dirs: np.ndarray, warn: bool = True) -> np.ndarray:
    """The correction (n, 3) in mm, mm, deg; zero (with a warning) outside the covered range."""
    A = basis(m, values, dirs)
    out = A @ np.asarray(m.coef, float)
    ok = inside(m, values)
    if not ok.all():
        out[~ok] = 0.0
        if warn:
            warnings.warn(
                f"residual_map: {int((~ok).sum())} of {ok.size} rows lie outside the range its data covered"
                f" ({', '.join(f'{n} {lo:.4g}..{hi:.4g}' for n, (lo, hi) in zip(m.inputs, m.range))}):"
                f" no correction there", ResidualMapWarning, stacklevel=3)
    return out


def to_params(m: ResidualMap) -> dict:
    """The ``[[effect]]`` table's keys (description.DATA_DRIVEN_EFFECTS) of a map."""
    c = np.asarray(m.coef, float)
    return {
        "inputs": list(m.inputs), "kind": m.kind, "range": [list(map(float, r)) for r in m.range],
        "q_range_mm": [list(map(float, r)) for r in m.q_range_mm], "period": float(m.period),
        "harmonics": int(m.harmonics), "degree": int(m.degree),
        "coef_x_mm": [float(v) for v in c[:, 0]], "coef_y_mm": [float(v) for v in c[:, 1]],
        "coef_phi_deg": [float(v) for v in c[:, 2]],
        "sd_x_mm": float(m.sd[0]), "sd_y_mm": float(m.sd[1]), "sd_phi_deg": float(m.sd[2]),
    }


def from_params(p) -> ResidualMap:
    cols = [np.asarray(p[k], float).ravel() for k in ("coef_x_mm", "coef_y_mm", "coef_phi_deg")]
    coef = np.column_stack(cols) if len({c.size for c in cols}) == 1 else np.zeros((0, 3))  # check() says why
    return ResidualMap(tuple(p["inputs"]), str(p["kind"]), tuple(tuple(map(float, r)) for r in p["range"]),
                       tuple(tuple(map(float, r)) for r in p["q_range_mm"]), float(p["period"]),
                       int(p["harmonics"]), int(p["degree"]), coef,
                       (float(p["sd_x_mm"]), float(p["sd_y_mm"]), float(p["sd_phi_deg"])))


def check(m: ResidualMap, n_segments: int) -> str | None:
    """Why a map cannot be evaluated (None: it can)."""
    if m.kind not in KINDS:
        return f"kind must be one of {', '.join(KINDS)}, got {m.kind!r}"
    if not 1 <= len(m.inputs) <= 2 or any(n not in INPUTS for n in m.inputs):
        return f"inputs must be one or two of {', '.join(INPUTS)}, got {list(m.inputs)}"
    if any(n in ("q2_mm", "T2_N") for n in m.inputs) and n_segments < 2:
        return "an input of tendon 2 needs two segments"
    if len(m.range) != len(m.inputs) or any(not hi > lo for lo, hi in m.range):
        return "range must give [lo, hi] with hi > lo for each input"
    if len(m.q_range_mm) != n_segments:
        return f"q_range_mm must give one [lo, hi] per segment ({n_segments})"
    if m.kind == "periodic" and (len(m.inputs) != 1 or not m.period > 0):
        return "a periodic map needs one input and a period > 0"
    if m.kind == "hysteretic" and (len(m.inputs) != 1 or not m.inputs[0].startswith("q")):
        return "a hysteretic map needs one tendon reading (q1_mm or q2_mm) as input"
    if m.harmonics < 1 or m.degree < 1:
        return "harmonics and degree must be >= 1"
    k = m.n_basis()
    if np.asarray(m.coef).shape != (k, 3):
        return f"coef_x_mm, coef_y_mm, coef_phi_deg must each have {k} entries for this basis"
    if not np.all(np.isfinite(m.coef)):
        return "coefficients must be finite"
    return None


def maps_of(desc) -> tuple[ResidualMap, ...]:
    """The residual maps of a description (usually none, at most one)."""
    return tuple(from_params(e.params) for e in desc.effects if e.name == NAME)


def correction(desc, q_enc_mm, dirs, T_N, pose_camera, warn: bool = True) -> np.ndarray:
    """Sum of the description's residual maps (n, 3) (mm, mm, deg) at these rows; zeros if it has none.

    ``q_enc_mm`` (n, nseg) encoder readings, ``dirs`` (n, nseg) motion directions, ``T_N``
    (n, nseg) the model's entry tensions, ``pose_camera`` (n, 3) the model's camera pose
    before the correction. The plant adds it to what its camera sees; an estimator
    subtracts it from a camera frame to compare it with the model.
    """
    pose = np.atleast_2d(np.asarray(pose_camera, float))
    out = np.zeros((pose.shape[0], 3))
    maps = maps_of(desc)
    if not maps:
        return out
    q = np.atleast_2d(np.asarray(q_enc_mm, float))
    T = np.atleast_2d(np.asarray(T_N, float)) if T_N is not None else np.full_like(q, np.nan)
    values = {"x_mm": pose[:, 0], "y_mm": pose[:, 1], "phi_deg": pose[:, 2]}
    for j in range(q.shape[1]):
        values[f"q{j + 1}_mm"] = q[:, j]
        values[f"T{j + 1}_N"] = T[:, j]
    for m in maps:
        out += evaluate(m, values, np.atleast_2d(dirs), warn)
    return out
