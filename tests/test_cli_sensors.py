"""``--sensors FILE``: the filter (``tdscr follow``) believes the file's sensors, the plant keeps its own;
``tdscr calibrate`` takes the camera noise from a sensor, plant or rig file."""

from __future__ import annotations

import io
import json
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import pytest

from tdscr_ctrl.cli import main
from tdscr_ctrl.commands import calibrate as calibrate_command
from tdscr_ctrl.description import load_description
from tdscr_ctrl.errors import DescriptionError, InputError
from tdscr_ctrl.estimation import filter_settings_for
from tdscr_ctrl.plant.config import load_plant_config
from tdscr_ctrl.recording.read import read_run
from tdscr_ctrl.rig.config import load_sensors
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


RIGS = ROOT / "rigs"
DATA = ROOT / "examples" / "data" / "excitation.csv"


@pytest.fixture
def noisy_rig(tmp_path):
    """A simulated rig whose plant's camera is noisier than the default (and than SensorSpec's defaults)."""
    text = PLANT.read_text()
    assert text.count("noise_xy_mm = 0.1 ") == 1
    (tmp_path / "noisy.toml").write_text(text.replace("noise_xy_mm = 0.1 ", "noise_xy_mm = 0.35 "))
    rig = tmp_path / "noisy_rig.toml"
    rig.write_text(f'driver = "tdscr_ctrl.rig.simulated:open_simulated"\n[settings]\nplant = "noisy.toml"\n'
                   f'clock = "simulated"\n')
    return rig


def test_a_rig_file_gives_its_sensors_or_its_simulated_plants(noisy_rig, tmp_path):
    assert load_sensors(noisy_rig).camera.noise_xy_mm == 0.35  # settings.plant, relative to the rig file
    assert load_sensors(RIGS / "simulated.toml") == load_plant_config(PLANT).sensors
    assert load_sensors(PLANT) == load_plant_config(PLANT).sensors
    rig = tmp_path / "lab.toml"
    rig.write_text('driver = "tdscr_ctrl.rig.socket_driver:open_socket"\n[sensors.camera]\nnoise_xy_mm = 0.25\n')
    assert load_sensors(rig).camera.noise_xy_mm == 0.25
    with pytest.raises(DescriptionError, match="key 'sensors': missing: the rig's driver describes"):
        load_sensors(RIGS / "hil_socket.toml")  # its device says, on connecting


def test_calibrate_reads_the_camera_of_a_rig_file(monkeypatch, noisy_rig, tmp_path):
    """The seam between the command and the library: what ``tdscr calibrate --sensors RIG`` hands
    to ``calibrate`` (a spy stops it there; the calibration itself is tested in test_calibration*)."""
    seen = []

    def spy(data, desc, settings, progress=None):
        seen.append(settings)
        raise InputError("stopped by the test")

    monkeypatch.setattr(calibrate_command, "calibrate", spy)
    err = io.StringIO()
    with redirect_stderr(err):
        rc = main(["calibrate", str(DATA), "--model", str(MODEL), "--out-dir", str(tmp_path / "cal"), "--quiet",
                   "--sensors", str(noisy_rig)])
    assert rc == 2 and "stopped by the test" in err.getvalue()
    assert seen[0].sensors.camera.noise_xy_mm == 0.35 and seen[0].sensors_source == str(noisy_rig)


def test_calibrate_refuses_a_rig_without_sensors_in_one_line(tmp_path):
    err = io.StringIO()
    with redirect_stderr(err), redirect_stdout(io.StringIO()):
        rc = main(["calibrate", str(DATA), "--model", str(MODEL), "--out-dir", str(tmp_path / "cal"), "--quiet",
                   "--sensors", str(RIGS / "hil_socket.toml")])
    lines = err.getvalue().strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "hil_socket.toml" in lines[0] and "sensors" in lines[0]
    assert not (tmp_path / "cal").exists()
