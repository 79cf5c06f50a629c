"""Open a recording in the rerun viewer, with rerun's analytics off.

The viewer is the ``rerun`` executable shipped inside rerun-sdk (``rerun_cli``). Unlike
the SDK's file writing and reading, every run of that executable starts rerun's
analytics pipeline unless its configuration file (``$XDG_CONFIG_HOME/rerun/analytics.json``,
``~/.config/rerun/analytics.json``) says ``"analytics_enabled": false`` (rerun 0.41 reads
no environment variable that turns it off; ``FORCE_RERUN_ANALYTICS`` turns it on). So
unless the user's own configuration already disables it, the viewer is started with
``XDG_CONFIG_HOME`` pointing at a private directory of this project whose
``rerun/analytics.json`` disables analytics (Linux; elsewhere the user is asked to run
``rerun analytics disable`` once).
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from ..errors import DataError, TdscrError

_MAGIC = b"RRF2"


def rerun_executable() -> Path:
    """The ``rerun`` binary of the installed rerun-sdk (``RERUN_CLI_PATH`` overrides, as in rerun_cli)."""
    if os.environ.get("RERUN_CLI_PATH"):
        return Path(os.environ["RERUN_CLI_PATH"])
    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or spec.origin is None:
        raise TdscrError("the rerun viewer is not installed (rerun-sdk==0.41.0 ships it as rerun_cli)")
    exe = Path(spec.origin).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
    if not exe.exists():
        raise TdscrError(f"the rerun viewer executable is missing: {exe}")
    return exe


def has_display(env: dict | None = None) -> bool:
    """True when a GUI can open: always on macOS/Windows, $DISPLAY or $WAYLAND_DISPLAY on Linux."""
    env = os.environ if env is None else env
    if sys.platform == "darwin" or sys.platform.startswith("win"):
        return True
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def _config_home(env: dict) -> Path:
    x = env.get("XDG_CONFIG_HOME")
    return Path(x) if x and Path(x).is_absolute() else Path(env.get("HOME", str(Path.home()))) / ".config"


def user_analytics_disabled(env: dict | None = None) -> bool:
    """Does the user's own rerun configuration turn analytics off?"""
    env = os.environ if env is None else env
    f = _config_home(env) / "rerun" / "analytics.json"
    try:
        return json.loads(f.read_text()).get("analytics_enabled") is False
    except (OSError, ValueError, AttributeError):
        return False


def private_config_home(env: dict | None = None) -> Path:
    """This project's rerun configuration directory (analytics off), created on first use."""
    env = os.environ if env is None else env
    cache = env.get("XDG_CACHE_HOME")
    base = Path(cache) if cache and Path(cache).is_absolute() else Path(env.get("HOME", str(Path.home()))) / ".cache"
    home = base / "tdscr-ctrl" / "rerun-config"
    cfg = home / "rerun" / "analytics.json"
    want = {
        "analytics_enabled": False,
        "analytics_id": "tdscr-ctrl-analytics-off",
        "metadata": {},
        "config_file_path": str(cfg),
        "data_dir_path": str(home / "rerun" / "analytics"),
    }
    try:
        if not cfg.exists() or json.loads(cfg.read_text()) != want:
            cfg.parent.mkdir(parents=True, exist_ok=True)
            cfg.write_text(json.dumps(want))
    except (OSError, ValueError) as exc:
        raise TdscrError(f"cannot write the viewer's analytics-off configuration {cfg}: {exc}") from None
    return home


def viewer_env(env: dict | None = None) -> dict:
    """The environment to run the ``rerun`` executable in, with rerun's analytics off."""
    env = dict(os.environ if env is None else env)
    env.pop("FORCE_RERUN_ANALYTICS", None)
    env["RERUN_ANALYTICS"] = "false"
    if user_analytics_disabled(env):
        return env
    if not sys.platform.startswith("linux"):
        raise TdscrError("rerun's analytics are on in your rerun configuration; tdscr never starts rerun with "
                         "them on: run `rerun analytics disable` once, then `tdscr view` again")
    env["XDG_CONFIG_HOME"] = str(private_config_home(env))
    return env


def check_recording(path: str | Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such recording")
    with open(path, "rb") as f:
        if f.read(4) != _MAGIC:
            raise DataError(f"{path}: not a rerun recording (.rrd)")
    return path


def how_to_view(path: Path) -> str:
    return "\n".join([
        f"no display here ($DISPLAY and $WAYLAND_DISPLAY are unset), so the rerun viewer cannot open {path}.",
        "To look at the run:",
        f"  - copy {path.name} to a machine with a display and run:  rerun {path.name}",
        "    (pip install rerun-sdk==0.41.0; run `rerun analytics disable` once to keep rerun's analytics off)",
        "  - or read its summary here:  tdscr inspect " + str(path),
    ])


#: how long a freshly started viewer is watched: one that dies within this is an error with its message [s]
STARTUP_WATCH_S = 2.0


def open_viewer(path: str | Path, watch_s: float = STARTUP_WATCH_S) -> subprocess.Popen:
    """Start the viewer on ``path`` detached from this process (it keeps running after tdscr exits).

    The viewer's stderr goes to a log file (``<cache>/tdscr-ctrl/viewer.log``) so that it never
    blocks on a full pipe; when the viewer exits with a failure status within ``watch_s`` seconds
    (no GPU, a bad file, a missing library), TdscrError carries the end of that log.
    """

    path = check_recording(path)
    cmd = [str(rerun_executable()), str(path)]
    env = viewer_env()
    log = _viewer_log(env)
    with open(log, "wb") as err:
        proc = subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=err, start_new_session=True)
    deadline = time.monotonic() + watch_s
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    code = proc.poll()
    if code is not None and code != 0:
        text = log.read_text(errors="replace").strip().splitlines()
        tail = " | ".join(text[-5:]) if text else "(it wrote nothing on stderr)"
        raise TdscrError(f"the rerun viewer did not start on {path} (exit status {code}): {tail} "
                         f"[full log: {log}]")
    return proc


def _viewer_log(env: dict) -> Path:
    cache = env.get("XDG_CACHE_HOME")
    base = Path(cache) if cache and Path(cache).is_absolute() else Path(env.get("HOME", str(Path.home()))) / ".cache"
    d = base / "tdscr-ctrl"
    d.mkdir(parents=True, exist_ok=True)
    return d / "viewer.log"
