"""Whose time the deadline misses of a real-time run are: the controller's computation or the rest.

A miss is a setpoint sent after its deadline (rig/monitor.py). Whether it would have been
sent in time without some part of the step's work is answered by replaying the run's own
per-step stage times through the loop's schedule (:func:`replay`: a step begins at its due
time or when the step before it has ended, whichever is later; one that begins a period or
more late re-bases the schedule, as StepMonitor.begin does; it misses when its work up to
``send`` ends after its due time plus a period) with a part of the work taken out:

The step's work between the steps (after its ``record`` stage, before the loop waits for its next
period: ``MPC.prepare``, the next step's model evaluations that need no new reading, and
``TipEstimator.prepare``, a real-time rig's camera frames (camera_after_send);
``after_s``, StepMonitor.waiting) delays the next step as ``record`` does and is the
controller's computation.

- ``replayed``: every stage as measured (how well the replay reproduces the counted misses:
  it knows neither the wake-up latency nor the cheaper held steps a streak brings);
- ``controller_only``: only the controller's computation, the ``estimate`` stage (the filter
  step), the ``mpc`` stage (the MPC step, with the direction tracker and the hold check,
  a few tens of microseconds) and the work between the steps; everything else (the reference and the sensors, the safety
  layer, the driver's send, the record) taken as free;
- ``without_controller``: everything but the controller's computation, that taken as free.

Each is ``(misses, of them begun late)``. ``controller_over_period``: the steps whose
controller computation alone took a period or more (each a miss whatever the rest costs).
"""

from __future__ import annotations

import numpy as np

#: the stages up to the setpoint being out (monitor.STAGES order) and the controller's own
_PRE = slice(0, 5)  # read, estimate, mpc, safety, send
_CONTROLLER = (1, 2)  # estimate, mpc
_RECORD = 5


def replay(pre_s, post_s, period_s: float) -> tuple[int, int]:
    """(misses, misses of steps whose own work ``pre_s[k]`` was shorter than a period) of steps that
    need ``pre_s[k]`` s to send and ``post_s[k]`` s after it, on the loop's schedule."""
    pre, post = np.asarray(pre_s, float), np.asarray(post_s, float)
    origin, end, misses, carried = 0.0, -np.inf, 0, 0
    for k in range(len(pre)):
        due = origin + k * period_s
        begin = max(due, end)
        if begin - due >= period_s:  # re-based: this step is due now
            origin, due = begin - k * period_s, begin
        sent = begin + pre[k]
        if sent > due + period_s:
            misses += 1
            carried += int(pre[k] < period_s)
        end = sent + post[k]
    return misses, carried


def attribution(stage_s: np.ndarray, period_s: float, after_s=None) -> dict:
    """The replays of the module docstring from per-step stage times (n, 6) in monitor.STAGES order (s)
    and the work between the steps ``after_s`` (n,; default none)."""
    st = np.nan_to_num(np.asarray(stage_s, float).reshape(-1, 6))
    after = np.zeros(len(st)) if after_s is None else np.nan_to_num(np.asarray(after_s, float))
    pre = st[:, _PRE].sum(axis=1)
    ctrl = st[:, list(_CONTROLLER)].sum(axis=1)
    post = st[:, _RECORD] + after
    return {"replayed": replay(pre, post, period_s),
            "controller_only": replay(ctrl, after, period_s),
            "without_controller": replay(pre - ctrl, st[:, _RECORD], period_s),
            "between_steps_s": _pct(after),
            "controller_over_period": int(np.count_nonzero(ctrl >= period_s)),
            "own_work_over_period": int(np.count_nonzero(pre >= period_s))}


def _pct(v: np.ndarray) -> tuple[float, float, float]:
    return (float(np.median(v)), float(np.percentile(v, 99)), float(v.max())) if len(v) else (np.nan,) * 3
