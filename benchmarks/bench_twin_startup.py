"""What the finisher costs an episode in which it never engages: its twin pool built lazily (on the
first engaged push, the default) against built at the start of the episode (as before).

    python benchmarks/bench_twin_startup.py [--repeats 5] [--recipe recipes/episode.toml]

Per repeat, interleaved: construct and close a :class:`~workbench.planning.finisher.PhysicsFinisher`
for the recipe's scene (lazy: what an unengaged episode pays now), and the same with
``pool.start()`` between (eager: this process's twin scene, plus ``plan.finish_workers`` - 1 spawned
worker processes on a machine of more than one core). Prints the median wall time of each, their
ratio, and the CPU seconds the spawned workers used (they start while the episode fits its first
frames, on the same cores). Under ``workbench eval --workers N`` each episode gets a share of the
cores, on 2 cores one, so there the pool is this process's twin alone.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main() -> None:
    # imported here, not at the top: a spawned worker re-imports this file (as the CLI's twin workers
    # re-import the console script, which imports no torch), and must not pay for torch
    from workbench.planning.finisher import PhysicsFinisher
    from workbench.recipe import load_recipe

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--recipe", type=Path, default=ROOT / "recipes" / "episode.toml")
    a = ap.parse_args()
    recipe = load_recipe(a.recipe)
    pcfg = recipe.plan.for_regions(1)  # a one-region target: the finisher is on by default there
    if pcfg.finish_stray <= 0:
        raise SystemExit(f"{a.recipe}: the finisher is off (plan.finish_stray = 0); nothing to measure")
    lazy, eager, child = [], [], []
    workers = None
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        with PhysicsFinisher(recipe.sim, recipe.cameras, pcfg):
            pass
        lazy.append(time.perf_counter() - t0)
        c0, t0 = children_cpu(), time.perf_counter()
        with PhysicsFinisher(recipe.sim, recipe.cameras, pcfg) as fin:
            fin.pool.start()
            workers = fin.pool.workers
        eager.append(time.perf_counter() - t0)
        child.append(children_cpu() - c0)
    ml, me = statistics.median(lazy), statistics.median(eager)
    print(f"finisher twins: {workers} (this process's + {workers - 1} spawned), {a.repeats} repeats")
    print(f"lazy  (never engaged): median {ml * 1000:8.1f} ms wall")
    print(f"eager (built at start): median {me * 1000:8.1f} ms wall in this process, "
          f"+ {statistics.median(child):.2f} s CPU in the spawned worker(s)")
    print(f"eager / lazy wall: {me / max(ml, 1e-9):.1f}x")


if __name__ == "__main__":
    main()
