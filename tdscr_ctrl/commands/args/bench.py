"""The command-line interface of ``tdscr bench``: its help text and arguments (the job:
:mod:`tdscr_ctrl.commands.bench`)."""

from __future__ import annotations

from ...bench import SECTIONS
from .._options import add_out, add_quiet

DESCRIPTION = (
    "Measure, in one run on this machine, the timings and accuracies of the project's "
    "solvers and loops. Prints medians, p95 and ratios to named baselines; --json for machines."
)


def add_arguments(p) -> None:
    p.add_argument("--only", nargs="+", choices=list(SECTIONS), metavar="SECTION",
                   help=f"run only these sections ({', '.join(SECTIONS)})")
    p.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run, noisier figures)")
    p.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE.json",
                   help="print all rows as JSON on stdout, the table on stderr (the old '--json FILE.json' writes "
                        "FILE.json: use --out)")
    add_out(p, "FILE.json", "also write all rows as JSON to FILE.json")
    add_quiet(p)
