"""``tdscr workspace --model MODEL --out-dir DIR``: workspace and dexterity (paper Fig. 6), PNG + CSV + summary."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from tqdm import tqdm

from ..description import load_description
from ..errors import InputError
from ..model import build_model
from ..outputs import staged_dir
from ..workspace import (PAPER_BEST_BAND_MM, PAPER_BEST_RANGE_DEG, PAPER_DEXTERITY_HALF_MM, PAPER_OFFSET_RANGE_MM,
                         compute_workspace, plot, write_csv)
from ._options import model_path, out_dir


def run(args) -> int:
    out = Path(out_dir(args))
    desc = load_description(model_path(args))
    model = build_model(desc, args.variant)
    t0 = time.perf_counter()
    bar = tqdm(total=100, desc="workspace", unit="%", file=sys.stderr, disable=args.quiet, leave=False)

    def progress(frac):
        bar.n = int(round(100 * frac))
        bar.refresh()

    ws = compute_workspace(model, heading_step_deg=args.heading_step, samples=args.samples,
                           offset_step_mm=args.offset_step, compiled=not args.no_compile, progress=progress)
    bar.close()
    nowrap = ws.refold(wrap=False)
    dt = time.perf_counter() - t0
    stem = f"workspace_{desc.name}_{args.variant}"
    png, csv_path = out / f"{stem}.png", out / f"{stem}.csv"
    try:
        with staged_dir(out) as tmp:  # the folder and its files appear only when both are written
            write_csv(ws, tmp / csv_path.name)
            plot(ws, tmp / png.name)
    except OSError as exc:
        raise InputError(f"--out-dir: cannot write into {out}: {exc.strerror or exc}") from None
    s, sn = ws.summary(), nowrap.summary()
    a, b = PAPER_BEST_BAND_MM
    print(f"tdscr workspace: {desc.name} ({args.variant}), each segment <= {desc.bending_limit_deg:g} deg, "
          f"rotation allowed; {ws.evaluations} model evaluations in {dt:.1f} s")
    rows = [
        ("radial offset range (mm)", f"[-{PAPER_OFFSET_RANGE_MM:g}, {PAPER_OFFSET_RANGE_MM:g}]",
         f"[{-s['max_offset_mm']:.1f}, {s['max_offset_mm']:.1f}]"),
        ("dexterity > 0.5 within (mm)", f"[-{PAPER_DEXTERITY_HALF_MM:g}, {PAPER_DEXTERITY_HALF_MM:g}]",
         "[{:.0f}, {:.0f}]".format(*s["dexterity_above_half_mm"])),
        ("largest range (deg) at |x| (mm)", f"{PAPER_BEST_RANGE_DEG:g} at {a:g}-{b:g}",
         "{:.1f} at {:.0f}-{:.0f}".format(s["max_range_deg"], *s["max_range_at_abs_offset_mm"])),
        (f"range (deg) over |x| = {a:g}-{b:g} mm", f"{PAPER_BEST_RANGE_DEG:g}",
         "{:.1f} .. {:.1f}".format(*s["range_deg_at_30_45_mm"])),
        ("range (deg) at x = 0", "-", f"{s['range_deg_at_0_mm']:.1f}"),
        ("same, headings beyond +-180 deg not folded", "", "largest {:.1f} at {:.0f}-{:.0f} mm; {:.1f} .. {:.1f} "
         "over {:g}-{:g} mm".format(sn["max_range_deg"], *sn["max_range_at_abs_offset_mm"],
                                    *sn["range_deg_at_30_45_mm"], a, b)),
    ]
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows + [("", "paper", "")])
    print(f"  {'':<{w0}}  {'paper':<{w1}}  our model")
    for r in rows:
        print(f"  {r[0]:<{w0}}  {r[1]:<{w1}}  {r[2]}")
    print(f"wrote {png} and {csv_path}")
    return 0
