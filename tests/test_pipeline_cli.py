"""Smoke test of every stage command on tiny data: collect -> splat -> train -> rollout/compare -> episode.

The recordings each stage writes are read back and must hold the entities the stage promises.
"""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from workbench.recording.readback import read_rrd

from .conftest import TINY, assert_rrd_verifies, run_cli

SPLAT_TINY = ["--set", "splat.num_points=60", "--set", "splat.iters_cold=25", "--set", "splat.iters_warm=8"]
TRAIN_TINY = ["--set", "train.epochs=2", "--set", "train.batch_size=4", "--set", "model.hidden=16",
              "--set", "model.message_passing_steps=1", "--set", "train.val_fraction=0.34"]
PLAN_TINY = ["--set", "plan.num_samples=3", "--set", "plan.num_iters=2", "--set", "episode.max_pushes=2"]


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipe")
    rgbd, gs = root / "rgbd", root / "gs"
    run_cli("collect", "--episodes", 3, "--steps", 2, "--out", rgbd, *TINY, "--record", root / "collect.rrd")
    p = run_cli("splat", rgbd, "--out", gs, *TINY, *SPLAT_TINY, "--record", root / "splat.rrd")
    run_cli("train", gs, "--out", root / "runA", *TINY, *TRAIN_TINY, "--record", root / "train.rrd")
    run_cli("train", gs, "--out", root / "runB", *TINY, *TRAIN_TINY, "--set", "train.seed=1")
    return {"root": root, "rgbd": rgbd, "gs": gs, "splat_stdout": p.stdout}


def test_splat_outputs_and_recording(pipeline):
    gs = pipeline["gs"]
    m = json.loads((gs / "manifest.json").read_text())
    assert m["episodes"] == ["episode_00000", "episode_00001", "episode_00002"]
    ep = json.loads((gs / "episode_00000" / "episode.json").read_text())
    assert ep["num_frames"] == 3 and len(ep["metrics"]) == 3
    assert all(k in ep["metrics"][0] for k in ("psnr", "depth_l1", "num_gaussians", "iters", "seconds"))
    assert (gs / "episode_00000" / "z_002.safetensors").is_file() and (gs / "config.toml").is_file()
    rrd = pipeline["root"] / "splat.rrd"
    assert_rrd_verifies(rrd)
    s = read_rrd(rrd)
    assert s.has("world/splats", "Ellipsoids3D:centers") and s.has("world/splats", "Ellipsoids3D:quaternions")
    assert s.has("render/cam0/rendered", "EncodedImage:blob") and s.has("render/cam0/observed")
    assert s.has("metrics/fit/loss", "Scalars:scalars") and s.has("world/cameras/cam1/rgb")
    assert "push" in s.timelines["/world/splats"]


def test_splat_refuses_a_damaged_source_before_it_starts(pipeline, tmp_path):
    import shutil

    src = tmp_path / "rgbd"
    shutil.copytree(pipeline["rgbd"], src)
    f = src / "episode_00002" / "frames.npz"
    f.write_bytes(f.read_bytes()[:200])  # the last episode cut short
    p = run_cli("splat", src, "--out", tmp_path / "gs", *TINY, *SPLAT_TINY, check=False)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1 and "episode_00002: damaged frames.npz" in lines[0], p.stderr
    assert not (tmp_path / "gs").exists()  # no progress, no output: nothing was fitted


def test_splat_resume_is_a_no_op(pipeline):
    p = run_cli("splat", pipeline["rgbd"], "--out", pipeline["gs"], *TINY, *SPLAT_TINY, "--resume",
                "--set", "splat.workers=2")  # how it runs may change
    assert "episodes: 0" in p.stdout
    assert json.loads((pipeline["gs"] / "manifest.json").read_text())["signature"]["splat"]["iters_cold"] == 25
    before = (pipeline["gs"] / "config.toml").read_text()
    p = run_cli("splat", pipeline["rgbd"], "--out", pipeline["gs"], *TINY, *SPLAT_TINY, "--resume",
                "--set", "splat.num_points=31", check=False)  # what it fits may not
    assert p.returncode == 2 and "fitted from other [splat] recipe" in p.stderr and "Traceback" not in p.stderr
    assert (pipeline["gs"] / "config.toml").read_text() == before


def test_train_outputs(pipeline):
    run = pipeline["root"] / "runA"
    assert (run / "checkpoints" / "last.safetensors").is_file() and (run / "config.toml").is_file()
    assert_rrd_verifies(pipeline["root"] / "train.rrd")
    s = read_rrd(pipeline["root"] / "train.rrd")
    assert any(e.startswith("/metrics/train") for e in s.entities()), s.entities()
    assert any(e.startswith("/metrics/val") for e in s.entities()), s.entities()


