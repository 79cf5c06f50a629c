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

``acts_on = "camera"``: an additive correction of the camera pose, coefficients per channel
``coef_x_mm``, ``coef_y_mm``, ``coef_phi_deg`` (one per column). ``acts_on = "tendon1"`` /
``"tendon2"``: a shift of that tendon's displacement beyond its encoder reading (a drive-side
error such as a periodic transmission error; its own reading is its one input, no
modulation), coefficients ``coef_q_mm``; ``effects.drive_to_tendon`` applies it (before the
backlash play), so the model's own Jacobian carries it to the pose. ``sd_*`` are the RMS
prediction uncertainty over the data. Outside the covered range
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
    coef: np.ndarray | None = None  # (n_basis, 3) on the camera, (n_basis, 1) on a tendon
    sd: tuple[float, ...] = (0.0, 0.0, 0.0)  # per output: x, y, phi (camera) or q (tendon)
    acts_on: str = "camera"  # "camera" | "tendon1" | "tendon2"
    # how it was fitted (not in the file: evaluation needs neither): ridge weight and degree per channel
    ridge: tuple[float, ...] = ()
    channel_degrees: tuple[int, ...] = ()

    @property
    def tendon(self) -> int | None:
        """The tendon (0-based) whose displacement the map shifts, or None for a camera map."""
        return None if self.acts_on == "camera" else int(self.acts_on[-1]) - 1

    def n_outputs(self) -> int:
        return 3 if self.tendon is None else 1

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
    # a camera map's pose effect depends on the pose (modulation by the readings); a tendon map is
    # a function of its own inputs only
    q = [_scale(values[f"q{j + 1}_mm"], r) for j, r in enumerate(m.q_range_mm)] if m.tendon is None else []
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
        cols += [(d * qj)[:, None] for k, qj in enumerate(q) if k != j]  # (none for a tendon map)
    return np.column_stack(cols)


def column_degrees(m: ResidualMap) -> np.ndarray | None:
    """Total polynomial degree of each basis column of a two-input smooth map (its columns of degree
    <= d are the map of degree d: a channel fitted at a lower degree has zeros beyond); None otherwise."""
    if m.kind != "smooth" or len(m.inputs) != 2:
        return None
    return np.array([a + b for a in range(m.degree + 1) for b in range(m.degree + 1) if 0 < a + b <= m.degree])


def inside(m: ResidualMap, values: dict[str, np.ndarray]) -> np.ndarray:
    """Rows whose inputs lie in the covered range (widened by RANGE_MARGIN of its span)."""
    ok = np.ones(np.asarray(values[m.inputs[0]]).size, dtype=bool)
    for name, (lo, hi) in zip(m.inputs, m.range):
        pad = RANGE_MARGIN * (hi - lo)
        v = np.asarray(values[name], float)
        ok &= (v >= lo - pad) & (v <= hi + pad)
    return ok


def evaluate(m: ResidualMap, values: dict[str, np.ndarray], dirs: np.ndarray, warn: bool = True) -> np.ndarray:
    """The correction (n, 3) in mm, mm, deg (camera) or (n, 1) in mm (tendon); zero (with a warning)
    outside the covered range."""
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
    cam = m.tendon is None
    col = lambda i: [float(v) for v in c[:, i]] if cam else []  # noqa: E731
    sd = tuple(m.sd) + (0.0,) * 3
    return {
        "inputs": list(m.inputs), "kind": m.kind, "acts_on": m.acts_on, "range": [list(map(float, r)) for r in m.range],
        "q_range_mm": [list(map(float, r)) for r in m.q_range_mm], "period": float(m.period),
        "harmonics": int(m.harmonics), "degree": int(m.degree),
        "coef_x_mm": col(0), "coef_y_mm": col(1), "coef_phi_deg": col(2),
        "coef_q_mm": [] if cam else [float(v) for v in c[:, 0]],
        "sd_x_mm": float(sd[0]) if cam else 0.0, "sd_y_mm": float(sd[1]) if cam else 0.0,
        "sd_phi_deg": float(sd[2]) if cam else 0.0, "sd_q_mm": 0.0 if cam else float(sd[0]),
    }


