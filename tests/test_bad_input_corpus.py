"""Bad input, generated: a corpus of broken files and options for every verb of ``tdscr``.

Each case is one verb run on one bad input (a file made from one of the project's own
files by one mutation: truncated, binary, not UTF-8, empty, NaN/inf/huge numbers, missing,
duplicated or unknown keys and columns, physically impossible values; or one bad option).
Every case must end with exit status 2, exactly one line on stderr of the form
``tdscr VERB: error: ...`` naming the file and the key / line / column, no traceback, and
nothing written (no output file, no recording). The verbs run in-process (``cli.main``);
a few cases run as real subprocesses to prove the exit status of the installed command.
"""

from __future__ import annotations

import contextlib
import io
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from tdscr_ctrl import cli

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "paper_prototype.toml"
PLANT = ROOT / "models" / "plants" / "default.toml"
PATH_TASK = ROOT / "planners" / "paper_path.toml"
POSE_TASK = ROOT / "planners" / "pose_grid.toml"
RIG = ROOT / "rigs" / "simulated.toml"
REFERENCE = ROOT / "tests" / "data" / "paper_prototype_improved_poses.csv"

DATA_HEADER = "t_s,q1_mm,q2_mm,x_mm,y_mm,phi_deg,T1_N,T2_N\n"
DATA_ROWS = ["0.0,0.0,0.0,0.0,72.6,0.0,0.0,0.0", "0.5,1.0,0.5,20.1,65.2,40.5,0.2,0.1",
             "1.0,2.0,-0.5,30.3,50.0,60.0,0.4,0.1"]
FK_HEADER = "q1_mm,q2_mm,dir1,dir2\n"
FK_ROWS = ["0.0,0.0,1,1", "1.0,0.5,1,1", "2.0,-0.5,1,-1"]


# ---- mutations of a file's bytes --------------------------------------------------------------
def _sub(pattern: str, repl: str, count: int = 1):
    """A mutation replacing the first match of ``pattern`` (a whole-line regex) by ``repl``."""

    def mutate(text: str) -> bytes:
        new, n = re.subn(pattern, repl, text, count=count, flags=re.M)
        assert n, f"mutation {pattern!r} matched nothing"
        return new.encode()

    return mutate


def _append(block: str, top: bool = False):
    """A mutation adding TOML ``block`` at the end of the file (``top``: before its first table)."""

    def mutate(text: str) -> bytes:
        if not top:
            return (text.rstrip("\n") + "\n\n" + block).encode()
        m = re.search(r"^\[", text, flags=re.M)
        i = m.start() if m else len(text)
        return (text[:i] + block + text[i:]).encode()

    return mutate


