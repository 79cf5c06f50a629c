"""Tendon tension propagation from cell i to cell i+1 (paper eq. 8-12, CONVENTIONS 2-4).

Everything here works on CasADi ``SX``/``MX`` and on floats alike.

The improved model's exact implicit equation (eq. 10 with eq. 11),

    F^2 (1 + mu^2) = T^2 + T'^2 - 2 T T' cos(theta),   T' = T - s mu F,
    theta = (phi_i + phi_{i+1}) / 2,

is solved *exactly* in a better-conditioned but equivalent form. Because
``T^2 + T'^2 - 2TT'cos(theta) = (T - T')^2 + 4TT' sin^2(theta/2)`` and
``(T - T')^2 = mu^2 F^2``, eq. (10) is identical to ``F^2 = 4 T T' sin^2(theta/2)``,
whose non-negative root is ``F = 2 sqrt(T T') |sin(theta/2)|``. Writing the tension
ratio ``r = T'/T = u^2`` this becomes the smooth scalar equation

    u^2 = 1 - 2 s mu u sin(theta / 2)

(exact while theta has the sign of T, which holds for every state of the cell model:
both cell angles carry the sign of their tensions). It stays regular at T = 0 (r = 1),
where the F-form of eq. (10) has a double root. It is solved by Newton's method from a
second-order start; ``residual_eq10`` evaluates eq. (10) itself so tests can check the
solution in the paper's own form.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

#: Newton iterations per cell; the start is within (mu*phi)^2 ~ 1e-4 so 3 give ~1e-30.
IMPROVED_NEWTON_ITERATIONS = 3


def improved_ratio(tau, m_i, m_next, s, mu, iterations: int = IMPROVED_NEWTON_ITERATIONS):
    """Tension ratio T_{i+1}/T_i of the improved model.

    ``tau`` is the tendon part of cell i's angle (k T_i, rad, k = D0 l0 / EI), ``m_i`` and
    ``m_next`` the parts due to external loads in cells i and i+1 (rad, 0 without load),
    ``s`` the tendon motion direction (+1 pulled in, -1 released), ``mu`` the friction
    coefficient. theta/2 = (tau (1 + r) + m_i + m_next) / 4.
    """
    c = (m_i + m_next) / 4.0
    half = lambda uu: c + tau * (1.0 + uu * uu) / 4.0  # noqa: E731  theta/2 as a function of u
    u = 1.0 - s * mu * ca.sin(c + tau / 2.0)
    for _ in range(iterations):
        h = half(u)
        g = u * u - 1.0 + 2.0 * s * mu * u * ca.sin(h)
        dg = 2.0 * u + 2.0 * s * mu * (ca.sin(h) + u * ca.cos(h) * tau * u / 2.0)
        u = u - g / dg
    return u * u


def simplified_ratio(phi_i, s, mu):
    """Tension ratio of the simplified model (normal force radial): F = 2|T| sin(|phi_i|/2)."""
    return 1.0 - 2.0 * s * mu * ca.sin(phi_i / 2.0)


def residual_eq10(T_i, T_next, phi_i, phi_next, s, mu):
    """Residual of eq. (10) in the paper's form, with F recovered from eq. (11) (N^2).

    Needs mu > 0 (F = s (T_i - T_next) / mu). Numeric (numpy) inputs.
    """
    F = s * (T_i - T_next) / mu
    theta = (phi_i + phi_next) / 2.0
    return F * F * (1.0 + mu * mu) - (T_i**2 + T_next**2 - 2.0 * T_i * T_next * np.cos(theta))
