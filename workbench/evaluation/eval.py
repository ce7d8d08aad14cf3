"""Evaluation trials: ``workbench eval`` runs N closed-loop episodes and summarises them.

Trial ``i`` runs :func:`~workbench.planning.episode.run_episode` on the task with seed
``eval.seed_offset + i``, or ``eval.seeds[i]`` where the recipe lists the seeds (``task.seed`` of the
recipe is ignored). Outputs in ``out_dir``:

``config.toml``
    the resolved recipe (with ``episode.checkpoint`` / ``episode.policy`` as run).
``trials.jsonl``
    one JSON object per finished trial (the episode summary plus ``trial``), appended, flushed
    and fsynced as each trial finishes. ``--resume`` reads it back, drops a truncated last line
    (an interrupted write) and runs only the seeds not yet present, so an interrupted evaluation
    continued with ``--resume`` neither loses nor duplicates a trial. A directory evaluated with a
    different recipe (sim, cameras, task, splat, plan, episode, seed offset) or checkpoint is
    refused.
``summary.json``
    ``n``, success rate with its Wilson interval, mean state error with a seeded percentile
    bootstrap interval, mean fraction in target, mean pushes, mean wall time per trial, median
    planning time per push, task, policy, checkpoint id, and the ``label`` / ``sweep`` of the
    recipe's ``[eval]`` section (read by ``workbench report``).

Seeds: the evaluation seed set ``{seed_offset + i}`` (default offset 1,000,000) is disjoint from
the training data. Training data come only from ``workbench collect``, whose episode ``e`` draws
its pile and pushes from ``np.random.default_rng([collect.seed, e])``; an evaluation task draws its
pile and target from ``np.random.default_rng([seed, 7919])`` (:func:`workbench.sim.tasks.make_task`)
and the baselines' randomness from ``default_rng([seed, 104729])``. These are different seeding
streams: an evaluation pile could only repeat a training pile if a collection had
``collect.seed = seed_offset + i`` *and* an episode index of 7919 — with the default offset no
recipe in ``recipes/`` comes anywhere near (collection seeds 0 and 1, at most a few hundred episodes).

Trials run in this process (``workers = 1``) or in a spawn :class:`ProcessPoolExecutor` with one
torch thread per worker, each told its share of the CPUs (``cpus // workers``) so that the
planner's candidate batches (``plan.candidate_groups``) run one after another instead of crowding
the other workers. Results are identical either way: each trial builds a fresh simulator and
depends only on the recipe, the checkpoint and its seed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import statistics
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from workbench.data.atomic import check_writable_dir, write_text_atomic
from workbench.data.parallel import ctrl_c_ignored, init_worker, stop_pool
from workbench.errors import ConfigError, DataError, WorkbenchError
from workbench.evaluation.config import MAX_TRIALS, OUT_FIELDS
from workbench.evaluation.stats import bootstrap_mean_interval, wilson_interval
from workbench.perception.config import fit_settings
from workbench.planning.config import MODEL_POLICIES, PLANNING_POLICIES
from workbench.recipe import recipe_from_toml_text, recipe_to_dict, recipe_to_toml, save_resolved
from workbench.threads import available_cpus, set_cpu_share

TRIALS_FILE = "trials.jsonl"
SUMMARY_FILE = "summary.json"
POLICIES = ("mpc", "random", "heuristic", "sweep", "oracle")


# ---------------------------------------------------------------------------- paths and seeds


def trial_seeds(seed_offset: int, trials: int, seeds=()) -> list[int]:
    """The task seeds of an evaluation: trial i uses ``seeds[i]`` where seeds are given, else
    ``seed_offset + i``."""
    if seeds:
        return [int(s) for s in seeds]
    return [seed_offset + i for i in range(trials)]


def format_out(out: str | Path, recipe, policy: str | None = None) -> Path:
    """Fill ``{task}``, ``{policy}``, ``{label}``, ``{sweep_name}`` in an ``eval.out`` path."""
    values = {"task": recipe.task.name, "policy": policy or recipe.episode.policy, "label": recipe.eval.label,
              "sweep_name": recipe.eval.sweep_name}
    try:
        return Path(str(out).format(**values))
    except (KeyError, IndexError, ValueError) as e:
        raise ConfigError(f"eval.out {str(out)!r}: bad placeholder ({e}); known: {', '.join(OUT_FIELDS)}") from None


def trial_record_path(record_dir: str | Path, task: str, trial: int, seed: int) -> Path:
    return Path(record_dir) / f"{task}-trial{trial:04d}-seed{seed}.rrd"


# ---------------------------------------------------------------------------- trials.jsonl


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def read_trials(path: Path) -> tuple[list[dict], bool]:
    """Read ``trials.jsonl``: ``(records, needs_rewrite)``.

    A last line that is not valid JSON (a write cut short) is dropped, as are blank lines and
    repeated seeds (the first record of a seed wins); ``needs_rewrite`` says whether anything
    was dropped. A malformed line before the last raises :class:`DataError`.
    """
    if not path.exists():
        return [], False
    lines = path.read_bytes().split(b"\n")
    tail = bool(lines[-1].strip())  # bytes after the last newline: an unfinished line
    dropped = tail
    lines = lines[:-1]
    records, seeds = [], set()
    for j, raw in enumerate(lines):
        if not raw.strip():
            dropped = True
            continue
        try:
            rec = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError):
            if j == len(lines) - 1 and not tail:  # the write cut short, though its newline got out
                dropped = True
                continue
            raise DataError(f"{path}: line {j + 1} is not JSON (mend or delete that line)") from None
        if not isinstance(rec, dict) or not isinstance(rec.get("seed"), int):
            raise DataError(f"{path}: line {j + 1} is not a trial record (no integer 'seed')")
        if rec["seed"] in seeds:
            dropped = True
            continue
        seeds.add(rec["seed"])
        records.append(rec)
    return records, dropped


def _rewrite_trials(path: Path, records: list[dict]) -> None:
    write_text_atomic(path, "".join(json.dumps(r, default=_json_default) + "\n" for r in records))


# ---------------------------------------------------------------------------- resume check


def _signature(recipe) -> dict:
    """The parts of a recipe that change what a trial does (not where it is written or how fast)."""
    from workbench.planning.config import HOLE_FIELDS
    from workbench.planning.episode import checkpoint_field
    from workbench.sim.tasks import num_target_regions, target_may_have_hole

    d = recipe_to_dict(recipe)
    # the [plan] the episodes run with: retry rounds that do not apply to this task's target are not part of it
    d["plan"] = recipe_to_dict(recipe.plan.for_regions(num_target_regions(recipe.task)))
    d["plan"].pop("group_threads", None)  # where the candidate batches run never changes a result
    d["plan"].pop("finish_workers", None)  # nor where the finisher's candidates are simulated
    d["plan"].pop("retry_max_regions", None)  # for_regions has applied it: retry_rounds holds its effect
    d["plan"].pop("finish_max_regions", None)  # and finish_stray this one's
    if not target_may_have_hole(recipe.task):  # no target of this task has a hole: finish_stray_hole never acts
        for k in (*HOLE_FIELDS, "finish_hole_weight", "hole_max_push_length"):
            d["plan"].pop(k, None)
    if not d["plan"].get("hole_max_push_length"):  # without the ring's push cap its gate means nothing
        d["plan"].pop("hole_cap_stray", None)
    if not d["plan"].get("finish_stray"):  # without the finisher its settings mean nothing
        for k in [k for k in d["plan"] if k.startswith("finish_")]:
            d["plan"].pop(k)
    if not d["plan"].get("init_nudge"):  # where nudges go means nothing when there are none
        d["plan"].pop("init_nudge_where", None)
    return {
        "sim": d["sim"],
        "cameras": d["cameras"],
        "task": {k: v for k, v in d["task"].items() if k != "seed"},
        "splat": fit_settings(d["splat"]),
        # the baselines do not plan: their trials do not depend on [plan]
        "plan": d["plan"] if d["episode"]["policy"] in PLANNING_POLICIES else None,
        "episode": {k: (checkpoint_field(v) if k == "checkpoint" else v)
                    for k, v in d["episode"].items() if k not in ("summary", "transitions_dir")},
        "eval": {"seed_offset": d["eval"]["seed_offset"]},
    }


def setting_hashes(recipe) -> dict:
    """Short hashes of the [plan] and [splat] a trial depends on (``plan_sha`` is None for a policy
    that does not plan). The report recomputes them from each result's ``config.toml``, so that a
    field added after a result was made (read back at the default that reproduces it, or migrated)
    does not make the same experiment look like another one."""
    sig = _signature(recipe)
    return {"plan_sha": _short_hash(sig["plan"]) if sig["plan"] is not None else None,
            "splat_sha": _short_hash(sig["splat"])}


def _short_hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:10]


def _first_difference(a, b, where: str = "") -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                return _first_difference(a.get(k), b.get(k), f"{where}.{k}" if where else k)
    return f"{where}: {a!r} then, {b!r} now"


def read_result_recipe(d: str | Path, consequence: str = ""):
    """The resolved recipe that the result directory ``d`` ran with (its ``config.toml``, read with the
    migrations of older schemas). Missing or unreadable: a one-line :class:`DataError` naming the file,
    followed by ``consequence`` where given (e.g. "cannot --resume")."""
    p = Path(d) / "config.toml"
    tail = f"; {consequence}" if consequence else ""
    try:
        return recipe_from_toml_text(p.read_text(), str(p))
    except OSError as e:
        raise DataError(f"{p}: cannot be read ({e.strerror or type(e).__name__}){tail}") from None
    except WorkbenchError as e:
        raise DataError(f"{p}: unreadable ({e}){tail}") from None
    except Exception as e:  # noqa: BLE001  (malformed TOML)
        raise DataError(f"{p}: unreadable ({type(e).__name__}){tail}") from None


def _check_resumable(out: Path, recipe, records: list[dict], ckpt_id) -> None:
    if (out / "config.toml").is_file():
        old = read_result_recipe(out, "cannot --resume")
        a, b = _signature(old), _signature(recipe)
        if a != b:
            raise DataError(f"{out} was evaluated with a different recipe ({_first_difference(a, b)}); "
                            f"cannot --resume it with this one")
    for r in records:
        if "error" in r:
            continue
        if r.get("checkpoint") != ckpt_id or r.get("policy", recipe.episode.policy) != recipe.episode.policy:
            raise DataError(f"{out}: trial seed {r['seed']} ran policy {r.get('policy')!r} with checkpoint "
                            f"{r.get('checkpoint')!r}, not {recipe.episode.policy!r} with {ckpt_id!r}; "
                            f"cannot --resume")


# ---------------------------------------------------------------------------- one trial


def _init_worker(cpu_share: int, parent_pid: int) -> None:
    init_worker(parent_pid)  # the parent owns Ctrl-C and stops the pool
    import torch

    torch.set_num_threads(1)
    set_cpu_share(cpu_share)  # the planner's candidate batches then share the CPUs with the other workers


def run_trial(recipe_toml: str, trial: int, seed: int, record_path: str | None = None) -> dict:
    """Run trial ``trial`` (task seed ``seed``) of a recipe given as TOML text; returns its record.

    A :class:`WorkbenchError` inside the episode becomes a record with ``error`` (counted in the
    summary's ``errors``, not in the statistics) so that one bad seed cannot stall a sweep."""
    from workbench.planning.episode import run_episode
    from workbench.recording.layout import Recorder
    from workbench.sim.cameras import make_rig

    recipe = recipe_from_toml_text(recipe_toml)
    recipe = dataclasses.replace(recipe, task=dataclasses.replace(recipe.task, seed=seed))
    ckpt = recipe.episode.checkpoint or None
    t0 = time.perf_counter()
    try:
        if record_path:
            with Recorder(record_path, "episode", recipe.record,
                          name=f"eval {recipe.task.name} trial {trial} seed {seed}",
                          cameras=make_rig(recipe.cameras, recipe.sim), recipe=recipe) as rec:
                s = run_episode(recipe, ckpt, recorder=rec, progress=False, policy=recipe.episode.policy)
        else:
            s = run_episode(recipe, ckpt, recorder=None, progress=False, policy=recipe.episode.policy)
    except WorkbenchError as e:
        s = {"task": recipe.task.name, "seed": seed, "policy": recipe.episode.policy,
             "error": f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}",
             "wall_s": time.perf_counter() - t0}
    out = {"trial": trial, **s}
    if record_path:
        out["recording"] = str(record_path)
    return json.loads(json.dumps(out, default=_json_default))  # plain JSON types, whatever the process


# ---------------------------------------------------------------------------- summary


def _mean(xs) -> float | None:
    return float(np.mean(xs)) if len(xs) else None


def _readings_mean(ok: list[dict], key: str) -> dict | None:
    """The mean of each reading in the trials' ``key`` dicts (``state_error_readings``,
    ``state_error_gaussians``, ``state_error_fit``); None unless every trial records them (older
    trials do not; an interrupted episode has no ``state_error_gaussians``)."""
    if not ok or not all(r.get(key) is not None for r in ok):
        return None
    return {k: _mean([float(r[key][k]) for r in ok]) for k in ok[0][key]}


def summarize(records: list[dict], recipe, ckpt_id, trials: int, extra: dict | None = None) -> dict:
    """Summary statistics of the trial records of one evaluation (``records`` sorted by seed)."""
    cfg = recipe.eval
    ok = [r for r in records if "error" not in r]
    n = len(ok)
    k = sum(bool(r["success"]) for r in ok)
    errs = [float(r["state_error"]) for r in ok]
    plan = [float(p) for r in ok for p in r.get("plan_s", [])]
    s = {
        "task": recipe.task.name,
        "policy": recipe.episode.policy,
        "policy_seed": recipe.episode.policy_seed,  # 0: the stream of the committed rows
        "checkpoint": ckpt_id,
        "label": cfg.label,
        "sweep": {"name": cfg.sweep_name, "value": cfg.sweep_value} if cfg.sweep_name else None,
        "n": n,
        "trials": trials,
        "complete": len(records) == trials,
        "errors": [r["seed"] for r in records if "error" in r],
        "successes": k,
        "success_rate": k / n if n else None,
        "success_ci": list(wilson_interval(k, n, cfg.confidence)) if n else None,
        "state_error_mean": _mean(errs),
        "state_error_ci": list(bootstrap_mean_interval(errs, cfg.confidence, cfg.bootstrap_samples,
                                                       cfg.bootstrap_seed)) if n else None,
        "state_error_median": float(np.median(errs)) if n else None,
        "fraction_in_target_mean": _mean([float(r["fraction_in_target"]) for r in ok]),
        "steps_mean": _mean([float(r["steps"]) for r in ok]),
        # pushes that truly moved no particle (trials recorded before 2026-12-16 do not say: None)
        "pushes_moving_nothing": (sum(int(r["pushes_moving_nothing"]) for r in ok)
                                  if ok and all("pushes_moving_nothing" in r for r in ok) else None),
        # the mean state error under each reading of sim.tasks.CHAMFER_READINGS (trials recorded
        # before 2026-12-25 do not hold them: None unless every trial does)
        "state_error_readings_mean": _readings_mean(ok, "state_error_readings"),
        # the same on the Gaussians: a cold fit of the last frame, and the planner's last (warm) fit,
        # against the target's fit (trials before the fiftieth session: None)
        "state_error_gaussians_mean": _readings_mean(ok, "state_error_gaussians"),
        "state_error_fit_mean": _readings_mean(ok, "state_error_fit"),
        "pushes": sum(int(r["steps"]) for r in ok),
        "time_per_trial_s": _mean([float(r["wall_s"]) for r in ok]),
        "plan_s_median": float(statistics.median(plan)) if plan else None,
        "confidence": cfg.confidence,
        "intervals": {"success": "wilson", "state_error": "percentile bootstrap of the mean",
                      "bootstrap_samples": cfg.bootstrap_samples, "bootstrap_seed": cfg.bootstrap_seed},
        "seed_offset": cfg.seed_offset,
        "seeds": [r["seed"] for r in records],
        "setting": {"num_views": recipe.cameras.num_views, "num_particles": recipe.sim.num_particles,
                    "particle_shape": recipe.sim.particle_shape, "max_pushes": recipe.episode.max_pushes,
                    "plan_K": recipe.plan.num_samples, "plan_N": recipe.plan.num_iters,
                    # what else a trial depends on, so that results are only compared like with like
                    **setting_hashes(recipe)},
    }
    if extra:
        s.update(extra)
    return s


