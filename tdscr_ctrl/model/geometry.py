"""Cell geometry and the planar chain (paper eq. 15-17, CONVENTIONS 6).

A cell's backbone is an arc of length ``l0`` and angle ``phi``; the spring axis lies
``offset`` (= D0/2 in the cell model, 0 for PCC) from the backbone towards the tendon,
so the cell end in its own frame is ``P = (l0/phi - offset) (1 - cos phi, sin phi)``.
"""

from __future__ import annotations

import casadi as ca

_SMALL = 1e-4  # below this |phi| the series (error < phi^6/5040) replaces the quotient


def _sinc_terms(phi, cos_phi, sin_phi):
    """(1 - cos phi)/phi and sin(phi)/phi, smooth through phi = 0."""
    small = ca.fabs(phi) < _SMALL
    safe = ca.if_else(small, 1.0, phi)
    p2 = phi * phi
    one_minus_cos_over = ca.if_else(small, phi / 2.0 - phi * p2 / 24.0, (1.0 - cos_phi) / safe)
    sin_over = ca.if_else(small, 1.0 - p2 / 6.0 + p2 * p2 / 120.0, sin_phi / safe)
    return one_minus_cos_over, sin_over


def cell_end(phi, l0, offset, cos_phi=None, sin_phi=None):
    """Cell end (x, y) in the cell's own frame (m): (l0/phi - offset)(1 - cos phi, sin phi)."""
    cp = ca.cos(phi) if cos_phi is None else cos_phi
    sp = ca.sin(phi) if sin_phi is None else sin_phi
    a, b = _sinc_terms(phi, cp, sp)
    x = l0 * a - offset * (1.0 - cp)
    y = l0 * b - offset * sp
    return x, y


def chain_step(x, y, theta, phi, l0, offset):
    """p_i = p_{i-1} + R(theta_{i-1}) P_i, theta_i = theta_{i-1} + phi_i (eq. 15-16)."""
    px, py = cell_end(phi, l0, offset)
    c, s = ca.cos(theta), ca.sin(theta)
    return x + c * px + s * py, y - s * px + c * py, theta + phi


def chain_step_cs(x, y, c, s, phi, l0, offset):
    """:func:`chain_step` carrying (cos theta, sin theta) instead of theta.

    The heading's cosine and sine are updated by the angle-addition formulas with the
    cell's own cos/sin, which the cell end needs anyway: one sin/cos pair per cell
    instead of two (round-off over 80 cells stays ~1e-16).
    """
    cp, sp = ca.cos(phi), ca.sin(phi)
    px, py = cell_end(phi, l0, offset, cp, sp)
    return x + c * px + s * py, y - s * px + c * py, c * cp - s * sp, s * cp + c * sp
