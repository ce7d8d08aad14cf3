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

_UMASK = os.umask(0)
os.umask(_UMASK)  # read once: mkstemp makes 0600 files, the final file gets the usual permissions


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """A temporary sibling path to write the file at ``path`` to (with any writer: numpy, torch,
    safetensors); on leaving the block it is fsynced and renamed onto ``path``, on an error removed.

    The temporary name is unique: writers in several processes (eval's workers rewriting one
    manifest) must not share one, or one renames away the file the other is still writing."""
    path = Path(path)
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
