"""Calibration: measured data -> residuals -> effects -> refit -> report.

Data flow::

    DATA.csv | RUN.rrd --source.read_data--> MeasuredData
    description --candidates--> parameter table (nominal mu/EI + every library effect)
    evaluate.Evaluator: table values -> predicted camera pose (+ Jacobian), through
        effects.drive_to_tendon -> model chain (super model, p) -> effects.camera_from_base
    holdout.time_blocks -> training / held-out rows
    pipeline.calibrate:
        fit.fit (nominal, identifiable only) -> diagnose.Search (screen, fit, score, accept;
        structure.structure_test for the explainable / unexplained structure)
        -> fit.fit on all rows -> calibrated Description
    report.write_model (model.toml), report.write_report (report.json, report.md, PNGs)

The physics of every effect lives in model/effects.py and model/catheter.py; nothing here
re-implements it: a candidate effect is an entry of description.EFFECT_PARAMS whose
parameters the evaluator passes to those functions.
"""

from .candidates import Candidate, library
from .fit import FitResult, FitSettings, Noise
from .metrics import Metrics, metrics
from .pipeline import CalibrationResult, CalibrationSettings, EffectReport, calibrate
from .report import write_model, write_report
from .source import read_data

__all__ = [
    "CalibrationResult", "CalibrationSettings", "Candidate", "EffectReport", "FitResult", "FitSettings", "Metrics",
    "Noise", "calibrate", "library", "metrics", "read_data", "write_model", "write_report",
]
