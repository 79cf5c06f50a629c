"""Cell geometry and the planar chain (paper eq. 15-17, CONVENTIONS 6).

A cell's backbone is an arc of length ``l0`` and angle ``phi``; the spring axis lies
``offset`` (= D0/2 in the cell model, 0 for PCC) from the backbone towards the tendon,
so the cell end in its own frame is ``P = (l0/phi - offset) (1 - cos phi, sin phi)``.
"""

from __future__ import annotations

import casadi as ca

_SMALL = 1e-4  # below this |phi| the series (error < phi^6/5040) replaces the quotient


def _sinc_terms(phi):
    """(1 - cos phi)/phi and sin(phi)/phi, smooth through phi = 0."""
    small = ca.fabs(phi) < _SMALL
    safe = ca.if_else(small, 1.0, phi)
    p2 = phi * phi
    one_minus_cos_over = ca.if_else(small, phi / 2.0 - phi * p2 / 24.0, (1.0 - ca.cos(phi)) / safe)
    sin_over = ca.if_else(small, 1.0 - p2 / 6.0 + p2 * p2 / 120.0, ca.sin(phi) / safe)
    return one_minus_cos_over, sin_over


def cell_end(phi, l0, offset):
    """Cell end (x, y) in the cell's own frame (m): (l0/phi - offset)(1 - cos phi, sin phi)."""
    a, b = _sinc_terms(phi)
    x = l0 * a - offset * (1.0 - ca.cos(phi))
    y = l0 * b - offset * ca.sin(phi)
    return x, y


def chain_step(x, y, theta, phi, l0, offset):
    """p_i = p_{i-1} + R(theta_{i-1}) P_i, theta_i = theta_{i-1} + phi_i (eq. 15-16)."""
    px, py = cell_end(phi, l0, offset)
    c, s = ca.cos(theta), ca.sin(theta)
    return x + c * px + s * py, y - s * px + c * py, theta + phi
