"""A greedy simulator oracle: how far can this pusher get on a target with the planner's candidates?

    python benchmarks/bench_oracle.py --task redistribute --seeds 2 6 [--candidates 32] [--max-pushes 20]
        [--mix 0.5 0.3 0.2] [--recipe recipes/episode.toml] [--set task.pattern=ring ...] [--workers 2]

For each seed (task seed ``eval.seed_offset + s``, as `workbench eval` numbers them), at every step
it draws ``--candidates`` pushes from the MPC's own initial sampler (``GradientMPC._sample_step``
with the recipe's ``plan.init_mix``, on the true cube centres instead of Gaussians), executes every
one of them in the simulator from the current state, and then executes the one that lowers the true
task cost most: the summed distance (m) of the cube centres to the target region(s). A step where
no candidate lowers it is counted as *stuck* and skipped. It stops on success or after
``--max-pushes`` steps (stuck ones included).

This separates the two halves of a failure: with the model replaced by the simulator itself, is
the target within reach of the pusher and of the candidates the planner starts from? It is greedy
and sees only K candidates, so its failure is not a proof that the target cannot be reached, and
its success is not a bound on the MPC. It is slow: K simulated pushes per step (~1.5 s each), i.e.
~16 min per seed at K = 32 and 20 steps.
"""

from __future__ import annotations

import argparse
import time
import types
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import torch

from workbench.errors import ConfigError, PushError
from workbench.planning.mpc import GradientMPC, _split_counts
from workbench.recipe import load_recipe
from workbench.sim.scene import Scene
from workbench.sim.tasks import make_task, task_metrics


def run_seed(recipe_path: str | None, overrides: list[str], seed: int, k: int, max_pushes: int,
             mix: tuple[float, float, float] | None = None) -> dict:
    r = load_recipe(recipe_path, overrides)
    sim = r.sim
    sampler = GradientMPC.for_sim(None, r.plan, sim)
    counts = _split_counts(k, mix or r.plan.init_mix)  # the transfer / through-Gaussian / through-centroid kinds
    kinds = torch.cat([torch.full((n,), i, dtype=torch.long) for i, n in enumerate(counts)])
    gen = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    with Scene(sim, r.cameras) as scene:
        task = make_task(scene, r.task, r.eval.seed_offset + seed)
        target = types.SimpleNamespace(means=torch.tensor(task.target_positions, dtype=torch.float32))

        def task_cost(pos: np.ndarray) -> float:
            return float(task.distance(pos[:, :2]).sum())

        trace, stuck = [], 0
        for _ in range(max_pushes):
            pos, quat = scene.particle_states()
            if task_metrics(pos, task, r.task)["success"]:
                break
            means = torch.tensor(pos, dtype=torch.float32)[None].expand(k, -1, -1)
            ones = torch.ones(k, len(pos))
            u = sampler.project(sampler._sample_step(means, ones, ones.bool(), target, kinds, gen))
            best_cost, best_u = task_cost(pos), None
            for cand in u.numpy().astype(np.float64):
                scene.set_particle_states(pos, quat)
                try:
                    scene.push(cand)
                except PushError:
                    continue
                c = task_cost(scene.particle_states()[0])
                if c < best_cost:
                    best_cost, best_u = c, cand
            scene.set_particle_states(pos, quat)
            if best_u is None:
                stuck += 1
                trace.append(None)
                continue
            scene.push(best_u)
            trace.append(task_metrics(scene.particle_states()[0], task, r.task)["fraction_in_target"])
        m = task_metrics(scene.particle_states()[0], task, r.task)
    return {"seed": seed, "pattern": task.regions[0].name, "success": m["success"],
            "fraction_in_target": m["fraction_in_target"], "state_error": m["state_error"],
            "steps": len(trace), "stuck": stuck, "trace": trace, "wall_s": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--recipe", default="recipes/episode.toml")
    ap.add_argument("--task", default=None, help="task.name (default: the recipe's)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="recipe override, as the CLI's")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--candidates", type=int, default=32)
    ap.add_argument("--max-pushes", type=int, default=20)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--mix", type=float, nargs=3, default=None, help="shares of the three candidate kinds "
                    "(default: the recipe's plan.init_mix)")
    args = ap.parse_args()
    overrides = ([f"task.name={args.task}"] if args.task else []) + args.overrides
    try:
        load_recipe(args.recipe, overrides)  # fail early on a bad recipe
    except ConfigError as e:
        raise SystemExit(f"error: {e}") from None
    jobs = [(args.recipe, overrides, s, args.candidates, args.max_pushes, args.mix and tuple(args.mix))
            for s in args.seeds]
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(run_seed, *zip(*jobs)))
    for res in results:
        trace = " ".join("-" if f is None else f"{f:.2f}" for f in res["trace"])
        print(f"seed {res['seed']:>3} {res['pattern']:>8}: success {res['success']!s:5}  in target "
              f"{res['fraction_in_target']:.2f}  state error {res['state_error'] * 1000:.1f} mm  steps "
              f"{res['steps']} (stuck {res['stuck']})  {res['wall_s']:.0f} s   trace {trace}")
    ok = sum(r["success"] for r in results)
    print(f"{ok}/{len(results)} solved by the greedy oracle (K = {args.candidates}, up to {args.max_pushes} steps)")


if __name__ == "__main__":
    main()
