"""Measured data for calibration and prediction: a CSV (CONVENTIONS format) or a run recording."""

from __future__ import annotations

from pathlib import Path

from ..data import DataBounds, MeasuredData, check_bounds, read_measured
from ..description import Description
from ..errors import DataError, TdscrError
from ..recording.read import measured_data


def read_data(path: str | Path, desc: Description | None = None) -> MeasuredData:
    """Read ``DATA.csv`` (rows with a missing camera pose kept as NaN: their encoder readings
    still set directions and backlash state) or ``RUN.rrd`` (its camera samples and encoders).

    With ``desc``, values beyond its stroke, tensions or reach are refused
    (:class:`~tdscr_ctrl.data.DataBounds`), as is anything malformed: a :class:`DataError`
    naming the file, the line (or sample), the column and the problem.
    """
    path = Path(path)
    bounds = DataBounds.of(desc) if desc is not None else DataBounds()
    if path.suffix.lower() == ".rrd":
        if not path.exists():
            raise DataError(f"{path}: no such recording")

        try:
            data = measured_data(path)
        except TdscrError:
            raise
        except Exception as exc:  # a damaged or foreign file: rerun's reader raises its own kinds
            raise DataError(f"{path}: cannot read the recording: {type(exc).__name__}: {exc}".splitlines()[0]) from None
        check_bounds(data, bounds)
        return data
    return read_measured(path, keep_nan_pose=True, bounds=bounds)
