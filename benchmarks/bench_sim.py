"""Simulator speeds on this machine: settle, push (simulated vs wall seconds), render ms per view.

Run: python benchmarks/bench_sim.py   (prints one table measured in this run)
"""

import argparse
import time

import numpy as np

from workbench.recipe import load_recipe
from workbench.sim.collect import collector_push
from workbench.sim.scene import Scene


def run(pushes: int) -> None:
    for res in [(128, 128), (320, 240), (640, 480)]:
        r = load_recipe(overrides=[f"cameras.width={res[0]}", f"cameras.height={res[1]}"])
        with Scene(r.sim, r.cameras) as s:
            rng = np.random.default_rng(0)
            t = time.perf_counter()
            s.random_pile(rng)
            pile_s = time.perf_counter() - t
            n = 5
            t = time.perf_counter()
            for _ in range(n):
                s.render()
            render_ms = 1000 * (time.perf_counter() - t) / (n * len(s.cameras))
            if res == (128, 128):
                sim, wall = [], []
                for _ in range(pushes):
                    pos, _ = s.particle_states()
                    u = collector_push(rng, pos, r.sim)
                    out = s.push(u)
                    sim.append(out.sim_seconds)
                    wall.append(out.wall_seconds)
                print(f"pile spawn+settle: {pile_s:.2f} s wall; push: {np.mean(sim):.2f} s simulated, "
                      f"{np.mean(wall):.2f} s wall (ratio {np.mean(wall) / np.mean(sim):.2f}) over {pushes} pushes")
            print(f"render {res[0]}x{res[1]}: {render_ms:.1f} ms per view (TinyRenderer, 50 cubes)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("pushes", type=int, nargs="?", default=10, help="pushes timed (default 10)")
    a = ap.parse_args()
    run(a.pushes)


if __name__ == "__main__":
    main()
