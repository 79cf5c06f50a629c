"""CasADi Functions kept on disk between processes, keyed on what they are built from.

A Function that takes a second to build (the model's, see :mod:`tdscr_ctrl.model.catheter`) is
saved once in CasADi's serialised form (``Function.serialize``) and loaded by later processes
in a fraction of that time (the paper model's ``fk``: 1.0 s to build with the rest of the
model, 0.16 s to load). The key (:func:`key_of`) hashes

- the recipe the caller gives (e.g. a description's TOML form and the model variant), so that
  a changed description never reuses another's Function;
- the package's own source (every ``tdscr_ctrl/**/*.py``), so that a changed builder never
  reuses an old Function;
- CasADi's version.

Files live in ``cache_dir()/functions`` (:func:`cache_dir`: ``$TDSCR_CACHE_DIR``, else
``$XDG_CACHE_HOME/tdscr_ctrl``, else ``~/.cache/tdscr_ctrl``; the compiled C objects of
:mod:`tdscr_ctrl.ik.compiled` live beside them). Each file carries a checksum of its payload
and is written to a temporary name and renamed (atomic): concurrent writers of the same key
write the same bytes, and a reader sees a whole file or none. A truncated or corrupt file is
rebuilt and replaced, never an error; a cache that cannot be written is skipped (one line on
stderr). The folder is kept under :data:`MAX_BYTES` (least recently used files go first).
``TDSCR_FUNCTION_CACHE=0`` turns the cache off.
"""

from __future__ import annotations

import hashlib
import os
import sys
import tempfile
from functools import lru_cache
from pathlib import Path
from typing import Callable

import casadi as ca

MAGIC = b"tdscr-function 1\n"  #: first line of a cache file; the second is the sha256 of the payload
SUFFIX = ".casadi"
MAX_BYTES = 600 * 1024 * 1024  #: the functions folder is pruned (oldest use first) above this
_PACKAGE = Path(__file__).resolve().parent
_WARNED: set[str] = set()


def cache_dir() -> Path:
    """Where cached objects live: $TDSCR_CACHE_DIR, else $XDG_CACHE_HOME/tdscr_ctrl, else ~/.cache/tdscr_ctrl."""
    env = os.environ.get("TDSCR_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "tdscr_ctrl"


def functions_dir() -> Path:
    return cache_dir() / "functions"


def enabled() -> bool:
    """False when ``TDSCR_FUNCTION_CACHE`` is 0/off/no/false."""
    return os.environ.get("TDSCR_FUNCTION_CACHE", "1").strip().lower() not in ("0", "off", "no", "false")


@lru_cache(maxsize=1)
def source_digest() -> str:
    """sha256 of every ``.py`` file of the package (path and content), in path order."""
    h = hashlib.sha256()
    for path in sorted(_PACKAGE.rglob("*.py")):
        h.update(path.relative_to(_PACKAGE).as_posix().encode())
        h.update(b"\0")
        h.update(path.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def key_of(*parts: str) -> str:
    """The cache key of a recipe: its ``parts``, the package's source and CasADi's version (20 hex digits)."""
    h = hashlib.sha256()
    for part in (*parts, source_digest(), ca.__version__):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:20]


def path_for(name: str, key: str) -> Path:
    return functions_dir() / f"{name}_{key}{SUFFIX}"


def _say(key: str, message: str) -> None:
    if key not in _WARNED:
        _WARNED.add(key)
        print(f"tdscr_ctrl: {message}", file=sys.stderr)


def load(name: str, key: str) -> ca.Function | None:
    """The cached Function ``name`` of ``key``, or None (not cached, cache off, or a bad file: removed)."""
    if not enabled():
        return None
    path = path_for(name, key)
    try:
        data = path.read_bytes()
    except OSError:
        return None
    head = len(MAGIC) + 65
    payload = data[head:]
    ok = (data.startswith(MAGIC) and data[len(MAGIC) + 64:head] == b"\n"
          and hashlib.sha256(payload).hexdigest().encode() == data[len(MAGIC):len(MAGIC) + 64])
    f = None
    if ok:
        try:
            f = ca.Function.deserialize(payload.decode("ascii"))
        except (RuntimeError, UnicodeDecodeError):
            f = None
    if f is None or f.name() != name:
        _remove(path)
        return None
    try:
        os.utime(path)  # its last use: pruning removes the least recently used files first
    except OSError:
        pass
    return f


def save(f: ca.Function, key: str) -> None:
    """Write ``f`` under its name and ``key`` (atomically); a cache that cannot be written is skipped."""
    if not enabled():
        return
    path = path_for(f.name(), key)
    try:
        payload = f.serialize().encode("ascii")
    except RuntimeError:  # a Function CasADi cannot serialise: built each time, as without a cache
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as out:
                out.write(MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)
            os.replace(tmp, path)
        except BaseException:
            _remove(Path(tmp))
            raise
    except OSError as exc:
        _say("save", f"cannot write the function cache in {path.parent} ({exc.strerror or exc}); building each time")
        return
    prune()


def cached(name: str, key: str, build: Callable[[], ca.Function]) -> ca.Function:
    """The Function ``name`` of ``key`` from the cache, else ``build()`` (saved for the next process)."""
    f = load(name, key)
    if f is None:
        f = build()
        save(f, key)
    return f


def prune(max_bytes: int = MAX_BYTES) -> None:
    """Remove the least recently used cache files while the folder holds more than ``max_bytes``."""
    try:
        entries = [(e.stat().st_mtime, e.stat().st_size, e.path) for e in os.scandir(functions_dir())
                   if e.is_file() and e.name.endswith(SUFFIX)]
    except OSError:
        return
    total = sum(size for _, size, _ in entries)
    for _, size, path in sorted(entries):
        if total <= max_bytes:
            break
        _remove(Path(path))
        total -= size


def _remove(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass
