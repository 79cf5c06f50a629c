"""Every script in examples/ runs, from a working directory that is not the repository
(the project's own files must resolve against the package), and prints what it says.

The numbers an example prints are checked against what it wrote where it can be (the
recording and its CSV export), and its closed-loop errors against loose bounds that a
broken loop would miss by far.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run_example(name: str, cwd: Path, *args: str) -> str:
    out = subprocess.run([sys.executable, str(EXAMPLES / name), *args], capture_output=True, text=True, cwd=cwd,
                         timeout=1800)
    assert out.returncode == 0, f"{name} failed:\n{out.stdout}\n{out.stderr}"
    assert "Traceback" not in out.stderr
    return out.stdout


def numbers(pattern: str, text: str) -> list[float]:
    """The groups of the first match of ``pattern`` in ``text``, as numbers."""
    m = re.search(pattern, text)
    assert m, f"not in the output: {pattern}"
    return [float(v) for v in m.groups()]


def test_every_example_is_tested():
    tested = {"quickstart.py", "ik_closed_loop.py", "calibrate_and_follow.py", "read_recording.py"}
    assert {p.name for p in EXAMPLES.glob("*.py")} == tested
    for p in EXAMPLES.glob("*.py"):
        assert len(p.read_text().splitlines()) <= 30, f"{p.name} is longer than 30 lines"


def test_quickstart(tmp_path):
    out = run_example("quickstart.py", tmp_path)
    (mm, deg), = re.findall(r"closed loop, true tip at the end of the dwell: ([\d.]+) mm, ([\d.]+) deg", out)
    assert float(mm) < 0.3 and float(deg) < 1.5
    assert list(tmp_path.iterdir()) == []  # record=False: nothing written


@pytest.mark.slow  # (tests/test_api.py covers the same calls in the fast suite)
def test_ik_closed_loop(tmp_path):
    out = run_example("ik_closed_loop.py", tmp_path)
    assert "out of reach; the closest pose" in out
    errs = re.findall(r"pose x = \S+ mm, phi = \S+ deg: true tip ([\d.]+) mm, ([\d.]+) deg off", out)
    assert len(errs) == 2 and all(float(mm) < 0.5 and float(deg) < 3.0 for mm, deg in errs)  # broken: far more
    rrd = Path(re.search(r"recording: (\S+\.rrd)", out).group(1))
    assert (tmp_path / rrd).is_file() and (tmp_path / rrd).parent == tmp_path / "logs"


@pytest.mark.slow  # (tests/test_api.py covers the same calls in the fast suite)
def test_read_recording_makes_one_then_reads_plots_and_exports_it(tmp_path):
    out = run_example("read_recording.py", tmp_path)
    steps = int(re.search(r": (\d+) steps over", out).group(1))
    assert steps >= int(2.0 * 250) + 1  # 2 s at the default 250 Hz, both ends (more if the reference was slowed)
    assert (tmp_path / "run.png").stat().st_size > 0
    csv = (tmp_path / "run.csv").read_text().splitlines()
    n_cam = int(re.search(r"camera: (\d+) samples", out).group(1))
    assert csv[0].startswith("t_s") and 0 < len(csv) - 1 <= n_cam  # one row per valid camera sample at most
    med, worst = numbers(r"filter vs truth: median ([\d.]+) mm, max ([\d.]+) mm", out)
    assert med <= worst and med < 0.5  # (the worst step is the filter's business: tests/test_estimation.py)
    again = run_example("read_recording.py", tmp_path, str(next((tmp_path / "logs").glob("*.rrd"))))
    assert re.search(r": (\d+) steps over", again).group(1) == str(steps)  # the same file read again


@pytest.mark.slow
def test_calibrate_and_follow(tmp_path):
    out = run_example("calibrate_and_follow.py", tmp_path)
    before, after = numbers(r"held-out position MAE ([\d.]+) -> ([\d.]+) mm", out)
    assert after < 0.5 * before
    assert "backlash" in out.split("effects found:")[1].splitlines()[0]
    assert (tmp_path / "calibrated" / "model.toml").is_file() and (tmp_path / "calibrated" / "report.json").is_file()
    pred = {name: float(v) for name, v in re.findall(r"(filed|calibrated): .*mean \|dx\| ([\d.]+) mm", out)}
    assert pred["calibrated"] < pred["filed"]  # the calibrated model predicts the data better
    loops = re.findall(r"(filed|calibrated): closed loop ([\d.]+) mm, ([\d.]+) deg", out)
    assert len(loops) == 2 and all(float(mm) < 0.5 for _, mm, _ in loops)
