"""Run independent jobs in this process or in a pool of spawned worker processes.

Results are handed to ``on_done`` in completion order, in the parent process, so the caller can
write manifests and update progress bars as each job finishes. An interrupt of the parent (Ctrl-C,
or SIGTERM turned into KeyboardInterrupt by the CLI) cancels what has not started and terminates
the workers, so the parent returns at once even when only it got the signal (a terminal's Ctrl-C
reaches the workers too; ``kill PID`` or a scheduler reaches only the parent). Jobs must write
their outputs atomically (temporary name, then rename): a terminated job leaves nothing under a
final name.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context


def run_jobs(fn: Callable, jobs: Sequence[tuple], workers: int, on_done: Callable) -> None:
    """Call ``fn(*args)`` for every ``args`` in ``jobs``; ``workers > 1`` uses spawned processes."""
    if workers <= 1 or len(jobs) <= 1:
        for args in jobs:
            on_done(fn(*args))
        return
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=get_context("spawn")) as ex:
        futs = [ex.submit(fn, *args) for args in jobs]
        try:
            for f in as_completed(futs):
                on_done(f.result())
        except BaseException:
            for f in futs:
                f.cancel()
            for proc in list((getattr(ex, "_processes", None) or {}).values()):
                proc.terminate()
            raise
