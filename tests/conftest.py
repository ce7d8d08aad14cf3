import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ.setdefault("RERUN_ANALYTICS", "0")
ROOT = Path(__file__).resolve().parent.parent


def run_cli(*args, check=True, timeout=600, env=None):
    """Run the `workbench` console script in a subprocess (as a user would)."""
    exe = Path(sys.executable).parent / "workbench"
    e = dict(os.environ, RERUN_ANALYTICS="0", **(env or {}))
    p = subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=e)
    if check and p.returncode != 0:
        raise AssertionError(f"workbench {' '.join(map(str, args))} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}")
    return p


@pytest.fixture(scope="session", autouse=True)
def checkout_left_clean():
    """No test writes into the checkout's runs/ or data/, the CLI's default output folders (a smoke
    test that forgets --record or --out would otherwise leave, or overwrite, a user's files there)."""
    start = time.time() - 1.0
    yield
    new = sorted(str(p.relative_to(ROOT)) for d in ("runs", "data") if (ROOT / d).is_dir()
                 for p in (ROOT / d).rglob("*") if p.is_file() and p.stat().st_mtime >= start)
    assert not new, f"the tests wrote into the checkout: {new[:5]}"


def assert_rrd_verifies(path) -> None:
    """`rerun rrd verify` passes on the recording (the rerun command must be installed)."""
    from workbench.recording.inspect import verify

    ok, line = verify(path)
    assert ok and not line.startswith("skipped"), line


@pytest.fixture(scope="module")
def one_thread():
    """Small tensor ops: one intra-op thread is as fast and does not stall when other jobs share
    the two cores. Modules opt in with ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    import torch

    from workbench.threads import set_cpu_share

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    set_cpu_share(1)  # the fits' and the planner's "0 = my share of the CPUs" then mean one
    yield
    set_cpu_share(None)
    torch.set_num_threads(n)


@pytest.fixture
def cli():
    return run_cli


TINY = [
    "--set", "sim.num_particles=12",
    "--set", "cameras.width=64",
    "--set", "cameras.height=64",
    "--set", "cameras.num_views=2",
]


@pytest.fixture
def tiny_args():
    return list(TINY)
