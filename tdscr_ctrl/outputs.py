"""All-or-nothing output: a command's files appear only when the whole run succeeded.

Files are written into a temporary directory (or file) beside the target, in the same
file system, and renamed into place at the end; a failure anywhere before that removes
the temporary and leaves the target as it was (absent, or with its old files).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from .errors import InputError


def _make_parents(path: Path) -> list[Path]:
    """Create the missing parent directories of ``path``; returns those created (deepest last)."""
    made = []
    for p in reversed(path.parents):
        if not p.exists():
            p.mkdir()
            made.append(p)
        elif not p.is_dir():
            raise InputError(f"{path}: {p} is not a directory")
    return made


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _remove_made(made: list[Path]) -> None:
    for p in reversed(made):
        try:
            p.rmdir()
        except OSError:
            pass


@contextmanager
def staged_dir(target: str | Path) -> Iterator[Path]:
    """Yield a temporary directory beside ``target``; on success its files move into ``target``.

    ``target`` absent: the temporary directory is renamed to it (atomic). ``target`` an
    existing directory: each file is renamed into it (each rename atomic; files of the
    target the run did not write stay). On an exception nothing of the run remains.
    """
    target = Path(target)
    if target.exists() and not target.is_dir():
        raise InputError(f"{target}: exists and is not a directory")
    made = _make_parents(target)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent))
    os.chmod(tmp, 0o777 & ~_umask())  # as a plain mkdir would make it (mkdtemp: owner only)
    try:
        yield tmp
        if not target.exists():
            os.rename(tmp, target)
        else:
            for f in sorted(tmp.iterdir()):
                if (target / f.name).is_dir():
                    shutil.rmtree(target / f.name)
                os.replace(f, target / f.name)
            tmp.rmdir()
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_made(made)
        raise


@contextmanager
def staged_file(target: str | Path) -> Iterator[Path]:
    """Yield a temporary file path beside ``target``; on success it replaces ``target`` (atomic)."""
    target = Path(target)
    if target.is_dir():
        raise InputError(f"{target}: is a directory, expected a file name")
    if not target.parent.exists():
        raise InputError(f"{target}: the directory {target.parent} does not exist")
    fd, name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent)
    os.close(fd)
    tmp = Path(name)
    os.chmod(tmp, 0o666 & ~_umask())  # as a plain open would make it (mkstemp: owner only)
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
