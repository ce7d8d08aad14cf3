"""Does re-fitting an unchanged scene change what the planner sees?

The episode loop warm-starts every fit from the previous one. Nothing moves between the fits here:
the observation is one static frame (a task's target arrangement), fitted cold once and then
warm-started ``refits`` times, with the warm-start count cap on (the default) and off
(``splat.warm_count_cap = 0``). Per re-fit it prints the number of Gaussians, their total opacity
and the planner's density cost against the cold fit of the same frame (0 = the planner sees the
same state), and at the end the ratio of the last costs, uncapped / capped.

Run: python benchmarks/bench_warm_drift.py [refits] [seed]
"""

import argparse
import dataclasses
import time

import torch

from workbench.perception.fitting import fit_frame
from workbench.planning.mpc import GradientMPC
from workbench.recipe import load_recipe
from workbench.sim.scene import Scene
from workbench.sim.tasks import make_task


def run(refits: int, seed: int) -> None:
    torch.set_num_threads(1)
    r = load_recipe(overrides=["task.name=collect", f"task.seed={seed}"])
    with Scene(r.sim, r.cameras) as scene:
        task = make_task(scene, r.task, seed)
        bg = scene.render_background()
        obs, cams, ws = task.target_obs, scene.cameras, r.sim.workspace
        planner = GradientMPC.for_sim(None, r.plan, r.sim)
        z_cold, _ = fit_frame(obs.rgb, obs.depth, cams, r.splat, ws, background=(bg.rgb, bg.depth))
        with torch.no_grad():
            d_ref = planner.density(z_cold).reshape(-1)

        def cost(z) -> float:
            with torch.no_grad():
                return float(planner.cost(z, d_ref).reshape(-1)[0])

        print(f"cold fit: {len(z_cold)} Gaussians, opacity sum {float(z_cold.opacities.sum()):.1f}")
        last = {}
        for cap in (1.0, 0.0):
            cfg = dataclasses.replace(r.splat, warm_count_cap=cap)
            z, t0 = z_cold, time.perf_counter()
            print(f"\nwarm_count_cap = {cap:g}\n refit  Gaussians  opacity sum  density cost vs cold  psnr")
            for i in range(refits):
                z, m = fit_frame(obs.rgb, obs.depth, cams, cfg, ws, background=(bg.rgb, bg.depth), init=z)
                print(f" {i + 1:5d}  {len(z):9d}  {float(z.opacities.sum()):11.1f}  {cost(z):20.3f}  "
                      f"{m['psnr_mean']:.2f}")
            last[cap] = (len(z), cost(z), (time.perf_counter() - t0) / refits)
        (n1, c1, s1), (n0, c0, s0) = last[1.0], last[0.0]
        print(f"\nafter {refits} re-fits: capped {n1} Gaussians, cost {c1:.3f} ({s1:.2f} s per fit); "
              f"uncapped {n0} Gaussians, cost {c0:.3f} ({s0:.2f} s per fit); "
              f"cost ratio uncapped / capped {c0 / max(c1, 1e-9):.1f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("refits", type=int, nargs="?", default=12, help="warm-started re-fits of the static frame (default 12)")
    ap.add_argument("seed", type=int, nargs="?", default=1000001, help="collect task seed of the frame (default 1000001)")
    a = ap.parse_args()
    run(a.refits, a.seed)


if __name__ == "__main__":
    main()
