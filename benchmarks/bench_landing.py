"""Does the planner's landing penalty see where the blade would be put down on a cube?

    python benchmarks/bench_landing.py [--scenes 6] [--candidates 200] [--margins 0 0.002 0.004 0.006]

The planner charges a push whose blade, put down at the push start, covers Gaussians of the fit
(:meth:`GradientMPC.landing`, grown by ``plan.landing_margin``). This measures that test against
the truth, with no model involved: for piles spread by a few of the collector's random pushes,
it fits Z from the cameras and draws candidate pushes that start 0-3 cm behind a random Gaussian
(the short approaches that finish a target, and the ones the collector refuses), keeping an even
share of each gap bucket below (most raw draws land on the pile). Ground truth:
whether the blade's footprint (``sim.pusher_length`` x ``sim.pusher_thickness``) overlaps the
footprint of any cube (a ``particle_size`` square at the cube's true position and yaw; a 2D
separating-axis test), and the gap from the blade to the nearest cube.

Prints, for every margin, how many landing candidates the penalty saturates (recall), how many
clear candidates it saturates anyway (false alarms), by the gap to the nearest cube, and the mean
penalty of each gap bucket. The default recipe's margin is ``plan.landing_margin``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np
import torch

from workbench.perception.fitting import fit_frame
from workbench.planning.episode import clip_push
from workbench.planning.mpc import GradientMPC
from workbench.recipe import load_recipe
from workbench.sim.collect import collector_push
from workbench.sim.scene import Scene


BUCKETS = [(-math.inf, 0.0, "on a cube"), (0.0, 0.002, "clear by 0-2 mm"), (0.002, 0.005, "clear by 2-5 mm"),
           (0.005, 0.01, "clear by 5-10 mm"), (0.01, math.inf, "clear by > 10 mm")]


def bucket_masks(gaps: np.ndarray) -> list[np.ndarray]:
    """One boolean mask of ``gaps`` per entry of BUCKETS (lo < gap <= hi)."""
    return [(gaps > lo) & (gaps <= hi) for lo, hi, _ in BUCKETS]


def yaw_of(q: np.ndarray) -> np.ndarray:
    """Rotation about z of (N, 4) wxyz quaternions."""
    w, x, y, z = q.T
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def rect_gap(c1, e1, h1, c2, e2, h2) -> float:
    """Signed gap between two rectangles (centre, unit axis, half extents along (axis, normal));
    <= 0 when they overlap (the largest separation over the four separating axes)."""
    axes = [e1, np.array([-e1[1], e1[0]]), e2, np.array([-e2[1], e2[0]])]
    d = c2 - c1
    gap = -math.inf
    for a in axes:
        r1 = h1[0] * abs(a @ e1) + h1[1] * abs(a @ np.array([-e1[1], e1[0]]))
        r2 = h2[0] * abs(a @ e2) + h2[1] * abs(a @ np.array([-e2[1], e2[0]]))
        gap = max(gap, abs(a @ d) - r1 - r2)
    return gap


def blade_gap(u: np.ndarray, pos: np.ndarray, yaw: np.ndarray, sim) -> float:
    """The smallest gap (m) between the put-down blade of push u and any cube; <= 0 = on a cube."""
    s, d = u[:2], u[2:] - u[:2]
    t = d / max(np.linalg.norm(d), 1e-12)
    hb = np.array([0.5 * sim.pusher_thickness, 0.5 * sim.pusher_length])
    hc = np.array([0.5 * sim.particle_size, 0.5 * sim.particle_size])
    near = np.linalg.norm(pos[:, :2] - s, axis=1) < 0.5 * sim.pusher_length + 0.02
    gaps = [rect_gap(s, t, hb, p[:2], np.array([math.cos(a), math.sin(a)]), hc) for p, a in zip(pos[near], yaw[near])]
    return min(gaps) if gaps else math.inf


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--spread-pushes", type=int, default=5, help="collector pushes that spread each pile first")
    ap.add_argument("--candidates", type=int, default=200, help="candidate pushes per scene")
    ap.add_argument("--margins", type=float, nargs="+", default=[0.0, 0.002, 0.004, 0.006])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    recipe = load_recipe()
    sim = recipe.sim
    # the landing test reads only the fit and the push: no dynamics model
    planners = {m: GradientMPC.for_sim(None, dataclasses.replace(recipe.plan, landing_margin=m), sim)
                for m in args.margins}
    rng = np.random.default_rng(args.seed)
    gaps, pens = [], {m: [] for m in args.margins}
    with Scene(sim, recipe.cameras) as scene:
        bg = scene.render_background()
        for k in range(args.scenes):
            x0, x1, y0, y1 = sim.workspace
            scene.random_pile(rng, center_xy=np.array([rng.uniform(x0 + 0.1, x1 - 0.1), rng.uniform(y0 + 0.1, y1 - 0.1)]))
            for _ in range(args.spread_pushes):
                pos, _ = scene.particle_states()
                scene.push(collector_push(rng, pos, sim))
            obs = scene.render()
            z = fit_frame(obs.rgb, obs.depth, scene.cameras, recipe.splat, sim.workspace,
                          background=(bg.rgb, bg.depth))[0]
            pos, quat = scene.particle_states()
            yaw = yaw_of(quat)
            zm = z.means.detach().numpy()
            cands = []
            for _ in range(10 * args.candidates):
                g = zm[rng.integers(len(zm)), :2]
                a = rng.uniform(0, 2 * math.pi)
                e = np.array([math.cos(a), math.sin(a)])
                s = g - rng.uniform(0.0, 0.03) * e + rng.uniform(-0.04, 0.04) * np.array([-e[1], e[0]])
                cands.append(clip_push(np.concatenate([s, s + rng.uniform(0.01, 0.05) * e]), sim))
            cands = np.asarray(cands)
            g_all = np.asarray([blade_gap(u, pos, yaw, sim) for u in cands])
            # as many of each gap bucket as there are (up to an even share): most raw draws land on the pile
            keep = np.concatenate([rng.permutation(np.flatnonzero(b))[:args.candidates // len(BUCKETS)]
                                   for b in bucket_masks(g_all)])
            cands = cands[keep]
            gaps += g_all[keep].tolist()
            u = torch.tensor(cands, dtype=torch.float32)
            with torch.no_grad():
                for m, pl in planners.items():
                    pens[m] += pl.landing(z.repeat(len(u)), u).tolist()
            print(f"scene {k + 1}/{args.scenes}: {len(zm)} Gaussians, {int((np.asarray(gaps[-len(cands):]) <= 0).sum())} "
                  f"of {len(cands)} candidates land on a cube", flush=True)
    gaps = np.asarray(gaps)
    land = gaps <= 0
    print(f"\n{len(gaps)} candidates over {args.scenes} scenes; {int(land.sum())} put the blade down on a cube "
          f"(true footprints); recipe margin {recipe.plan.landing_margin * 1000:.0f} mm, full penalty at "
          f"{recipe.plan.landing_count:g} Gaussians")
    head = "| margin | saturated when on a cube | saturated when clear | " + " | ".join(
        f"mean penalty, {b[2]} (n)" for b in BUCKETS) + " |"
    print(head)
    print("|" + " --- |" * (3 + len(BUCKETS)))
    masks = bucket_masks(gaps)
    for m in args.margins:
        p = np.asarray(pens[m])
        sat = p > 0.99
        cells = [f"{p[b].mean():.2f} ({int(b.sum())})" if b.any() else "-" for b in masks]
        print(f"| {m * 1000:.0f} mm | {sat[land].mean():.2f} | {sat[~land].mean():.2f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
