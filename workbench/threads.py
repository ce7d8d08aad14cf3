"""Run a block with a given number of torch intra-op threads, restoring the previous count after;
and the share of the machine's CPUs this process may keep busy."""

from __future__ import annotations

import os
from contextlib import contextmanager

import torch

_cpu_share: int | None = None


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def cpu_share() -> int:
    """CPUs this process may keep busy: :func:`available_cpus`, or less where a parent that runs
    several such processes side by side said so (:func:`set_cpu_share`)."""
    return min(_cpu_share, available_cpus()) if _cpu_share else available_cpus()


def set_cpu_share(n: int | None) -> None:
    """Limit :func:`cpu_share` to ``n`` (>= 1) CPUs; None lifts the limit."""
    global _cpu_share
    _cpu_share = None if n is None else max(1, int(n))


@contextmanager
def torch_threads(n: int):
    """``with torch_threads(n):`` -- n > 0 sets the intra-op thread count for the block; 0 leaves it."""
    before = torch.get_num_threads()
    if n > 0 and n != before:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)
