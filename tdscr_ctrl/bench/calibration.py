"""``tdscr bench`` section "calibration": a 240-pose calibration with the effect search, timed.

Data: ``tdscr simulate``'s excitation of a plant (240 settled poses, 200 Hz control; the
simulation itself is not timed). Timed: ``calibration.calibrate`` from the measured data to
the calibrated description (nominal fit, every round of the effect search, the final refit;
not the report's plots). The first calibration in a process also builds the model's
CasADi Functions (the super models, cached for later calibrations); it is reported as
"cold", the following ones as "warm" (median of ``WARM_REPEATS``). Each time is given as wall time
and as the process's CPU time (with the load average: other work on the machine inflates the
wall time, not the CPU time: the budgets are for the CPU time). Accuracy rows: held-out errors before/after and
whether the plant's effects (and only those) were found. Budget (issue 12): under 30 s.

A long stream (full runs only): the frames of the same excitation with the camera at
``STREAM_CAMERA_HZ``, about 9k rows, the size of a recorded paper-path run; timed from the
data to the calibrated description, the reduction to informative rows (calibration/reduce.py)
included. Budget (issue 12): under 60 s.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from ..calibration import calibrate
from ..calibration.candidates import initial_values
from ..calibration.evaluate import Evaluator
from ..description import load_description, read_toml
from ..plant import ExcitationSettings, SimulatedPlant, load_plant, parse_plant, simulate_excitation
from . import Row, time_calls, timing_row

PLANTS_DIR = Path(__file__).resolve().parents[2] / "models" / "plants"
MODEL = Path(__file__).resolve().parents[2] / "models" / "paper_prototype.toml"
N_POSES = 240
BUDGET_S = 30.0
STREAM_BUDGET_S = 60.0
STREAM_CAMERA_HZ = 120.0  #: 240 poses of frames at this rate: ~9k rows
WARM_REPEATS = 2  #: full runs: warm calibrations of the first plant (their median is reported)


def _data(plant_name: str, seed: int):
    plant = load_plant(PLANTS_DIR / f"{plant_name}.toml", control_rate_hz=200.0)
    return plant, simulate_excitation(plant, N_POSES, seed=seed)


def _stream_data(seed: int):
    path = PLANTS_DIR / "default.toml"
    table = read_toml(path)
    table["camera"] = {**table["camera"], "rate_hz": STREAM_CAMERA_HZ}
    plant = SimulatedPlant(parse_plant(table, path), control_rate_hz=200.0)
    return plant, simulate_excitation(plant, N_POSES, seed=seed, settings=ExcitationSettings(sample="frames"))


def _stream_rows(desc) -> list[Row]:
    plant, data = _stream_data(seed=1)
    dt, cpu, res = _one("default", desc, data)
    truth = {(e.name, e.segment) for e in plant.config.truth.effects}
    found = {(e.name, e.segment) for e in res.effects if e.name not in ("unexplained", "residual_map")}
    note = next((n for n in res.data_info["notes"] if n.startswith("long run reduced")), "not reduced")
    return [
        timing_row("calibration", f"calibrate a {len(data)}-row stream (frames at {STREAM_CAMERA_HZ:g} Hz), default plant",
                   np.array([dt]), "s", note=f"budget {STREAM_BUDGET_S:.0f} s; {note}"),
        timing_row("calibration", f"calibrate a {len(data)}-row stream: CPU time (user + sys of this process)",
                   np.array([cpu]), "s", note=f"budget {STREAM_BUDGET_S:.0f} s; {_load_note()}"),
        Row("calibration", "stream: effects found == the plant's", float(found == truth), "bool",
            note=", ".join(sorted(f"{n}{'_' + str(s) if s else ''}" for n, s in found)) or "none"),
        Row("calibration", "stream: held-out position MAE before -> after", res.after.pos_mae_mm, "mm",
            note=f"before {res.before.pos_mae_mm:.3f} mm"),
    ]


def _one(plant_name: str, desc, data):
    """(wall s, CPU s, result) of one calibration: the CPU time is what the machine's other load does not inflate."""
    t0, c0 = time.perf_counter(), time.process_time()
    res = calibrate(data, desc)
    return time.perf_counter() - t0, time.process_time() - c0, res


def _load_note() -> str:
    try:
        return f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores while timed"
    except OSError:
        return ""


def run(quick: bool) -> list[Row]:
    os.environ.setdefault("RERUN_ANALYTICS", "false")

    desc = load_description(MODEL)
    rows: list[Row] = []
    plants = ("default",) if quick else ("default", "tip_load", "drift")
    for k, name in enumerate(plants):
        plant, data = _data(name, seed=1)
        truth = {(e.name, e.segment) for e in plant.config.truth.effects}
        times, cpus = [], []
        res = None
        for rep in range(1 if quick or k else WARM_REPEATS + 1):
            dt, cpu, res = _one(name, desc, data)
            times.append(dt)
            cpus.append(cpu)
        found = {(e.name, e.segment) for e in res.effects if e.name != "unexplained"}
        label = "cold: builds the model Functions" if k == 0 else "model Functions cached"
        rows.append(timing_row("calibration", f"calibrate {N_POSES} poses, {name} plant ({label})", np.array(times[:1]), "s",
                               note=f"budget {BUDGET_S:.0f} s; {len(res.search.rounds)} search rounds,"
                                    f" {res.data_info['evaluations']} evaluations"))
        rows.append(timing_row("calibration", f"calibrate {N_POSES} poses, {name} plant ({label}): CPU time",
                               np.array(cpus[:1]), "s", note=f"budget {BUDGET_S:.0f} s; {_load_note()}"))
        if len(times) > 1:
            rows.append(timing_row("calibration", f"calibrate {N_POSES} poses, {name} plant (warm)", np.array(times[1:]), "s",
                                   note=f"budget {BUDGET_S:.0f} s; median of {len(times) - 1}"))
            rows.append(timing_row("calibration", f"calibrate {N_POSES} poses, {name} plant (warm): CPU time",
                                   np.array(cpus[1:]), "s", note=f"budget {BUDGET_S:.0f} s; {_load_note()}"))
        rows.append(Row("calibration", f"{name}: effects found == the plant's", float(found == truth), "bool",
                        note=", ".join(sorted(f"{n}{'_' + str(s) if s else ''}" for n, s in found)) or "none"))
        rows.append(Row("calibration", f"{name}: held-out position MAE before -> after", res.after.pos_mae_mm, "mm",
                        note=f"before {res.before.pos_mae_mm:.3f} mm (the description as filed)"))
        rows.append(Row("calibration", f"{name}: held-out heading MAE before -> after", res.after.ang_mae_deg, "deg",
                        note=f"before {res.before.ang_mae_deg:.3f} deg"))
    if not quick:
        rows += _stream_rows(desc)
    # the cost of one evaluation and one Jacobian of the 240 rows (all parameters of the library)

    ev = Evaluator(desc, data)
    values = initial_values(desc)
    rows_all = np.arange(len(data))
    names = tuple(n for n in ev.table if not n.startswith("tip_load"))

    def evaluate():
        ev._last = None  # noqa: SLF001 - time the work, not the cache
        ev.predict(values, rows_all)

    def jacobian():
        ev._last = None  # noqa: SLF001
        ev.predict(values, rows_all, names)


    rows.append(timing_row("calibration", f"predict {N_POSES} rows (warm-started FK)", time_calls(evaluate, 5 if quick else 20), "ms"))
    rows.append(timing_row("calibration", f"predict + Jacobian, {N_POSES} rows x {len(names)} parameters",
                           time_calls(jacobian, 5 if quick else 20), "ms"))
    return rows