def test_rollout_and_compare(pipeline):
    root = pipeline["root"]
    p = run_cli("rollout", root / "runA", "--data", pipeline["gs"], "--episode", 1, "--record", root / "roll.rrd")
    assert "no-motion" in p.stdout and "note:" not in p.stderr
    assert_rrd_verifies(root / "roll.rrd")
    # more steps than the episode has pushes: it says so and rolls out the whole episode
    q = run_cli("rollout", root / "runA", "--data", pipeline["gs"], "--episode", 1, "--steps", 50)
    assert "note:" in q.stderr and "not rollout.steps = 50" in q.stderr and p.stdout.startswith(q.stdout)
    roll = read_rrd(root / "roll.rrd")
    assert roll.has("world/rollouts/runA", "Ellipsoids3D:centers") and not roll.has("world/rollouts/runB")
    p = run_cli("compare", root / "runA", root / "runB", "--data", pipeline["gs"], "--episode", 0,
                "--record", root / "cmp.rrd")
    assert "runA" in p.stdout and "runB" in p.stdout
    assert_rrd_verifies(root / "cmp.rrd")
    s = read_rrd(root / "cmp.rrd")
    assert s.has("world/rollouts/runA", "Ellipsoids3D:centers") and s.has("world/rollouts/runB", "Ellipsoids3D:centers")
    assert s.has("world/splats") and s.has("world/particles") and s.has("tables", "TextDocument:text")
    assert (root / "cmp.md").read_text().count("|") > 10
    p = run_cli("inspect", root / "cmp.rrd", "--png", root / "cmp-png", "--no-verify")
    assert "kind: rollout" in p.stdout and "/world/rollouts/runB" in p.stdout
    assert any(f.name.endswith("top_down.png") for f in (root / "cmp-png").iterdir())


