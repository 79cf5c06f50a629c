"""``tdscr replay RUN.rrd``: the recorded sensor streams through the estimator again."""

from __future__ import annotations

from ..recording.replay import parse_override, replay_run


def run(args) -> int:
    overrides = dict(parse_override(s) for s in args.set)
    result = replay_run(args.run, out=args.out, overrides=overrides, write=not args.no_write,
                         progress=not args.quiet)
    print(result.format())
    if not overrides and result.compared and not result.identical:
        print("replay does NOT reproduce the recorded estimates with the recorded settings")
        return 1
    return 0