def from_params(p) -> ResidualMap:
    acts_on = str(p.get("acts_on", "camera"))
    if acts_on == "camera":
        cols = [np.asarray(p[k], float).ravel() for k in ("coef_x_mm", "coef_y_mm", "coef_phi_deg")]
        sd = (float(p["sd_x_mm"]), float(p["sd_y_mm"]), float(p["sd_phi_deg"]))
    else:
        cols = [np.asarray(p["coef_q_mm"], float).ravel()]
        sd = (float(p["sd_q_mm"]),)
    coef = np.column_stack(cols) if len({c.size for c in cols}) == 1 else np.zeros((0, len(cols)))  # check() says why
    return ResidualMap(tuple(p["inputs"]), str(p["kind"]), tuple(tuple(map(float, r)) for r in p["range"]),
                       tuple(tuple(map(float, r)) for r in p["q_range_mm"]), float(p["period"]),
                       int(p["harmonics"]), int(p["degree"]), coef, sd, acts_on)


def check(m: ResidualMap, n_segments: int) -> str | None:
    """Why a map cannot be evaluated (None: it can)."""
    if m.acts_on not in ("camera", "tendon1", "tendon2"):
        return f"acts_on must be camera, tendon1 or tendon2, got {m.acts_on!r}"
    if m.tendon is not None and (m.tendon >= n_segments or m.inputs != (f"q{m.tendon + 1}_mm",)):
        return f"a map on {m.acts_on} must have its own reading (q{m.tendon + 1}_mm) as its one input"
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
    if np.asarray(m.coef).shape != (k, m.n_outputs()):
        which = "coef_x_mm, coef_y_mm, coef_phi_deg must each" if m.tendon is None else "coef_q_mm must"
        return f"{which} have {k} entries for this basis"
    if not np.all(np.isfinite(m.coef)):
        return "coefficients must be finite"
    return None


def maps_of(desc) -> tuple[ResidualMap, ...]:
    """The residual maps of a description (usually none, at most one)."""
    return tuple(from_params(e.params) for e in desc.effects if e.name == NAME)


def correction(desc, q_enc_mm, dirs, T_N, pose_camera, warn: bool = True) -> np.ndarray:
    """Sum of the description's camera maps (n, 3) (mm, mm, deg) at these rows; zeros if it has none.

    ``q_enc_mm`` (n, nseg) encoder readings, ``dirs`` (n, nseg) motion directions, ``T_N``
    (n, nseg) the model's entry tensions, ``pose_camera`` (n, 3) the model's camera pose
    before the correction. The plant adds it to what its camera sees; an estimator
    subtracts it from a camera frame to compare it with the model.
    """
    pose = np.atleast_2d(np.asarray(pose_camera, float))
    out = np.zeros((pose.shape[0], 3))
    maps = maps_of(desc)
    if not any(m.tendon is None for m in maps):
        return out
    q = np.atleast_2d(np.asarray(q_enc_mm, float))
    T = np.atleast_2d(np.asarray(T_N, float)) if T_N is not None else np.full_like(q, np.nan)
    values = {"x_mm": pose[:, 0], "y_mm": pose[:, 1], "phi_deg": pose[:, 2]}
    for j in range(q.shape[1]):
        values[f"q{j + 1}_mm"] = q[:, j]
        values[f"T{j + 1}_N"] = T[:, j]
    for m in maps:
        if m.tendon is None:
            out += evaluate(m, values, np.atleast_2d(dirs), warn)
    return out


def tendon_offset(desc, q_enc_mm, dirs, warn: bool = True) -> np.ndarray:
    """Sum of the description's tendon maps (n, nseg) in mm: what each tendon moves beyond its encoder
    reading (a drive-side error, e.g. a periodic transmission error), at readings ``q_enc_mm`` (n, nseg)
    with motion directions ``dirs`` (n, nseg); zeros if it has none."""
    q = np.atleast_2d(np.asarray(q_enc_mm, float))
    out = np.zeros_like(q)
    for m in maps_of(desc):
        if m.tendon is not None:
            values = {f"q{j + 1}_mm": q[:, j] for j in range(q.shape[1])}
            out[:, m.tendon] += evaluate(m, values, np.atleast_2d(dirs), warn)[:, 0]
    return out
