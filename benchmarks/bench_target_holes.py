"""Which targets have a hole: the planner's hole finder on every trial's fitted target.

    python benchmarks/bench_target_holes.py results/main/mpc-collect results/main/mpc-split [--seeds S ...]

``plan.hole_weight`` and ``plan.init_nudge_where = "holes"`` act only on targets with a hole
(:meth:`workbench.planning.mpc.GradientMPC.target_has_hole`: leak-grid columns outside the
target's closed support that no chain of such columns joins to the grid's edge). On every other
target the planner draws the same samples and computes the same cost as with both off, so a result
row made without them holds for them too -- on the targets this benchmark finds without a hole.

For each result directory of ``workbench eval`` (its ``config.toml``: task, cameras, fitting and
planner settings), every trial's task is built in the simulator and its target observation fitted
exactly as the episode does (no pushes: about 7 s per seed with two runs side by side on 2 cores), and the hole finder runs on
it. Prints per directory and target layout (the trials' ``regions``) how many targets have a hole,
and the seeds of those that do. Trials made since the episode summary records ``target_hole``
are checked against it.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_endgame import fitted_target  # noqa: E402

from workbench.dynamics.analytic import SweepDynamics  # noqa: E402
from workbench.planning.mpc import GradientMPC  # noqa: E402
from workbench.recipe import load_recipe  # noqa: E402


def target_has_hole(recipe, seed: int) -> tuple[bool, str]:
    """(whether the fitted target of task seed ``seed`` has a hole, its layout's region names)."""
    sim = recipe.sim
    task, zt = fitted_target(recipe, seed)
    names = "+".join(r.name for r in task.regions)
    # the planner's hole finder needs only its leak grid's settings; any dynamics model will do
    planner = GradientMPC.for_sim(SweepDynamics.for_sim(sim), recipe.plan.for_regions(len(task.regions)), sim)
    return planner.target_has_hole(zt), names


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results", type=Path, nargs="+", help="result directories of workbench eval")
    ap.add_argument("--seeds", type=int, nargs="*", default=None, help="only these task seeds")
    args = ap.parse_args()
    for d in args.results:
        trials = [json.loads(x) for x in (d / "trials.jsonl").read_text().splitlines() if x.strip()]
        trials = [t for t in trials if "error" not in t and (not args.seeds or t["seed"] in set(args.seeds))]
        recipe = load_recipe(d / "config.toml")
        by = collections.defaultdict(lambda: [0, 0, []])  # layout -> [targets, with a hole, their seeds]
        t0, disagree = time.perf_counter(), []
        for i, t in enumerate(trials):
            hole, names = target_has_hole(recipe, t["seed"])
            if "target_hole" in t and bool(t["target_hole"]) != hole:
                disagree.append(t["seed"])
            row = by[names]
            row[0] += 1
            if hole:
                row[1] += 1
                row[2].append(t["seed"])
            print(f"\r{d}: {i + 1}/{len(trials)} targets fitted", end="", flush=True)
        print(f"\r{d}: {len(trials)} targets in {time.perf_counter() - t0:.0f} s" + " " * 20)
        for names, (n, k, seeds) in sorted(by.items()):
            print(f"  {names:>12}: {k}/{n} with a hole" + (f" (seeds {' '.join(map(str, seeds))})" if seeds else ""))
        if disagree:
            print(f"  the trials' own target_hole disagrees for seeds {disagree}")


if __name__ == "__main__":
    main()
