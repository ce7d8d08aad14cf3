"""Smoke tests of `workbench collect`: determinism, resume after a kill, the .rrd it writes, bad input."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from workbench.data.rgbd import RGBDDataset
from workbench.recording.readback import read_rrd

from .conftest import ROOT, TINY, assert_rrd_verifies


def _collect_args(out, episodes=3, steps=2, extra=()):
    return ["collect", "--episodes", episodes, "--steps", steps, "--seed", 0, "--out", out, *TINY, *extra]


def _arrays(root):
    ds = RGBDDataset(root)
    return {n: ds.load(n) for n in ds.episodes}


def test_collect_deterministic_and_recorded(cli, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    rrd = tmp_path / "a.rrd"
    p = cli(*_collect_args(a, extra=["--record", rrd]))
    assert "wall_s_per_push" in p.stdout
    cli(*_collect_args(b, extra=["--workers", 2]))  # same seed, other worker count
    ea, eb = _arrays(a), _arrays(b)
    assert list(ea) == ["episode_00000", "episode_00001", "episode_00002"] == list(eb)
    for n in ea:
        for k in ("rgb", "depth", "mask", "particle_pos", "particle_quat", "pushes"):
            np.testing.assert_array_equal(getattr(ea[n], k), getattr(eb[n], k), err_msg=f"{n}.{k}")
    ep = ea["episode_00000"]
    assert ep.rgb.shape == (3, 2, 64, 64, 3) and ep.depth.dtype == np.float32 and ep.pushes.shape == (2, 4)
    assert ep.particle_pos.shape == (3, 12, 3)
    # the pushes moved material
    assert np.abs(ep.particle_pos[-1] - ep.particle_pos[0]).max() > 0.005
    assert (a / "config.toml").is_file() and (a / "background.npz").is_file()

    # the recording verifies and holds cameras, images, particles and pushes on a sequence timeline
    assert_rrd_verifies(rrd)
    s = read_rrd(rrd)
    for cam in ("cam0", "cam1"):
        assert s.has(f"world/cameras/{cam}", "Pinhole:image_from_camera")
        assert s.has(f"world/cameras/{cam}/rgb", "EncodedImage:blob")
        assert s.has(f"world/cameras/{cam}/depth", "DepthImage:buffer")
        assert s.rows[f"/world/cameras/{cam}/rgb"] == 9
    assert s.has("world/particles", "Boxes3D:centers") and "push" in s.timelines["/world/particles"]
    assert s.has("world/push", "Arrows3D:vectors") and s.rows["/world/push"] == 6
    assert "push" in s.timelines["/world/push"]

    # damaged files are one-line DataErrors naming the file
    from workbench.errors import DataError
    for f in (b / "episode_00001" / "frames.npz", b / "background.npz"):
        f.write_bytes(f.read_bytes()[:100])  # cut short
    with pytest.raises(DataError, match=r"episode_00001: damaged frames.npz \(BadZipFile"):
        RGBDDataset(b).load("episode_00001")
    with pytest.raises(DataError, match=r"episode_00001: damaged frames.npz \(BadZipFile"):
        RGBDDataset(b).check("episode_00001")  # what splat checks before it starts
    RGBDDataset(b).check("episode_00000")
    np.savez(b / "episode_00000" / "frames.npz", rgb=np.zeros(1))  # an archive without its other arrays
    with pytest.raises(DataError, match=r"episode_00000: damaged frames.npz \(no depth, mask, particle_pos"):
        RGBDDataset(b).check("episode_00000")
    with pytest.raises(DataError, match=r"background.npz: missing or damaged"):
        RGBDDataset(b).background()


def test_resume_after_kill(tmp_path):
    out = tmp_path / "c"
    exe = Path(sys.executable).parent / "workbench"
    args = [str(exe), *map(str, _collect_args(out, episodes=4, steps=2))]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=dict(os.environ, RERUN_ANALYTICS="0"))
    def manifest_episodes() -> list:
        try:
            return json.loads((out / "manifest.json").read_text())["episodes"]
        except (OSError, ValueError, KeyError):  # not written yet (it is replaced atomically)
            return []

    # kill once the manifest lists a finished episode (the episode folder appears just before the
    # manifest names it); generous deadline: a loaded machine can take minutes for the first one
    deadline = time.time() + 600
    while time.time() < deadline and not manifest_episodes() and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, "collect finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = json.loads((out / "manifest.json").read_text())["episodes"]
    assert 1 <= len(done_before) < 4
    subprocess.run(args + ["--resume"], cwd=ROOT, check=True, capture_output=True)
    m = json.loads((out / "manifest.json").read_text())
    assert m["episodes"] == [f"episode_{i:05d}" for i in range(4)]
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(("episode", ".episode"))) == m["episodes"]
    # identical to an uninterrupted run of the same seed
    ref = tmp_path / "ref"
    subprocess.run([str(exe), *map(str, _collect_args(ref, episodes=4, steps=2))], cwd=ROOT, check=True,
                   capture_output=True)
    ra, rb = _arrays(out), _arrays(ref)
    for n in ra:
        np.testing.assert_array_equal(ra[n].rgb, rb[n].rgb)
        np.testing.assert_array_equal(ra[n].particle_pos, rb[n].particle_pos)


@pytest.mark.parametrize(
    "args, needle",
    [
        (["collect", "--episodes", "-1"], "collect.episodes"),
        (["collect", "--set", "sim.bogus=1"], "unknown recipe field"),
        (["collect", "--recipe", "nope.toml"], "recipe not found"),
        (["recipe", "--set", "task.name=fold"], "task.name"),
        (["recipe", "--recipe", "tests"], "is a directory, not a TOML file"),
        (["recipe", "bogus"], "no command 'bogus'"),
        # Typer's usage errors, one line too (not its boxed help)
        (["episode", "--seed", "abc"], "Invalid value for '--seed'"),
        (["episode", "--tsak", "collect"], "No such option: --tsak"),
        (["episod"], "No such command 'episod'"),
        (["extend", "somewhere", "--out", "elsewhere"], "Missing option '--max-pushes'"),
        (["episode", "--seed", "99999999999999999999"], "task.seed"),  # beyond a 64-bit seed
        (["compare", "only-one", "--data", "somewhere"], "two or more checkpoints"),
        # outputs that cannot be written are refused before the run, not after it
        (["episode", "--summary", "README.md/ep.json"], "README.md is a file, not a directory"),
        (["episode", "--record", "tests"], "recording tests is a directory"),
        (["inspect", "tests"], "is a directory, not an .rrd file"),
        (["report", "README.md", "--out", "elsewhere"], "a file, not a `workbench eval` result"),
        # the table beside a rollout's recording never replaces a file that is not such a table
        (["rollout", "somewhere", "--data", "somewhere", "--record", "README.rrd"], "README.md (the table beside"),
        (["rollout", "somewhere", "--data", "somewhere", "--record", "tests"], "recording tests is a directory"),
        (["collect", "--episodes", "99999999999999999999"], "collect.episodes"),  # not a MemoryError
        (["eval", "--trials", "99999999999999999999"], "eval.trials"),
    ],
)
def test_bad_input_one_line_exit_2(cli, args, needle):
    p = cli(*args, check=False)
    assert p.returncode == 2
    err = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and needle in err[0], p.stderr
    assert "Traceback" not in p.stderr


def test_recipe_resolves_as_the_named_command(cli):
    """`workbench recipe splat` is the recipe `workbench splat` runs on (recipes/splat.toml over the
    built-in defaults), `--recipe` and `--set` still win, and a command without a recipe file
    (rollout) prints the built-in defaults."""
    import tomllib

    from workbench.recipe import RECIPES_DIR

    def resolved(*args):
        return tomllib.loads(cli("recipe", *args).stdout)

    base, splat = resolved(), resolved("splat")
    pinned = tomllib.loads((RECIPES_DIR / "splat.toml").read_text())["splat"]["iters_cold"]
    assert splat["splat"]["iters_cold"] == pinned != base["splat"]["iters_cold"]
    assert resolved("splat", "--set", "splat.iters_cold=7")["splat"]["iters_cold"] == 7
    assert resolved("rollout") == base
    assert resolved("episode", "--recipe", RECIPES_DIR / "splat.toml")["splat"]["iters_cold"] == pinned


def test_existing_output_needs_resume(cli, tmp_path):
    out = tmp_path / "d"
    cli(*_collect_args(out, episodes=1, steps=1))
    p = cli(*_collect_args(out, episodes=1, steps=1), check=False)
    assert p.returncode == 2 and "--resume" in p.stderr
    p = cli(*_collect_args(out, episodes=1, steps=1, extra=["--set", "sim.particle_size=0.012", "--resume"]), check=False)
    assert p.returncode == 2 and "different recipe" in p.stderr


def test_ten_push_recording_is_small(cli, tmp_path):
    """A 10-push episode with 4 views at 128x128 records into well under 5 MB (JPEG RGB, mm depth)."""
    rrd = tmp_path / "ten.rrd"
    cli("collect", "--episodes", 1, "--steps", 10, "--seed", 3, "--out", tmp_path / "ten", "--record", rrd)
    size = rrd.stat().st_size
    assert size < 5e6, size
    s = read_rrd(rrd)
    assert s.rows["/world/cameras/cam3/rgb"] == 11 and s.rows["/world/push"] == 10


_SLOW_JOBS = '''
import os, signal, sys, time
from pathlib import Path
from workbench.data.parallel import run_jobs

def job(i, pids):
    (Path(pids) / str(os.getpid())).touch()
    time.sleep(60)
    return i

def _term(s, f):
    raise KeyboardInterrupt

if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _term)  # as the CLI's stage wrapper does
    print("started", flush=True)
    try:
        run_jobs(job, [(i, sys.argv[1]) for i in range(4)], 2, print)
    except KeyboardInterrupt:
        print("interrupted", flush=True)
'''


def test_interrupting_only_the_parent_stops_the_worker_pool(tmp_path):
    """SIGTERM to the parent alone (kill PID, a scheduler) must not leave it waiting for its
    workers' running jobs (here 60 s each)."""
    import signal
    import subprocess
    import sys
    import time

    script = tmp_path / "slow_jobs.py"
    script.write_text(_SLOW_JOBS)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "started"
        time.sleep(2.0)  # the workers are spawned and inside job()
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
        assert "interrupted" in out and time.monotonic() - t0 < 15
    finally:
        proc.kill()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_workers_die_with_a_killed_parent(tmp_path):
    """SIGKILL of the parent (no chance to stop its pool): its workers are killed with it instead of
    going on writing outputs under final names."""
    pids = tmp_path / "pids"
    pids.mkdir()
    script = tmp_path / "slow_jobs.py"
    script.write_text(_SLOW_JOBS)
    proc = subprocess.Popen([sys.executable, str(script), str(pids)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "started"
        t0 = time.monotonic()
        while len(list(pids.iterdir())) < 2 and time.monotonic() - t0 < 60:
            time.sleep(0.1)
        workers = [int(p.name) for p in pids.iterdir()]
        assert len(workers) == 2
        proc.kill()
        proc.wait(timeout=10)
        t0 = time.monotonic()
        alive = workers
        while alive and time.monotonic() - t0 < 10:
            time.sleep(0.1)
            alive = [w for w in workers if _alive(w)]
        assert not alive, f"workers {alive} outlived their parent"
    finally:
        proc.kill()


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[-1][:1] != "Z"  # a zombie is dead, only not yet reaped
    except FileNotFoundError:
        return False


def test_atomic_writes_from_several_processes_share_no_temporary_file(tmp_path):
    """write_json_atomic in parallel processes onto one path (eval's workers rewrite one manifest):
    none fails, the file is one writer's complete JSON, no temporary file is left, and its mode is
    the usual one (not mkstemp's 0600)."""
    code = ("import sys; from workbench.data.atomic import write_json_atomic\n"
            "for i in range(200): write_json_atomic(sys.argv[1], {'writer': sys.argv[2], 'i': i, 'pad': 'x' * 20000})")
    target = tmp_path / "manifest.json"
    procs = [subprocess.Popen([sys.executable, "-c", code, str(target), str(w)], cwd=ROOT, stderr=subprocess.PIPE)
             for w in range(3)]
    errs = [p.communicate(timeout=120)[1].decode() for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], errs
    got = json.loads(target.read_text())
    assert got["i"] == 199 and got["writer"] in {"0", "1", "2"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json"]
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask
