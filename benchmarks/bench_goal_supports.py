"""Goals the finisher could read from the target observation, against the task's region, on the rings.

    python benchmarks/bench_goal_supports.py results/partial/mpc-finish-samples3-ring-p0 \\
        [--failures OTHER_ROW ...] [--erode 0.0025 0.005] [--levels 0.1 0.15 0.2] [--seeds S ...]

The finisher counts cubes out of, aims into and scores against a support in the table plane. Read
from Z_target alone, that is the fitted target's support (the sharp density above ``leak_level`` of
its peak, closed by ``hole_seal``: :class:`workbench.planning.finisher.TargetSupport`), optionally
eroded (``plan.finish_goal_erode``) or at a higher level (``plan.finish_goal_level``); the task's own
goal is its region (``plan.finish_goal_region``, on a ring by default since schema 8). For every
target with a hole (the ring) among the first row's trials, the task is built and its target
observation fitted as the episode does (~25 s a target on one core), and each support is compared
with the region on the finisher's grid: the share of its columns outside the region and of the
region's columns it misses (means over the targets), the target arrangement's own cubes outside it,
and, of the cubes each row's *failed* trials left out of the region (their ``outside`` positions),
how many it sees as out (signed distance > 0). A support that misses the region where the finished
cubes lie counts them as out; one that reaches past it hides the cubes just outside.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_endgame import fitted_target  # noqa: E402
from bench_paired import read_row  # noqa: E402

from workbench.planning.finisher import TargetSupport  # noqa: E402
from workbench.recipe import load_recipe  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("result", type=Path, help="a workbench eval result directory (its rings and recipe)")
    ap.add_argument("--failures", type=Path, nargs="*", default=[], help="more rows whose failures are located")
    ap.add_argument("--erode", type=float, nargs="*", default=[0.0025], help="plan.finish_goal_erode values (m)")
    ap.add_argument("--levels", type=float, nargs="*", default=[0.15], help="leak levels of tighter supports")
    ap.add_argument("--seeds", type=int, nargs="*", default=None, help="only these task seeds")
    args = ap.parse_args()
    recipe = load_recipe(args.result / "config.toml")
    rows = {d: read_row(d) for d in [args.result, *args.failures]}
    seeds = [s for s, t in rows[args.result].items() if t.get("target_hole") and (not args.seeds or s in args.seeds)]
    if not seeds:
        raise SystemExit(f"error: {args.result} has no trial on a target with a hole")
    plan = recipe.plan.for_target(True)
    variants = {"fitted (the schema-7 goal)": plan}
    for e in args.erode:
        variants[f"fitted, eroded {e * 1000:g} mm"] = dataclasses.replace(plan, finish_goal_erode=e)
    for lv in args.levels:
        variants[f"fitted at level {lv:g}"] = dataclasses.replace(plan, leak_level=lv)
    names = [*variants, "the region"]
    stats = {n: {"out": [], "miss": [], "tgt_out": 0, **{d: [0, 0] for d in rows}} for n in names}
    t0 = time.perf_counter()
    for i, seed in enumerate(seeds):
        task, zt = fitted_target(recipe, seed)
        sups = {n: TargetSupport(zt, recipe.sim.workspace, c) for n, c in variants.items()}
        sups["the region"] = region = TargetSupport(zt, recipe.sim.workspace, plan, region=task.contains)
        reg = region.inside  # every support is on the same grid (its pitch and bounds are the same)
        for n, sup in sups.items():
            assert sup.inside.shape == reg.shape
            st = stats[n]
            st["out"].append((sup.inside & ~reg).sum() / reg.sum())
            st["miss"].append((reg & ~sup.inside).sum() / reg.sum())
            st["tgt_out"] += int((sup.signed_distance(task.target_positions[:, :2]) > 0).sum())
            for d, trials in rows.items():
                t = trials.get(seed)
                if t is None or t["success"] or not t.get("outside"):
                    continue
                xy = np.array([o["xy"] for o in t["outside"]], dtype=np.float64).reshape(-1, 2)
                st[d][0] += int((sup.signed_distance(xy) > 0).sum())
                st[d][1] += len(xy)
        print(f"  {i + 1}/{len(seeds)} targets ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    print(f"{len(seeds)} ring targets of {args.result} ({time.perf_counter() - t0:.0f} s); the failures' outside "
          f"cubes it sees as out, per row: {', '.join(d.name for d in rows)}")
    print("| support | its columns outside the region | region's columns it misses | target cubes out of it | "
          + " | ".join(f"failures' cubes seen out: {d.name}" for d in rows) + " |")
    print("| --- | --- | --- | --- | " + " | ".join("---" for _ in rows) + " |")
    for n in names:
        st = stats[n]
        seen = " | ".join(f"{st[d][0]} of {st[d][1]}" for d in rows)
        print(f"| {n} | {np.mean(st['out']) * 100:.1f} % | {np.mean(st['miss']) * 100:.1f} % | {st['tgt_out']} | {seen} |")


if __name__ == "__main__":
    main()
