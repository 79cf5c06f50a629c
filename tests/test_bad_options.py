"""Bad options of tdscr follow / tdscr plan: one-line error, exit 2, nothing left behind."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TDSCR = [sys.executable, "-m", "tdscr_ctrl.cli"]


def _run(args, cwd):
    return subprocess.run(TDSCR + args, cwd=cwd, capture_output=True, text=True, timeout=600)


@pytest.mark.parametrize("opt", [["--duration", "-1"], ["--duration", "nan"], ["--duration", "inf"], ["--seed", "-1"]])
def test_follow_refuses_bad_options_before_anything_is_written(tmp_path, opt):
    logs = tmp_path / "logs"
    r = _run(["follow", str(ROOT / "planners" / "paper_path.toml"), "--model", str(ROOT / "models" / "paper_prototype.toml"),
              "--plant", str(ROOT / "models" / "plants" / "default.toml"), "--logs", str(logs), *opt], tmp_path)
    assert r.returncode == 2
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("tdscr follow: error: " + opt[0]), r.stderr
    assert "Traceback" not in r.stderr and not logs.exists()


def test_follow_config_refuses_them_too():
    from tdscr_ctrl.errors import InputError
    from tdscr_ctrl.loop import FollowConfig

    for kw in ({"duration_s": -1.0}, {"duration_s": math.nan}, {"duration_s": math.inf}, {"seed": -1}, {"seed": 1.5}):
        with pytest.raises(InputError):
            FollowConfig(**kw)
    assert FollowConfig(duration_s=2.0, seed=0).seed == 0


def test_plan_of_a_path_out_of_reach_is_an_error_and_writes_nothing(tmp_path):
    task = tmp_path / "far.toml"
    task.write_text('kind = "path"\nname = "far_away"\ncorridor_width_mm = 3.0\nspeed_mm_s = 6.0\n'
                    '[start]\nx_mm = 400.0\nz_mm = 75.0\n'
                    '[[segment]]\ntype = "line"\nlength_mm = 3.0\nheading_deg = 20.0\n')
    out = tmp_path / "out" / "traj.csv"
    r = _run(["plan", str(task), "--model", str(ROOT / "models" / "paper_prototype.toml"), "--out", str(out),
              "--quiet"], tmp_path)
    assert r.returncode == 2 and "beyond the model's reach" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists() and not out.with_suffix(".png").exists()
