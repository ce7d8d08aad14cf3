"""Does re-fitting an unchanged scene change what the planner sees?

The episode loop warm-starts every fit from the previous one. Nothing moves between the fits here:
the observation is one static frame, fitted cold once and then warm-started ``refits`` times, with
the warm-start count cap on (the default) and off (``splat.warm_count_cap = 0``). Per re-fit it
prints the number of Gaussians, their total opacity and the planner's density cost against the
cold fit of the same frame (0 = the planner sees the same state).

Two kinds of frame:

* default: a *collect* task's target arrangement (one flat layer); the cost against its own cold fit
  is also the cost against the target, and the end line gives the ratio uncapped / capped;
* ``--pushes N``: a *redistribute* task's initial pile spread by N collector pushes (piled, tilted
  cubes, as in the middle of an episode). Then it also prints the cost against the task's *target*
  fit — the number an episode logs as ``cost_before`` / ``cost_after`` — which should not change
  either while nothing moves, and the least-squares trend of that cost per re-fit.

Per re-fit it also prints the Gaussians' shape: the geometric mean of their standard deviations and
the mean of their longest ones (mm). ``--capped-only`` skips the uncapped run.

Run: python benchmarks/bench_warm_drift.py [refits] [seed] [--pushes N] [--capped-only] [--set KEY=VALUE ...]
"""

import argparse
import dataclasses
import time

import numpy as np
import torch

from workbench.perception.fitting import fit_frame
from workbench.planning.mpc import GradientMPC
from workbench.recipe import load_recipe
from workbench.sim.collect import collector_push
from workbench.sim.scene import Scene
from workbench.sim.tasks import make_task


def run(refits: int, seed: int, pushes: int = 0, capped_only: bool = False, overrides: list[str] | None = None) -> None:
    torch.set_num_threads(1)
    task_name = "redistribute" if pushes else "collect"
    r = load_recipe(overrides=[f"task.name={task_name}", f"task.seed={seed}", *(overrides or [])])
    with Scene(r.sim, r.cameras) as scene:
        task = make_task(scene, r.task, seed)
        bg = scene.render_background()
        cams, ws = scene.cameras, r.sim.workspace
        B = (bg.rgb, bg.depth)
        planner = GradientMPC.for_sim(None, r.plan.for_regions(len(task.regions)), r.sim)
        if pushes:
            rng = np.random.default_rng([seed, 31])
            for _ in range(pushes):
                scene.push(collector_push(rng, scene.particle_states()[0], r.sim))
            obs = scene.render()
        else:
            obs = task.target_obs
        z_cold, _ = fit_frame(obs.rgb, obs.depth, cams, r.splat, ws, background=B)
        z_t = fit_frame(task.target_obs.rgb, task.target_obs.depth, cams, r.splat, ws, background=B)[0] if pushes else None
        with torch.no_grad():
            d_ref = planner.density(z_cold).reshape(-1)
            d_tgt = planner.density(z_t).reshape(-1) if pushes else None

        def cost(z, d) -> float:
            with torch.no_grad():
                return float(planner.cost(z, d).reshape(-1)[0])

        print(f"{'redistribute pile after ' + str(pushes) + ' pushes' if pushes else 'collect target'}, "
              f"seed {seed}; cold fit: {len(z_cold)} Gaussians, opacity sum {float(z_cold.opacities.sum()):.1f}"
              + (f", cost against the target {cost(z_cold, d_tgt):.3f}" if pushes else ""))
        last, trend = {}, {}
        for cap in ((1.0,) if capped_only else (1.0, 0.0)):
            cfg = dataclasses.replace(r.splat, warm_count_cap=cap)
            z, t0 = z_cold, time.perf_counter()
            print(f"\nwarm_count_cap = {cap:g}\n refit  Gaussians  opacity sum  cost vs cold fit"
                  + ("  cost vs target" if pushes else "") + "  psnr   std geo-mean / longest (mm)")
            series = []
            for i in range(refits):
                z, m = fit_frame(obs.rgb, obs.depth, cams, cfg, ws, background=B, init=z)
                series.append(cost(z, d_tgt) if pushes else cost(z, d_ref))
                geo = float(torch.exp(torch.log(z.scales).mean())) * 1000
                longest = float(z.scales.max(1).values.mean()) * 1000
                print(f" {i + 1:5d}  {len(z):9d}  {float(z.opacities.sum()):11.1f}  {cost(z, d_ref):16.3f}"
                      + (f"  {series[-1]:15.3f}" if pushes else "") + f"  {m['psnr_mean']:.2f}"
                      + f"  {geo:.2f} / {longest:.2f}")
            trend[cap] = float(np.polyfit(np.arange(1, refits + 1), series, 1)[0]) if refits > 1 else 0.0
            last[cap] = (len(z), cost(z, d_ref), (time.perf_counter() - t0) / refits,
                         cost(z, d_tgt) if pushes else None)
        what = "against the target" if pushes else "against the cold fit"
        print(f"\ntrend of the cost {what}, least squares per re-fit: "
              + ", ".join(f"{'capped' if cap else 'uncapped'} {v:+.3f}" for cap, v in trend.items()))
        if not capped_only:
            (n1, c1, s1, _), (n0, c0, s0, _) = last[1.0], last[0.0]
            print(f"\nafter {refits} re-fits: capped {n1} Gaussians, cost {c1:.3f} ({s1:.2f} s per fit); "
                  f"uncapped {n0} Gaussians, cost {c0:.3f} ({s0:.2f} s per fit); "
                  f"cost ratio uncapped / capped {c0 / max(c1, 1e-9):.1f}x")
        if pushes:
            c_t = cost(z_cold, d_tgt)
            after = [f"{v:.3f} (x{v / max(c_t, 1e-9):.2f})" for v in (last[cap][3] for cap in last)]
            print(f"cost against the target: cold fit {c_t:.3f}, after {refits} capped re-fits {after[0]}"
                  + (f", uncapped {after[1]}" if len(after) > 1 else ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("refits", type=int, nargs="?", default=12, help="warm-started re-fits of the static frame (default 12)")
    ap.add_argument("seed", type=int, nargs="?", default=1000001, help="task seed of the frame (default 1000001)")
    ap.add_argument("--pushes", type=int, default=0, help="spread a redistribute task's pile by this many collector "
                    "pushes and also report the cost against its target (default 0: a collect target frame)")
    ap.add_argument("--capped-only", action="store_true", help="only the default, capped re-fits")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="recipe override for every fit and the cost, e.g. splat.min_scale=0.001 (repeatable)")
    a = ap.parse_args()
    run(a.refits, a.seed, a.pushes, a.capped_only, a.overrides)


if __name__ == "__main__":
    main()