def test_episode_smoke(pipeline):
    root = pipeline["root"]
    rrd, summary = root / "ep.rrd", root / "ep.json"
    p = run_cli("episode", "--task", "split", "--seed", 3, "--checkpoint", root / "runA", *TINY, *SPLAT_TINY,
                *PLAN_TINY, "--record", rrd, "--summary", summary)
    assert "episode split seed 3" in p.stdout
    s = json.loads(summary.read_text())
    for k in ("task", "seed", "success", "fraction_in_target", "state_error", "steps", "wall_s", "plan_s", "checkpoint"):
        assert k in s
    assert s["task"] == "split" and 1 <= s["steps"] <= 2 and len(s["plan_s"]) == s["steps"]
    assert s["state_error_readings"]["summed"] == pytest.approx(s["state_error"])
    # split has two target regions, so the retry rounds are off; the coarse fallback is off by default
    assert s["plan"]["retry_rounds"] == 0
    # the K candidates as two batches, on as many threads as this machine gives the process (at most 2)
    from workbench.threads import available_cpus

    assert s["plan"]["batches"] == 2 and s["plan"]["batch_threads"] == min(2, available_cpus())
    assert all(e["plan_rounds"] == 1 and e["plan_fallback"] is False for e in s["log"])
    from workbench.planning.mpc import INIT_KINDS

    assert all(e["plan_kind"] in INIT_KINDS + ("warm",) for e in s["log"])  # which sampler kind seeded the push
    # each push says how far it truly moved the particles; the summary counts those that moved none
    assert all(e["moved_max"] >= 0.0 and 0 <= e["moved_count"] <= 12 for e in s["log"])
    assert all((e["moved_count"] == 0) == (e["moved_max"] <= 0.001) for e in s["log"])
    assert s["pushes_moving_nothing"] == sum(e["moved_count"] == 0 for e in s["log"])
    assert s["regions"] == ["target_a", "target_b"] and len(s["region_fractions"]) == 2
    assert s["target_hole"] is False  # two discs: the hole term and hole-only nudges stay idle
    assert all(len(e["region_fractions"]) == 2 for e in s["log"])  # how the split went, push by push
    # every particle left outside is listed (none when all are in), farthest from the target first
    assert len(s["outside"]) == round((1 - s["fraction_in_target"]) * 12)
    d = [o["distance"] for o in s["outside"]]
    assert d == sorted(d, reverse=True) and all(x > 0 for x in d)
    assert all(o["in_hole"] is False and len(o["xy"]) == 2 for o in s["outside"])  # discs have no hole
    assert "num_samples = 3" in (root / "ep.config.toml").read_text()  # the resolved recipe beside the output
    assert_rrd_verifies(rrd)
    r = read_rrd(rrd)
    for entity, comp in [("world/cameras/cam0/rgb", "EncodedImage"), ("world/splats", "Ellipsoids3D"),
                         ("world/target/splats", "Ellipsoids3D"), ("world/target/regions", "LineStrips3D"),
                         ("world/plan/chosen", "Arrows3D"), ("world/plan/candidates", "Arrows3D"),
                         ("world/plan/rollout/t1", "Ellipsoids3D"), ("density/current", "Image"),
                         ("density/target", "Image"), ("density/predicted", "Image"),
                         ("metrics/plan/candidate_00", "Scalars"), ("metrics/episode/cost_after", "Scalars"),
                         ("world/push", "Arrows3D"), ("summary", "TextDocument")]:
        assert r.has(entity, comp), (entity, r.entities())
    # the state error on the Gaussians: the readings between the recording's target splats and the cold
    # fit of the last frame (world/final_fit), and the planner's own last fit (world/splats)
    from workbench.recording.inspect import read
    from workbench.recording.readback import read_column
    from workbench.sim.tasks import chamfer_readings

    def centres(e):
        return np.asarray(read_column(rrd, e, "Ellipsoids3D:centers")[-1], np.float64).reshape(-1, 3)

    target = centres("world/target/splats")
    assert s["state_error_gaussians"] == pytest.approx(chamfer_readings(target, centres("world/final_fit")), rel=1e-6)
    assert s["state_error_fit"] == pytest.approx(chamfer_readings(target, centres("world/splats")), rel=1e-6)
    assert s["state_error_gaussians"]["summed"] > 0 and s["final_fit_s"] > 0
    assert s["state_error_gaussians"] != s["state_error_fit"]  # a cold fit is not the warm-started one
    assert f"state_error_gaussians_m: {s['state_error_gaussians']['summed']:.4g}" in p.stdout
    assert s["log"][-1]["state_error_fit"] == pytest.approx(s["state_error_fit"]["summed"])
    logged = dict(read(rrd).scalars("/metrics/episode/state_error_fit", "push"))  # one per observed state
    assert sorted(logged) == list(range(s["steps"] + 1))
    assert logged[s["steps"]] == pytest.approx(s["state_error_fit"]["summed"])
    assert [t.get("push") for t, _ in read(rrd).rows["/world/final_fit"]] == [s["steps"]]  # once, at the last push
    # the viewer shows an entity on the push timeline only if it is static or logged on it
    assert read(rrd).log_time_only() == []
    # read back headless by `workbench inspect`: the per-push table, and push 1's images as PNG files
    png = root / "ep-png"
    out = run_cli("inspect", rrd, "--png", png, "--push", 1).stdout
    assert "kind: episode" in out and "rerun rrd verify: " in out and "NO FOOTER" not in out
    assert "log_time only" not in out and "recipe: the run's resolved recipe" in out
    # the recording carries the resolved recipe: the same TOML as the config saved beside the summary
    assert run_cli("inspect", rrd, "--recipe").stdout == (root / "ep.config.toml").read_text()
    table = [ln.split() for ln in out.splitlines() if ln[:4].strip().isdigit()]
    assert [int(t[0]) for t in table] == list(range(s["steps"] + 1))
    assert "state_error_fit" in out  # the per-push table's column of the state error on the planner's fits
    assert float(table[0][1]) == pytest.approx(s["log"][0]["cost_before"], rel=1e-3)
    from PIL import Image

    from workbench.recording.inspect import decode_image

    for name in ("push001_top_down.png", "push001_density_current.png", "push001_density_predicted.png",
                 "push001_world_cameras_cam0_rgb.png", "push001_world_cameras_cam0_depth.png"):
        assert (png / name).is_file(), sorted(x.name for x in png.iterdir())
    logged = decode_image(read(rrd).at("/density/current", "push", 1))
    assert np.array_equal(np.asarray(Image.open(png / "push001_density_current.png")), logged)


