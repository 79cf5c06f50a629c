"""Predicted camera poses of any description on any measured data (``tdscr predict``)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ..data import MeasuredData
from ..description import Description
from ..model import build_model
from ..model.effects import predict_measured
from .report import ROWS_TAG
from .sampling import Sampling, detect_sampling, with_holds


def recorded_sampling(model_path) -> Sampling | None:
    """How ``tdscr calibrate`` read its rows, from the calibrated description's header (or None)."""
    try:
        text = Path(model_path).read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if not line.startswith("#"):
            break
        if ROWS_TAG in line:
            v = line.split(ROWS_TAG, 1)[1].strip()
            return v if v in ("settled", "stream") else None
    return None


def predict_rows(desc: Description, data: MeasuredData, variant: str = "improved",
                 sampling: Sampling | None = None) -> tuple[MeasuredData, Sampling]:
    """``data`` with x_mm, y_mm, phi_deg replaced by what ``desc``'s camera would report.

    One row per row of ``data``; directions from the row order (``effects.predict_measured``),
    for settled rows with a hold before each (see ``sampling.py``; ``None`` detects it).
    """
    sampling = sampling or detect_sampling(data)
    model = build_model(desc, variant)
    q = np.asarray(data.q_mm, float)[:, : desc.n_segments]
    t = np.asarray(data.t_s, float)
    if sampling == "settled" and len(t) > 1:
        q2, t2 = with_holds(q, t)
        out = predict_measured(desc, model, q2, t2)
        pick = slice(1, None, 2)
    else:
        out = predict_measured(desc, model, q, t)
        pick = slice(None)
    pred = replace(data, x_mm=np.asarray(out["x_mm"])[pick], y_mm=np.asarray(out["y_mm"])[pick],
                   phi_deg=np.asarray(out["phi_deg"])[pick], T_N=None,
                   source=f"tdscr predict {desc.source or desc.name} ({variant}, {sampling} rows)")
    return pred, sampling
