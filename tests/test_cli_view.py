"""``tdscr view``: a viewer that dies at start is an error with its message (a stub stands in for rerun)."""

from __future__ import annotations

import sys

import pytest

from tdscr_ctrl.cli import main

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="a shell stub for the viewer")


def _setup(tmp_path, monkeypatch, script: str):
    rrd = tmp_path / "run.rrd"
    rrd.write_bytes(b"RRF2" + bytes(64))  # the magic is all view checks before starting the viewer
    stub = tmp_path / "rerun"
    stub.write_text("#!/bin/sh\n" + script)
    stub.chmod(0o755)
    monkeypatch.setenv("RERUN_CLI_PATH", str(stub))
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    return rrd


def test_a_viewer_that_fails_to_start_is_an_error_with_its_message(tmp_path, monkeypatch, capsys):
    rrd = _setup(tmp_path, monkeypatch, 'echo "Error: no suitable GPU adapter found" >&2\nexit 3\n')
    assert main(["view", str(rrd)]) == 2
    err = capsys.readouterr().err
    assert "did not start" in err and "exit status 3" in err and "no suitable GPU adapter" in err


def test_a_viewer_that_keeps_running_is_opened(tmp_path, monkeypatch, capsys):
    rrd = _setup(tmp_path, monkeypatch, "sleep 5\n")
    assert main(["view", str(rrd)]) == 0
    assert "opened" in capsys.readouterr().out
