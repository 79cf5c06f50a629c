"""The options every ``tdscr`` verb spells the same way (docs/cli.md; tests/test_cli_convention.py).

One function per concept adds its option with its one spelling, metavar and help; old
spellings are added as hidden aliases (``help=argparse.SUPPRESS``) writing to the same
``dest``, for one release. Conventions:

- ``--model FILE.toml``: the (controller's) catheter description; ``--plant FILE.toml``
  the simulated plant; ``--logs DIR`` where recordings go; ``--rate-hz HZ`` the control
  rate; ``--seed S`` the sensor noise seed.
- ``--out FILE.ext`` is always one file (its metavar names the extension), ``--out-dir
  DIR`` always a folder; ``--json`` prints JSON on stdout instead of text; ``--quiet``
  turns progress on stderr off; ``--plot FILE.png`` also draws a figure to that file.
- A numeric option names its unit in square brackets in its help: ``[mm]``, ``[deg]``,
  ``[s]``, ``[Hz]``, ``[N]``, ``[mm/s]``, or what it counts (``[poses]``, ``[samples]``),
  ``[integer]`` for a seed, ``[dimensionless]`` for a ratio or a direction.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace

from ..errors import InputError
from ..paths import project_file
from ..schema import Range

SUPPRESS = argparse.SUPPRESS
VARIANTS = ("improved", "simplified", "pcc")
DEFAULT_MODEL = "models/paper_prototype.toml"
DEFAULT_PLANT = "models/plants/default.toml"


def add_model(p, *, default: str | None = DEFAULT_MODEL, positional_alias: bool = False,
              help_: str = "catheter description (models/*.toml or a calibrated DIR/model.toml)") -> None:
    """``--model FILE.toml``; ``positional_alias``: the old positional MODEL is still accepted (hidden)."""
    dflt = f" (default: {default})" if default else " (required)"
    p.add_argument("--model", metavar="FILE.toml", default=None, help=help_ + dflt)
    if positional_alias:
        p.add_argument("model_pos", nargs="?", metavar="MODEL", default=None, help=SUPPRESS)
    p.set_defaults(_model_default=default)


def model_path(args) -> str:
    """The description the user named: ``--model``, the old positional MODEL, or the default."""
    given = getattr(args, "model", None)
    pos = getattr(args, "model_pos", None)
    if given and pos and given != pos:
        raise InputError(f"two descriptions given: --model {given} and {pos}; give one (--model)")
    m = given or pos or getattr(args, "_model_default", None)
    if not m:
        raise InputError("no description given: --model FILE.toml (e.g. models/paper_prototype.toml)")
    return m if (given or pos) else str(project_file(m))  # a default is the project's own file, from any directory


def add_plant(p, *, positional_alias: bool = False) -> None:
    """``--plant FILE.toml``: the simulated plant (models/plants/*.toml)."""
    p.add_argument("--plant", metavar="FILE.toml", default=None,
                   help=f"simulated plant, models/plants/*.toml (default: {DEFAULT_PLANT})")
    if positional_alias:
        p.add_argument("plant_pos", nargs="?", metavar="PLANT", default=None, help=SUPPRESS)


def plant_path(args) -> str:
    given, pos = getattr(args, "plant", None), getattr(args, "plant_pos", None)
    if given and pos and given != pos:
        raise InputError(f"two plants given: --plant {given} and {pos}; give one (--plant)")
    return given or pos or str(project_file(DEFAULT_PLANT))  # the default: the project's own file


def add_variant(p, *, what: str = "the model's") -> None:
    p.add_argument("--variant", choices=VARIANTS, default="improved",
                   help=f"{what} tension propagation: improved (paper eq. 8-12), simplified, or pcc "
                        f"(constant curvature) (default: %(default)s)")


#: physical ranges of the numeric options (a value outside is refused by the parser, one line, exit 2)
OPTION_RANGES: dict[str, Range] = {
    "rate_hz": Range(0.0, 10000.0, "a control rate, at most 10 kHz", low_open=True),
    "seed": Range(0, 2**32 - 1, "a seed of numpy's random generator"),
    "duration_s": Range(0.0, 1e6, "a run's simulated time, at most 1e6 s", low_open=True),
    "ins_stroke_mm": Range(0.0, 5000.0, "an insertion stroke, at most 5 m", low_open=True),
    "x_mm": Range(-1000.0, 1000.0, "a tip's lateral offset, within 1 m"),
    "phi_deg": Range(-360.0, 360.0, "a tip heading, within one turn either way"),
    "position_mm": Range(-10000.0, 10000.0, "a tip position, within 10 m"),
    "direction": Range(-1e6, 1e6, "a direction's component"),
    "q_mm": Range(-100.0, 100.0, "a tendon displacement, within 100 mm"),
    "rot_deg": Range(-720.0, 720.0, "a rotation, within two turns"),
    "knot_dt_s": Range(0.0, 10.0, "a time between knots, at most 10 s", low_open=True),
    "dwell_s": Range(0.0, 3600.0, "a dwell, at most an hour", low_open=True),
    "poses": Range(1, 100000, "a number of poses"),
    "speed_mm_s": Range(0.0, 1000.0, "a tendon speed, at most 1 m/s", low_open=True),
    "heading_step_deg": Range(0.0, 360.0, "a heading step that divides 360 deg", low_open=True),
    "samples": Range(5, 100000, "samples per heading line"),
    "offset_step_mm": Range(0.0, 1000.0, "an offset bin, at most 1 m", low_open=True),
}


def number(kind: str, whole: bool = False):
    """An argparse ``type``: a finite number inside ``OPTION_RANGES[kind]`` (a whole number with ``whole``)."""
    rng = OPTION_RANGES[kind]

    def parse(text: str):
        try:
            v = int(text) if whole else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a {'whole ' if whole else ''}number: {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be finite, got {text}")
        why = rng.problem(v)
        if why:
            raise argparse.ArgumentTypeError(why)
        return v

    parse.__name__ = "whole number" if whole else "number"
    return parse


def add_logs(p) -> None:
    """``--logs DIR`` (old: ``--logs-dir``)."""
    p.add_argument("--logs", metavar="DIR", default="logs", help="folder of the run's recordings (default: %(default)s)")
    p.add_argument("--logs-dir", dest="logs", help=SUPPRESS)


def add_rate_hz(p, default: float = 250.0) -> None:
    """``--rate-hz HZ`` (old: ``--rate``)."""
    p.add_argument("--rate-hz", type=number("rate_hz"), metavar="HZ", default=default,
                   help="control rate (setpoints, encoders, MPC steps) [Hz] (default: %(default)s)")
    p.add_argument("--rate", type=number("rate_hz"), dest="rate_hz", help=SUPPRESS)


def add_seed(p) -> None:
    p.add_argument("--seed", type=number("seed", whole=True), metavar="S", default=None,
                   help="seed of the plant's sensor noise [integer] (default: the plant file's)")


def add_out(p, metavar: str, help_: str, *, required: bool = False, aliases: tuple[str, ...] = ()) -> None:
    """``--out FILE.ext``: one output file (the metavar names its extension); ``aliases``: old spellings."""
    if "." not in metavar:
        raise ValueError(f"--out names a file: its metavar needs an extension, got {metavar!r}")
    p.add_argument("--out", metavar=metavar, required=required, help=help_)
    for a in aliases:
        p.add_argument(a, dest="out", help=SUPPRESS)


def add_out_dir(p, help_: str, *, required: bool = False, old_out: bool = False) -> None:
    """``--out-dir DIR``: an output folder (created if missing); ``old_out``: ``--out DIR`` still accepted."""
    p.add_argument("--out-dir", metavar="DIR", default=None, help=help_ + " (created if missing)")
    if old_out:
        p.add_argument("--out", dest="out_dir", help=SUPPRESS)
    p.set_defaults(_out_dir_required=required)


def out_dir(args) -> str | None:
    d = getattr(args, "out_dir", None)
    if d is None and getattr(args, "_out_dir_required", False):
        raise InputError("give the output folder: --out-dir DIR")
    return d


def add_json(p, what: str = "the results") -> None:
    p.add_argument("--json", action="store_true", help=f"print {what} as JSON on stdout instead of text")


def add_quiet(p) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def add_plot(p, what: str) -> None:
    p.add_argument("--plot", metavar="FILE.png", default=None, help=f"also draw {what} to FILE.png")


def add_no_compile(p) -> None:
    p.add_argument("--no-compile", action="store_true",
                   help="evaluate the model in the CasADi VM (no C compiler needed; slower)")


def add_strict(p) -> None:
    p.add_argument("--strict", action="store_true",
                   help="exit with status 1 when a target of the task is not met (default: 0; the verdict is printed)")


def add_ins_stroke(p) -> None:
    p.add_argument("--ins-stroke", type=number("ins_stroke_mm"), metavar="MM",
                   help="insertion stroke of the controller's description, [0, MM] instead of the file's "
                        "(the filed 150 mm is ASSUMED; the rings need more) [mm]")


def with_ins_stroke(desc, stroke_mm):
    """The description with its insertion stroke replaced by [0, stroke_mm] (None: unchanged), said aloud."""
    if stroke_mm is None:
        return desc
    if not stroke_mm > 0:
        raise InputError(f"--ins-stroke must be > 0 mm, got {stroke_mm}")
    print(f"note: insertion stroke set to [0, {stroke_mm:g}] mm (file: {list(desc.limits.ins_mm)} mm)",
          file=sys.stderr, flush=True)
    return replace(desc, limits=replace(desc.limits, ins_mm=(0.0, float(stroke_mm))))
