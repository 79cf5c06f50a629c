"""``tdscr follow --sensors FILE``: the filter believes the file's sensors, the plant keeps its own."""

from __future__ import annotations

import io
import json
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import pytest

from tdscr_ctrl.cli import main
from tdscr_ctrl.description import load_description
from tdscr_ctrl.estimation import filter_settings_for
from tdscr_ctrl.plant.config import load_plant_config
from tdscr_ctrl.recording.read import read_run
from tdscr_ctrl.sensor_spec import load_sensor_spec

ROOT = Path(__file__).resolve().parents[1]
PLANT = ROOT / "models" / "plants" / "default.toml"
MODEL = ROOT / "models" / "paper_prototype.toml"


SHORT_PATH = """kind = "path"
name = "short_line"
corridor_width_mm = 3.0
speed_mm_s = 8.0
[start]
x_mm = -30.0
z_mm = 60.0
[[segment]]
type = "line"
length_mm = 4.0
heading_deg = 45.0
"""


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    """A short path task and its plan (planned once for every run here)."""
    d = tmp_path_factory.mktemp("short_path")
    task, traj = d / "short_line.toml", d / "short_line.csv"
    task.write_text(SHORT_PATH)
    with redirect_stdout(io.StringIO()):
        assert main(["plan", str(task), "--out", str(traj), "--quiet"]) == 0
    return task, traj


def _follow(planned, out_dir: Path, *extra: str) -> tuple[int, dict, str]:
    task, traj = planned
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        rc = main(["follow", str(task), "--trajectory", str(traj), "--plant", str(PLANT), "--rate-hz", "100",
                   "--duration", "0.3", "--logs", str(out_dir / "logs"), "--json", "--quiet", *extra])
    return rc, json.loads(out.getvalue()) if rc == 0 else {}, err.getvalue()


def test_the_filter_believes_the_sensor_file_and_the_plant_keeps_its_own(planned, tmp_path):
    plant = load_plant_config(PLANT).sensors
    own = plant.camera
    sensors = tmp_path / "noisier_camera.toml"
    sensors.write_text(f"[camera]\nnoise_xy_mm = {4 * own.noise_xy_mm}\nnoise_phi_deg = {4 * own.noise_phi_deg}\n")
    rc, rep, err = _follow(planned, tmp_path, "--sensors", str(sensors))
    assert rc == 0, err
    run = read_run(rep["recording"])
    believed = filter_settings_for(load_description(MODEL), load_sensor_spec(sensors), control_rate_hz=100.0)
    mine = filter_settings_for(load_description(MODEL), plant, control_rate_hz=100.0)
    assert believed.camera_sigma != mine.camera_sigma  # the file says something else than the plant
    assert run.filter_settings["camera_sigma"] == pytest.approx(list(believed.camera_sigma))
    assert run.filter_settings["camera_sigma"][0] == pytest.approx(4 * own.noise_xy_mm)
    assert load_plant_config(PLANT).sensors == plant  # the plant's own tables are what it draws from


def test_a_bad_sensor_file_is_refused_before_the_run(planned, tmp_path):
    bad = tmp_path / "bad_sensors.toml"
    bad.write_text("[camera]\nnoise_xy_mm = -1.0\n")
    rc, _, err = _follow(planned, tmp_path, "--sensors", str(bad))
    assert rc == 2 and "bad_sensors.toml" in err and "camera.noise_xy_mm" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "logs").exists()
