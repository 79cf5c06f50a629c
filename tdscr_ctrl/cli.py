"""The ``tdscr`` command: one subcommand per module in ``tdscr_ctrl/commands``.

Each verb has two modules: ``tdscr_ctrl/commands/args/<verb>.py`` defines ``DESCRIPTION`` (its
help text) and ``add_arguments(parser)`` and imports only the option helpers;
``tdscr_ctrl/commands/<verb>.py`` defines ``run(args) -> int`` and imports the library it runs.
The first is imported to parse the command line, the second only once it parsed, so that
``tdscr --help``, ``tdscr VERB --help`` and a bad option stay fast. Project errors (:class:`TdscrError`) end the command
with their message and exit code 2, never a traceback; so do a bad option (one line, not
argparse's usage block) and a file the system cannot read or write (:class:`OSError`).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from .errors import TdscrError

#: command -> (module, one-line help). Order is the order of ``tdscr --help``.
COMMANDS: dict[str, tuple[str, str]] = {
    "fk": ("tdscr_ctrl.commands.fk", "forward kinematics of a description on a CSV of tendon inputs"),
    "ik": ("tdscr_ctrl.commands.ik", "inverse kinematics of one target or a task file"),
    "workspace": ("tdscr_ctrl.commands.workspace", "workspace and dexterity (paper Fig. 6): PNG + CSV"),
    "simulate": ("tdscr_ctrl.commands.simulate", "drive a simulated plant through an excitation, write measured data"),
    "plan": ("tdscr_ctrl.commands.plan", "offline trajectory optimisation of a task (CasADi Opti + Ipopt)"),
    "follow": ("tdscr_ctrl.commands.follow", "closed-loop following of a task (MPC + filter) on a plant, recorded"),
    "poses": ("tdscr_ctrl.commands.poses", "the paper's Table I in simulation: open and closed loop on the pose grid"),
    "inspect": ("tdscr_ctrl.commands.inspect", "summary of a recorded run; export its measured data as CSV"),
    "replay": ("tdscr_ctrl.commands.replay", "feed a recording's raw sensor streams back through the estimator"),
    "view": ("tdscr_ctrl.commands.view", "open a recording in the rerun viewer"),
    "calibrate": ("tdscr_ctrl.commands.calibrate", "fit, diagnose and extend the model from measured data"),
    "predict": ("tdscr_ctrl.commands.predict", "predicted tip poses of a description on a data file"),
    "bench": ("tdscr_ctrl.commands.bench", "benchmarks: medians, p95 and ratios measured on this machine"),
}


def version() -> str:
    """The installed package's version (``unknown`` when run from a tree that is not installed).

    ``importlib.metadata`` is imported here, not at module top: it costs ~0.1 s, and only
    ``--version`` and ``--help`` print the version (docs/package.md)."""
    import importlib.metadata  # (lazy: a verb's start does not pay for it)

    try:
        return importlib.metadata.version("tdscr-ctrl")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


class _Parser(argparse.ArgumentParser):
    """A verb's parser: a bad option is one line on stderr (``tdscr VERB: error: ...``), exit status 2."""

    def error(self, message: str):
        message = message.removeprefix("argument ")  # "--seed: must be ..." names the option first
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def interface_module(module_name: str) -> str:
    """The module with a verb's help and arguments: ``tdscr_ctrl.commands.args.<verb>`` of ``tdscr_ctrl.commands.<verb>``."""
    package, _, verb = module_name.rpartition(".")
    return f"{package}.args.{verb}"


def build_parser(name: str):
    """(the module that runs verb ``name``, its argument parser): the parser is built from the verb's
    interface module alone (the job's module is not imported); tests/test_cli_convention.py walks every verb's."""
    module_name, help_ = COMMANDS[name]
    interface = importlib.import_module(interface_module(module_name))
    cmd = _Parser(prog=f"tdscr {name}", description=getattr(interface, "DESCRIPTION", help_))
    interface.add_arguments(cmd)
    return module_name, cmd


def top_parser() -> argparse.ArgumentParser:
    """The ``tdscr`` parser: the verbs and ``--version`` (built for ``--help`` and an unknown verb only)."""
    parser = argparse.ArgumentParser(prog="tdscr", description="tdscr-ctrl: model, control and calibration of a TDSCR")
    parser.add_argument("--version", action="version", version=f"tdscr {version()}",
                        help="print the version of tdscr-ctrl and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_) in COMMANDS.items():
        sub.add_parser(name, help=help_, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("RERUN_ANALYTICS", "false")  # the project never sends rerun analytics
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        top_parser().print_help()
        return 0
    if argv[0] == "--version":
        print(f"tdscr {version()}")
        return 0
    name = argv[0]
    if name not in COMMANDS:
        top_parser().error(f"unknown command {name!r}; see 'tdscr --help'")
    module_name, cmd = build_parser(name)
    try:
        args = cmd.parse_args(argv[1:])
    except SystemExit as exc:  # --help (0) or a bad option (2, its one line already printed): a status, not an exit
        return exc.code if isinstance(exc.code, int) else 2
    try:
        return int(importlib.import_module(module_name).run(args) or 0)
    except TdscrError as exc:
        print(f"tdscr {name}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file the command was told to read or write: the system's reason, one line
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"tdscr {name}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"tdscr {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
