"""Success per target layout of result directories, on the seeds they share: per pattern for
*redistribute*, per distance between the two discs for *split*.

    python benchmarks/bench_patterns.py results/main/mpc-redistribute results/main/mpc-nocoarse-redistribute
    python benchmarks/bench_patterns.py results/main/mpc-split

``task.pattern = "random"`` draws one of the recipe's patterns per seed (ring, line, corner by
default). Trials made since the episode summary records ``regions`` name it; for older trials the
pattern is re-drawn by :func:`workbench.sim.tasks.pile_and_regions`, the first part of
``make_task`` (it needs the simulator but no rendering). Prints, per pattern, the number of seeds
and each directory's successes and mean fraction in target.

For *split* the layout is the distance between the two disc centres (re-drawn the same way), in
the bins of ``SPLIT_BINS``; each cell also counts the trials that end with a disc below its
``task.split_min_fraction`` share ("lopsided"). The pusher's longest push is 15 cm.
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path

import numpy as np

from workbench.recipe import load_recipe
from workbench.sim.scene import Scene
from workbench.sim.tasks import pile_and_regions


SPLIT_BINS = (0.12, 0.15, 0.18)  # m: split layouts by disc-centre distance, [0.12, 0.15), [0.15, 0.18), >= 0.18


def pattern_of_seed(scene: Scene, recipe, seed: int) -> str:
    """The pattern ``make_task`` draws for ``seed`` (its random stream up to the target region)."""
    return pile_and_regions(scene, recipe.task, seed)[3][0].name


def split_layout_of_seed(scene: Scene, recipe, seed: int) -> str:
    """The bin of ``SPLIT_BINS`` that the distance between the two discs of ``seed`` falls in."""
    a, b = (np.asarray(r.anchor) for r in pile_and_regions(scene, recipe.task, seed)[3])
    d = float(np.linalg.norm(a - b))
    edges = [*SPLIT_BINS, float("inf")]
    for lo, hi in zip(edges, edges[1:]):
        if d < hi:
            return f"discs {100 * lo:.0f}-{100 * hi:.0f} cm apart" if hi < float("inf") else f"discs >= {100 * lo:.0f} cm apart"
    return f"discs {100 * d:.0f} cm apart"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("results", type=Path, nargs="*",
                    default=[Path("results/main/mpc-redistribute"), Path("results/main/heuristic-redistribute")],
                    help="result directories of `workbench eval` (redistribute); default: the MPC and heuristic rows")
    args = ap.parse_args()
    runs = {}
    for d in args.results:
        trials = [json.loads(line) for line in (d / "trials.jsonl").read_text().splitlines() if line.strip()]
        runs[d] = {t["seed"]: t for t in trials if "error" not in t}
    seeds = sorted(set.intersection(*(set(r) for r in runs.values())))
    recipe = load_recipe(args.results[0] / "config.toml")
    split = recipe.task.name == "split"
    if recipe.task.name not in ("redistribute", "split"):
        raise SystemExit(f"{args.results[0]} is a {recipe.task.name} result, not redistribute or split")
    # a layout the trials name (the pattern of newer redistribute trials) is read; the others re-drawn
    patterns = {} if split else {s: t["regions"][0] for r in runs.values() for s, t in r.items()
                                 if s in seeds and t.get("regions")}
    missing = [s for s in seeds if s not in patterns]
    if missing:
        with Scene(recipe.sim, recipe.cameras) as scene:
            layout = split_layout_of_seed if split else pattern_of_seed
            patterns.update({s: layout(scene, recipe, s) for s in missing})
    by = collections.defaultdict(list)
    for s in seeds:
        by[patterns[s]].append(s)
    print(f"{len(seeds)} seeds shared by {len(runs)} result(s)")
    for name, ss in sorted(by.items()):
        cells = []
        for d, r in runs.items():
            ok = sum(r[s]["success"] for s in ss)
            frac = sum(r[s]["fraction_in_target"] for s in ss) / len(ss)
            lop = sum(min(r[s]["region_fractions"]) < recipe.task.split_min_fraction for s in ss) if split else 0
            cells.append(f"{d.name}: {ok}/{len(ss)} (in target {frac:.2f}{f', lopsided {lop}' if split else ''})")
        print(f"{name:>8}  " + "  ".join(cells))


if __name__ == "__main__":
    main()
