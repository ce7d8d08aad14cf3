"""The end game of failed episodes: continue near misses for a few more pushes per planner setting.

    python benchmarks/bench_endgame.py results/main/mpc-split [--pushes 5] [--max-distance 0.01]
                                       [--seeds 1000008 1000011 ...] [--set plan.leak_weight=1 ...]
                                       [--no-control] [--warm]

Most failed trials end with a few cubes just outside the target (`outside` in trials.jsonl). This
picks the failed trials of a result directory whose every left-out particle lies within
``--max-distance`` of the target, replays their logged pushes in the simulator (bit-identical:
the check against the logged metrics is printed) to their end state, and from that same state
continues each for up to ``--pushes`` more pushes under the directory's own recipe and under each
``--set`` variant (a fresh scene set to the end state and a fresh fit of it, the same planner seed
per trial); a variant that sets ``episode.checkpoint`` plans with that model, one that sets
``episode.policy=sweep`` with the analytic sweep model. It prints, per
setting, how many trials reach success, the mean state error at the end and the median plan time,
next to the first setting. The directory's own recipe is the control: it says what more pushes
alone would do. ``--warm`` runs every setting a second time from the episode's own last fit (the
replayed chain of warm-started fits; the line says whether its density cost matches the log) instead
of the fresh cold fit, which tells whether the drift of warm fits (docs/results.md) is what keeps the
near misses out. Not a substitute for whole episodes: it measures the end game only.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from workbench.dynamics.analytic import SweepDynamics
from workbench.dynamics.train import load_checkpoint
from workbench.perception.fitting import fit_frame, warm_start
from workbench.planning.episode import DEFAULT_CHECKPOINT, clip_push
from workbench.planning.mpc import GradientMPC
from workbench.recipe import load_recipe
from workbench.sim.scene import Scene
from workbench.sim.tasks import make_task, task_metrics


def fitted_target(recipe, seed: int):
    """(task, Z_target) of task seed ``seed``: the task built in a fresh scene and its target
    observation fitted exactly as the episode does (cold, background given); no pushes."""
    sim = recipe.sim
    recipe.task.seed = seed
    with Scene(sim, recipe.cameras) as scene:
        task = make_task(scene, recipe.task, seed)
        bg = scene.render_background()
        zt, _ = fit_frame(task.target_obs.rgb, task.target_obs.depth, scene.cameras, recipe.splat, sim.workspace,
                          background=(bg.rgb, bg.depth))
    return task, zt


def replay(recipe, trial: dict, after_push=None, fits: bool = False):
    """The scene and task after the trial's logged pushes. The episode's renders are repeated in its
    order: without them the replay does not reproduce the logged end state. ``after_push(scene, task)``
    is called after every push (e.g. to trace the state). With ``fits`` the episode's chain of fits
    is repeated too (cold on frame 0, then warm-started as in ``run_episode``) and its last fit is
    returned as a third value: the state the planner of the episode saw at its end."""
    scene = Scene(recipe.sim, recipe.cameras)
    task = make_task(scene, recipe.task, trial["seed"])
    bg = scene.render_background()
    obs = scene.render()
    fit = lambda o, frame, prev: fit_frame(o.rgb, o.depth, scene.cameras, recipe.splat,  # noqa: E731
                                           recipe.sim.workspace, background=(bg.rgb, bg.depth),
                                           init=warm_start(recipe.splat, frame, prev))[0]
    z = fit(obs, 0, None) if fits else None
    for i, e in enumerate(trial["log"]):
        scene.push(np.asarray(e["push"], dtype=np.float64))
        obs = scene.render()
        if fits:
            z = fit(obs, i + 1, z)
        if after_push is not None:
            after_push(scene, task)
    return (scene, task, z) if fits else (scene, task)


def cold_fit_end_state(recipe, trial: dict, target: bool = True):
    """(Z, Z_target, true positions, true quaternions) at a trial's logged end: the replayed end state
    and (with ``target``, else None) the task's target, each fitted cold with the background given
    (the finisher benchmarks' perceived state; not the episode's warm-started chain --
    ``replay(fits=True)`` gives that)."""
    scene, task = replay(recipe, trial)
    try:
        bg, obs = scene.render_background(), scene.render()
        fit = lambda o: fit_frame(o.rgb, o.depth, scene.cameras, recipe.splat, recipe.sim.workspace,  # noqa: E731
                                  background=(bg.rgb, bg.depth))[0]
        z, zt = fit(obs), (fit(task.target_obs) if target else None)
        pos, quat = scene.particle_states()
    finally:
        scene.close()
    return z, zt, pos, quat


def continue_trial(recipe, model, end_state, seed: int, pushes: int, plan_seed: int, z_start=None) -> dict:
    """From ``end_state`` (positions, quaternions) in a fresh scene of the trial's task: fit the
    target and the state (or start from ``z_start``, e.g. the episode's own warm-started fit of it),
    then plan and push until success or ``pushes`` pushes; the fits that follow are warm-started."""
    sim = recipe.sim
    with Scene(sim, recipe.cameras) as scene:
        task = make_task(scene, recipe.task, seed)
        bg = scene.render_background()
        fit = lambda o, init=None: fit_frame(o.rgb, o.depth, scene.cameras, recipe.splat,  # noqa: E731
                                             sim.workspace, background=(bg.rgb, bg.depth), init=init)[0]
        zt = fit(task.target_obs)
        scene.set_particle_states(*end_state)
        obs = scene.render()
        z = fit(obs) if z_start is None else z_start
        planner = GradientMPC.for_sim(model, recipe.plan.for_regions(len(task.regions)), sim)
        gen = torch.Generator().manual_seed(plan_seed)
        with torch.no_grad():  # the density cost of the starting state (as the episode logs it)
            cost0 = float(planner.cost(z, planner.density(zt).reshape(-1)).reshape(-1)[0])
        m = task_metrics(scene.particle_states()[0], task, recipe.task)
        plan_s, n = [], 0
        while not m["success"] and n < pushes:
            p = planner.plan(z, zt, gen)
            plan_s.append(p.plan_s)
            scene.push(clip_push(p.action, sim))
            z = fit(scene.render(), init=z)
            m = task_metrics(scene.particle_states()[0], task, recipe.task)
            n += 1
    return {"success": m["success"], "pushes": n, "cost0": cost0, "state_error": m["state_error"],
            "fraction_in_target": m["fraction_in_target"], "plan_s": plan_s}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("results", type=Path, nargs="?", default=Path("results/main/mpc-split"),
                    help="a result directory of workbench eval (trials.jsonl, config.toml); default: the split row")
    ap.add_argument("--pushes", type=int, default=5, help="extra pushes per trial at most")
    ap.add_argument("--max-distance", type=float, default=0.01,
                    help="near miss: every left-out particle within this distance (m) of the target")
    ap.add_argument("--seeds", type=int, nargs="*", default=None, help="these failed trials instead")
    ap.add_argument("--plan-seed-offset", type=int, default=17,
                    help="the planner's generator seed is the trial's seed plus this (not the episode's own)")
    ap.add_argument("--set", dest="sets", action="append", default=[],
                    help="a planner variant: comma-separated section.field=value overrides (repeatable)")
    ap.add_argument("--no-control", action="store_true", help="skip the directory's own recipe (run only the --set variants)")
    ap.add_argument("--warm", action="store_true",
                    help="also continue every setting from the episode's own last fit (its chain of warm-started "
                         "fits, replayed) instead of a fresh cold fit: does the drift of the warm fits matter?")
    args = ap.parse_args()
    trials = [json.loads(line) for line in (args.results / "trials.jsonl").read_text().splitlines() if line.strip()]
    failed = [t for t in trials if not t["success"] and "error" not in t]
    if args.seeds:
        picked = [t for t in failed if t["seed"] in set(args.seeds)]
    else:
        picked = [t for t in failed if t["outside"] and max(o["distance"] for o in t["outside"]) <= args.max_distance]
    variants = [("recipe of the results", [])] + [(s, s.split(",")) for s in args.sets]
    recipes = [load_recipe(args.results / "config.toml", ov) for _, ov in variants]
    if args.no_control:  # the directory's own recipe was measured before: only the variants
        variants, recipes = variants[1:], recipes[1:]
        if not variants:
            ap.error("--no-control needs at least one --set variant")
    ckpts = [Path(r.episode.checkpoint) if r.episode.checkpoint else DEFAULT_CHECKPOINT for r in recipes]
    models = {c: load_checkpoint(c)[0].eval() for c in set(ckpts)}  # each variant plans with its own model
    # a variant with episode.policy = "sweep" plans with the analytic model instead
    model_of = [SweepDynamics.for_sim(r.sim) if r.episode.policy == "sweep" else models[c] for r, c in zip(recipes, ckpts)]
    print(f"{args.results}: {len(picked)} of {len(failed)} failed trials "
          f"({'given seeds' if args.seeds else f'all left-out particles within {args.max_distance * 1000:.0f} mm'}), "
          f"up to {args.pushes} more pushes each", flush=True)
    # with --warm every setting runs twice: from a fresh cold fit, then from the episode's own last fit
    out = {n: [] for name, _ in variants for n in ((name, name + " (episode's warm fit)") if args.warm else (name,))}
    for t in picked:
        t0 = time.perf_counter()
        for r in recipes:
            r.task.seed = t["seed"]
        scene, task, z_ep = replay(recipes[0], t, fits=True) if args.warm else (*replay(recipes[0], t), None)
        try:
            end = scene.particle_states()
            m = task_metrics(end[0], task, recipes[0].task)
        finally:
            scene.close()
        same = abs(m["state_error"] - t["state_error"]) < 1e-9
        row = []
        for (name, _), r, model in zip(variants, recipes, model_of):
            res = continue_trial(r, model, end, t["seed"], args.pushes, t["seed"] + args.plan_seed_offset)
            out[name].append(res)
            row.append(f"{'ok' if res['success'] else '--'} {res['pushes']}")
            if args.warm:
                res = continue_trial(r, model, end, t["seed"], args.pushes, t["seed"] + args.plan_seed_offset,
                                     z_start=z_ep)
                out[name + " (episode's warm fit)"].append(res)
                same_fit = abs(res["cost0"] - t["log"][-1]["cost_after"]) <= 1e-4 * abs(t["log"][-1]["cost_after"])
                row.append(f"warm{'' if same_fit else ' (fit DIFFERS from the log)'} "
                           f"{'ok' if res['success'] else '--'} {res['pushes']}")
        print(f"  seed {t['seed']}: replay {'matches the log' if same else 'DIFFERS from the log'}, "
              f"{len(t['outside'])} left out; " + " | ".join(row) + f"  ({time.perf_counter() - t0:.0f} s)", flush=True)
    if not picked:
        return
    base = max(sum(r["success"] for r in out[variants[0][0]]), 1)
    print(f"\n{'setting':64s} {'success':>8s} {'pushes':>7s} {'SE mm':>6s} {'plan s':>7s}  success vs first")
    for name, rs in out.items():
        k = sum(r["success"] for r in rs)
        ps = [s for r in rs for s in r["plan_s"]]
        print(f"{name[:64]:64s} {k:4d}/{len(rs):<3d} {np.mean([r['pushes'] for r in rs]):7.1f} "
              f"{1000 * np.mean([r['state_error'] for r in rs]):6.1f} "
              f"{statistics.median(ps) if ps else float('nan'):7.2f}  x{k / base:.1f}")


if __name__ == "__main__":
    main()
