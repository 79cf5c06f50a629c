"""``tdscr bench``: run the benchmark sections and print medians, p95 and ratios."""

from __future__ import annotations

import importlib
import json
import os
import platform
import sys
import time

from ..bench import Row, SECTIONS
from ._progress import Progress


def machine() -> dict:
    return {
        "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "python": platform.python_version(),
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "platform": platform.platform(),
    }


def _fmt(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v:.4g}"


def run(args) -> int:
    rows: list[Row] = []
    info = machine()
    to_stdout_json = args.json == "-"
    log = sys.stderr if to_stdout_json else sys.stdout
    print(f"tdscr bench  {info['date_utc']}  {info['cpu']}  {info['cores']} cores  Python {info['python']}", file=log)

    say = Progress("bench", args.quiet)  # heartbeats on stderr while a section runs (the table: stdout)
    names = args.only or list(SECTIONS)
    for i, name in enumerate(names, start=1):
        mod = importlib.import_module(SECTIONS[name])
        print(f"\n== {name} ==", file=log, flush=True)
        say(f"section {i} of {len(names)}: {name}")
        with say.working(f"section {name} ({i} of {len(names)})"):
            section_rows = mod.run(quick=args.quick)
        for r in section_rows:
            ratio = f"  x{r.ratio:.1f} vs {r.baseline}" if r.ratio is not None else ""
            p95 = f"  p95 {_fmt(r.p95)}" if r.p95 is not None else ""
            n = f"  (n={r.n})" if r.n else ""
            note = f"  [{r.note}]" if r.note else ""
            print(f"  {r.name:<58} {_fmt(r.median):>10} {r.unit:<6}{p95}{n}{ratio}{note}", file=log)
        rows.extend(section_rows)
    payload = {"machine": info, "rows": [r.as_dict() for r in rows]}
    text = json.dumps(payload, indent=2)
    if to_stdout_json:
        print(text)
    for out in {args.out, None if to_stdout_json else args.json} - {None}:
        with open(out, "w") as f:
            f.write(text + "\n")
    return 0
