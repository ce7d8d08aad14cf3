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

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context


@contextlib.contextmanager
def ctrl_c_ignored():
    """Ctrl-C ignored in this block. Around the start of worker processes: a spawned child inherits
    the ignored SIGINT and Python keeps it so, so a terminal's Ctrl-C (which reaches the whole
    process group) cannot print a worker's traceback while it imports torch; the parent alone
    handles the interrupt and stops the workers. Around a clean-up after an interrupt: a second
    Ctrl-C cannot cut it short. A no-op outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def die_with_parent(parent_pid: int) -> None:
    """In a worker process: be killed when the parent process dies (Linux ``PR_SET_PDEATHSIG``), so a
    parent killed with SIGKILL leaves no workers writing on; exit at once if it is already gone.
    Elsewhere a no-op."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:
        os._exit(1)


def init_worker(parent_pid: int) -> None:
    """The start of every worker process (pools, eval's trials, the finisher's twins): Ctrl-C is the
    parent's to handle, and the worker dies with its parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent(parent_pid)


def stop_pool(ex: ProcessPoolExecutor, futs) -> None:
    """After an interrupt or a failure: cancel the jobs not yet started, terminate the running
    workers and wait for them to exit, with a second Ctrl-C ignored until it is done."""
    with ctrl_c_ignored():
        for f in futs:
            f.cancel()
        procs = list((getattr(ex, "_processes", None) or {}).values())
        for proc in procs:
            proc.terminate()
        ex.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.join(timeout=5.0)


def run_jobs(fn: Callable, jobs: Sequence[tuple], workers: int, on_done: Callable) -> None:
    """Call ``fn(*args)`` for every ``args`` in ``jobs``; ``workers > 1`` uses spawned processes."""
    if workers <= 1 or len(jobs) <= 1:
        for args in jobs:
            on_done(fn(*args))
        return
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=get_context("spawn"),
                             initializer=init_worker, initargs=(os.getpid(),)) as ex:
        with ctrl_c_ignored():  # the pool starts its processes as the jobs are submitted
            futs = [ex.submit(fn, *args) for args in jobs]
        try:
            for f in as_completed(futs):
                on_done(f.result())
        except BaseException:
            stop_pool(ex, futs)
            raise
