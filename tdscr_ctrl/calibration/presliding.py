"""Pre-sliding friction for the calibration's loss: a friction direction that turns over a short travel.

The model's friction (CONVENTIONS rule 8) is Coulomb: a tendon's friction direction ``s`` is
the sign of its last motion, so it flips on any reversal, however short. Where a drive
reverses by about the width of its play, the tendon moves back by a few micrometres or not at
all depending on the play's last micrometre, and the predicted tensions (and, less, the pose)
of that row jump between the two friction branches: the training loss has a step in the play
width (one row, hundreds of tension sigmas) and a fit ends on whichever side it starts.

A real tendon does not slide at once: its contacts deform first (pre-sliding), and the
friction they carry turns over a short travel. Here it is the reset-integrator (elasto-plastic)
friction of the first order: after a reversal ``s`` moves linearly with the tendon's travel,
``ds = 2 dq / travel_mm``, and is held at +-1 once it gets there. It is continuous (and
piecewise linear) in the tendon sequence, hence in the play width and the other drive
parameters; a tendon that moves at least ``travel_mm`` after a reversal has the Coulomb
direction again, exactly. The calibration fits with it (``FitSettings.presliding_mm``); its
reported errors and the calibrated description use the model's Coulomb friction.
"""

from __future__ import annotations

import numpy as np


def presliding_directions(q_mm: np.ndarray, dirs: np.ndarray, travel_mm: float) -> np.ndarray:
    """Friction direction (N, k) in [-1, 1] of each tendon along a time-ordered sequence.

    ``q_mm`` (N, k): tendon displacement at the catheter; ``dirs`` (N, k): its Coulomb directions
    (``directions_from_sequence``: +1 pulled, -1 released). Each run of one Coulomb direction starts
    from the value the previous run ended on and moves towards the run's direction by
    ``2 / travel_mm`` per mm travelled from the run's turning point (the row before the run); the
    first run is taken as turned over. ``travel_mm <= 0`` gives ``dirs`` as they are."""
    d = np.asarray(dirs, dtype=float)
    if travel_mm <= 0.0 or d.shape[0] < 2:
        return d.copy()
    q = np.asarray(q_mm, dtype=float)
    s = d.copy()
    rate = 2.0 / travel_mm
    for c in range(d.shape[1]):
        starts = np.flatnonzero(d[1:, c] != d[:-1, c]) + 1  # first row of every run after the first
        if starts.size == 0:
            continue
        ends = np.append(starts[1:], d.shape[0])
        s_end = d[0, c]  # the first run is turned over
        col = s[:, c]
        for a, b in zip(starts.tolist(), ends.tolist()):
            sgn = d[a, c]
            travel = sgn * (q[a:b, c] - q[a - 1, c])  # >= 0 along a run (its motion is monotone)
            run = np.minimum(sgn * s_end + rate * np.maximum(travel, 0.0), 1.0)
            col[a:b] = sgn * run
            s_end = col[b - 1]
    return s
