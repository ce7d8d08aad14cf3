"""Can the planner see the cubes a failed trial left out? Where they lie against the fitted target.

    python benchmarks/bench_support_misses.py results/main/mpc-redistribute [more result dirs] [--seeds S ...]
        [--set plan.finish_goal_erode=0.0025]

The planner never sees the target *regions*: it sees the fitted target Gaussians Z_target of the
target arrangement (50 cubes placed at random inside the regions, centres >= 7.5 mm from their
edge). Success counts every cube centre inside the region. So a cube just outside the region may
lie inside the fitted target's support and look placed to any planner that reads Z_target.

For every failed trial of each ``workbench eval`` result directory, the task is built and its target
observation fitted exactly as the episode does (a few seconds per seed), and every cube the trial
left outside (the summary's ``outside`` positions; summaries made before they were recorded are
replayed push by push, ~40 s per trial) is located against the target's support on the finisher's grid
(:class:`workbench.planning.finisher.TargetSupport`: the sharp density's support, closed by
``hole_seal``, on a ``finish_spacing`` grid; ``--set`` overrides the result's recipe, e.g. the
support eroded by ``plan.finish_goal_erode``). Prints per pattern: the outside cubes, how many of
them lie inside the fitted support (signed distance <= 0) or within 2 mm of it, the median
distance to the region and to the support, and the failed trials whose every outside cube is
inside the support (failures no planner that reads only Z_target can tell from a success), with
how far the support's area and edge sit from the region's.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_endgame import fitted_target, replay  # noqa: E402

from workbench.planning.finisher import TargetSupport  # noqa: E402
from workbench.recipe import load_recipe  # noqa: E402


def locate(recipe, trial: dict) -> dict:
    """The signed distances (m) of a trial's outside cubes to the fitted target's support, and how the
    support's grid columns agree with the region's."""
    sim = recipe.sim
    seed = trial["seed"]
    task, zt = fitted_target(recipe, seed)
    sup = TargetSupport(zt, sim.workspace, recipe.plan)
    if all("xy" in o for o in trial["outside"]):
        xy = np.array([o["xy"] for o in trial["outside"]]).reshape(-1, 2)
    else:  # summaries before 2026-12-18 do not hold the positions: replay the logged pushes
        scene, task = replay(recipe, trial)
        pos = scene.particle_states()[0]
        scene.close()
        xy = pos[~task.contains(pos[:, :2]), :2]
        xy = xy[np.argsort(-task.distance(xy))]
        if len(xy) != len(trial["outside"]):
            raise SystemExit(f"seed {seed}: the replay leaves {len(xy)} cubes out, the log {len(trial['outside'])}")
    cols = np.concatenate([sup.inside_cols, sup.outside_cols])
    in_sup = np.r_[np.ones(len(sup.inside_cols), bool), np.zeros(len(sup.outside_cols), bool)]
    in_reg = task.contains(cols)
    return {"sd": sup.signed_distance(xy), "dist": task.distance(xy),
            "support_only": int((in_sup & ~in_reg).sum()), "region_only": int((in_reg & ~in_sup).sum()),
            "both": int((in_sup & in_reg).sum()), "cell": sup.pitch ** 2}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results", type=Path, nargs="+", help="result directories of workbench eval")
    ap.add_argument("--seeds", type=int, nargs="*", default=None, help="only these trials")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                    help="override the result's recipe (the support's settings, e.g. plan.finish_goal_erode=0.0025)")
    args = ap.parse_args()
    for d in args.results:
        recipe = load_recipe(d / "config.toml", args.overrides)
        trials = [json.loads(x) for x in (d / "trials.jsonl").read_text().splitlines() if x.strip()]
        failed = [t for t in trials if not t["success"] and "error" not in t and t.get("outside")
                  and (not args.seeds or t["seed"] in set(args.seeds))]
        t0 = time.perf_counter()
        by = collections.defaultdict(list)
        for t in failed:
            by["+".join(t.get("regions") or [recipe.task.name])].append((t["seed"], locate(recipe, t)))
        print(f"{d}: {len(failed)} failed trials with cubes outside ({time.perf_counter() - t0:.0f} s)")
        print("| pattern | failed | outside cubes | inside the fitted support | within 2 mm of it | median to region "
              "| median to support | failures all inside the support | support's columns outside / missing "
              "the region |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for name, rows in sorted(by.items()):
            sd = np.concatenate([r["sd"] for _, r in rows])
            dist = np.concatenate([r["dist"] for _, r in rows])
            hidden = [s for s, r in rows if np.all(r["sd"] <= 0)]
            so = np.median([r["support_only"] / max(r["both"], 1) for _, r in rows])
            ro = np.median([r["region_only"] / max(r["both"], 1) for _, r in rows])
            print(f"| {name} | {len(rows)} | {len(sd)} | {int((sd <= 0).sum())} | {int((sd <= 0.002).sum())} | "
                  f"{np.median(dist) * 1000:.1f} mm | {np.median(sd) * 1000:+.1f} mm | {len(hidden)} "
                  f"({', '.join(str(s) for s in hidden[:12])}{' ...' if len(hidden) > 12 else ''}) | "
                  f"{so * 100:.0f} % / {ro * 100:.0f} % |", flush=True)


if __name__ == "__main__":
    main()