def test_inspect_stage_recordings_and_bad_files(pipeline, tmp_path):
    """`workbench inspect` reads every stage's recording back without a viewer, and refuses files
    that are not (complete) recordings with one line and exit code 2."""
    root = pipeline["root"]
    p = run_cli("inspect", root / "splat.rrd")
    assert "kind: splat" in p.stdout and "/world/splats" in p.stdout and "verified without error" in p.stdout
    assert "log_time only" not in p.stdout  # every entity is static or on the frame timeline
    assert "[splat]" in run_cli("inspect", root / "splat.rrd", "--recipe").stdout  # the stage's recipe rides along
    p = run_cli("inspect", root / "train.rrd", "--no-verify")
    assert "kind: train" in p.stdout and "scalar series" in p.stdout and "rerun rrd verify" not in p.stdout
    assert "log_time only" not in p.stdout and "recipe: the run's resolved recipe" in p.stdout
    import rerun as rr

    from workbench.recording.layout import Recorder

    with Recorder(tmp_path / "old.rrd", "train") as rec:  # as recorded before recipes were logged
        rec.set_time(step=0)
        rec.log("metrics/train/loss", rr.Scalars(1.0))
    p = run_cli("inspect", tmp_path / "old.rrd", "--recipe", check=False)
    assert p.returncode == 2 and "holds no recipe" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    # a collection holds several episodes whose push numbers restart: --episode picks one
    png = tmp_path / "png"
    for ep in (0, 1):
        p = run_cli("inspect", root / "collect.rrd", "--png", png, "--episode", ep, "--push", 1, "--no-verify")
        assert "kind: collect" in p.stdout and "log_time only" not in p.stdout
    from PIL import Image

    a, b = (np.asarray(Image.open(png / f"episode00{ep}_push001_world_cameras_cam0_rgb.png")) for ep in (0, 1))
    assert a.shape == b.shape and np.abs(a.astype(int) - b).mean() > 0.5  # two different scenes
    assert (png / "episode001_push001_top_down.png").is_file()
    p = run_cli("inspect", root / "collect.rrd", "--png", png, "--episode", 7, "--no-verify", check=False)
    assert p.returncode == 2 and "episode 7 is outside" in p.stderr and p.stdout == ""
    (tmp_path / "afile").write_text("x")  # an unwritable --png is refused before anything is printed
    p = run_cli("inspect", root / "collect.rrd", "--png", tmp_path / "afile", "--no-verify", check=False)
    assert p.returncode == 2 and "is a file, not a directory" in p.stderr and p.stdout == "", p.stdout
    for bad, why in ((tmp_path / "missing.rrd", "not found"), (tmp_path / "junk.rrd", "not a readable Rerun")):
        if bad.name == "junk.rrd":
            bad.write_bytes(b"not a recording at all" * 10)
        p = run_cli("inspect", bad, check=False)
        assert p.returncode == 2 and why in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    cut = tmp_path / "cut.rrd"  # a writer killed mid-run: no footer
    cut.write_bytes((root / "splat.rrd").read_bytes()[: (root / "splat.rrd").stat().st_size // 2])
    p = run_cli("inspect", cut, check=False)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "cut short" in p.stderr, p.stderr  # said as such, not as a decoder's message cut mid-word


def test_mpc_eval_resume(pipeline):
    """An MPC evaluation continues with --resume: the summary and every trial carry the same
    checkpoint id (name + weights hash), and a re-trained checkpoint is refused."""
    root = pipeline["root"]
    d = root / "mpc-eval"
    args = ["eval", "--task", "collect", "--policy", "mpc", "--checkpoint", root / "runA", *TINY, *SPLAT_TINY,
            *PLAN_TINY, "--set", "episode.max_pushes=1", "--out", d]
    run_cli(*args, "--trials", 1)
    run_cli(*args, "--trials", 2, "--resume")
    s = json.loads((d / "summary.json").read_text())
    run_cli(*args, "--trials", 2, "--resume", "--workers", 3)  # nothing to run: re-summarises only
    lines = [json.loads(x) for x in (d / "trials.jsonl").read_text().splitlines()]
    again = json.loads((d / "summary.json").read_text())
    assert again["workers"] == s["workers"] != 3 and again["wall_s_this_run"] == s["wall_s_this_run"]
    s = again
    assert [x["seed"] for x in lines] == [1_000_000, 1_000_001] and s["n"] == 2
    assert s["checkpoint"].startswith("runA-") and {x["checkpoint"] for x in lines} == {s["checkpoint"]}
    args_b = [a if a != root / "runA" else root / "runB" for a in args]
    p = run_cli(*args_b, "--trials", 3, "--resume", check=False)
    assert p.returncode != 0 and "cannot --resume" in p.stderr


def test_eval_writes_the_planners_transitions_and_train_reads_them(pipeline):
    """episode.transitions_dir: each trial's fits, executed pushes and particle states become one D_GS
    episode (the workers' episodes side by side, one manifest), which `workbench train` reads next to
    the random-push data: one round of data aggregation on tiny data."""
    from workbench.dynamics.dataset import GSDataset

    root = pipeline["root"]
    d, tr = root / "dagger-eval", root / "dagger-gs"
    run_cli("eval", "--task", "collect", "--policy", "mpc", "--checkpoint", root / "runA", *TINY, *SPLAT_TINY,
            *PLAN_TINY, "--trials", 2, "--workers", 2, "--out", d, "--set", f"episode.transitions_dir={tr}")
    lines = [json.loads(x) for x in (d / "trials.jsonl").read_text().splitlines()]
    m = json.loads((tr / "manifest.json").read_text())
    names = [f"episode_collect_s{x['seed']}_p0" for x in sorted(lines, key=lambda x: x["seed"])]
    assert m["episodes"] == names and m["format"] == "gs-mpc-gs"
    ds = GSDataset(tr)
    for x in lines:
        ep = ds.episode(f"episode_collect_s{x['seed']}_p0")
        assert x["transitions"] == str(tr / ep.name)
        assert ep.num_pushes == x["steps"] == len(ep.frames) - 1
        assert np.allclose(ep.pushes.numpy(), [s["push"] for s in x["log"]], atol=1e-6)  # the executed pushes
        assert ep.particles.shape[:2] == (x["steps"] + 1, 12) and ep.particle_quats.shape[-1] == 4
        z0, z1 = ep.frames[0].means.numpy(), ep.frames[-1].means.numpy()
        assert z0.shape != z1.shape or not np.allclose(z0, z1)  # one fit per push, not one frame repeated
        meta = json.loads((tr / ep.name / "episode.json").read_text())
        assert meta["checkpoint"] == x["checkpoint"] and meta["task"] == "collect" and meta["seed"] == x["seed"]
    # the trials do not depend on where their transitions go: a resume without the field is the same row
    run_cli("eval", "--task", "collect", "--policy", "mpc", "--checkpoint", root / "runA", *TINY, *SPLAT_TINY,
            *PLAN_TINY, "--trials", 2, "--out", d, "--resume")
    run_cli("train", pipeline["gs"], tr, "--out", root / "runD", *TINY, *TRAIN_TINY)
    assert (root / "runD" / "checkpoints" / "last.safetensors").is_file()


def test_eval_config_names_the_shipped_checkpoint_portably(tmp_path):
    """With the shipped checkpoint, config.toml says checkpoint = '' (not this clone's absolute
    path), and a config written by a clone elsewhere (its absolute path to the shipped file, as
    results made before 2026-12-18 have) still resumes here."""
    d = tmp_path / "shipped"
    args = ["eval", "--task", "collect", "--policy", "mpc", *TINY, *SPLAT_TINY, *PLAN_TINY,
            "--set", "episode.max_pushes=1", "--trials", 1, "--out", d]
    run_cli(*args)
    cfg = (d / "config.toml").read_text()
    assert 'checkpoint = ""' in cfg and "default-model.safetensors" not in cfg
    (d / "config.toml").write_text(cfg.replace('checkpoint = ""', 'checkpoint = "/elsewhere/clone/workbench/assets/'
                                                                  'default-model.safetensors"'))
    n = len((d / "trials.jsonl").read_text().splitlines())
    run_cli("eval", "--recipe", d / "config.toml", "--resume", "--trials", 1)  # nothing to run: re-summarises
    assert len((d / "trials.jsonl").read_text().splitlines()) == n == 1
    assert 'checkpoint = ""' in (d / "config.toml").read_text()


@pytest.mark.parametrize("policy", ["random", "heuristic"])
def test_baseline_episode(pipeline, policy):
    root = pipeline["root"]
    run_cli("episode", "--task", "collect", "--seed", 1, "--policy", policy, *TINY, *SPLAT_TINY, *PLAN_TINY,
                "--record", root / f"{policy}.rrd")
    s = json.loads((root / f"{policy}.json").read_text())
    assert s["policy"] == policy and s["checkpoint"] is None  # a baseline needs no model
    assert s["task"] == "collect" and s["seed"] == 1 and isinstance(s["success"], bool)
    assert 1 <= s["steps"] == len(s["log"]) == len(s["plan_s"]) == len(s["sim_s"])
    assert 0.0 <= s["fraction_in_target"] <= 1.0 and s["state_error"] > 0.0
    assert s["fraction_in_target"] == s["log"][-1]["fraction_in_target"]  # the final metrics are the last push's
    # the recording shows what a baseline did: the scene it saw and fitted, and each push it made
    rrd = root / f"{policy}.rrd"
    assert_rrd_verifies(rrd)
    r = read_rrd(rrd)
    for entity, comp in [("world/cameras/cam0/rgb", "EncodedImage"), ("world/splats", "Ellipsoids3D"),
                         ("world/target/regions", "LineStrips3D"), ("world/push", "Arrows3D"),
                         ("metrics/episode/fraction_in_target", "Scalars"), ("summary", "TextDocument")]:
        assert r.has(entity, comp), (entity, r.entities())


def test_interrupted_episode_keeps_a_partial_summary_and_a_valid_recording(tmp_path):
    """SIGTERM (or Ctrl-C) during an episode: exit 130, the recording closed with its footer, and a
    summary of the pushes done so far, marked ``"interrupted": true``, written where the full one goes."""
    import os
    import signal
    import subprocess
    import sys

    exe = Path(sys.executable).parent / "workbench"
    rec, out = tmp_path / "ep.rrd", tmp_path / "ep.json"
    args = ["episode", "--task", "collect", "--seed", 1, "--policy", "random", *TINY, *SPLAT_TINY,
            "--set", "episode.max_pushes=50", "--record", rec, "--summary", out]
    proc = subprocess.Popen([str(exe), *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=dict(os.environ, RERUN_ANALYTICS="0"))
    try:
        while True:  # wait for the second push's line: one push is logged by then
            line = proc.stdout.readline()
            assert line, "the episode ended before it could be interrupted"
            if line.startswith("push  2:"):
                break
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted after" in err and "Traceback" not in err and "--resume" not in err
    s = json.loads(out.read_text())
    assert s["interrupted"] is True and s["steps"] >= 2 and len(s["log"]) == s["steps"] and not s["success"]
    assert len(s["plan_s"]) >= s["steps"] and s["task"] == "collect"
    assert (tmp_path / "ep.config.toml").is_file()
    assert_rrd_verifies(rec)
    from workbench.recording.inspect import read

    assert read(rec).footer  # closed on the signal, not cut off
    r = read_rrd(rec)
    assert r.has("world/splats", "Ellipsoids3D:centers") and r.has("metrics/episode/cost_after")


def test_sweep_baseline_eval(tmp_path):
    """The ``sweep`` baseline plans like the MPC, with the analytic sweep model instead of a checkpoint:
    no checkpoint is loaded, the model's id stands in its place, and the planner's log is there."""
    d = tmp_path / "sweep"
    run_cli("eval", "--task", "collect", "--trials", 1, "--policy", "sweep", *TINY, *SPLAT_TINY, *PLAN_TINY,
            "--set", "episode.max_pushes=1", "--out", d)
    s = json.loads((d / "summary.json").read_text())
    t = json.loads((d / "trials.jsonl").read_text().splitlines()[0])
    assert s["policy"] == "sweep" and s["checkpoint"] == t["checkpoint"] == "analytic-w100mm-f4mm-tau2mm"
    assert t["steps"] == 1 and t["log"][0]["predicted_cost"] is not None and t["plan"]["K"] == 3
    assert "checkpoint = \"\"" in (d / "config.toml").read_text()


def test_oracle_episode(pipeline):
    """The oracle diagnostic plans with the checkpoint, tries the MPC's choice and the K final candidates
    in the simulator, and logs which one it kept and where the MPC's choice ranked."""
    root = pipeline["root"]
    out = root / "oracle.json"
    run_cli("episode", "--task", "collect", "--seed", 1, "--policy", "oracle", "--checkpoint", root / "runA",
            *TINY, *SPLAT_TINY, *PLAN_TINY, "--set", "episode.max_pushes=1", "--summary", out,
            "--record", root / "oracle.rrd")  # not the default runs/episodes/ of the checkout
    s = json.loads(out.read_text())
    assert s["policy"] == "oracle" and s["checkpoint"].startswith("runA-") and s["steps"] == 1
    o = s["log"][0]["oracle"]
    assert 0 <= o["index"] <= 3 and 0 <= o["mpc_rank"] <= 3 and o["score"] <= o["mpc_score"]
    # where the finisher chose without the MPC (plan.finish_skip_mpc) the oracle tries its candidates instead
    out2 = root / "oracle-skip.json"
    run_cli("episode", "--task", "collect", "--seed", 1, "--policy", "oracle", "--checkpoint", root / "runA",
            *TINY, *SPLAT_TINY, *PLAN_TINY, "--set", "episode.max_pushes=1", "--set", "plan.finish_stray=12",
            "--set", "plan.finish_candidates=2", "--set", "plan.finish_skip_mpc=true", "--summary", out2,
            "--record", root / "oracle-skip.rrd")
    e = json.loads(out2.read_text())["log"][0]
    assert e["finish"]["engaged"] and e["predicted_cost"] is None  # no MPC plan this push
    assert 0 <= e["oracle"]["index"] <= 2 and e["oracle"]["score"] <= e["oracle"]["mpc_score"]


def test_finisher_on_a_ring_runs_its_ring_settings(tmp_path):
    """On a target with a hole (redistribute's ring) the episode runs the finisher with the ring's
    settings: finish_stray_hole in place of finish_stray, finish_samples_hole (3 by default since
    schema 7) copies of the estimate per candidate and the task's region as its goal (since schema 8),
    and says so on the console and in the summary."""
    out = tmp_path / "ring.json"
    p = run_cli("episode", "--task", "redistribute", "--seed", 1000002, "--set", "cameras.width=64",
                "--set", "cameras.height=64", "--set", "cameras.num_views=2", *SPLAT_TINY, "--set",
                "splat.num_points=150", *PLAN_TINY, "--set", "episode.max_pushes=1", "--set", "plan.finish_stray_hole=50",
                "--set", "plan.finish_candidates=2", "--summary", out, "--record", tmp_path / "ring.rrd")
    s = json.loads(out.read_text())
    assert s["target_hole"] and s["regions"] == ["ring"]  # 50 cubes fitted at 64 px still show the hole
    assert (s["plan"]["finish_stray"], s["plan"]["finish_samples"]) == (50, 3)
    assert s["plan"]["finish_goal"] == "region"  # finish_goal_region_hole (since schema 8): the ring's region
    assert s["log"][0]["finish"]["engaged"]
    assert "2 finishing push(es) simulated on 3 copies of the estimate each" in p.stdout


def test_finisher_episode(pipeline):
    """With plan.finish_stray on, the episode estimates the objects from the fit, simulates the MPC's push
    and the finishing candidates on them, logs the choice in the summary and both in the recording."""
    root = pipeline["root"]
    out, rrd = root / "finish.json", root / "finish.rrd"
    p = run_cli("episode", "--task", "collect", "--seed", 1, "--checkpoint", root / "runA", *TINY, *SPLAT_TINY,
                *PLAN_TINY, "--set", "episode.max_pushes=1", "--set", "plan.finish_stray=12",
                "--set", "plan.finish_stray_hole=4",  # acts on targets with a hole only: not collect's disc
                "--set", "plan.finish_candidates=2", "--summary", out, "--record", rrd)
    assert "finisher:" in p.stdout and "2 finishing push(es) simulated" in p.stdout  # the console says what it did
    s = json.loads(out.read_text())
    assert s["plan"]["finish_stray"] == 12 and not s["target_hole"]
    assert s["plan"]["finish_samples"] == 1  # finish_samples_hole (3) acts on a ring only
    assert s["plan"]["finish_goal"] == "fitted"  # and finish_goal_region_hole: the disc's fitted support
    f = s["log"][0]["finish"]
    assert 1 <= f["stray"] <= 12 and f["engaged"] and f["num_candidates"] == 2  # the pile starts off the target
    assert 0 <= f["index"] <= 2 and f["score"] <= f["mpc_score"] and f["finish_s"] > 0
    assert "objects" not in f and "candidates" not in f  # arrays go to the recording only
    r = read_rrd(rrd)
    assert r.has("world/plan/finisher/objects", "Boxes3D") and r.has("world/plan/finisher/candidates", "Arrows3D")
    assert_rrd_verifies(rrd)
    png = root / "finish-png"  # the top-down plot draws the estimated cubes and the finisher's pushes
    run_cli("inspect", rrd, "--png", png, "--push", 0)
    assert (png / "push000_top_down.png").is_file()
    # plan.finish_skip_mpc: where the finisher engages the MPC does not plan; its push is still drawn
    out2, rrd2 = root / "finish-skip.json", root / "finish-skip.rrd"
    run_cli("episode", "--task", "collect", "--seed", 1, "--checkpoint", root / "runA", *TINY, *SPLAT_TINY,
            *PLAN_TINY, "--set", "episode.max_pushes=1", "--set", "plan.finish_stray=12",
            "--set", "plan.finish_candidates=2", "--set", "plan.finish_skip_mpc=true", "--summary", out2, "--record", rrd2)
    e = json.loads(out2.read_text())["log"][0]
    assert e["finish"]["engaged"] and not e["finish"]["with_mpc"] and e["predicted_cost"] is None
    assert "plan_rounds" not in e and e["finish"]["num_candidates"] == 2 and 0 <= e["finish"]["index"] < 2
    r2 = read_rrd(rrd2)
    assert r2.has("world/plan/chosen", "Arrows3D") and r2.has("world/plan/finisher/candidates", "Arrows3D")
    assert_rrd_verifies(rrd2)
    # plan.finish_true_state + finish_goal_region: the true cubes counted against the region itself, so
    # the finisher's stray count is the episode's own count of cubes outside the target
    out3 = root / "finish-truth.json"
    p3 = run_cli("episode", "--task", "collect", "--seed", 1, "--checkpoint", root / "runA", *TINY, *SPLAT_TINY,
                 *PLAN_TINY, "--set", "episode.max_pushes=1", "--set", "plan.finish_stray=12",
                 "--set", "plan.finish_candidates=2", "--set", "plan.finish_true_state=true",
                 "--set", "plan.finish_goal_region=true", "--summary", out3, "--record", root / "finish-truth.rrd")
    f0 = float(re.search(r"push  0: in-target (\d\.\d+)", p3.stdout).group(1))
    f3 = json.loads(out3.read_text())["log"][0]["finish"]
    assert f3["stray"] == 12 - round(f0 * 12) and f3["engaged"]
    from workbench.recording.inspect import read as read_recording

    rec = read_recording(root / "finish-truth.rrd")  # the cubes the finisher simulated are the true ones
    est = rec.at("/world/plan/finisher/objects", "push", 0, exact=True)["Boxes3D:centers"]
    true = rec.at("/world/particles", "push", 0, exact=True)["Boxes3D:centers"]
    assert np.allclose(np.asarray(est, dtype=np.float64), np.asarray(true, dtype=np.float64), atol=1e-6)


def test_bad_inputs(pipeline, tmp_path):
    p = run_cli("episode", "--task", "fold", check=False)
    assert p.returncode == 2 and "task.name" in p.stderr and "Traceback" not in p.stderr
    p = run_cli("eval", "--task", "split", "--policy-seed", -1, "--out", tmp_path / "ps", check=False)
    assert p.returncode == 2 and "policy_seed" in p.stderr and "Traceback" not in p.stderr
    p = run_cli("splat", tmp_path / "missing", check=False)
    assert p.returncode == 2 and "not found" in p.stderr
    p = run_cli("compare", pipeline["root"] / "runA", tmp_path, "--data", pipeline["gs"], check=False)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    p = run_cli("train", pipeline["gs"], pipeline["gs"], "--out", tmp_path / "run2", check=False)
    assert p.returncode == 2 and "given twice" in p.stderr and "Traceback" not in p.stderr
    p = run_cli("train", pipeline["gs"], "--out", tmp_path / "run3", "--set", f"train.extra_data=['{tmp_path}/x']",
                check=False)
    assert p.returncode == 2 and "D_GS directory not found" in p.stderr and not (tmp_path / "run3").exists()
    p = run_cli("rollout", pipeline["root"] / "runA", "--data", pipeline["gs"], "--episode", 99, check=False)
    assert p.returncode == 2 and "episode 99" in p.stderr
    # a stage that loads the simulator still prints exactly one line (pybullet's banners are silenced)
    # ... and a run that fails on bad input leaves the recording already at its path as it was
    old = tmp_path / "ep.rrd"
    old.write_bytes(b"an earlier recording")
    p = run_cli("episode", "--task", "split", "--checkpoint", tmp_path / "nope.safetensors", *TINY,
                "--record", old, check=False)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1 and lines[0].startswith("error:"), p.stderr
    assert old.read_bytes() == b"an earlier recording" and sorted(x.name for x in tmp_path.iterdir()) == ["ep.rrd"]


def test_episode_interrupted_during_start_up_writes_a_start_up_summary(tmp_path, monkeypatch):
    """Ctrl-C while the first observations are fitted, before any push: exit 130, a summary that says
    so (no pushes, no metrics: ``None``, ``"interrupted_in": "start-up"``), and no recording."""
    from typer.testing import CliRunner

    import workbench.perception.fitting as F
    from workbench.cli.main import app

    calls = []

    def fit_then_interrupt(*args, **kwargs):  # the target's fit runs, the first observation's is cut
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    real = F.fit_frame
    monkeypatch.setattr(F, "fit_frame", fit_then_interrupt)
    rec, out = tmp_path / "ep.rrd", tmp_path / "ep.json"
    res = CliRunner().invoke(app, ["episode", "--task", "split", "--seed", "2", "--policy", "random", *TINY,
                                   *SPLAT_TINY, "--record", str(rec), "--summary", str(out)])
    assert res.exit_code == 130, res.output
    assert "interrupted during start-up" in res.output and "Traceback" not in res.output
    s = json.loads(out.read_text())
    assert s["interrupted"] is True and s["interrupted_in"] == "start-up" and s["steps"] == 0 and s["log"] == []
    assert s["task"] == "split" and s["seed"] == 2 and s["success"] is False and s["fraction_in_target"] is None
    assert len(s["regions"]) == 2 and len(s["splat_s"]) == 0  # the task was made; no fit completed
    assert (tmp_path / "ep.config.toml").is_file()
    assert "no recording" in res.output  # nothing had reached a timeline: the recording is dropped, as
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep.config.toml", "ep.json"]  # is its partial file


def test_interrupted_splat_leaves_no_partial_episode(pipeline, tmp_path, monkeypatch):
    """Ctrl-C while episodes are being fitted: the finished episode stays, the unfinished one's hidden
    partial directory is removed (not left for --resume to find), and the interrupt propagates."""
    import workbench.perception.splat as S
    from workbench.recipe import load_recipe

    out = tmp_path / "gs"

    def interrupted(fn, jobs, workers, on_done):
        on_done(fn(*jobs[0]))  # the first episode is fitted and listed
        (out / f".{jobs[1][2]}.partial-12345").mkdir()  # the second one was being fitted
        raise KeyboardInterrupt

    monkeypatch.setattr(S, "run_jobs", interrupted)
    sets = [x for x in (*TINY, *SPLAT_TINY) if x != "--set"] + [f"splat.out={out}", "splat.workers=1"]
    with pytest.raises(KeyboardInterrupt):
        S.splat(pipeline["rgbd"], load_recipe(overrides=sets), progress=False)
    assert not list(out.glob(".episode_*"))
    assert json.loads((out / "manifest.json").read_text())["episodes"] == ["episode_00000"]
