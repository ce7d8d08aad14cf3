"""Replanning time of the gradient MPC on real episode states, per planner setting, in one run.

    python benchmarks/bench_planner.py [--task split] [--seeds 0 1 2] [--repeats 3]
                                       [--set plan.coarse_scale=0.04 --set plan.num_iters=15 ...]

For each seed it builds the task in the simulator and fits the start and target frames exactly as
``workbench episode`` does, then times ``GradientMPC.plan`` with the shipped checkpoint under the
default [plan] recipe and under each ``--set`` variant (every variant on the same states, the same
process, interleaved; by default: the K candidates as one batch, the planner before 2026-12-16; the
two batches run one after the other; a 4-sigma fine field), plus the default recipe run the way the
planner ran before 2026-12-15 (but in the default's batches): the
model's weights trainable (autograd then also builds the weight gradients) and the graph of Z_0
rebuilt at every forward pass (a plain callable cannot take the prebuilt one). It prints the
median plan time per setting, its split (initial samples / Adam steps / chosen rollout) and the
ratio to the first setting. Run it on an idle machine: the planner runs its ``plan.candidate_groups``
(2) batches on as many threads, each with ``plan.threads`` (1) torch thread.
"""

from __future__ import annotations

import argparse
import statistics

import torch

from workbench.dynamics.train import load_checkpoint
from workbench.perception.fitting import fit_frame
from workbench.planning.episode import DEFAULT_CHECKPOINT
from workbench.planning.mpc import GradientMPC
from workbench.recipe import load_recipe
from workbench.sim.scene import Scene
from workbench.sim.tasks import make_task


def episode_states(task_name: str, seeds: list[int]):
    """[(seed, Z_0, Z_target)] of each seed's task, fitted exactly as ``workbench episode`` fits
    them, and the task's number of target regions (the same for every seed of a task)."""
    states, n_regions = [], 1
    for seed in seeds:
        recipe = load_recipe(overrides=[f"task.name={task_name}", f"task.seed={seed}"])
        with Scene(recipe.sim, recipe.cameras) as scene:
            task = make_task(scene, recipe.task, seed)
            bg = scene.render_background()
            zt, _ = fit_frame(task.target_obs.rgb, task.target_obs.depth, scene.cameras, recipe.splat,
                              recipe.sim.workspace, background=(bg.rgb, bg.depth))
            obs = scene.render()
            z0, _ = fit_frame(obs.rgb, obs.depth, scene.cameras, recipe.splat, recipe.sim.workspace,
                              background=(bg.rgb, bg.depth))
        states.append((seed, z0, zt))
        n_regions = len(task.regions)
    return states, n_regions


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="split")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--set", dest="sets", action="append", default=None,
                    help="a planner variant: one or more comma-separated section.field=value overrides "
                         "(default variants: plan.candidate_groups=1, plan.group_threads=1, "
                         "plan.density_cutoff_sigmas=4)")
    args = ap.parse_args()
    sets = args.sets if args.sets is not None else ["plan.candidate_groups=1", "plan.group_threads=1",
                                                    "plan.density_cutoff_sigmas=4"]
    variants = [("default", [])] + [(s, s.split(",")) for s in sets]
    model, _ = load_checkpoint(DEFAULT_CHECKPOINT)
    model.eval()
    states, n_regions = episode_states(args.task, args.seeds)
    planners = []
    for name, ov in variants:
        r = load_recipe(overrides=[f"task.name={args.task}", *ov])
        planners.append((name, GradientMPC.for_sim(model, r.plan.for_regions(n_regions), r.sim)))
    r = load_recipe(overrides=[f"task.name={args.task}"])
    trainable = GradientMPC.for_sim(lambda z, u: model(z, u), r.plan.for_regions(n_regions), r.sim)
    planners.append(("default, trainable weights, graph per step", trainable))
    times = {name: [] for name, _ in planners}
    parts = {name: [] for name, _ in planners}
    for seed, z0, zt in states:
        for name, mpc in planners:  # warm-up (first call builds caches)
            mpc.plan(z0, zt, torch.Generator().manual_seed(seed))
        for rep in range(args.repeats):
            for name, mpc in planners:
                res = mpc.plan(z0, zt, torch.Generator().manual_seed(seed * 100 + rep))
                times[name].append(res.plan_s)
                parts[name].append(res.timings)
    c = planners[0][1].cfg
    print(f"task {args.task}, seeds {args.seeds}, {args.repeats} plans per seed and setting; "
          f"K={c.num_samples} N={c.num_iters} T={c.horizon} in {c.candidate_groups} batch(es) on "
          f"{planners[0][1].group_threads(c.candidate_groups)} thread(s), {c.threads} torch thread(s) each")
    base = statistics.median(times[planners[0][0]])
    for name, _ in planners:
        med = statistics.median(times[name])
        split = {k: statistics.median(p[k] for p in parts[name]) for k in parts[name][0]}
        print(f"{name:<40s} median {med:6.3f} s  (init {split['init_s']:.3f}, optimise {split['optimise_s']:.3f}, "
              f"rollout {split['rollout_s']:.3f})  x{med / base:.2f} of default")


if __name__ == "__main__":
    main()
