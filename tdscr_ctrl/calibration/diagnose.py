"""The effect search: which effects of the library do the residuals support?

Greedy forward selection with held-out scoring. Each round, at the current fit:

1. noise scales from the current training residuals (robust), and the held-out loss ``S``;
2. the *explainable* structure: the held-out gain of a generic regression of the residuals
   on q, time and direction (``structure.py``);
3. screening: one Jacobian of every candidate's parameters at the current point and a
   linearised (Gauss-Newton, loss-weighted, bounded) fit of each candidate and of each pair of
   the best few, jointly with the parameters already free, scored on the held-out rows;
4. full nonlinear fits (``fit.py``) of the candidates and pairs the screening found promising,
   on the training rows, scored on the held-out rows.

A move (one effect, or two at once) is accepted when all of these hold:

- held-out information criterion: ``n ln(S / S_move) > k ln n`` (n held-out residuals, k
  added parameters): extra parameters must pay for themselves;
- significance: paired t statistic of the row-wise held-out gains ``>= t_min``, both sets of
  residuals scaled by the noise the better of the two fits leaves (per channel, the smaller of
  the round's scale and the move's): the round's scale comes from the residuals of the current
  fit, which a missing effect inflates (0.45-0.6 mm against a camera of 0.05 mm), and at an
  inflated scale the robust loss is quadratic, so that a few rows carry the gain and its t is
  small although the move removes most of the held-out loss; at the scale the move leaves, a
  residual the move removes counts by its size, not by its square (a gain of a single wild row
  counts less, not more);
- relevance: the move explains at least ``alpha`` of the explainable structure, so that an
  effect outside the library is not forced onto a library effect that only mimics a part of
  it; (a pair must also beat each of its members alone by the criterion).

The best accepted move is added, everything is refitted, and the next round starts; the
search stops when no move is accepted. Held-out rows whose current residual is wilder than
``wild_z`` sigmas in a channel are left out of that round's scores (camera outliers).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from itertools import combinations
from typing import Callable

import numpy as np
from scipy.optimize import lsq_linear

from ..model import param_names
from .candidates import Candidate
from .evaluate import Evaluator
from .fit import FitResult, FitSettings, Noise, estimate_noise, fit, residuals, robust_loss
from .holdout import Split
from .structure import Gain, StructureTest, feature_table, group_basis, held_out_gain, structure_test

Progress = Callable[[str], None]
MOVE_MAX_NFEV = 15  #: evaluations of one move's fit
#: effects probed at these multiples of their typical size besides the linearised step
PROBES: dict[str, tuple[float, ...]] = {"backlash": (3.0, 10.0, 30.0), "drift": (-10.0, -2.0, 2.0, 10.0)}


@dataclass(frozen=True)
class SearchSettings:
    t_min: float = 3.0  #: paired t statistic a held-out gain must reach
    alpha: float = 0.5  #: share of the explainable structure a move must explain
    min_relative: float = 0.03  #: least relative held-out gain of a structure test
    screen_share: float = 0.3  #: fully fit a move whose linearised gain reaches this share of the needed gain
    max_full_fits: int = 4  #: single candidates fully fitted per round (best linearised gains)
    pair_top: int = 3  #: pairs are formed from this many best single candidates
    max_rounds: int = 6
    wild_z: float = 8.0  #: held-out residuals beyond this many sigmas are not scored (outliers)
    fit: FitSettings = field(default_factory=FitSettings)


@dataclass(frozen=True)
class MoveScore:
    """One tested move: its effects, parameter count, linearised and full held-out results."""

    keys: tuple[str, ...]
    n_params: int
    linear_gain: float
    gain: float | None = None
    criterion: float | None = None  # n ln(S/S_move) - k ln n (> 0: supported)
    t_stat: float | None = None
    share: float | None = None  # gain / explainable structure
    accepted: bool = False
    reason: str = "not promising in the screening"
    fit_seconds: float = 0.0

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class Round:
    index: int
    structure: tuple[str, ...]
    noise: Noise
    held_out_loss: float
    held_out_rows: int
    wild_rows: int
    explainable: Gain
    moves: tuple[MoveScore, ...]
    accepted: tuple[str, ...]
    seconds: float
    structure_test: StructureTest


@dataclass(frozen=True)
class SearchResult:
    structure: tuple[Candidate, ...]
    fit: FitResult  # final fit on the training rows
    rounds: tuple[Round, ...]
    final_test: StructureTest  # residual structure left after the last accepted move
    noise: Noise
    dropped: tuple[dict, ...] = ()  # effects the backward check removed


def _keys(structure) -> tuple[str, ...]:
    return tuple(c.key for c in structure)


def free_names(nominal_free: tuple[str, ...], structure) -> tuple[str, ...]:
    return tuple(nominal_free) + tuple(n for c in structure for n in c.param_names)


def noise_of(ev: Evaluator, values, rows, settings: FitSettings) -> Noise:
    pr = ev.predict(values, rows)
    r = pr.pose - ev.measured[rows]
    rT = None
    if settings.use_tension and ev.T_measured is not None:
        rT = pr.T_N - ev.T_measured[rows]
    return estimate_noise(r[:, :2], r[:, 2], rT)


def move_gain(z_h: np.ndarray, z_new: np.ndarray, sig_round: np.ndarray, sig_move: np.ndarray, fs: FitSettings,
              t_min: float) -> Gain:
    """Held-out gain of a move (residuals scaled by the round's ``sig_round``), its t statistic with both
    sets of residuals scaled by the smaller of ``sig_round`` and the move's own noise ``sig_move`` per
    channel (the module docstring: the noise the better of the two fits leaves)."""
    gain = held_out_gain(z_h, z_new, fs.f_scale, fs.loss, (), t_min, 0.0)
    f = sig_round / np.minimum(sig_round, sig_move)
    if not np.any(f > 1.0):
        return gain
    common = held_out_gain(z_h * f, z_new * f, fs.f_scale, fs.loss, (), t_min, 0.0)
    return replace(gain, t_stat=common.t_stat, significant=common.significant)


class Search:
    """One effect search on one evaluator and split (see the module docstring)."""

    def __init__(self, ev: Evaluator, split: Split, nominal_free: tuple[str, ...], settings: SearchSettings,
                 progress: Progress | None = None, filed: dict[str, float] | None = None):
        self.ev, self.split, self.nominal_free, self.s = ev, split, tuple(nominal_free), settings
        self.filed = dict(filed or {})
        self.progress = progress or (lambda msg: None)
        usable = np.zeros(ev.n_rows, dtype=bool)
        usable[np.concatenate([split.train, split.held_out])] = True
        self.basis = group_basis(feature_table(ev.t_s, ev.q_enc_mm, usable), ev.nseg)
        self.rounds: list[Round] = []

    # ---- helpers ------------------------------------------------------------------------
    def _fit(self, values, free, noise) -> FitResult:
        """A move's fit: from a good start (linearised step or probe), so fewer evaluations suffice."""
        fs = self.s.fit
        fs = replace(fs, max_nfev=min(fs.max_nfev, MOVE_MAX_NFEV))
        return fit(self.ev, values, free, self.split.train, noise, fs)

    def _z(self, values, rows, noise, names=()):
        return residuals(self.ev, values, rows, noise, self.s.fit, names)

    def _loss(self, z) -> np.ndarray:
        return robust_loss(z, self.s.fit.f_scale, self.s.fit.loss)

    def _mu_variants(self, values: dict[str, float]) -> list[dict[str, float]]:
        """The current values, and the same with the free friction coefficients as filed."""
        out = [dict(values)]
        mus = [n for n in self.nominal_free if param_names.is_friction(n)]
        if self.filed and any(abs(values[n] - self.filed[n]) > 0.02 for n in mus):
            v = dict(values)
            for n in mus:
                v[n] = self.filed[n]
            out.append(v)
        return out

    def _needed_gain(self, S: float, n: int, k: int) -> float:
        """Held-out gain at which n ln(S/S') = k ln n."""
        return S * (1.0 - math.exp(-k * math.log(n) / n))

    # ---- one round ---------------------------------------------------------------------
    def round(self, index: int, structure: tuple[Candidate, ...], cur: FitResult, test_only: bool = False
              ) -> tuple[tuple[Candidate, ...], FitResult, Round]:
        t0 = time.perf_counter()
        ev, sp, fs = self.ev, self.split, self.s.fit
        free_A = free_names(self.nominal_free, structure)
        noise = noise_of(ev, cur.values, sp.train, fs)
        # refit to convergence with this round's scales: every move is compared with a current fit
        # that is optimal under the same loss (else re-optimising shared parameters looks like a gain)
        cur = fit(ev, cur.values, free_A, sp.train, noise, fs)
        z_tr, _ = self._z(cur.values, sp.train, noise)
        z_h, _ = self._z(cur.values, sp.held_out, noise)
        ok = np.all(np.abs(z_h[:, :3]) <= self.s.wild_z, axis=1)  # camera channels: outliers are camera's
        if ok.sum() < max(5, ok.size // 2):  # structure, not outliers: keep every row
            ok[:] = True
        held = sp.held_out[ok]
        z_h = z_h[ok]
        n_res = z_h.size
        S = float(self._loss(z_h).sum())
        sig = noise.vector(z_h.shape[1] > 3, ev.nseg)
        test = structure_test(z_tr, z_h, self.basis, sp.train, held, sig, fs.f_scale, fs.loss,
                              self.s.t_min, self.s.min_relative)
        excess = max(test.all.gain, 0.0)
        self.progress(
            f"round {index}: held-out loss {S:.1f} over {held.size} rows"
            f" ({(~ok).sum()} wild), explainable structure {test.all.gain:.1f}"
            f" ({'significant' if test.all.significant else 'not significant'})"
        )
        used = {c.key for c in structure}
        cands = [c for c in ev.candidates if c.key not in used]
        if not cands or test_only:
            r = Round(index, _keys(structure), noise, S, held.size, int((~ok).sum()), test.all, (), (),
                      time.perf_counter() - t0, test)
            return structure, cur, r
        # -- screening: linearised fits of every candidate at the current point
        names = free_A + tuple(n for c in cands for n in c.param_names)
        rows = np.concatenate([sp.train, held])
        zz, JJ = self._z(cur.values, rows, noise, names)
        ntr = sp.train.size
        typ = np.array([ev.table[n].typical for n in names])
        JJ = JJ * typ[None, None, :]
        lo = np.array([(ev.table[n].lower - cur.values[n]) / ev.table[n].typical for n in names])
        hi = np.array([(ev.table[n].upper - cur.values[n]) / ev.table[n].typical for n in names])
        z_trl, J_tr = zz[:ntr], JJ[:ntr]
        z_hl, J_h = zz[ntr:], JJ[ntr:]
        w = 1.0 / np.sqrt(np.sqrt(1.0 + (z_trl / fs.f_scale) ** 2)) if fs.loss != "linear" else np.ones_like(z_trl)
        col = {n: i for i, n in enumerate(names)}

        def linear(move: tuple[Candidate, ...]):
            sel = [col[n] for n in free_A + tuple(n for c in move for n in c.param_names)]
            A = (J_tr[:, :, sel] * w[:, :, None]).reshape(-1, len(sel))
            b = -(z_trl * w).ravel()
            l, h = lo[sel], hi[sel]
            l = np.minimum(l, 0.0)
            h = np.maximum(h, 0.0)
            res = lsq_linear(A, b, bounds=(l, h + 1e-12 * (h == l)), method="bvls" if len(sel) < 12 else "trf")
            d = res.x
            z_new = z_hl + np.einsum("nck,k->nc", J_h[:, :, sel], d)
            gain = float(S - self._loss(z_new).sum())
            return gain, dict(zip([names[i] for i in sel], d))

        lin: dict[tuple[str, ...], tuple[float, dict, tuple[Candidate, ...]]] = {}
        for c in cands:
            g, d = linear((c,))
            lin[(c.key,)] = (g, d, (c,))
        # -- probes: effects whose linearisation at the neutral point can mislead (a wide play, a drift
        # that flips a creeping tendon's direction) are also evaluated at a few sizes, with the nominal
        # friction as fitted and as filed (a nominal fit may have bent mu to absorb the effect)
        probe_start: dict[str, dict] = {}
        train_n = sp.train.size
        for c in cands:
            grid = PROBES.get(c.name)
            if grid is None:
                continue
            name = c.param_names[0]
            spec = ev.table[name]
            best = None
            for mult in grid:
                val = float(np.clip(spec.neutral + mult * spec.typical, spec.lower, spec.upper))
                for mu_variant in self._mu_variants(cur.values):
                    v = dict(mu_variant)
                    v[name] = val
                    zz_p, _ = self._z(v, rows, noise)
                    S_tr = float(self._loss(zz_p[:train_n]).sum())
                    if best is None or S_tr < best[0]:
                        best = (S_tr, v, float(S - self._loss(zz_p[train_n:]).sum()))
            if best is not None:
                probe_start[c.key] = best[1]
                g_lin, d, move = lin[(c.key,)]
                if best[2] > g_lin:
                    lin[(c.key,)] = (best[2], d, move)
        singles = sorted((v for v in lin.values()), key=lambda v: -v[0])
        top = [v[2][0] for v in singles[: self.s.pair_top] if v[0] > 0]
        for a, b in combinations(top, 2):
            g, d = linear((a, b))
            lin[(a.key, b.key)] = (g, d, (a, b))
        # -- choose the promising moves
        def k_of(move):
            return sum(c.n_params for c in move)

        full: list[tuple[str, ...]] = []
        for g, d, move in singles[: self.s.max_full_fits]:
            if g >= self.s.screen_share * self._needed_gain(S, n_res, k_of(move)):
                full.append(_keys(move))
        for key, (g, d, move) in lin.items():
            if len(move) == 2:
                best_member = max(lin[(move[0].key,)][0], lin[(move[1].key,)][0])
                k2 = min(c.n_params for c in move)
                if g - best_member >= self.s.screen_share * self._needed_gain(S, n_res, k2) and g > 0:
                    full.append(key)
        # -- full fits and scores
        scores: dict[tuple[str, ...], MoveScore] = {}
        fits: dict[tuple[str, ...], FitResult] = {}

        def full_fit(key):
            g_lin, d, move = lin[key] if key in lin else (float("nan"), {}, tuple(next(c for c in cands if c.key == k) for k in key))
            start = dict(cur.values)
            for c in move:
                for n in c.param_names:
                    spec = ev.table[n]
                    start[n] = float(np.clip(cur.values[n] + d.get(n, 0.0) * spec.typical, spec.lower, spec.upper))
            starts = [start]
            if len(move) == 1 and move[0].key in probe_start:
                starts.append(probe_start[move[0].key])
            elif len(move) == 2:
                alt = dict(start)
                for c in move:  # each member from its own best single fit, if there is one
                    src = fits.get((c.key,))
                    if src is not None:
                        for n in c.param_names:
                            alt[n] = src.values[n]
                starts.append(alt)
            if len(starts) > 1:
                losses = [float(self._loss(self._z(v, sp.train, noise)[0]).sum()) for v in starts]
                start = starts[int(np.argmin(losses))]
            self.progress(f"  fitting {' + '.join(key)} ...")
            fr = self._fit(start, free_A + tuple(n for c in move for n in c.param_names), noise)
            with_T = z_h.shape[1] > 3
            sig_move = noise_of(ev, fr.values, sp.train, fs).vector(with_T, ev.nseg)  # (the fit's last rows)
            z_new, _ = self._z(fr.values, held, noise)
            S_m = float(self._loss(z_new).sum())
            gain = move_gain(z_h, z_new, noise.vector(with_T, ev.nseg), sig_move, fs, self.s.t_min)
            k = k_of(move)
            crit = n_res * math.log(S / S_m) - k * math.log(n_res) if S_m > 0 else float("inf")
            share = gain.gain / excess if excess > 0 else float("inf")
            fits[key] = fr
            scores[key] = MoveScore(key, k, g_lin, gain.gain, crit, gain.t_stat, share, False, "", fr.seconds)
            return scores[key]

        for key in full:
            full_fit(key)
        for key in list(scores):
            if len(key) == 2:
                for member in key:
                    if (member,) not in scores:
                        full_fit((member,))
        # -- decide
        decided: dict[tuple[str, ...], MoveScore] = {}
        for key, m in scores.items():
            reasons = []
            if not m.criterion > 0:
                reasons.append(f"criterion {m.criterion:.1f} <= 0 (extra parameters not paid for)")
            if not m.t_stat >= self.s.t_min:
                reasons.append(f"t {m.t_stat:.1f} < {self.s.t_min}")
            if not m.gain >= self.s.alpha * excess:
                reasons.append(f"explains {m.share:.0%} of the structure (< {self.s.alpha:.0%})")
            if len(key) == 2:
                for member, other in ((key[0], key[1]), (key[1], key[0])):
                    single = scores[(member,)]
                    k_other = next(c.n_params for c in cands if c.key == other)
                    S_single = S - single.gain
                    S_pair = S - m.gain
                    if not (S_pair > 0 and n_res * math.log(S_single / S_pair) > k_other * math.log(n_res)):
                        reasons.append(f"{other} adds too little to {member}")
            ok_m = not reasons
            decided[key] = MoveScore(key, m.n_params, m.linear_gain, m.gain, m.criterion, m.t_stat, m.share, ok_m,
                                     "supported" if ok_m else "; ".join(reasons), m.fit_seconds)
        moves = [decided.get(k) or MoveScore(k, k_of(v[2]), v[0]) for k, v in lin.items()]
        moves.sort(key=lambda m: -(m.criterion if m.criterion is not None else -1e300))
        good = [m for m in moves if m.accepted]
        accepted: tuple[str, ...] = ()
        if good:
            best = max(good, key=lambda m: m.criterion)
            accepted = best.keys
            add = tuple(next(c for c in cands if c.key == k) for k in best.keys)
            structure = structure + add
            cur = fits[best.keys]
            self.progress(f"  accepted {' + '.join(best.keys)} (held-out gain {best.gain:.1f}, t {best.t_stat:.1f})")
        else:
            self.progress("  no effect supported")
        r = Round(index, _keys(structure), noise, S, held.size, int((~ok).sum()), test.all, tuple(moves), accepted,
                  time.perf_counter() - t0, test)
        return structure, cur, r

    def run(self, structure: tuple[Candidate, ...], start: FitResult) -> SearchResult:
        """Rounds until no move is accepted (the last round's structure test is the final one),
        then a backward check: an effect the others have made unnecessary is dropped."""
        cur = start
        given = {c.key for c in structure}
        for i in range(1, self.s.max_rounds + 2):
            last = i == self.s.max_rounds + 1  # past the limit: only test what is left
            structure, cur, r = self.round(i, structure, cur, test_only=last)
            self.rounds.append(r)
            if not r.accepted:
                break
        structure, cur, dropped = self.backward(structure, cur, r.noise, given)
        if dropped:
            structure, cur, r = self.round(len(self.rounds) + 1, structure, cur, test_only=True)
            self.rounds.append(r)
        return SearchResult(structure, cur, tuple(self.rounds), r.structure_test, r.noise, tuple(dropped))

    def backward(self, structure, cur: FitResult, noise: Noise, given: set[str]):
        """Drop, one at a time, found effects whose removal the held-out criterion does not punish."""
        dropped: list[dict] = []
        sp = self.split
        while sum(c.key not in given for c in structure) >= 2:
            z_h, _ = self._z(cur.values, sp.held_out, noise)
            ok = np.all(np.abs(z_h[:, :3]) <= self.s.wild_z, axis=1)
            held = sp.held_out[ok]
            n_res = z_h[ok].size
            S = float(self._loss(z_h[ok]).sum())
            best = None
            for c in structure:
                if c.key in given:
                    continue
                rest = tuple(x for x in structure if x is not c)
                v = dict(cur.values)
                for n in c.param_names:
                    v[n] = self.ev.table[n].neutral
                self.progress(f"  backward check: without {c.key} ...")
                fr = self._fit(v, free_names(self.nominal_free, rest), noise)
                z_new, _ = self._z(fr.values, held, noise)
                S_without = float(self._loss(z_new).sum())
                margin = n_res * math.log(max(S_without, 1e-300) / max(S, 1e-300)) - c.n_params * math.log(n_res)
                if best is None or margin < best[0]:
                    best = (margin, c, fr, rest)
            if best is None or best[0] > 0:
                break
            margin, c, fr, rest = best
            self.progress(f"  dropped {c.key}: the other effects explain it (criterion {margin:.1f})")
            dropped.append({"effect": c.key, "criterion": margin})
            structure, cur = rest, fr
        return structure, cur, dropped
