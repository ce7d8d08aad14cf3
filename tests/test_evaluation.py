"""Evaluation: interval statistics, `workbench eval` (trials.jsonl, summary.json, resume) and
`workbench report` (Tables I/II, ablation plot, generalisation table) on tiny settings.

Trials use the heuristic / random baselines (no checkpoint) on a 12-cube pile seen by two 32x32
cameras, with one push per episode: a few seconds per trial.
"""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from workbench.errors import DataError
from workbench.evaluation.eval import read_result_recipe, read_trials, summarize
from workbench.evaluation.report import report
from workbench.evaluation.stats import bootstrap_mean_interval, fisher_exact, mcnemar_exact, wilson_interval
from workbench.planning.config import EpisodeConfig
from workbench.recipe import load_recipe, recipe_to_toml

from .conftest import TINY, assert_rrd_verifies, run_cli

EVAL_TINY = [*TINY, "--set", "cameras.width=32", "--set", "cameras.height=32", "--set", "splat.num_points=30",
             "--set", "splat.iters_cold=5", "--set", "splat.iters_warm=2", "--set", "episode.max_pushes=1"]
OFFSET = 1_000_000
SUMMARY_KEYS = ("n", "success_rate", "success_ci", "state_error_mean", "state_error_ci", "fraction_in_target_mean",
                "steps_mean", "time_per_trial_s", "plan_s_median", "task", "policy", "checkpoint", "label", "sweep")


# ---------------------------------------------------------------------------- statistics


@pytest.mark.parametrize("k, n, lo, hi", [
    (8, 10, 0.4902, 0.9433),
    (0, 10, 0.0, 0.2775),
    (10, 10, 0.7225, 1.0),
    (50, 100, 0.4038, 0.5962),
    (1, 20, 0.0089, 0.2361),
])
def test_wilson_known_values(k, n, lo, hi):
    a, b = wilson_interval(k, n)
    assert a == pytest.approx(lo, abs=6e-4) and b == pytest.approx(hi, abs=6e-4)
    assert 0.0 <= a <= k / n <= b <= 1.0


def test_wilson_edge_cases():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = wilson_interval(3, 7)
    lo2, hi2 = wilson_interval(4, 7)
    assert lo == pytest.approx(1 - hi2) and hi == pytest.approx(1 - lo2)  # symmetric in k <-> n - k
    assert wilson_interval(8, 10, 0.99)[0] < 0.4902  # wider at 99 %
    with pytest.raises(ValueError):
        wilson_interval(11, 10)


def test_exact_tests_known_values():
    # Fisher's tea-tasting table [[3, 1], [1, 3]]: two-sided p = 34 / 70
    assert fisher_exact(3, 4, 1, 4) == pytest.approx(34 / 70)
    assert fisher_exact(1, 4, 3, 4) == pytest.approx(34 / 70)  # symmetric in the samples
    assert fisher_exact(4, 4, 0, 4) == pytest.approx(2 / 70)
    assert fisher_exact(0, 5, 0, 7) == 1.0 and fisher_exact(3, 3, 2, 2) == 1.0
    # brute force over every table of the same margins
    from math import comb
    k1, n1, k2, n2 = 27, 33, 18, 33
    pm = [comb(45, x) * comb(21, 33 - x) / comb(66, 33) for x in range(12, 34)]
    assert fisher_exact(k1, n1, k2, n2) == pytest.approx(sum(p for p in pm if p <= pm[k1 - 12] * (1 + 1e-9)))
    # McNemar: 1 against 9 discordant seeds -> 2 * (1 + 10) / 2**10
    assert mcnemar_exact(1, 9) == pytest.approx(22 / 1024) and mcnemar_exact(9, 1) == mcnemar_exact(1, 9)
    assert mcnemar_exact(5, 5) == 1.0 and mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(0, 6) == pytest.approx(2 / 64)
    with pytest.raises(ValueError):
        fisher_exact(5, 4, 0, 4)
    with pytest.raises(ValueError):
        mcnemar_exact(-1, 2)


def test_bootstrap_interval():
    x = np.random.default_rng(3).exponential(0.01, size=40)
    a = bootstrap_mean_interval(x, seed=0)
    assert a == bootstrap_mean_interval(x, seed=0)  # seeded: the same trials give the same interval
    assert a != bootstrap_mean_interval(x, seed=1)
    assert a[0] < x.mean() < a[1]
    assert bootstrap_mean_interval([0.02], seed=0) == (0.02, 0.02)
    assert bootstrap_mean_interval([0.5, 0.5, 0.5]) == (0.5, 0.5)
    y = np.random.default_rng(0).normal(0.0, 1.0, size=400)  # close to the normal interval for large n
    lo, hi = bootstrap_mean_interval(y, samples=4000)
    assert (hi - lo) == pytest.approx(2 * 1.96 * y.std(ddof=1) / 20, rel=0.15)
    with pytest.raises(ValueError):
        bootstrap_mean_interval([])


def _record(seed, success, err, plan=(0.1,)):
    return {"trial": seed - OFFSET, "seed": seed, "task": "collect", "policy": "mpc", "success": success,
            "fraction_in_target": 1.0 if success else 0.5, "state_error": err, "steps": len(plan), "wall_s": 2.0,
            "plan_s": list(plan), "checkpoint": "ck"}