COMMON = {  # mutations any text file can take: (mutation, what the message must say)
    "empty": (lambda t: b"", None),
    "truncated": (lambda t: t.encode()[: len(t.encode()) * 2 // 5], None),
    "binary": (lambda t: bytes(range(256)) * 8, "not UTF-8|binary|NUL"),
    "non_utf8": (lambda t: t.encode().replace(b"\n", b"\n# \xb5m latin-1\n", 3), "UTF-8"),
}

#: description mutations: name -> (mutation, the key the message must name, a word of its reason)
MODEL_BAD = {
    "nan": (_sub(r"^D0_mm = .*$", "D0_mm = nan"), "catheter.D0_mm", "finite"),
    "inf": (_sub(r"^EI_Nm2 = .*$", "EI_Nm2 = inf"), r"segment\[1\].EI_Nm2", "finite"),
    "huge": (_sub(r"^length_mm = .*$", "length_mm = 1e308"), r"segment\[1\].length_mm", ""),
    "tiny_length": (_sub(r"^length_mm = .*$", "length_mm = 1e-300"), r"segment\[1\].length_mm", ""),
    "huge_D0": (_sub(r"^D0_mm = .*$", "D0_mm = 1e6"), "catheter.D0_mm", ""),
    "huge_mu": (_sub(r"^mu = .*$", "mu = 1e6"), r"segment\[1\].mu", "friction"),
    "negative_EI": (_sub(r"^EI_Nm2 = .*$", "EI_Nm2 = -1e-6"), r"segment\[1\].EI_Nm2", ""),
    "many_cells": (_sub(r"^cells = .*$", "cells = 1000000000"), r"segment\[1\].cells", ""),
    "huge_stroke": (_sub(r"^q_mm = .*$", "q_mm = [-1e308, 1e308]"), "limits.q_mm", ""),
    "huge_tension": (_sub(r"^tension_N = .*$", "tension_N = [1e308, 1.0]"), "limits.tension_N", ""),
    "huge_rate": (_sub(r"^q_rate_mm_s = .*$", "q_rate_mm_s = 1e308"), "limits.q_rate_mm_s", ""),
    "string_number": (_sub(r"^D0_mm = .*$", 'D0_mm = "1.4"'), "catheter.D0_mm", "number"),
    "missing_key": (_sub(r"^mu = 0.2 .*\n", ""), r"segment\[1\].mu", "missing"),
    "unknown_key": (_sub(r"^\[catheter\]$", "[catheter]\nD0_m = 1.4"), "catheter.D0_m", "unknown"),
    "duplicated_key": (_sub(r"^\[catheter\]$", "[catheter]\nD0_mm = 1.5"), "line", "TOML"),
    "negative_compliance": (lambda t: (t + '\n[[effect]]\nname = "compliance"\nsegment = 1\nmm_per_N = -50.0\n').encode(),
                            r"effect\[1\].mm_per_N", "stretch"),
    "unknown_effect": (lambda t: (t + '\n[[effect]]\nname = "magic"\n').encode(), r"effect\[1\].name", "unknown"),
}
PLANT_BAD = {
    "nan_override": (_sub(r"^mu = .*$", "mu = [nan, 0.33]"), "overrides.mu", ""),
    "huge_mu": (_sub(r"^mu = .*$", "mu = [1e6, 0.33]"), "mu", "friction"),
    "negative_compliance": (_sub(r"^mm_per_N = 0.15 .*$", "mm_per_N = -50.0"), "mm_per_N", "stretch"),
    "unknown_key": (_sub(r"^\[camera\]$", "[camera]\nframes_per_s = 30.0"), "camera.frames_per_s", "unknown"),
    "missing_truth": (_sub(r"^truth = .*\n", ""), "truth", "missing"),
    "truth_not_there": (_sub(r"^truth = .*$", 'truth = "nowhere.toml"'), "nowhere.toml", ""),
    "huge_noise": (_sub(r"^noise_xy_mm = .*$", "noise_xy_mm = 1e308"), "camera.noise_xy_mm", ""),
    "negative_rate": (_sub(r"^rate_hz = .*$", "rate_hz = -30.0"), "camera.rate_hz", ""),
    "prob_above_one": (_sub(r"^dropout_prob = .*$", "dropout_prob = 2.0"), "camera.dropout_prob", ""),
    # [[fault]] tables (plant/faults.py)
    "fault_unknown_kind": (_append('[[fault]]\nkind = "meteor"\n'), r"fault\[1\].kind", "one of"),
    "fault_missing_mode": (_append('[[fault]]\nkind = "solver"\n'), r"fault\[1\].mode", "missing"),
    "fault_unknown_key": (_append('[[fault]]\nkind = "camera_loss"\nsize_mm = 1.0\n'), r"fault\[1\].size_mm",
                          "unknown key for a camera_loss fault"),
    "fault_nan_start": (_append('[[fault]]\nkind = "camera_loss"\nstart_s = nan\n'), r"fault\[1\].start_s", "finite"),
    "fault_huge_offset": (_append('[[fault]]\nkind = "camera_time_offset"\noffset_s = 1e308\n'),
                          r"fault\[1\].offset_s", "time-stamp"),
    "fault_probability": (_append('[[fault]]\nkind = "encoder_glitch"\nprobability = 1.5\n'),
                          r"fault\[1\].probability", "probability"),
    "fault_not_tables": (_append('fault = 3\n', top=True), "fault", r"\[\[fault\]\]"),
    # [[unmodelled]] tables (plant/unmodelled.py)
    "unmodelled_unknown": (_append('[[unmodelled]]\nname = "wobble"\n'), r"unmodelled\[1\].name", "unknown"),
    "unmodelled_segment": (_append('[[unmodelled]]\nname = "sheath_hysteresis"\nsegment = 3\nlag_mm = 0.01\n'
                                   'length_mm = 0.1\n'), r"unmodelled\[1\].segment", "segment"),
    "unmodelled_missing": (_append('[[unmodelled]]\nname = "transmission_error"\nsegment = 1\namplitude_mm = 0.01\n'),
                           r"unmodelled\[1\].period_mm", "missing"),
    "unmodelled_negative_lag": (_append('[[unmodelled]]\nname = "sheath_hysteresis"\nsegment = 1\nlag_mm = -0.01\n'
                                        'length_mm = 0.1\n'), r"unmodelled\[1\].lag_mm", "negative"),
    "unmodelled_huge_radius": (_append('[[unmodelled]]\nname = "lens_distortion"\nk1 = 0.01\nradius_mm = 1e308\n'),
                               r"unmodelled\[1\].radius_mm", "radius"),
    "unmodelled_fish_eye": (_append('[[unmodelled]]\nname = "lens_distortion"\nk1 = 5.0\nradius_mm = 40.0\n'),
                            r"unmodelled\[1\].k1", "fish-eye"),
}
RIG_BAD = {  # rig files (rig/config.py)
    "unknown_driver": (_sub(r"^driver = .*$", 'driver = "no.such.module:open"'), "driver", ""),
    "bad_driver": (_sub(r"^driver = .*$", 'driver = "not a factory"'), "driver", "package.module:factory"),
    "missing_driver": (_sub(r"^driver = .*\n", ""), "driver", "missing"),
    "unknown_key": (_sub(r"^realtime = .*$", "realtime = false\nrealtme = true"), "realtme", "unknown"),
    "realtime_not_bool": (_sub(r"^realtime = .*$", "realtime = 1"), "realtime", "true or false"),
    "safety_unknown": (_append("[safety]\nwatchdog_s = 0.1\n"), "safety.watchdog_s", "unknown"),
    "safety_zero": (_append("[safety]\nwatchdog_timeout_s = 0.0\n"), "safety.watchdog_timeout_s", "within"),
    "safety_not_bool": (_append("[safety]\nmodel_checks = 1\n"), "safety.model_checks", "true or false"),
    "deadline_zero": (_append("[deadline]\nmiss_streak_hold = 0\n"), "deadline.miss_streak_hold", "within"),
    "deadline_fraction": (_append("[deadline]\nrecord_queue_steps = 2.5\n"), "deadline.record_queue_steps", "whole"),
    "deadline_inf": (_append("[deadline]\nfault_abort_s = inf\n"), "deadline.fault_abort_s", "finite"),
    "sensors_unknown": (_append("[sensors.gps]\nrate_hz = 1.0\n"), "sensors.gps", "unknown"),
    "sensors_negative_rate": (_append("[sensors.camera]\nrate_hz = -30.0\n"), "sensors.camera.rate_hz", ""),
}
TASK_BAD = {  # the paper path
    "nan": (_sub(r"^speed_mm_s = .*$", "speed_mm_s = nan"), "speed_mm_s", "finite"),
    "huge": (_sub(r"^speed_mm_s = .*$", "speed_mm_s = 1e308"), "speed_mm_s", ""),
    "unknown_key": (_sub(r"^kind = .*$", 'kind = "path"\nspeeed_mm_s = 3.0'), "speeed_mm_s", "unknown"),
    "unknown_kind": (_sub(r"^kind = .*$", 'kind = "spiral"'), "kind", ""),
}
POSE_TASK_BAD = {
    "nan": (_sub(r"^x_mm = .*$", "x_mm = [0.0, nan]"), "x_mm", "finite"),
    "huge": (_sub(r"^x_mm = .*$", "x_mm = [0.0, 1e308]"), "x_mm", ""),
    "missing_grid": (_sub(r"^x_mm = .*\n", ""), "x_mm", "missing"),
}


def _data(rows, header=DATA_HEADER) -> bytes:
    return (header + "".join(r + "\n" for r in rows)).encode()


#: measured-data CSV cases: name -> (bytes, what the message must say)
DATA_BAD = {
    "empty": (b"", ""),
    "header_only": (DATA_HEADER.encode(), "no usable rows"),
    "binary": (bytes(range(256)) * 8, "NUL|binary|UTF-8"),
    "non_utf8": (_data(DATA_ROWS).replace(b"0.5,", b"0\xb55,", 1), "UTF-8"),
    "truncated_row": (_data(DATA_ROWS + ["1.5,2.5,0.1,31.0"]), "line 5"),
    "inf_x": (_data(DATA_ROWS + ["1.5,2.5,0.1,inf,50,60,0.1,0.1"]), "line 5"),
    "huge_q": (_data(DATA_ROWS + ["1.5,1e308,0.1,31,50,60,0.1,0.1"]), "line 5, column q1_mm"),
    "q_beyond_stroke": (_data(DATA_ROWS + ["1.5,49,0.1,31,50,60,0.1,0.1"]), "line 5, column q1_mm.*stroke"),
    "missing_column": (_data(["0,0,0,72,0"], "t_s,q1_mm,x_mm,y_mm,phi_deg\n"), "q2_mm"),
    "duplicated_column": (_data(["0,0,0,0,72,0,0"], "t_s,q1_mm,q2_mm,x_mm,y_mm,x_mm,phi_deg\n"), "x_mm"),
    "word": (_data(DATA_ROWS + ["1.5,0.1,zero,31,50,60,0.1,0.1"]), "line 5, column q2_mm"),
}

FK_BAD = {
    "empty": (b"", ""),
    "header_only": (FK_HEADER.encode(), "no data"),
    "binary": (bytes(range(256)) * 8, "NUL|binary|UTF-8"),
    "non_utf8": ((FK_HEADER + "0.0,0.\xb5,1,1\n").encode("latin-1"), "UTF-8"),
    "truncated_row": (_data(FK_ROWS + ["1.0"], FK_HEADER), "line 5"),
    "nan": (_data(FK_ROWS + ["nan,0,1,1"], FK_HEADER), "line 5.*q1_mm"),
    "inf": (_data(FK_ROWS + ["0,-inf,1,1"], FK_HEADER), "line 5.*q2_mm"),
    "huge_q": (_data(FK_ROWS + ["1e308,0,1,1"], FK_HEADER), "line 5.*q1_mm.*stroke"),
    "q_beyond_stroke": (_data(FK_ROWS + ["0,49,1,1"], FK_HEADER), "line 5.*q2_mm.*stroke"),
    "bad_dir": (_data(FK_ROWS + ["0,0,2,1"], FK_HEADER), "line 5.*dir1"),
    "missing_column": (_data(["0,0,1"], "q1_mm,q2_mm,dir1\n"), "dir2"),
    "duplicated_column": (_data(["0,0,1,1,0"], "q1_mm,q2_mm,dir1,dir2,q1_mm\n"), "q1_mm.*twice"),
    "word": (_data(FK_ROWS + ["zero,0,1,1"], FK_HEADER), "line 5.*q1_mm"),
}

RRD_BAD = {
    "empty": (b"", ""),
    "binary": (bytes(range(256)) * 8, ""),
    "text": (b"this is not a recording\n", ""),
    "truncated": (b"TRUNCATED", ""),  # replaced by the first bytes of a real recording (the fixture's)
}


# ---- the cases ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    id: str
    argv: tuple[str, ...]  # with {bad} for the bad file and {out} for the output folder
    bad: bytes | None  # content of the bad file (None: an option case, no file)
    suffix: str  # the bad file's extension
    says: str  # regex the error line must match (beyond naming the file)


def _text(path: Path) -> str:
    """A file's text with its relative references (a plant's truth, a rig's plant) made absolute,
    so that a mutated copy elsewhere refers to the same files."""
    text = path.read_text(encoding="utf-8")
    return re.sub(r'^((?:truth|plant) = )"(\.\./[^"]+)"', lambda m: f'{m.group(1)}"{(path.parent / m.group(2)).resolve()}"',
                  text, flags=re.M)


#: a run the bad input fails to stop would still be short (the case then fails, in seconds)
SHORT_FOLLOW = ["--duration", "0.2", "--quiet"]
SHORT_POSES = ["--settle", "0.3", "--average", "0.1", "--only", "open", "--quiet"]

#: verb -> argv around a bad description (``{bad}``)
MODEL_VERBS = {
    "fk": ["fk", "--model", "{bad}", "--in", str(REFERENCE), "--out", "{out}/fk.csv"],
    "ik": ["ik", "--model", "{bad}", "--x", "10", "--phi", "30"],
    "workspace": ["workspace", "--model", "{bad}", "--out-dir", "{out}/ws", "--quiet"],
    "simulate": ["simulate", "--model", "{bad}", "--plant", str(PLANT), "--excite", "3", "--out", "{out}/d.csv",
                 "--logs", "{out}/logs", "--quiet"],
    "plan": ["plan", str(PATH_TASK), "--model", "{bad}", "--out", "{out}/traj.csv", "--quiet"],
    "follow": ["follow", str(PATH_TASK), "--model", "{bad}", "--plant", str(PLANT), "--logs", "{out}/logs",
               *SHORT_FOLLOW],
    "poses": ["poses", "{pose1}", "--model", "{bad}", "--plant", str(PLANT), "--logs", "{out}/logs", *SHORT_POSES],
    "calibrate": ["calibrate", "{data}", "--model", "{bad}", "--out-dir", "{out}/cal", "--quiet"],
    "predict": ["predict", "{data}", "--model", "{bad}", "--out", "{out}/pred.csv"],
}
PLANT_VERBS = {
    "simulate": ["simulate", "--plant", "{bad}", "--excite", "3", "--out", "{out}/d.csv", "--logs", "{out}/logs",
                 "--quiet"],
    "follow": ["follow", str(PATH_TASK), "--plant", "{bad}", "--logs", "{out}/logs", *SHORT_FOLLOW],
    "poses": ["poses", "{pose1}", "--plant", "{bad}", "--logs", "{out}/logs", *SHORT_POSES],
}
TASK_VERBS = {
    "plan": ["plan", "{bad}", "--out", "{out}/traj.csv", "--quiet"],
    "follow": ["follow", "{bad}", "--logs", "{out}/logs", *SHORT_FOLLOW],
}
POSE_TASK_VERBS = {
    "ik": ["ik", "--model", str(MODEL), "--task", "{bad}", "--out", "{out}/ik.csv"],
    "poses": ["poses", "{bad}", "--logs", "{out}/logs", *SHORT_POSES],
}
DATA_VERBS = {
    "calibrate": ["calibrate", "{bad}", "--model", str(MODEL), "--out-dir", "{out}/cal", "--quiet"],
    "predict": ["predict", "{bad}", "--model", str(MODEL), "--out", "{out}/pred.csv"],
}
RRD_VERBS = {  # (view shows a truncated recording: the sink is crash-safe, a cut file is a valid run so far)
    "inspect": ["inspect", "{bad}", "--out", "{out}/m.csv"],
    "replay": ["replay", "{bad}", "--out", "{out}/new.rrd", "--quiet"],
}
VIEW_BAD = {k: v for k, v in RRD_BAD.items() if k != "truncated"}

#: bad options: (id, argv, regex the message must match: the option's name and the problem)
OPTION_BAD = [
    ("fk-in-missing", ["fk", "--model", str(MODEL), "--in", "{out}/nowhere.csv", "--out", "{out}/fk.csv"], "nowhere.csv"),
    ("fk-out-dir-missing", ["fk", "--model", str(MODEL), "--in", str(REFERENCE), "--out", "{out}/no/dir/fk.csv"],
     "--out"),
    ("ik-x-nan", ["ik", "--model", str(MODEL), "--x", "nan", "--phi", "30"], "--x"),
    ("ik-phi-huge", ["ik", "--model", str(MODEL), "--x", "10", "--phi", "1e308"], "--phi"),
    ("ik-x-beyond-reach", ["ik", "--model", str(MODEL), "--x", "1e6", "--phi", "30"], "--x|reach"),
    ("ik-q-held-huge", ["ik", "--model", str(MODEL), "--mode", "II", "--q-held", "1e308", "--x", "10", "--phi",
                        "30"], "--q-held|q_held"),
    ("ik-position-inf", ["ik", "--model", str(MODEL), "--position", "inf", "0", "50", "--direction", "0", "0", "1"],
     "--position"),
    ("ik-direction-zero", ["ik", "--model", str(MODEL), "--position", "10", "0", "50", "--direction", "0", "0", "0"],
     "--direction.*non-zero"),
    ("ik-dirs-bad", ["ik", "--model", str(MODEL), "--x", "10", "--phi", "30", "--dirs", "2", "1"], "dirs"),
    ("workspace-step-zero", ["workspace", "--model", str(MODEL), "--out-dir", "{out}/ws", "--heading-step", "0",
                             "--quiet"], "--heading-step"),
    ("workspace-samples-zero", ["workspace", "--model", str(MODEL), "--out-dir", "{out}/ws", "--samples", "0",
                                "--quiet"], "--samples"),
    ("workspace-offset-nan", ["workspace", "--model", str(MODEL), "--out-dir", "{out}/ws", "--offset-step", "nan",
                              "--quiet"], "--offset-step"),
    ("simulate-excite-zero", ["simulate", "--excite", "0", "--out", "{out}/d.csv", "--logs", "{out}/logs", "--quiet"],
     "--excite"),
    ("simulate-rate-nan", ["simulate", "--excite", "3", "--rate-hz", "nan", "--out", "{out}/d.csv", "--logs",
                           "{out}/logs", "--quiet"], "--rate-hz"),
    ("simulate-seed-negative", ["simulate", "--excite", "3", "--seed", "-1", "--out", "{out}/d.csv", "--logs",
                                "{out}/logs", "--quiet"], "--seed"),
    ("simulate-speed-huge", ["simulate", "--excite", "3", "--speed-mm-s", "1e308", "--out", "{out}/d.csv", "--logs",
                             "{out}/logs", "--quiet"], "--speed-mm-s"),
    ("plan-knot-dt-zero", ["plan", str(PATH_TASK), "--knot-dt", "0", "--out", "{out}/t.csv", "--quiet"], "--knot-dt"),
    ("plan-ins-stroke-negative", ["plan", str(PATH_TASK), "--ins-stroke", "-5", "--out", "{out}/t.csv", "--quiet"],
     "--ins-stroke"),
    ("follow-rate-zero", ["follow", str(PATH_TASK), "--rate-hz", "0", "--logs", "{out}/logs", *SHORT_FOLLOW],
     "--rate-hz"),
    ("follow-rate-huge", ["follow", str(PATH_TASK), "--rate-hz", "1e308", "--logs", "{out}/logs", *SHORT_FOLLOW],
     "--rate-hz"),
    ("follow-duration-nan", ["follow", str(PATH_TASK), "--duration", "nan", "--logs", "{out}/logs", "--quiet"],
     "--duration"),
    ("follow-trajectory-missing", ["follow", str(PATH_TASK), "--trajectory", "{out}/nowhere.csv", "--logs",
                                   "{out}/logs", *SHORT_FOLLOW], "nowhere.csv"),
    ("follow-task-missing", ["follow", "{out}/nowhere.toml", "--logs", "{out}/logs", *SHORT_FOLLOW], "nowhere.toml"),
    ("poses-settle-negative", ["poses", "{pose1}", "--settle", "-1", "--logs", "{out}/logs", "--quiet"], "--settle"),
    ("poses-average-above-settle", ["poses", "{pose1}", "--settle", "1", "--average", "5", "--logs", "{out}/logs",
                                    "--quiet"], "--average"),
    ("poses-rate-inf", ["poses", "{pose1}", "--rate-hz", "inf", "--logs", "{out}/logs", *SHORT_POSES], "--rate-hz"),
    ("inspect-missing", ["inspect", "{out}/nowhere.rrd"], "nowhere.rrd"),
    ("replay-set-unknown", ["replay", "{rrd}", "--set", "no_such_setting=1", "--out", "{out}/n.rrd", "--quiet"],
     "no_such_setting|no filter settings"),
    ("replay-set-nan", ["replay", "{rrd}", "--set", "q_process_mm=nan", "--out", "{out}/n.rrd", "--quiet"], ""),
    ("replay-set-no-equals", ["replay", "{rrd}", "--set", "novalue", "--out", "{out}/n.rrd", "--quiet"], "key=value"),
    ("calibrate-sensors-missing", ["calibrate", "{data}", "--model", str(MODEL), "--sensors", "{out}/nowhere.toml",
                                   "--out-dir", "{out}/cal", "--quiet"], "nowhere.toml"),
    ("predict-data-missing", ["predict", "{out}/nowhere.csv", "--model", str(MODEL), "--out", "{out}/p.csv"],
     "nowhere.csv"),
    ("bench-only-unknown", ["bench", "--only", "no_such_section", "--quiet"], "no_such_section"),
    ("follow-rig-missing", ["follow", str(PATH_TASK), "--rig", "{out}/nowhere.toml", "--logs", "{out}/logs",
                            *SHORT_FOLLOW], "nowhere.toml"),
]


def _file_cases() -> list[Case]:
    cases = []

    def add(kind, verbs, base: Path, bad: dict, suffix: str, key_required=True):
        text = _text(base) if base else ""
        table = dict(bad)
        if base is not None:
            for name, (mut, says) in COMMON.items():
                table[name] = (mut, "", says or "")
        for vname, argv in verbs.items():
            for name, entry in table.items():
                if callable(entry[0]):
                    mut, key, word = entry
                    content = mut(text)
                    says = key if not word else f"{key}.*{word}|{word}.*{key}" if key else word
                else:
                    content, says = entry
                cases.append(Case(f"{vname}-{kind}-{name}", tuple(argv), content, suffix, says))

    add("model", MODEL_VERBS, MODEL, MODEL_BAD, ".toml")
    add("plant", PLANT_VERBS, PLANT, PLANT_BAD, ".toml")
    add("task", TASK_VERBS, PATH_TASK, TASK_BAD, ".toml")
    add("posetask", POSE_TASK_VERBS, POSE_TASK, POSE_TASK_BAD, ".toml")
    add("data", DATA_VERBS, None, DATA_BAD, ".csv")
    add("fkin", {"fk": ["fk", "--model", str(MODEL), "--in", "{bad}", "--out", "{out}/fk.csv"]}, None, FK_BAD, ".csv")
    add("rrd", RRD_VERBS, None, RRD_BAD, ".rrd")
    add("rrd", {"view": ["view", "{bad}"]}, None, VIEW_BAD, ".rrd")
    add("rig", {"follow": ["follow", str(PATH_TASK), "--rig", "{bad}", "--logs", "{out}/logs", *SHORT_FOLLOW]}, RIG,
        RIG_BAD, ".toml")
    return cases


CASES = _file_cases() + [Case(i, tuple(a), None, "", s) for i, a, s in OPTION_BAD]


@pytest.fixture(scope="module")
def good_files(tmp_path_factory):
    """A valid data file and a real (short) recording, for the cases that need one good input beside the bad."""
    d = tmp_path_factory.mktemp("good")
    data = d / "data.csv"
    data.write_bytes(_data(DATA_ROWS))
    pose1 = d / "one_pose.toml"
    pose1.write_text('kind = "pose_set"\nname = "one_pose"\n[[pose]]\nx_mm = 10.0\nphi_deg = 20.0\n')
    return {"data": data, "pose1": pose1, "rrd": _short_recording(d)}


def _short_recording(d: Path) -> Path:
    """A real recording of 40 steps with the filter's settings (what replay and inspect read), written
    by the project's recorder; no simulation needed."""
    from tdscr_ctrl.description import load_description
    from tdscr_ctrl.estimation import filter_settings_for
    from tdscr_ctrl.recording.sink import RunRecorder
    from tdscr_ctrl.sensor_spec import SensorSpec
    from tdscr_ctrl.signals import EncoderState, Setpoint, StepRecord

    desc = load_description(MODEL)
    settings = filter_settings_for(desc, SensorSpec(), control_rate_hz=100.0)
    with RunRecorder("corpus", d) as rec:
        rec.log_static(desc, filter_settings=settings.to_dict(), task={"kind": "test"})
        for k in range(40):
            q = (0.01 * k, -0.005 * k)
            rec.log_step(StepRecord(step=k, t_s=0.01 * k, encoder=EncoderState(0.01 * k, q), sent=Setpoint(q)))
    return rec.path


def _run_in_process(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = cli.main(argv)
        except SystemExit as exc:  # argparse
            rc = exc.code if isinstance(exc.code, int) else 1
    return rc, out.getvalue(), err.getvalue()


def _listing(d: Path) -> set[str]:
    return {str(p.relative_to(d)) for p in d.rglob("*")}


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_line_exit_2_and_leaves_nothing(case, tmp_path, good_files):
    bad = tmp_path / f"bad{case.suffix}"
    if case.bad is not None:
        content = case.bad
        if content == b"TRUNCATED":
            content = good_files["rrd"].read_bytes()[:300]
        bad.write_bytes(content)
    out = tmp_path / "out"
    out.mkdir()
    subst = {"bad": str(bad), "out": str(out), **{k: str(v) for k, v in good_files.items()}}
    argv = [a.format(**subst) for a in case.argv]
    before = _listing(tmp_path)
    rc, stdout, stderr = _run_in_process(argv)
    lines = stderr.strip().splitlines()
    verb = argv[0]
    assert rc == 2, f"exit {rc}; stderr: {stderr[-2000:]}"
    assert "Traceback" not in stderr
    assert len(lines) == 1, f"{len(lines)} lines on stderr:\n{stderr[-2000:]}"
    line = lines[0]
    assert line.startswith(f"tdscr {verb}: error: "), line
    if case.bad is not None:
        assert bad.name in line, f"the message does not name the file: {line}"
    if case.says:
        assert re.search(case.says, line), f"{case.says!r} not in: {line}"
    assert _listing(tmp_path) == before, f"left behind: {_listing(tmp_path) - before}"


@pytest.mark.parametrize("argv, says", [
    (["fk", "--model", str(MODEL), "--in", "{bad}", "--out", "{out}/fk.csv"], "stroke"),
    (["predict", "{bad2}", "--model", str(MODEL), "--out", "{out}/p.csv"], "stroke"),
    (["ik", "--model", "{badmodel}", "--x", "10", "--phi", "30"], "mu"),
])
def test_the_installed_command_exits_2(argv, says, tmp_path):
    """The same refusals through a real process: exit status 2, one line, no traceback."""
    (tmp_path / "bad.csv").write_bytes(_data(FK_ROWS + ["1e308,0,1,1"], FK_HEADER))
    (tmp_path / "bad2.csv").write_bytes(_data(DATA_ROWS + ["1.5,49,0.1,31,50,60,0.1,0.1"]))
    (tmp_path / "badmodel.toml").write_bytes(MODEL_BAD["huge_mu"][0](_text(MODEL)))
    out = tmp_path / "out"
    out.mkdir()
    subst = {"bad": str(tmp_path / "bad.csv"), "bad2": str(tmp_path / "bad2.csv"),
             "badmodel": str(tmp_path / "badmodel.toml"), "out": str(out)}
    r = subprocess.run([sys.executable, "-m", "tdscr_ctrl.cli", *[a.format(**subst) for a in argv]],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr and re.search(says, lines[0]), r.stderr
    assert not any(out.iterdir())
