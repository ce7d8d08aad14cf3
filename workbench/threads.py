"""Run a block with a given number of torch intra-op threads, restoring the previous count after."""

from __future__ import annotations

from contextlib import contextmanager

import torch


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
