"""Measured data for calibration and prediction: a CSV (CONVENTIONS format) or a run recording."""

from __future__ import annotations

from pathlib import Path

from ..data import MeasuredData, read_measured
from ..errors import DataError


def read_data(path: str | Path) -> MeasuredData:
    """Read ``DATA.csv`` (rows with a missing camera pose kept as NaN: their encoder readings
    still set directions and backlash state) or ``RUN.rrd`` (its camera samples and encoders)."""
    path = Path(path)
    if path.suffix.lower() == ".rrd":
        if not path.exists():
            raise DataError(f"{path}: no such recording")
        from ..recording.read import measured_data  # lazy: only recordings need rerun

        return measured_data(path)
    return read_measured(path, keep_nan_pose=True)
