"""The planner's inner loop (one Adam step's objective, forward + backward) against the way it was
computed before 2026-12-22, on real episode states, in one run.

    python benchmarks/bench_inner_loop.py [--tasks collect redistribute split] [--seeds 0 1] [--repeats 25]
                                          [--plans 3] [--group-threads 0]

For each task and seed it fits the start and target frames as ``workbench episode`` does, builds the
default planner and times ``GradientMPC.score`` + backward on one batch of the K / 2 initial
candidates (what each of the two planner threads runs N times per plan), single-threaded,
interleaving the variants:

* **default** -- the GNN's messages in a dense (n, k) neighbour table with the edge part C e_ij
  precomputed once per plan; the one-height density kernel;
* **general density kernel** -- the fields' one-height kernel off (``one_height_kernel = False``:
  the kernel before 2026-12-22, with today's cheaper box indices);
* **GNN edge by edge** -- the message passing as a scatter-mean over the edge list, the edge part
  recomputed at every forward (the model's forward before 2026-12-22, same weights);
* **both** -- the planner's inner loop before 2026-12-22 (but for the box indices).

It prints each variant's median time, its ratio to *both*, and the largest relative difference of
its objective from the default's (float rounding only). With ``--plans P`` it also times P whole
plans per state for *default* and *both* (``--group-threads 0``: the two batches side by side, as
``workbench episode`` runs them on 2 cores; 1: one after the other, as each worker of ``workbench
eval --workers 2``) and reports the largest difference of the chosen pushes.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from bench_planner import episode_states

from workbench.dynamics.reference import EdgeByEdgeDynamics
from workbench.dynamics.train import load_checkpoint
from workbench.planning.episode import DEFAULT_CHECKPOINT
from workbench.planning.mpc import GradientMPC, frozen_parameters
from workbench.recipe import load_recipe


def planner(dynamics, recipe, n_regions, general_kernel: bool) -> GradientMPC:
    mpc = GradientMPC.for_sim(dynamics, recipe.plan.for_regions(n_regions), recipe.sim)
    for f in (mpc.field, mpc.coarse, mpc.leak):
        if f is not None:
            f.one_height_kernel = not general_kernel
    return mpc


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="+", default=["collect", "redistribute", "split"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--repeats", type=int, default=25)
    ap.add_argument("--plans", type=int, default=3)
    ap.add_argument("--group-threads", type=int, default=0,
                    help="plan.group_threads of the whole plans (0: one thread per batch, as an idle episode; "
                         "1: the batches one after the other, as each worker of `workbench eval --workers 2`)")
    args = ap.parse_args()
    model, _ = load_checkpoint(DEFAULT_CHECKPOINT)
    model.eval()
    old_gnn = EdgeByEdgeDynamics(model)
    names = ["default", "general density kernel", "GNN edge by edge", "both"]
    times = {n: [] for n in names}
    worst = {n: 0.0 for n in names}
    plan_times = {"default": [], "both": []}
    push_diff = 0.0
    for task in args.tasks:
        recipe = load_recipe(overrides=[f"task.name={task}", f"plan.group_threads={args.group_threads}"])
        states, n_regions = episode_states(task, args.seeds)
        mpcs = {"default": planner(model, recipe, n_regions, False),
                "general density kernel": planner(model, recipe, n_regions, True),
                "GNN edge by edge": planner(old_gnn, recipe, n_regions, False),
                "both": planner(old_gnn, recipe, n_regions, True)}
        for seed, z0, zt in states:
            ref = mpcs["default"]
            u0, _ = ref.sample_initial(z0, zt, torch.Generator().manual_seed(seed))
            u0 = ref.project(u0)[: max(1, len(u0) // ref.num_batches(len(u0)))]
            zK = z0.repeat(len(u0))
            steps = {}
            with torch.no_grad():
                d_t = ref.density(zt)[0]
                cost_now = float(ref.cost(z0, d_t)[0])
            for name, mpc in mpcs.items():
                with frozen_parameters(mpc.dynamics):
                    edges0 = mpc._first_step_edges(zK)
                mass0 = mpc.leak_mass(z0)

                def step(mpc=mpc, edges0=edges0, mass0=mass0):
                    u = u0.clone().requires_grad_(True)
                    c = mpc.score(zK, u, d_t, cost_now, edges0, mass0)
                    c.sum().backward()
                    return c.detach()

                steps[name] = step
            torch.set_num_threads(1)
            with frozen_parameters(model):
                base = steps["default"]()
                for name in names:
                    c = steps[name]()
                    worst[name] = max(worst[name], float((c - base).abs().max() / base.abs().max()))
                for _ in range(args.repeats):
                    for name in names:
                        t0 = time.perf_counter()
                        steps[name]()
                        times[name].append(time.perf_counter() - t0)
            for rep in range(args.plans):
                res = {}
                for name in ("default", "both"):
                    res[name] = mpcs[name].plan(z0, zt, torch.Generator().manual_seed(seed * 100 + rep))
                    plan_times[name].append(res[name].plan_s)
                push_diff = max(push_diff, float((res["default"].actions - res["both"].actions).abs().max()))
            print(f"{task} seed {seed}: {len(z0)} Gaussians, {len(u0)} candidates per batch", flush=True)
    ref_t = statistics.median(times["both"])
    print(f"\nscore + backward, one batch, 1 thread ({len(times['both'])} samples per variant):")
    for name in names:
        med = statistics.median(times[name])
        print(f"  {name:<24s} median {med * 1e3:7.1f} ms  x{med / ref_t:.3f} of 'both'  "
              f"objective vs default: max rel diff {worst[name]:.1e}")
    if args.plans:
        a, b = statistics.median(plan_times["default"]), statistics.median(plan_times["both"])
        print(f"whole plans ({len(plan_times['both'])} per variant, plan.group_threads = {args.group_threads}): default median {a:.3f} s, both {b:.3f} s, x{a / b:.3f}; "
              f"chosen pushes differ by at most {push_diff:.1e} m")


if __name__ == "__main__":
    main()
