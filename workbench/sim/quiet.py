"""Silence the C-level banners pybullet prints ("pybullet build time: ...", "argv[0]=") so that the
CLI's stderr holds only the workbench's own messages (one line per error)."""

from __future__ import annotations

import contextlib
import importlib
import os
import sys


@contextlib.contextmanager
def quiet_c_output():
    """Redirect the process's stdout/stderr file descriptors to /dev/null inside the block."""
    try:
        fds = [sys.stdout.fileno(), sys.stderr.fileno()]
    except (AttributeError, OSError, ValueError):  # e.g. captured streams without descriptors
        yield
        return
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(fd) for fd in fds]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in fds:
            os.dup2(devnull, fd)
        yield
    finally:
        for fd, s in zip(fds, saved):
            os.dup2(s, fd)
            os.close(s)
        os.close(devnull)


with quiet_c_output():  # the banner is printed on pybullet's first import
    importlib.import_module("pybullet")
