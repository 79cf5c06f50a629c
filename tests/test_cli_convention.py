"""The command-line convention (docs/cli.md), checked on every verb's argparse parser.

Every option has help; a numeric option names its unit in square brackets; the same
concept has one spelling in every verb (``--model``, ``--plant``, ``--logs``, ``--rate-hz``,
``--seed``, ``--out`` a file, ``--out-dir`` a folder, ``--json``, ``--quiet``, ``--plot``,
``--variant``); old spellings are hidden aliases that parse to the same value.
"""

from __future__ import annotations

import argparse
import re

import pytest

from tdscr_ctrl.cli import COMMANDS, build_parser, main
from tdscr_ctrl.commands import _options

#: the unit vocabulary of numeric options' help (docs/cli.md)
UNITS = {"mm", "deg", "s", "ms", "Hz", "N", "mm/s", "%", "poses", "samples", "rows", "steps", "integer",
         "dimensionless"}
#: concept (argparse dest) -> its one visible spelling
CANONICAL = {
    "model": "--model", "plant": "--plant", "logs": "--logs", "rate_hz": "--rate-hz", "seed": "--seed",
    "out": "--out", "out_dir": "--out-dir", "json": "--json", "quiet": "--quiet", "plot": "--plot",
    "variant": "--variant", "no_compile": "--no-compile", "strict": "--strict",
}
#: old spellings that may only exist as hidden aliases
OLD = {"--rate", "--logs-dir", "--csv", "--description"}
#: verbs that run long enough to print progress (and so take --quiet)
LONG_JOBS = {"follow", "poses", "plan", "calibrate", "bench", "simulate", "workspace", "replay"}
HIDDEN_POSITIONALS = {"model_pos", "plant_pos"}


def _parsers():
    return {name: build_parser(name)[1] for name in COMMANDS}


PARSERS = _parsers()


def _actions(parser):
    return [a for a in parser._actions if not isinstance(a, (argparse._HelpAction, argparse._VersionAction))]


def _visible(parser):
    return [a for a in _actions(parser) if a.help is not argparse.SUPPRESS]


@pytest.mark.parametrize("verb", sorted(COMMANDS))
def test_every_option_has_help_and_every_hidden_one_is_an_alias(verb):
    p = PARSERS[verb]
    visible_dests = {a.dest for a in _visible(p)}
    for a in _actions(p):
        name = "/".join(a.option_strings) or a.dest
        if a.help is argparse.SUPPRESS:
            assert a.dest in visible_dests or a.dest in HIDDEN_POSITIONALS, \
                f"tdscr {verb} {name}: hidden but not an alias of a visible option"
            continue
        assert a.help and len(a.help.strip()) >= 8, f"tdscr {verb} {name}: no help text"


@pytest.mark.parametrize("verb", sorted(COMMANDS))
def test_numeric_options_name_their_unit(verb):
    for a in _visible(PARSERS[verb]):
        if a.type in (int, float):
            units = set(re.findall(r"\[([^\]\d][^\]]*)\]", a.help))
            assert units & UNITS, (f"tdscr {verb} {'/'.join(a.option_strings) or a.dest}: numeric, but its help "
                                   f"names no unit in [brackets] from {sorted(UNITS)}: {a.help!r}")


def test_one_spelling_per_concept_across_verbs():
    spelling_of: dict[str, set[str]] = {}
    dest_of: dict[str, set[str]] = {}
    for verb, p in PARSERS.items():
        for a in _visible(p):
            for s in a.option_strings:
                assert s not in OLD, f"tdscr {verb}: old spelling {s} is visible (make it a hidden alias)"
                dest_of.setdefault(s, set()).add(a.dest)
            if a.option_strings:
                spelling_of.setdefault(a.dest, set()).add(max(a.option_strings, key=len))
            if a.dest in CANONICAL:
                assert CANONICAL[a.dest] in a.option_strings, \
                    f"tdscr {verb}: {a.dest} is spelled {a.option_strings}, the convention is {CANONICAL[a.dest]}"
    two_concepts = {s: d for s, d in dest_of.items() if len(d) > 1}
    assert not two_concepts, f"one spelling, two concepts: {two_concepts}"
    two_spellings = {d: s for d, s in spelling_of.items() if len(s) > 1}
    assert not two_spellings, f"one concept, two spellings: {two_spellings}"


