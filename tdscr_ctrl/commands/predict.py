"""``tdscr predict DATA.csv --model MODEL --out PRED.csv``: predicted tip poses of a description on a data file.

One output row per input row (rows the reader had to skip for a NaN encoder or time value
are counted and reported), directions from the row order, every effect of the description
applied (``effects.predict_measured``: drive effects, mechanics, camera). PRED.csv is in the
measured-data format, with the predicted camera pose in x_mm, y_mm, phi_deg; when the data
has camera poses, the error figures of the prediction are printed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..calibration.metrics import metrics
from ..calibration.predict import predict_rows, recorded_sampling
from ..calibration.sampling import detect_sampling
from ..calibration.source import read_data
from ..data import write_measured
from ..description import load_description
from ..outputs import staged_file
from ._options import model_path


def run(args) -> int:
    args.model = model_path(args)
    desc = load_description(args.model)
    data = read_data(args.data, desc)
    sampling = None if args.rows == "auto" else args.rows
    if sampling is None and detect_sampling(data) == "settled" and recorded_sampling(args.model) == "stream":
        sampling = "stream"  # the calibration found the drift's friction does not follow the creep
    pred, sampling = predict_rows(desc, data, args.variant, sampling)
    with staged_file(Path(args.out)) as tmp:  # PRED.csv appears only when complete
        write_measured(tmp, pred)
    print(f"predicted {len(pred)} rows of {args.data} with {args.model} ({args.variant}, {sampling} rows) -> {args.out}")
    if data.skipped_rows:
        print(f"  {data.skipped_rows} input rows skipped: NaN encoder or time value (no prediction possible)")
    ok = np.all(np.isfinite(data.pose()), axis=1)
    if ok.any():
        m = metrics(pred.pose()[ok], data.pose()[ok])
        print(f"  against the file's camera poses ({m.n_rows} rows): position MAE {m.pos_mae_mm:.4f} mm"
              f" (max {m.pos_max_mm:.4f}), heading MAE {m.ang_mae_deg:.4f} deg (max {m.ang_max_deg:.4f})")
    return 0