def test_summarize_and_sweep_fields():
    r = load_recipe(overrides=["task.name=collect", "eval.sweep_name=views", "eval.sweep_value=3",
                               "eval.label=ours"])
    recs = [_record(OFFSET + i, i < 8, 0.001 * (i + 1), plan=(0.1, 0.3)) for i in range(10)]
    recs.append({"trial": 10, "seed": OFFSET + 10, "task": "collect", "policy": "mpc", "error": "PhysicsError: x"})
    s = summarize(recs, r, "ck", 11)
    assert s["n"] == 10 and s["successes"] == 8 and s["errors"] == [OFFSET + 10] and s["complete"]
    assert s["success_ci"] == pytest.approx([0.4902, 0.9433], abs=6e-4)
    assert s["state_error_mean"] == pytest.approx(0.0055)
    assert s["state_error_ci"][0] < 0.0055 < s["state_error_ci"][1]
    assert s["plan_s_median"] == pytest.approx(0.2) and s["time_per_trial_s"] == 2.0 and s["steps_mean"] == 2.0
    assert s["sweep"] == {"name": "views", "value": 3.0} and s["label"] == "ours" and s["checkpoint"] == "ck"
    assert s["state_error_readings_mean"] is None  # records written before the readings
    json.dumps(s)
    for i, x in enumerate(recs[:10]):
        x["state_error_readings"] = {"summed": x["state_error"], "squared": 1e-4 * (i + 1)}
    s = summarize(recs, r, "ck", 11)
    assert s["state_error_readings_mean"] == pytest.approx({"summed": 0.0055, "squared": 5.5e-4})
    assert s["state_error_gaussians_mean"] is None  # not every trial records them
    for i, x in enumerate(recs[:10]):
        x["state_error_gaussians"] = {"summed": 0.002 * i, "averaged": 0.001 * i}
    s = summarize(recs, r, "ck", 11)
    assert s["state_error_gaussians_mean"] == pytest.approx({"summed": 0.009, "averaged": 0.0045})


def test_read_trials_repairs_and_rejects(tmp_path):
    p = tmp_path / "trials.jsonl"
    a, b = json.dumps({"seed": 1, "x": 1}), json.dumps({"seed": 2})
    p.write_text(f"{a}\n\n{a}\n{b}\n" + b[:5])  # blank line, repeated seed, truncated tail
    recs, dirty = read_trials(p)
    assert [r["seed"] for r in recs] == [1, 2] and dirty
    p.write_text(f"{a}\n{b}\n")
    assert read_trials(p) == ([{"seed": 1, "x": 1}, {"seed": 2}], False)
    p.write_text(f"{a}\n{b[:5]}\n")  # a cut line that still got its newline is the last one: dropped
    assert [r["seed"] for r in read_trials(p)[0]] == [1]
    p.write_text(f"{a}\n{a}\n\n{b[:5]}\n")  # the same after a repeated seed and a blank line
    assert read_trials(p) == ([{"seed": 1, "x": 1}], True)
    p.write_text(f"{a}\n{b[:5]}\n{b[:3]}")  # with an unfinished tail, a bad full line before it is corruption
    with pytest.raises(DataError, match="line 2"):
        read_trials(p)
    p.write_text(f"{b[:5]}\n{a}\n")  # corruption in the middle is not an interrupted write
    with pytest.raises(DataError, match="line 1 is not JSON \\(mend or delete that line\\)"):
        read_trials(p)  # the message fits report as well as eval --resume


# ---------------------------------------------------------------------------- workbench eval


