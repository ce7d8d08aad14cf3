"""Atomic file writes: write a temporary sibling, fsync, rename over the final name.

A reader (or a resumed job) therefore sees either the old file or the complete new one, never a
partial write, even when the process is killed mid-way.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

from workbench.errors import DataError

_UMASK = os.umask(0)
os.umask(_UMASK)  # read once: mkstemp makes 0600 files, the final file gets the usual permissions


def _check_utf8(path: Path, label: str) -> None:
    """The recipe saved with every output and the Rerun sink write paths as UTF-8."""
    try:
        str(path).encode("utf-8")
    except UnicodeEncodeError:
        raise DataError(f"{label}: the path is not valid UTF-8") from None


def _check_folder(folder: Path, label: str) -> None:
    """The nearest existing folder of ``folder`` (itself or an ancestor) is a directory that a file
    can be made in (a probe file, removed at once); else a one-line DataError starting ``label``."""
    base = folder
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise DataError(f"{label}: {base} is a file, not a directory")
    try:
        fd, probe = tempfile.mkstemp(dir=base, prefix=".workbench-probe-")
    except OSError as e:
        raise DataError(f"{label}: cannot write in {base} ({e.strerror or type(e).__name__})") from None
    os.close(fd)
    os.unlink(probe)


def check_writable_dir(path: str | Path, what: str = "output directory") -> None:
    """Raise a one-line :class:`DataError` unless a directory can be made at (or is) ``path`` and
    written in: checked before a long job starts, so that it does not fail at its end. Creates
    nothing that stays."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise DataError(f"{what} {path} is a file, not a directory")
    _check_utf8(path, f"{what} {path}")
    _check_folder(path, f"{what} {path}")


def check_writable_file(path: str | Path, what: str = "output file") -> None:
    """As :func:`check_writable_dir` for a file at ``path``: not a directory, its folder writable."""
    path = Path(path)
    if path.is_dir():
        raise DataError(f"{what} {path} is a directory, not a file")
    _check_utf8(path, f"{what} {path}")
    _check_folder(path.parent, f"{what} {path}")


def remove_stale_temporaries(folder: str | Path) -> None:
    """Remove the temporary files of :func:`atomic_path` writes that a SIGKILL cut short in
    ``folder`` (call it where no other process writes, e.g. when a run resumes)."""
    folder = Path(folder)
    if folder.is_dir():
        for tmp in folder.glob(".*.tmp"):
            tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """A temporary sibling path to write the file at ``path`` to (with any writer: numpy, torch,
    safetensors); on leaving the block it is fsynced and renamed onto ``path``, on an error removed.

    The temporary name is unique: writers in several processes (eval's workers rewriting one
    manifest) must not share one, or one renames away the file the other is still writing."""
    path = Path(path)
    if path.is_dir():
        raise DataError(f"cannot write {path}: it is a directory")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode())


def write_json_atomic(path: str | Path, obj, **dumps_kw) -> None:
    kw = {"indent": 2, **dumps_kw}
    write_text_atomic(path, json.dumps(obj, **kw) + "\n")