@pytest.mark.parametrize("verb", sorted(COMMANDS))
def test_out_is_a_file_and_out_dir_a_folder(verb):
    for a in _visible(PARSERS[verb]):
        if "--out" in a.option_strings:
            assert a.dest == "out" and re.search(r"\.\w+$", a.metavar or ""), \
                f"tdscr {verb} --out must name one file (metavar with an extension), got {a.metavar!r}"
        if "--out-dir" in a.option_strings:
            assert a.dest == "out_dir" and a.metavar == "DIR"
        if a.metavar == "DIR":
            assert set(a.option_strings) & {"--out-dir", "--logs"}, \
                f"tdscr {verb} {a.option_strings}: a folder option that is neither --out-dir nor --logs"
        if "--plot" in a.option_strings:
            assert a.metavar == "FILE.png"
        if "--variant" in a.option_strings:
            assert tuple(a.choices) == _options.VARIANTS


@pytest.mark.parametrize("verb", sorted(LONG_JOBS))
def test_long_jobs_take_quiet(verb):
    assert any("--quiet" in a.option_strings for a in _visible(PARSERS[verb]))


def test_version(capsys):
    assert main(["--version"]) == 0
    out = capsys.readouterr().out.strip()
    assert re.fullmatch(r"tdscr \S+", out), out


@pytest.mark.parametrize("verb, old, new, key", [
    ("fk", ["M.toml", "--in", "a.csv", "--out", "b.csv"], ["--model", "M.toml", "--in", "a.csv", "--out", "b.csv"],
     "model"),
    ("ik", ["M.toml", "--x", "1", "--phi", "2", "--csv", "t.csv"],
     ["--model", "M.toml", "--x", "1", "--phi", "2", "--out", "t.csv"], "out"),
    ("workspace", ["M.toml", "--out", "d"], ["--model", "M.toml", "--out-dir", "d"], "out_dir"),
    ("simulate", ["P.toml", "--excite", "3", "--out", "x.csv", "--logs-dir", "L", "--description", "D.toml"],
     ["--plant", "P.toml", "--excite", "3", "--out", "x.csv", "--logs", "L", "--model", "D.toml"], "logs"),
    ("follow", ["T.toml", "--rate", "100"], ["T.toml", "--rate-hz", "100"], "rate_hz"),
    ("poses", ["--rate", "100"], ["--rate-hz", "100"], "rate_hz"),
    ("calibrate", ["D.csv", "--model", "M.toml", "--out", "d"], ["D.csv", "--model", "M.toml", "--out-dir", "d"],
     "out_dir"),
    ("predict", ["M.toml", "D.csv", "--out", "p.csv"], ["D.csv", "--model", "M.toml", "--out", "p.csv"], "model"),
    ("inspect", ["R.rrd", "--csv", "m.csv"], ["R.rrd", "--out", "m.csv"], "out"),
])
def test_old_spellings_parse_to_the_same_values(verb, old, new, key):
    p = PARSERS[verb]
    a_old, a_new = p.parse_args(old), p.parse_args(new)
    if key == "model":
        assert _options.model_path(a_old) == _options.model_path(a_new) == "M.toml"
    else:
        assert getattr(a_old, key) == getattr(a_new, key) is not None
    if verb == "simulate":
        assert _options.plant_path(a_old) == _options.plant_path(a_new) == "P.toml"
        assert a_old.model == a_new.model == "D.toml"
    if verb == "predict":
        assert a_old.data == a_new.data == "D.csv"


def test_two_different_models_are_refused(capsys):
    assert main(["fk", "A.toml", "--model", "B.toml", "--in", "x.csv", "--out", "y.csv"]) == 2
    assert "two descriptions" in capsys.readouterr().err
    assert main(["fk", "--in", "x.csv", "--out", "y.csv"]) == 2
    assert "--model" in capsys.readouterr().err


def test_help_and_bad_options_import_no_library():
    """``tdscr VERB --help`` and a bad option parse with the verb's interface module alone
    (commands/args/): none of the library the verb runs (CasADi, SciPy, the public face) is imported, nor
    importlib.metadata (only --version and the top-level --help print the version)."""
    import subprocess
    import sys

    code = (
        "import contextlib, io, sys\n"
        "from tdscr_ctrl.cli import COMMANDS, main\n"
        "with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):\n"
        "    codes = [main([v, '--help']) for v in COMMANDS] + [main(['follow', 'T.toml', '--seed', 'x'])]\n"
        "heavy = sorted(m for m in ('casadi', 'scipy', 'matplotlib', 'rerun', 'osqp', 'tdscr_ctrl.api',\n"
        "                           'tdscr_ctrl.model', 'tdscr_ctrl.loop', 'importlib.metadata')\n"
        "         if m in sys.modules)\n"
        "print(codes, heavy)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == f"{[0] * len(COMMANDS) + [2]} []"