@pytest.fixture(scope="module")
def evals(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    p = run_cli("eval", "--task", "collect", "--trials", 2, "--policy", "heuristic", *EVAL_TINY, "--out", root / "heur")
    return {"root": root, "heur": root / "heur", "stdout": p.stdout}


def _lines(d: Path) -> list[dict]:
    return [json.loads(x) for x in (d / "trials.jsonl").read_text().splitlines()]


def test_eval_outputs(evals):
    d = evals["heur"]
    lines = _lines(d)
    assert [x["seed"] for x in lines] == [OFFSET, OFFSET + 1] and [x["trial"] for x in lines] == [0, 1]
    assert all(x["policy"] == "heuristic" and x["task"] == "collect" and x["steps"] == 1 for x in lines)
    s = json.loads((d / "summary.json").read_text())
    for k in SUMMARY_KEYS:
        assert k in s, k
    assert s["n"] == 2 and s["task"] == "collect" and s["policy"] == "heuristic" and s["checkpoint"] is None
    assert s["complete"] and s["sweep"] is None and s["steps_mean"] == 1.0 and s["time_per_trial_s"] > 0
    assert s["pushes"] == 2 and s["pushes_moving_nothing"] == sum(x["pushes_moving_nothing"] for x in lines)
    k = sum(bool(x["success"]) for x in lines)
    assert s["successes"] == k and s["success_rate"] == k / 2
    assert s["success_ci"] == pytest.approx(list(wilson_interval(k, 2)))
    assert s["state_error_ci"][0] <= s["state_error_mean"] <= s["state_error_ci"][1]
    cfg = load_recipe(d / "config.toml")
    assert cfg.episode.policy == "heuristic" and cfg.eval.trials == 2 and cfg.sim.num_particles == 12
    assert "eval collect (heuristic): " in evals["stdout"] and "success_ci" in evals["stdout"]
    g = s["state_error_gaussians_mean"]["summed"]  # the mean of the trials' readings on the fits' Gaussians
    assert g == pytest.approx(np.mean([x["state_error_gaussians"]["summed"] for x in lines]))
    assert f"state_error_gaussians_m: {g:.4g}" in evals["stdout"]


def test_eval_resume_after_truncated_line(evals, tmp_path):
    d = tmp_path / "resumed"
    shutil.copytree(evals["heur"], d)
    first, second = (d / "trials.jsonl").read_text().splitlines(True)
    (d / "trials.jsonl").write_text(first + second[: len(second) // 2])  # killed while writing trial 1
    run_cli("eval", "--task", "collect", "--trials", 3, "--policy", "heuristic", *EVAL_TINY, "--out", d,
            "--resume", "--workers", 2)
    lines = _lines(d)
    assert sorted(x["seed"] for x in lines) == [OFFSET, OFFSET + 1, OFFSET + 2]  # each once, none lost
    redone = next(x for x in lines if x["seed"] == OFFSET + 1)
    orig = json.loads(second)
    assert redone["state_error"] == orig["state_error"] and redone["log"][0]["push"] == orig["log"][0]["push"]
    s = json.loads((d / "summary.json").read_text())
    assert s["n"] == 3 and s["seeds"] == [OFFSET, OFFSET + 1, OFFSET + 2] and s["workers"] == 2
    # a complete evaluation resumed again runs nothing and stays as it is; a baseline does not
    # plan, so another [plan] does not stop it from resuming
    before = (d / "trials.jsonl").read_text()
    run_cli("eval", "--task", "collect", "--trials", 3, "--policy", "heuristic", *EVAL_TINY, "--out", d, "--resume",
            "--set", "plan.num_samples=5")
    assert (d / "trials.jsonl").read_text() == before
    assert s["setting"]["plan_sha"] is None and len(s["setting"]["splat_sha"]) == 10


def test_interrupted_parallel_eval_leaves_no_partial_recordings(tmp_path, monkeypatch):
    """Ctrl-C during `eval --workers 2`: the running workers are killed before they can close their
    recordings, so their footer-less ``*.partial.rrd`` files are removed; the finished trial keeps its
    line and its verified recording, and --resume redoes the rest."""
    import time

    import tqdm as tqdm_module

    from workbench.evaluation.eval import evaluate

    recs = tmp_path / "recs"
    seen = []

    class StopAfterFirst(tqdm_module.tqdm):
        def update(self, n=1):
            t0 = time.time()  # wait until a running trial has begun its recording, then "press Ctrl-C"
            while not list(recs.glob("*.partial.rrd")) and time.time() - t0 < 60:
                time.sleep(0.05)
            seen.extend(recs.glob("*.partial.rrd"))
            raise KeyboardInterrupt

    monkeypatch.setattr(tqdm_module, "tqdm", StopAfterFirst)
    overrides = [x for x in EVAL_TINY if x != "--set"] + ["task.name=collect"]
    recipe = load_recipe(overrides=overrides)
    with pytest.raises(KeyboardInterrupt):
        evaluate(recipe, policy="heuristic", out_dir=tmp_path / "out", trials=4, workers=2, record_dir=recs,
                 progress=False)
    assert seen, "no trial was recording when the evaluation was interrupted"
    assert not list(recs.glob("*.partial.rrd"))
    lines = _lines(tmp_path / "out")
    assert len(lines) == 1
    assert_rrd_verifies(lines[0]["recording"])


def test_empty_path_options_mean_the_default_not_the_current_directory(tmp_path):
    """`--checkpoint ''` is the shipped checkpoint and `--record-dir ''` no recordings, as their help
    says, even over a recipe that names others (a Path option would turn '' into '.')."""
    rec = tmp_path / "named.toml"
    rec.write_text(f'[episode]\ncheckpoint = "{tmp_path / "nowhere"}"\n[eval]\nrecord_dir = "{tmp_path / "recs"}"\n')
    d = tmp_path / "out"
    run_cli("eval", "--recipe", rec, "--task", "collect", "--trials", 1, "--policy", "heuristic", *EVAL_TINY,
            "--out", d, "--checkpoint", "", "--record-dir", "")
    cfg = load_recipe(d / "config.toml")
    assert cfg.episode.checkpoint == "" and cfg.eval.record_dir == ""
    assert not (tmp_path / "recs").exists() and "recording" not in _lines(d)[0]


def test_eval_explicit_seeds(evals, tmp_path):
    """eval.seeds names the trials' task seeds: a resume keeps the ones done and runs the rest."""
    d = tmp_path / "picked"
    shutil.copytree(evals["heur"], d)
    before = {x["seed"]: x for x in _lines(d)}
    run_cli("eval", "--task", "collect", "--policy", "heuristic", *EVAL_TINY, "--out", d, "--resume",
            "--set", f"eval.seeds=[{OFFSET + 5}, {OFFSET + 1}]")
    lines = _lines(d)
    assert [x["seed"] for x in lines] == [OFFSET, OFFSET + 1, OFFSET + 5]  # appended, the old ones kept
    assert lines[1] == before[OFFSET + 1]
    s = json.loads((d / "summary.json").read_text())
    assert s["seeds"] == [OFFSET + 5, OFFSET + 1] and s["n"] == 2 and s["trials"] == 2 and s["complete"]
    assert load_recipe(d / "config.toml").eval.seeds == (OFFSET + 5, OFFSET + 1)
    p = run_cli("eval", "--task", "collect", "--policy", "heuristic", *EVAL_TINY, "--out", tmp_path / "dup",
                "--set", "eval.seeds=[3, 3]", check=False)
    assert p.returncode == 2 and "more than once" in p.stderr and "Traceback" not in p.stderr


def test_eval_refuses_to_mix(evals):
    d = evals["heur"]
    p = run_cli("eval", "--task", "collect", "--trials", 2, "--policy", "heuristic", *EVAL_TINY, "--out", d,
                check=False)
    assert p.returncode == 2 and "--resume" in p.stderr and "Traceback" not in p.stderr
    p = run_cli("eval", "--task", "collect", "--trials", 2, "--policy", "random", *EVAL_TINY, "--out", d,
                "--resume", check=False)
    assert p.returncode == 2 and "different recipe" in p.stderr and "Traceback" not in p.stderr


@pytest.fixture(scope="module")
def random_eval(evals):
    d = evals["root"] / "rand"
    run_cli("eval", "--task", "split", "--trials", 1, "--policy", "random", *EVAL_TINY, "--out", d,
            "--set", "eval.label=random pushes", "--record-dir", evals["root"] / "rrd")
    return d


def test_eval_label_and_recordings(evals, random_eval):
    s = json.loads((random_eval / "summary.json").read_text())
    assert s["label"] == "random pushes" and s["task"] == "split" and s["n"] == 1
    rrds = sorted((evals["root"] / "rrd").glob("*.rrd"))
    assert [p.name for p in rrds] == [f"split-trial0000-seed{OFFSET}.rrd"]
    assert_rrd_verifies(rrds[0])


# ---------------------------------------------------------------------------- workbench report


def _fake_result(root: Path, name: str, task: str, overrides: list[str], k: int, n: int, ck: str = "ck") -> Path:
    """A result directory as `workbench eval` writes it, from made-up trial records."""
    r = load_recipe(overrides=[f"task.name={task}", *overrides])
    recs = [_record(OFFSET + i, i < k, 0.002 + 0.001 * i) for i in range(n)]
    d = root / name
    d.mkdir(parents=True)
    (d / "summary.json").write_text(json.dumps(summarize(recs, r, ck, n)))
    (d / "trials.jsonl").write_text("".join(json.dumps(x) + "\n" for x in recs))
    (d / "config.toml").write_text(recipe_to_toml(r))
    return d


def test_report_tables_and_sweep_plot(evals, random_eval, tmp_path):
    sweep = [_fake_result(tmp_path, f"views-{v}-{t}", t, ["eval.sweep_name=views", f"eval.sweep_value={v}",
                                                                   f"cameras.num_views={v}"], k, 4)
             for v, k in ((1, 1), (2, 3)) for t in ("collect", "split")]
    shapes = [_fake_result(tmp_path, f"shape-{s}", "collect", ["eval.sweep_name=shape", f"eval.sweep_value={i}",
                                                                f"eval.label={s}", f"sim.particle_shape={s}"], 2, 3)
              for i, s in enumerate(("sphere", "capsule"), start=1)]
    # the main-table MPC row (4 views, 50 cubes, 6 seeds of which the sweeps ran the first 4 or 3):
    # the views sweep's 4-view point and the cube row, each on the sweep's seeds
    main = _fake_result(tmp_path, "mpc-collect", "collect", [], 4, 6)
    other = _fake_result(tmp_path, "mpc-collect-K8", "collect", ["plan.num_samples=8", "eval.label=K8"], 0, 4)
    # another draw of the main row's samples is not the sweep's 4-view point (its peers ran policy seed 0)
    draw = _fake_result(tmp_path, "mpc-collect-draw1", "collect", ["episode.policy_seed=1"], 0, 6)
    out = tmp_path / "report"
    p = run_cli("report", evals["heur"], random_eval, *sweep, *shapes, main, other, draw, "--out", out)
    md = (out / "report.md").read_text()
    assert "views.png" in p.stdout
    assert "## Table I" in md and "## Table II" in md
    t1 = md.split("## Table I")[1].split("## Table II")[0]
    t2 = md.split("## Table II")[1].split("##")[0]
    assert "| Method | Collection | Splitting | Redistributing |" in t1
    # the tiny evaluations ran 1 push, the made-up results the default budget: rows name their budget
    n = EpisodeConfig().max_pushes
    heur = next(line for line in t1.splitlines() if line.startswith("| heuristic, ≤ 1 push |"))
    s = json.loads((evals["heur"] / "summary.json").read_text())
    lo, hi = s["success_ci"]
    assert f"{s['success_rate']:.2f} [{lo:.2f}, {hi:.2f}] (2)" in heur and heur.endswith("| – | – |")
    assert "| random pushes, ≤ 1 push | – |" in t1 and "(1) | – |" in t1
    assert f"{s['state_error_mean']:.4f} [" in t2 and "views" not in t1 + t2  # sweeps stay out of Tables I/II
    # the readings of the Chamfer distance: only the rows whose trials record them (the real evaluations)
    readings = md.split("## State error under each reading")[1].split("## ")[0]
    summed = s["state_error_readings_mean"]["summed"]
    assert summed == pytest.approx(s["state_error_mean"])
    assert f"| heuristic, ≤ 1 push | Collection | 2 | cube centres | {summed * 1e3:.2f} |" in readings
    # and on the Gaussians: of a cold fit of the last frame and of the planner's fit, distances of their own
    for key, on in (("state_error_gaussians_mean", "Gaussians, cold fit"),
                    ("state_error_fit_mean", "Gaussians, planner's fit")):
        gauss = s[key]["summed"]
        assert 0 < gauss < 0.5 and gauss != pytest.approx(summed)
        assert f"| heuristic, ≤ 1 push | Collection | 2 | {on} | {gauss * 1e3:.2f} |" in readings
    rows = [line for line in readings.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert [r.split(" | ")[0] for r in rows] == ["| heuristic, ≤ 1 push"] * 3 + ["| random pushes, ≤ 1 push"] * 3, rows
    png = out / "views.png"
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    views = md.split("sweep `views`")[1].split("## ")[0]
    assert "![views](views.png)" in md and "| 1 | 0.25 [" in views and "| 2 | 0.75 [" in views
    # 4 views comes from the main run (collect only); the K=8 run differs in more than views
    assert "| 4 | 1.00 [" in views and "(4) |" in views and f"4 (collect) = `{main}` (the 4 of its 6" in views
    assert "K8" not in views and "draw1" not in views
    # the paired tables: every collect row on the 2 seeds the heuristic ran
    paired = md.split("(paired comparison)")[1].split("## ")[0]
    row = next(line for line in paired.splitlines() if line.startswith(f"| mpc (ck), ≤ {n} pushes |"))
    assert row.startswith(f"| mpc (ck), ≤ {n} pushes | 1.00 [") and "(2) |" in row
    assert f"| K8, ≤ {n} pushes | 0.00 [" in paired
    gen = md.split("## Zero-shot generalisation")[1]
    assert "| sphere × 50 | 0.67 [" in gen and "| capsule × 50 | 0.67 [" in gen and "| cube × 50 | 1.00 [" in gen
    assert "(the 3 of its 6 seeds" in gen
    assert "Fraction in target" in gen
    assert not (out / "shape.png").exists()
    sources = md.split("## Sources")[1]
    assert "| shape=sphere |" in sources and "| views=2 |" in sources  # a shape point is named, not numbered
    # re-running over a glob that now also catches the last report folder: it is skipped, same report
    again = run_cli("report", evals["heur"], random_eval, *sweep, *shapes, main, other, draw, out, "--out", out)
    assert again.returncode == 0 and (out / "report.md").read_text() == md


def test_report_mp_steps_sweep_is_one_line_over_checkpoints(tmp_path):
    """Each point of the message-passing sweep is its own checkpoint; the points still form one
    line (one row per step count), not one 'method' per checkpoint."""
    pts = [_fake_result(tmp_path, f"mp-{v}", "split", ["eval.sweep_name=mp_steps", f"eval.sweep_value={v}"],
                        v, 4, ck=f"mp-steps-{v}-abc") for v in (1, 2)]
    out = tmp_path / "r"
    report(pts, out)
    md = (out / "report.md").read_text()
    assert "| 1 | – | 0.25 [" in md and "| 2 | – | 0.50 [" in md and "· mpc" not in md
    assert (out / "mp_steps.png").is_file()


def test_report_generalisation_rows_of_two_methods_stay_apart(tmp_path):
    """Shape and count rows of two planners (the older shape rows label themselves by their shape
    only) are separate rows of the generalisation table, each cube x 50 row taken from its own
    planner's main run; without the method in the row names the second planner's rows were dropped."""
    old = [_fake_result(tmp_path, "shape-sphere", "split", ["eval.sweep_name=shape", "eval.sweep_value=1",
                                                            "eval.label=sphere", "sim.particle_shape=sphere"], 1, 4),
           _fake_result(tmp_path, "particles-25", "split", ["eval.sweep_name=particles", "eval.sweep_value=25",
                                                            "sim.num_particles=25"], 2, 4),
           _fake_result(tmp_path, "main", "split", [], 3, 4)]
    new = [_fake_result(tmp_path, "shape-sphere-new", "split", ["eval.sweep_name=shape", "eval.sweep_value=1",
                                                                "eval.label=new", "sim.particle_shape=sphere",
                                                                "plan.num_samples=8"], 0, 4),
           _fake_result(tmp_path, "particles-25-new", "split", ["eval.sweep_name=particles", "eval.sweep_value=25",
                                                                "eval.label=new", "sim.num_particles=25",
                                                                "plan.num_samples=8"], 4, 4),
           _fake_result(tmp_path, "main-new", "split", ["plan.num_samples=8"], 1, 4)]
    out = tmp_path / "r"
    report(old + new, out)
    gen = (out / "report.md").read_text().split("## Zero-shot generalisation")[1].split("## ")[0]
    succ = gen.split("State error")[0]
    for row, rate in (("sphere × 50 · mpc (ck)", "0.25"), ("sphere × 50 · new", "0.00"),
                      ("cube × 25 · mpc (ck)", "0.50"), ("cube × 25 · new", "1.00"),
                      ("cube × 50 · mpc (ck)", "0.75"), ("cube × 50 · new", "0.25")):
        assert f"| {row} | – | {rate} [" in succ, row
    assert f"cube (split) = `{tmp_path / 'main'}`" in gen and f"cube (split) = `{tmp_path / 'main-new'}`" in gen


def test_report_rehashes_settings_from_each_config(tmp_path):
    """A summary written before a recipe field existed hashed a recipe without it; the report
    recomputes the setting hashes from the result's config.toml, so such a row still pairs with a
    newer one of the same experiment, while a row that changed a trial's settings does not."""
    from workbench.evaluation.eval import setting_hashes
    from workbench.evaluation.report import load_results

    old = _fake_result(tmp_path, "old", "split", [], 2, 4)
    floor = _fake_result(tmp_path, "floor", "split", ["splat.min_scale=0.001"], 2, 4)
    s = json.loads((old / "summary.json").read_text())
    s["setting"]["splat_sha"], s["setting"]["plan_sha"] = "stale00000", "stale11111"  # an older signature
    (old / "summary.json").write_text(json.dumps(s))
    a, b = load_results([old, floor])
    want = setting_hashes(load_recipe(overrides=["task.name=split"]))
    assert {k: a["setting"][k] for k in want} == want
    assert b["setting"]["splat_sha"] != a["setting"]["splat_sha"] and b["setting"]["plan_sha"] == a["setting"]["plan_sha"]


def test_report_rows_name_the_push_budget_when_it_differs(tmp_path):
    """The same method at two push budgets is two rows of Table I (named with the budget), not one
    row overwritten; with one budget throughout the names stay bare."""
    a = _fake_result(tmp_path, "mpc-split", "split", [], 3, 4)
    b = _fake_result(tmp_path, "mpc-10-split", "split", ["episode.max_pushes=10"], 1, 4)
    c = _fake_result(tmp_path, "heuristic-split", "split", ["episode.policy=heuristic"], 0, 4, ck="")
    report([a, b, c], tmp_path / "r")
    t1 = (tmp_path / "r" / "report.md").read_text().split("## Table I")[1].split("## Table II")[0]
    n = EpisodeConfig().max_pushes
    assert f"| mpc (ck), ≤ {n} pushes | – | 0.75 [" in t1 and "| mpc (ck), ≤ 10 pushes | – | 0.25 [" in t1
    assert f"| heuristic, ≤ {n} pushes | – | 0.00 [" in t1
    # rows of one budget stand together: the default budget's MPC and heuristic, then the 10-push MPC
    order = [line.split(" | ")[0] for line in t1.splitlines() if line.startswith("| ") and "pushes" in line]
    assert order == [f"| mpc (ck), ≤ {n} pushes", f"| heuristic, ≤ {n} pushes", "| mpc (ck), ≤ 10 pushes"]
    sources = (tmp_path / "r" / "report.md").read_text().split("## Sources")[1]
    assert f"| 4 | {n} | – |" in sources and "| 4 | 10 | – |" in sources
    report([a, c], tmp_path / "r2")
    t1 = (tmp_path / "r2" / "report.md").read_text().split("## Table I")[1].split("## Table II")[0]
    assert "| mpc (ck) | – | 0.75 [" in t1 and "pushes" not in t1


def test_report_names_another_draw_of_a_policy():
    from workbench.evaluation.report import method_label

    base = {"policy": "mpc", "checkpoint": "ck", "label": ""}
    assert method_label(base) == "mpc (ck)" == method_label({**base, "policy_seed": 0})
    assert method_label({**base, "policy_seed": 2}) == "mpc (ck), policy seed 2"
    # a labelled row names its draw too, unless its label does
    assert method_label({**base, "policy_seed": 2, "label": "ours"}) == "ours, policy seed 2"
    assert method_label({**base, "policy_seed": 2, "label": "ours, policy seed 2"}) == "ours, policy seed 2"


def test_report_bad_input(tmp_path):
    with pytest.raises(DataError, match="not found"):
        report([tmp_path / "missing"], tmp_path / "r")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "summary.json").write_text("{not json")
    with pytest.raises(DataError, match="malformed"):
        report([tmp_path / "bad"], tmp_path / "r")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no summary.json"):
        report([tmp_path / "empty"], tmp_path / "r2")


def test_failure_stats_counts_near_misses(tmp_path):
    """The 'why trials failed' table: near misses by the farthest outside particle, uneven splits,
    unseen particles; results without ``outside`` records (older runs) are left out."""
    from workbench.evaluation.report import _failure_section, failure_stats

    def out(*mm, unseen=0):
        return [{"particle": i, "distance": d / 1000, "nearest_gaussian": 0.02 if i < unseen else 0.003}
                for i, d in enumerate(sorted(mm, reverse=True))]

    recs = [dict(_record(OFFSET + 0, True, 0.01), outside=[]),
            dict(_record(OFFSET + 1, False, 0.02), outside=out(1.0, 0.5)),  # <= 2 mm
            dict(_record(OFFSET + 2, False, 0.02), outside=out(4.0)),  # <= 5 mm
            dict(_record(OFFSET + 3, False, 0.03), outside=out(30.0, 1.0, unseen=1)),  # far, one unseen
            dict(_record(OFFSET + 4, False, 0.02), outside=[]),  # all inside: an uneven split
            {"trial": 5, "seed": OFFSET + 5, "task": "collect", "policy": "mpc", "error": "PhysicsError: x"}]
    (tmp_path / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    s = {"_dir": str(tmp_path), "task": "collect", "policy": "mpc", "checkpoint": "ck", "label": ""}
    f = failure_stats(s)
    assert f["n"] == 5 and f["failed"] == 4 and f["split_only"] == 1
    assert f["within"] == {2.0: 1, 5.0: 2, 10.0: 2}
    assert f["outside_median"] == 1.5 and f["particles"] == 5 and f["unseen"] == 1
    md = "\n".join(_failure_section([s]))
    assert "| 4 / 5 | 1 | 2 | 2 | 0 | 1 | 1.5 | 1 / 5 | – |" in md  # these records predate in_hole
    assert f["region_short"] == 0 and f["in_hole"] is None  # not a split result
    # episodes now say whether each particle left out lies in a ring's hole
    holed = [dict(r, outside=[dict(o, in_hole=o["distance"] < 0.002) for o in r["outside"]]) if "outside" in r else r
             for r in recs]
    (tmp_path / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in holed))
    assert failure_stats(s)["in_hole"] == 3 and "| 1 / 5 | 3 / 5 |" in "\n".join(_failure_section([s]))

    # split: a region below task.split_min_fraction (0.3 here, from the directory's config.toml)
    from workbench.recipe import save_resolved

    save_resolved(load_recipe(overrides=["task.name=split"]), tmp_path)
    split = [dict(r, task="split", region_fractions=fr) for r, fr in
             zip(recs[:5], ([0.5, 0.5], [0.7, 0.28], [0.6, 0.3], [0.9, 0.1], [0.8, 0.2]))]
    (tmp_path / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in split))
    f = failure_stats(dict(s, task="split"))
    assert f["region_short"] == 3 and f["split_only"] == 1
    (tmp_path / "trials.jsonl").write_text(json.dumps(_record(OFFSET, False, 0.02)) + "\n")  # no 'outside'
    assert failure_stats(s) is None and _failure_section([s]) == []


def test_pushes_to_success_counts_within_the_budget(tmp_path):
    """The 'pushes to success' table: solved trials by the pushes they took (cumulative), up to the
    row's push budget; failed and errored trials count in n only; rows without a solved trial are left out."""
    from workbench.evaluation.report import _pushes_section, pushes_to_success

    recs = [_record(OFFSET + i, ok, 0.01, plan=(0.1,) * steps)
            for i, (ok, steps) in enumerate([(True, 3), (True, 5), (True, 12), (True, 20), (False, 20), (True, 0)])]
    recs.append({"trial": 6, "seed": OFFSET + 6, "task": "collect", "policy": "mpc", "error": "PhysicsError: x"})
    (tmp_path / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    s = {"_dir": str(tmp_path), "task": "collect", "policy": "mpc", "checkpoint": "ck", "label": "",
         "setting": {"max_pushes": 20}}
    p = pushes_to_success(s)
    assert p["n"] == 6 and p["solved"] == 5 and p["median"] == 5.0
    assert p["within"] == {5: 3, 10: 3, 15: 4, 20: 5}
    md = "\n".join(_pushes_section([s]))
    assert "| ≤ 5 | ≤ 10 | ≤ 15 | ≤ 20 | median pushes (solved) |" in md and "| 6 | 3 | 3 | 4 | 5 | 5 |" in md
    # a 30-push row adds its column; the 20-push row has none there
    s30 = dict(s, label="thirty", setting={"max_pushes": 30})
    assert pushes_to_success(s30)["within"][30] == 5
    md = "\n".join(_pushes_section([s, s30]))
    assert "| 6 | 3 | 3 | 4 | 5 | – | 5 |" in md and "| thirty, ≤ 30 pushes | Collection | 6 | 3 | 3 | 4 | 5 | 5 | 5 |" in md
    # a budget off the marks is a column of its own, filled for every row that ran that far
    s12 = dict(s, label="twelve", setting={"max_pushes": 12})
    md = "\n".join(_pushes_section([s, s12]))
    assert "| ≤ 5 | ≤ 10 | ≤ 12 | ≤ 15 | ≤ 20 |" in md and "| 6 | 3 | 3 | 4 | 4 | 5 | 5 |" in md
    assert "| twelve, ≤ 12 pushes | Collection | 6 | 3 | 3 | 4 | – | – | 5 |" in md
    (tmp_path / "trials.jsonl").write_text(json.dumps(_record(OFFSET, False, 0.02)) + "\n")  # nothing solved
    assert pushes_to_success(s) is None and _pushes_section([s]) == []


# ---------------------------------------------------------------------------- workbench extend


def _row(root: Path, name: str, recs: list[dict], budget: int) -> Path:
    r = load_recipe(overrides=["task.name=collect", f"episode.max_pushes={budget}"])
    d = root / name
    d.mkdir(parents=True)
    (d / "summary.json").write_text(json.dumps(summarize(recs, r, "ck", len(recs))))
    (d / "trials.jsonl").write_text("".join(json.dumps(x) + "\n" for x in recs))
    (d / "config.toml").write_text(recipe_to_toml(r))
    return d


def test_compose_extended_checks_the_reruns(tmp_path):
    """The extended row: the base's solved trials as they are, its failures replaced by re-runs that
    repeat their pushes; a re-run that diverges, a missing one or another recipe is refused."""
    from workbench.evaluation.extend import compose_extended, first_divergence

    def rec(seed, ok, pushes):
        return dict(_record(seed, ok, 0.01, plan=(0.1,) * len(pushes)), log=[{"push": p} for p in pushes])

    a, b, c = [0.4, 0.0, 0.5, 0.0], [0.45, 0.01, 0.5, 0.05], [0.5, 0.02, 0.4, 0.0]
    base = _row(tmp_path, "base", [rec(OFFSET, True, [a]), rec(OFFSET + 1, False, [a, b]),
                                   rec(OFFSET + 2, False, [b, c])], budget=2)
    reruns = _row(tmp_path, "reruns", [rec(OFFSET + 1, True, [a, b, c]), rec(OFFSET + 2, False, [b, c, a])], budget=3)
    s = compose_extended(base, reruns, tmp_path / "ext")
    lines = _lines(tmp_path / "ext")
    assert [x["seed"] for x in lines] == [OFFSET, OFFSET + 1, OFFSET + 2] and [x["steps"] for x in lines] == [1, 3, 3]
    assert [x["trial"] for x in lines] == [0, 1, 2] and s["successes"] == 2 and s["n"] == 3 and s["reruns"] == 2
    assert s["setting"]["max_pushes"] == 3 and load_recipe(tmp_path / "ext" / "config.toml").episode.max_pushes == 3
    assert first_divergence(rec(0, False, [a, b]), rec(0, False, [a, c, c])) == 1
    assert first_divergence(rec(0, False, [a, b]), rec(0, False, [a])) == 1  # ran fewer pushes than the base

    bad = _row(tmp_path, "diverged", [rec(OFFSET + 1, True, [a, c, c]), rec(OFFSET + 2, False, [b, c, a])], budget=3)
    with pytest.raises(DataError, match=r"1 of 2 re-runs .* differs at push 1"):
        compose_extended(base, bad, tmp_path / "ext2")
    short = _row(tmp_path, "short", [rec(OFFSET + 1, True, [a, b, c])], budget=3)
    with pytest.raises(DataError, match="1 of the 2 failures"):
        compose_extended(base, short, tmp_path / "ext2")
    same = _row(tmp_path, "same-budget", [rec(OFFSET + 1, True, [a, b])], budget=2)
    with pytest.raises(DataError, match="not more than"):
        compose_extended(base, same, tmp_path / "ext2")
    other = tmp_path / "other"
    shutil.copytree(reruns, other)
    r = load_recipe(overrides=["task.name=collect", "episode.max_pushes=3", "plan.num_samples=4"])
    (other / "config.toml").write_text(recipe_to_toml(r))
    with pytest.raises(DataError, match="another recipe"):
        compose_extended(base, other, tmp_path / "ext2")
    with pytest.raises(DataError, match="already holds another evaluation"):  # never overwrites another row
        compose_extended(base, reruns, reruns)
    assert not (tmp_path / "ext2").exists()


def test_compose_by_target_takes_each_kind_of_target_from_the_row_that_ran_it_alike(tmp_path):
    """A row of a recipe that differs from another only on targets with a hole (the schema-7 ring
    and schema-8 settings) is composed from that row's trials without a hole and a third row's with one,
    which ran the rings as the recipe does (here with finish_samples = 3 and the region as the goal
    everywhere: the same on a ring as finish_samples_hole = 3 and finish_goal_region_hole). Another setting, a wrong kind, a missing seed or another row's directory
    is refused; a script does the same from the shell with a one-line error."""
    import subprocess
    import sys as _sys

    from workbench.evaluation.compose import compose_by_target, effective_signature

    def row(name, recs, sets):
        r = load_recipe(overrides=["task.name=redistribute", "eval.trials=4", *sets])
        d = tmp_path / name
        d.mkdir()
        (d / "summary.json").write_text(json.dumps(summarize(recs, r, "ck", len(recs))))
        (d / "trials.jsonl").write_text("".join(json.dumps(x) + "\n" for x in recs))
        (d / "config.toml").write_text(recipe_to_toml(r))
        return d

    def rec(seed, ok, hole, src):
        return dict(_record(seed, ok, 0.01), task="redistribute", target_hole=hole, src=src)

    holes = {OFFSET + 1: True, OFFSET + 3: True}  # seeds 1 and 3 have a ring
    old = ["plan.finish_stray_hole=0", "plan.finish_samples_hole=0", "plan.finish_goal_region_hole=false"]  # < 7
    base = row("base", [rec(s, s % 2 == 0, holes.get(s, False), "base") for s in range(OFFSET, OFFSET + 4)], old)
    ring_sets = ["plan.finish_stray_hole=8", "plan.finish_samples=3", "plan.finish_samples_hole=0",
                 "plan.finish_goal_region=true", "plan.finish_goal_region_hole=false"]  # the region everywhere
    rings = row("rings", [rec(s, True, True, "rings") for s in holes], ring_sets)
    new = load_recipe(overrides=["task.name=redistribute", "eval.trials=4"])
    assert (new.plan.finish_stray_hole, new.plan.finish_samples_hole) == (8, 3)
    assert effective_signature(new, False) == effective_signature(load_recipe(base / "config.toml"), False)
    assert effective_signature(new, True) != effective_signature(load_recipe(base / "config.toml"), True)

    s = compose_by_target(new, base, rings, tmp_path / "new")
    lines = _lines(tmp_path / "new")
    assert [x["seed"] for x in lines] == list(range(OFFSET, OFFSET + 4)) and [x["trial"] for x in lines] == [0, 1, 2, 3]
    assert [x["src"] for x in lines] == ["base", "rings", "base", "rings"] and s["successes"] == 4
    assert s["composed_from"] == {"no_hole": str(base), "no_hole_trials": 2, "hole": str(rings), "hole_trials": 2}
    assert load_recipe(tmp_path / "new" / "config.toml").plan.finish_samples_hole == 3 and s["complete"]
    assert compose_by_target(new, base, rings, tmp_path / "new")["successes"] == 4  # composing again: the same

    with pytest.raises(DataError, match="ran targets with a hole otherwise than this recipe.*finish_(samples|goal)"):
        compose_by_target(new, base, base, tmp_path / "x")  # the base ran its rings on the fitted support, one copy
    other = row("other", [rec(s, True, holes.get(s, False), "other") for s in range(OFFSET, OFFSET + 4)],
                [*old, "plan.num_iters=3"])
    with pytest.raises(DataError, match="without a hole otherwise.*num_iters"):
        compose_by_target(new, other, rings, tmp_path / "x")
    few = row("few", [rec(OFFSET + 1, True, True, "few")], ring_sets)
    with pytest.raises(DataError, match="1 of the 4 seeds have no finished trial of their kind"):
        compose_by_target(new, base, few, tmp_path / "x")
    wrong = row("wrong", [rec(s, True, False, "wrong") for s in holes], ring_sets)
    with pytest.raises(DataError, match="has a hole in one source and not in the other"):
        compose_by_target(new, base, wrong, tmp_path / "x")
    with pytest.raises(DataError, match="already holds another evaluation"):
        compose_by_target(new, base, rings, rings)
    rings2 = tmp_path / "rings2"
    shutil.copytree(rings, rings2)
    with pytest.raises(DataError, match="already holds another evaluation"):  # composed from other sources
        compose_by_target(new, base, rings2, tmp_path / "new")
    assert not (tmp_path / "x").exists()

    script = Path(__file__).resolve().parents[1] / "scripts" / "compose_by_target.py"
    ok = subprocess.run([_sys.executable, script, "--no-hole", base, "--hole", rings, "--out", tmp_path / "cli",
                         "--set", "plan.finish_stray_hole=8", "--set", "plan.finish_samples_hole=3",
                         "--set", "plan.finish_goal_region_hole=true"],
                        capture_output=True, text=True)
    assert ok.returncode == 0 and "4/4 solved (2 trials from" in ok.stdout, ok.stderr
    assert _lines(tmp_path / "cli") == lines
    # without --set the recipe is the base's (the rings at <= 3 strays, one copy): the rings row ran otherwise
    bad = subprocess.run([_sys.executable, script, "--no-hole", base, "--hole", rings, "--out", tmp_path / "y"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and bad.stderr.startswith("error: ")


def test_extend_cli_reruns_only_the_failures(evals, tmp_path):
    base = evals["heur"]
    failed = [x["seed"] for x in _lines(base) if not x["success"]]
    assert failed  # one heuristic push does not solve the tiny collect task
    p = run_cli("extend", base, "--max-pushes", 2, "--out", tmp_path / "ext")
    lines = _lines(tmp_path / "ext")
    assert [x["seed"] for x in lines] == [OFFSET, OFFSET + 1]
    assert [x["seed"] for x in _lines(tmp_path / "ext" / "reruns")] == failed
    for x, b in zip(lines, _lines(base)):
        if x["seed"] in failed:  # the same first push (the heuristic on the same fit), then one more
            assert x["log"][0]["push"] == b["log"][0]["push"] and x["steps"] == 2
        else:
            assert x == b
    s = json.loads((tmp_path / "ext" / "summary.json").read_text())
    assert s["extended_from"] == str(base) and s["reruns"] == len(failed) and s["setting"]["max_pushes"] == 2
    assert "extended" in p.stdout and "solved" in p.stdout
    p = run_cli("extend", base, "--max-pushes", 1, "--out", tmp_path / "ext3", check=False)
    assert p.returncode == 2 and "must exceed" in p.stderr and "Traceback" not in p.stderr
    # a base whose trials.jsonl lost trials its summary counts as complete is refused, nothing written
    from workbench.evaluation.extend import extend

    cut = tmp_path / "cut"
    shutil.copytree(base, cut)
    (cut / "trials.jsonl").write_text((base / "trials.jsonl").read_text().splitlines(True)[0])
    with pytest.raises(DataError, match="holds 1 trial.*complete with 2"):
        extend(cut, 2, tmp_path / "ext4", progress=False)
    assert not (tmp_path / "ext4").exists()


def test_extend_records_the_reruns_beside_a_recorded_base_row(tmp_path):
    """A base row with recordings: the re-runs are recorded into OUT/reruns/recordings, and the base
    row's recordings stay as they were (the re-runs' trial numbers would name the same files)."""
    base, recs = tmp_path / "base", tmp_path / "recs"
    run_cli("eval", "--task", "collect", "--trials", 2, "--policy", "heuristic", *EVAL_TINY, "--out", base,
            "--record-dir", recs)
    before = {p.name: p.read_bytes() for p in recs.glob("*.rrd")}
    failed = [x for x in _lines(base) if not x["success"]]
    assert len(before) == 2 and failed
    run_cli("extend", base, "--max-pushes", 2, "--out", tmp_path / "ext")
    assert {p.name: p.read_bytes() for p in recs.glob("*.rrd")} == before
    reruns = sorted(p.name for p in (tmp_path / "ext" / "reruns" / "recordings").glob("*.rrd"))
    assert reruns == sorted(Path(x["recording"]).name for x in _lines(tmp_path / "ext" / "reruns"))
    assert len(reruns) == len(failed)
    for x in _lines(tmp_path / "ext"):
        assert Path(x["recording"]).is_file()


def test_read_result_recipe_reads_a_config_or_says_in_one_line_why_not(tmp_path):
    """The one reader of a result's config.toml (eval --resume, extend, report): the recipe it ran with,
    or a DataError naming the file and, where given, what cannot be done."""
    r = load_recipe(None, ["episode.max_pushes=7"])
    (tmp_path / "config.toml").write_text(recipe_to_toml(r))
    assert read_result_recipe(tmp_path).episode.max_pushes == 7
    with pytest.raises(DataError, match=r"nope.config\.toml: cannot be read .*; cannot --resume$"):
        read_result_recipe(tmp_path / "nope", "cannot --resume")
    (tmp_path / "config.toml").write_text("[plan\nnum_samples = ")
    with pytest.raises(DataError, match=r"config\.toml: unreadable \(TOMLDecodeError\)$"):
        read_result_recipe(tmp_path)
    (tmp_path / "config.toml").write_text("[plan]\nnum_samples = -3\n")
    with pytest.raises(DataError, match=r"config\.toml: unreadable \(.*num_samples.*\)"):
        read_result_recipe(tmp_path)
