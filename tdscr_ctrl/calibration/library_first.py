"""An effect of the library before a data-driven map: the map must not take what physics explains.

The effect search scores a candidate on the held-out blocks alone; a real effect can miss its
``t_min`` there (a backlash of tendon 1 at t 2.9 on a frame stream) and then show up in the
structure test (``locate.py``), which scores every block, as a structure along that tendon's
reading. A residual map of that structure (``residual_fit.py``) would explain it as well: a
hysteretic tendon map is a play by direction, a smooth one a compliance. So before any map,
each library effect of the tendon the structure lives in (its backlash, compliance, drift; the
coupling for tendon 2) that the search did not take is fitted on the training blocks, and it
takes the structure when

- it lowers the loss of every block (each row scored, ``structure.held_out_gain``: paired
  t >= ``t_min``, positive gain) and the information criterion ``n ln(S/S') > k ln n`` pays for its
  parameters, over the rows of all blocks (its 1-4 parameters are fitted on the training blocks:
  their rows' share of its gain is in-sample, a bias of about k sigma^2 against a gain that must
  reach k ln n), and
- the structure test on its residual places nothing along that tendon any more (it explains the
  structure, not a part of it).

Of those that do, the one with the lowest loss is taken. A structure it does not explain (a
periodic drive error, which no play or compliance removes) goes on to the map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .candidates import Candidate
from .diagnose import PROBES, SearchResult, free_names
from .evaluate import Evaluator
from .fit import FitResult, FitSettings, fit, residuals, robust_loss
from .holdout import Split
from .locate import Location
from .residual_fit import tendon_of
from .structure import Gain, held_out_gain


@dataclass(frozen=True)
class Taken:
    """A library effect that explains the located structure: its fit and what the structure test says then."""

    candidate: Candidate
    fit: FitResult
    location: Location
    gain: Gain
    criterion: float

    def as_dict(self) -> dict:
        return {"effect": self.candidate.key, "gain": self.gain.gain, "t_stat": self.gain.t_stat,
                "criterion": self.criterion,
                "left": None if self.location.best is None else {"inputs": list(self.location.best.inputs),
                                                                 "kind": self.location.best.kind}}


def _start(ev: Evaluator, starts: list[dict], c: Candidate, rows: np.ndarray, fr: FitResult, fs: FitSettings) -> dict:
    """The candidate's starting point: neutral, one typical size either way, or the search's probe sizes
    (a play's linearisation at zero width is flat), from each of ``starts`` (the current values, and
    with the friction as filed: a nominal fit may have bent mu to absorb the effect), whichever fits
    the training rows best."""
    name = c.param_names[0]
    spec = ev.table[name]
    best = None
    for values in starts:
        for mult in (0.0, -1.0, 1.0) + PROBES.get(c.name, ()):
            v = dict(values)
            v[name] = float(np.clip(spec.neutral + mult * spec.typical, spec.lower, spec.upper))
            S = float(robust_loss(residuals(ev, v, rows, fr.noise, fs)[0], fs.f_scale, fs.loss).sum())
            if best is None or S < best[0]:
                best = (S, v)
    return best[1]


def library_takes(ev: Evaluator, search: SearchResult, loc: Location, split: Split, nominal_free: tuple[str, ...],
                  fs: FitSettings, t_min: float, relocate: Callable[[dict], Location],
                  mu_variants: Callable[[dict], list[dict]], say: Callable[[str], None]) -> Taken | None:
    """The library effect that explains ``loc``'s structure (see the module docstring), or None.
    ``relocate(values)``: the structure test on the residual of ``values``; ``mu_variants(values)``:
    the starting points to try (``diagnose.Search._mu_variants``)."""
    j = tendon_of(loc.best, ev.nseg)
    if j is None:
        return None
    used = {c.key for c in search.structure}
    cands = [c for c in ev.candidates if c.key not in used
             and (c.segment == j + 1 or (c.name == "coupling" and j == 1))]
    blocks = split.block_rows()
    rows = np.concatenate(blocks)
    sigma = search.noise.vector(False, ev.nseg)

    def z_of(values):
        return (ev.predict(values, rows).pose - ev.measured[rows]) / sigma

    z0 = z_of(search.fit.values)
    S0 = float(robust_loss(z0, fs.f_scale, fs.loss).sum())
    best: Taken | None = None
    for c in cands:
        say(f"   does {c.key} explain it? ...")
        start = _start(ev, mu_variants(search.fit.values), c, split.train, search.fit, fs)
        fr = fit(ev, start, free_names(nominal_free, search.structure + (c,)), split.train, search.noise, fs)
        z1 = z_of(fr.values)
        g = held_out_gain(z0, z1, fs.f_scale, fs.loss, ("x", "y", "phi"), t_min, 0.0)
        S1 = float(robust_loss(z1, fs.f_scale, fs.loss).sum())
        crit = z0.size * math.log(max(S0, 1e-300) / max(S1, 1e-300)) - c.n_params * math.log(z0.size)
        if not (g.significant and crit > 0):
            say(f"   {c.key}: no (every block: gain {g.gain:.1f}, t {g.t_stat:.1f}, criterion {crit:.1f})")
            continue
        loc_c = relocate(fr.values)
        say(f"   {c.key}: gain {g.gain:.1f}, t {g.t_stat:.1f}, criterion {crit:.1f}; structure left:"
            f" {'none' if loc_c.best is None else ', '.join(loc_c.best.inputs) + ' ' + loc_c.best.kind}")
        if tendon_of(loc_c.best, ev.nseg) == j:
            continue  # structure left along the tendon: the effect explains only a part of it
        if best is None or S1 < robust_loss(z_of(best.fit.values), fs.f_scale, fs.loss).sum():
            best = Taken(c, fr, loc_c, g, crit)
    return best