# ---------------------------------------------------------------------------- evaluate


def _resolve_checkpoint(checkpoint, policy: str, sim) -> tuple[str, str | None, dict]:
    """(path recorded in config.toml, checkpoint id, model config) — loaded once to fail early. The
    ``sweep`` policy's "checkpoint" is its analytic model (its id names the blade it models)."""
    if policy == "sweep":
        from workbench.dynamics.analytic import SweepDynamics

        return "", SweepDynamics.for_sim(sim).describe(), {}
    if policy not in MODEL_POLICIES:
        return "", None, {}
    from workbench.dynamics.train import load_checkpoint
    from workbench.planning.episode import DEFAULT_CHECKPOINT, checkpoint_field, checkpoint_id

    checkpoint = checkpoint_field(checkpoint)  # '' for the shipped one: config.toml runs from any clone
    ckpt = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
    if not ckpt.exists():
        what = "the checkpoint shipped with the package" if not checkpoint else "checkpoint"
        raise DataError(f"{what} not found: {ckpt}")
    _, meta = load_checkpoint(ckpt)
    # the id every trial record carries (run_episode): name + hash of the weights, so that a
    # --resume with re-trained weights under the same name is refused
    return checkpoint, checkpoint_id(ckpt), dict(meta.get("model_config") or {})


