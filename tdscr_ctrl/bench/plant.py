"""``tdscr bench`` section "plant": cost of the simulated plant, the safety layer and the excitation.

Every figure is timed in this run:

- one plant step at the control rate (``send`` + ``wait_until`` + ``read`` + ``camera.poll``
  of the raw simulated drive) while the tendons ramp, for the default plant (backlash,
  compliance, noisy camera) and the ideal one; the catheter shape is evaluated lazily
  (camera frames, truth requests), so this is the servo + drive-effect integration;
- one truth evaluation (``truth_pose()`` after a tendon move): ``fk_warm`` from the
  previous tau, with ``fk`` from scratch as the baseline;
- one ``SafeActuator.send`` while ramping: with the model checks (tension, bending through
  the model: one warm-started model evaluation) and, as the baseline, without them;
- ``simulate_excitation`` of the default plant: wall time per simulated second.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from ..actuator import SafeActuator, SafetySettings
from ..conventions import MM_PER_M
from ..plant import load_plant, run_excitation
from ..signals import Setpoint
from . import Row, time_calls, timing_row

PLANTS_DIR = Path(__file__).resolve().parents[2] / "models" / "plants"
SECTION = "plant"


def _ramp(k: int) -> Setpoint:
    t = k * 1e-3
    return Setpoint((2.0 * math.sin(1.5 * t), 1.5 * math.sin(2.3 * t)))


def run(quick: bool = False) -> list[Row]:
    rows: list[Row] = []
    n = 500 if quick else 5000
    for name in ("default", "ideal"):
        p = load_plant(PLANTS_DIR / f"{name}.toml", control_rate_hz=1000.0)
        dr = p.actuator
        k = [0]

        def step():
            k[0] += 1
            dr.send(_ramp(k[0]))
            dr.wait_until(k[0] * p.dt_s)
            dr.read()
            p.camera.poll(k[0] * p.dt_s)

        rows.append(timing_row(SECTION, f"plant step at 1 kHz ({name}, ramping, camera 30 Hz)", time_calls(step, n), "us"))

    # truth evaluation after each 1 kHz step of a ramp (the step itself is not timed)
    p = load_plant(PLANTS_DIR / "default.toml", control_rate_hz=1000.0)
    reps = 200 if quick else 2000
    warm, full = np.empty(reps), np.empty(reps)
    for i in range(reps + 2):
        p.actuator.send(_ramp(i + 1))
        p.actuator.wait_until((i + 1) * p.dt_s)
        q, d = p.tendon_mm() / MM_PER_M, p.directions().astype(float)
        t0 = time.perf_counter()
        p.truth_pose()
        t1 = time.perf_counter()
        p.model.fk(q, d, p.p)
        t2 = time.perf_counter()
        if i >= 2:
            warm[i - 2], full[i - 2] = t1 - t0, t2 - t1
    rows.append(timing_row(SECTION, "truth evaluation: fk (from scratch)", full, "us"))
    rows.append(timing_row(SECTION, "truth evaluation: truth_pose() (fk_warm from the previous tau)", warm, "us",
                           ratio=float(np.median(full) / np.median(warm)), baseline="fk"))

    for checks in (False, True):
        p = load_plant(PLANTS_DIR / "default.toml", control_rate_hz=1000.0)
        safe = SafeActuator(p.actuator, p.nominal, model=p.nominal_model, settings=SafetySettings(model_checks=checks))
        k = [0]
        # time send alone: the clock advances outside the timed region
        times = np.empty(n)
        for i in range(n + 2):
            k[0] += 1
            p.actuator.wait_until(k[0] * p.dt_s)
            t0 = time.perf_counter()
            safe.send(_ramp(k[0]))
            if i >= 2:
                times[i - 2] = time.perf_counter() - t0
        if checks:
            rows.append(timing_row(SECTION, "SafeActuator.send with model checks (ramping)", times, "us",
                                   ratio=float(np.median(base) / np.median(times)), baseline="without model checks"))
        else:
            base = times
            rows.append(timing_row(SECTION, "SafeActuator.send without model checks", times, "us"))

    p = load_plant(PLANTS_DIR / "default.toml", control_rate_hz=200.0)
    poses = 3 if quick else 10
    t0 = time.perf_counter()
    r = run_excitation(p, poses)
    wall = time.perf_counter() - t0
    rows.append(Row(SECTION, f"simulate_excitation (default, {poses} poses, 200 Hz): wall per simulated s",
                    wall / r.duration_s * 1e3, "ms", n=r.steps,
                    note=f"{r.duration_s:.1f} s simulated in {wall:.2f} s"))
    return rows
