"""Noise adaptation: the scale ``lam`` of the model-error random walk, per axis, by covariance
matching of the accepted camera innovations (docs/estimation.md, "Noise adaptation")."""

from __future__ import annotations

import numpy as np

from .kalman import Anchor, Measurement
from .settings import ADAPT_CLIP, FilterSettings


class NoiseAdaptation:
    """Covariance matching, per axis: ``E[y^2] = base + lam dC``, ``base = P_bb(anchor) + Q_e + R``.

    Weighted least squares for ``lam`` (weights ``1 / Var(y^2) = 1 / (2 S^2)``) with exponential
    forgetting over ``adapt_updates`` camera updates; each ``y^2`` clipped at ``ADAPT_CLIP S`` so
    that a few wild innovations (reversal transients) do not set the scale of the typical ones.
    The state (lam, num, den) lives in the filter's anchors, so that a roll-back restores it.
    """

    def __init__(self, settings: FilterSettings):
        self.settings = settings
        self.alpha = 1.0 / settings.adapt_updates if settings.adapt_updates > 0 else 0.0
        self.lo, self.hi = settings.adapt_range

    def prior_weights(self, sb2: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Running sums (num = den) of the a-priori state: the derived noise (lam = 1) counts as
        one update after ``adapt_prior_travel_mm`` of tendon travel."""
        d0 = sb2 * self.settings.adapt_prior_travel_mm / self.settings.bias_travel_mm
        return d0 * d0 / (np.diag(R) + d0) ** 2

    def __call__(self, a: Anchor, meas: Measurement, y: np.ndarray, gap: bool = False
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lam, num, den) after the innovation ``y`` of ``meas`` applied from anchor ``a``
        (``gap``: the interval is a camera gap, kalman.gap_noise)."""
        if self.alpha <= 0.0 or meas.C[6] != a.C[6] or gap:
            # (a reversal renewal or a camera gap in the interval: its innovation says nothing clean about lam)
            return a.lam, a.num, a.den
        dC = meas.C[:3] - a.C[:3]
        base = a.P.diagonal()[3:] + meas.Qe.diagonal() + meas.R.diagonal()
        S = base + a.lam * dC
        y2 = np.minimum(y * y, ADAPT_CLIP * S)
        w = dC / (S * S)
        al = self.alpha
        num = (1.0 - al) * a.num + al * w * (y2 - base)
        den = (1.0 - al) * a.den + al * w * dC
        return np.minimum(np.maximum(num / den, self.lo), self.hi), num, den  # (np.clip's numbers)