def evaluate(recipe, checkpoint=None, policy: str = "mpc", out_dir=None, trials: int | None = None,
             workers: int | None = None, resume: bool | None = None, record_dir=None,
             progress: bool = True) -> dict:
    """Run (or resume) ``trials`` episodes of ``recipe.task.name``; write and return the summary.

    Arguments left ``None`` come from ``recipe.eval`` (``out``, ``trials``, ``workers``, ``resume``,
    ``record_dir``). ``checkpoint`` (``None`` = the packaged checkpoint) is used only by ``mpc``.
    """
    from tqdm import tqdm

    if policy not in POLICIES:
        raise ConfigError(f"policy {policy!r} is not one of {', '.join(POLICIES)}")
    ev = recipe.eval
    trials = ev.trials if trials is None else int(trials)
    if ev.seeds:
        trials = len(ev.seeds)  # an explicit seed list sets the number of trials
    workers = ev.workers if workers is None else int(workers)
    resume = ev.resume if resume is None else bool(resume)
    record_dir = (ev.record_dir or None) if record_dir is None else (str(record_dir) or None)
    if not 1 <= trials <= MAX_TRIALS or workers < 1:
        raise ConfigError(f"need 1 <= trials <= {MAX_TRIALS} and workers >= 1, got {trials} and {workers}")
    ckpt_path, ckpt_id, model_cfg = _resolve_checkpoint(checkpoint, policy, recipe.sim)
    out = format_out(out_dir if out_dir is not None else ev.out, recipe, policy)
    recipe = dataclasses.replace(
        recipe,
        episode=dataclasses.replace(recipe.episode, checkpoint=ckpt_path, policy=policy),
        eval=dataclasses.replace(ev, out=str(out), trials=trials, workers=workers, resume=resume,
                                 record_dir=str(record_dir or "")))

    trials_path = out / TRIALS_FILE
    if out.exists() and not out.is_dir():
        raise DataError(f"eval output {out} is a file, not a directory")
    if not resume and (trials_path.exists() or (out / SUMMARY_FILE).exists()):
        raise DataError(f"{out} already holds an evaluation; pass --resume to continue it or pick another --out")
    records, dirty = read_trials(trials_path)
    if resume:
        _check_resumable(out, recipe, records, ckpt_id)
    check_writable_dir(out, "eval output")
    if record_dir:
        check_writable_dir(record_dir, "record directory")  # before anything is written
    out.mkdir(parents=True, exist_ok=True)
    if dirty:
        _rewrite_trials(trials_path, records)
    save_resolved(recipe, out)

    seeds = trial_seeds(recipe.eval.seed_offset, trials, recipe.eval.seeds)
    wanted = set(seeds)
    done = {r["seed"]: r for r in records if r["seed"] in wanted}
    todo = [(i, s) for i, s in enumerate(seeds) if s not in done]
    text = recipe_to_toml(recipe)

    def rec_path(i, s):
        return str(trial_record_path(record_dir, recipe.task.name, i, s)) if record_dir else None

    extra = {"model_config": model_cfg} if model_cfg else {}
    bar = tqdm(total=trials, initial=len(done), desc=f"eval {recipe.task.name} ({policy})", unit="trial",
               disable=not progress)
    wall0 = time.perf_counter()
    fh = open(trials_path, "a")

    ran = []

    def finished(r: dict) -> None:
        ran.append(r["seed"])
        fh.write(json.dumps(r, default=_json_default) + "\n")
        fh.flush()
        os.fsync(fh.fileno())
        done[r["seed"]] = r
        ok = [x for x in done.values() if "error" not in x]
        bar.set_postfix(success=f"{sum(bool(x['success']) for x in ok)}/{len(ok)}", refresh=False)
        bar.update(1)

    try:
        if workers == 1 or len(todo) <= 1:
            for i, s in todo:
                finished(run_trial(text, i, s, rec_path(i, s)))
        else:
            nproc = min(workers, len(todo))
            ex = ProcessPoolExecutor(max_workers=nproc, mp_context=get_context("spawn"), initializer=_init_worker,
                                     initargs=(max(1, available_cpus() // nproc), os.getpid()))
            with ctrl_c_ignored():  # the pool starts its processes as the trials are submitted
                futs = [ex.submit(run_trial, text, i, s, rec_path(i, s)) for i, s in todo]
            try:
                for f in as_completed(futs):
                    finished(f.result())
            except BaseException:
                # stop now: pending trials are cancelled, running ones killed (redone by --resume)
                stop_pool(ex, futs)
                if record_dir:
                    # a killed worker cannot close its recording: drop the footer-less partial files
                    # of the trials that did not finish (--resume redoes them)
                    from workbench.recording.layout import partial_path

                    with ctrl_c_ignored():
                        for i, s in todo:
                            if s not in done:
                                partial_path(rec_path(i, s)).unlink(missing_ok=True)
                raise
            ex.shutdown(wait=True)
    finally:
        fh.close()
        bar.close()
        ordered = [done[s] for s in seeds if s in done]
        run = {"wall_s_this_run": time.perf_counter() - wall0, "workers": workers}
        if not ran and (out / SUMMARY_FILE).is_file():
            # nothing ran this time (a --resume that only re-summarises): keep how the trials were run
            try:
                prev = json.loads((out / SUMMARY_FILE).read_text())
                run = {k: prev[k] for k in run if k in prev} or run
            except (OSError, ValueError):
                pass
        if recipe.episode.transitions_dir and Path(recipe.episode.transitions_dir).is_dir():
            # the workers wrote their episodes side by side: one manifest listing all of them
            from workbench.planning.transitions import write_transitions_manifest

            write_transitions_manifest(recipe.episode.transitions_dir)
        summary = summarize(ordered, recipe, ckpt_id, trials, extra={"out": str(out), **run, **extra})
        write_text_atomic(out / SUMMARY_FILE, json.dumps(summary, indent=2, default=_json_default) + "\n")
    return summary
