"""Atomic file writes: write a temporary sibling, fsync, rename over the final name.

A reader (or a resumed job) therefore sees either the old file or the complete new one, never a
partial write, even when the process is killed mid-way.
"""

from __future__ import annotations

import json
import os
from pathlib import Path


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode())


def write_json_atomic(path: str | Path, obj, **dumps_kw) -> None:
    kw = {"indent": 2, **dumps_kw}
    write_text_atomic(path, json.dumps(obj, **kw) + "\n")
