"""Reconstruction quality and speed of h(O_t) on simulated frames, with a held-out camera.

The scene is rendered by an 8-camera ring; cameras 0, 2, 4, 6 are exactly the default 4-view rig
(azimuths 0/90/180/270 deg) and are fitted, camera 1 (azimuth 45 deg) is held out. Over
``episodes`` x ``steps + 1`` frames (cold fit on each episode's first frame, warm starts after a
random push) it prints PSNR on fitted and held-out views, kept Gaussians, fit seconds, and the
geometric checks: every kept Gaussian centre within 1 cm of a particle centre, and every particle
seen by a fitted camera (some pixel of it above the table-removal height) within 1 cm of a kept
Gaussian. It also prints how many Gaussians gap filling added and carving removed per frame.

Run: python benchmarks/bench_fitting.py [episodes] [steps]
"""

import argparse
import time

import numpy as np
import torch

from workbench.perception.fitting import fit_frame
from workbench.perception.rasterizer import cameras_to_tensors, render
from workbench.recipe import load_recipe
from workbench.sim.collect import collector_push
from workbench.sim.scene import Scene

FIT = [0, 2, 4, 6]
HELD = 1


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) / 255 - b.astype(np.float64) / 255) ** 2))
    return 10 * np.log10(1.0 / max(mse, 1e-10))


def seen_particles(obs, cams, table_height: float) -> np.ndarray:
    """Particles that a fitted camera sees *as material*: at least one pixel of theirs lifts to a point
    above the table-removal height. A cube buried under others whose only visible pixels are its
    bottom 2 mm sliver is indistinguishable from the table by depth, so it does not count."""
    ids = []
    for k, v in enumerate(FIT):
        p = cams[k].backproject(obs.depth[v])
        ok = (obs.mask[v] >= 0) & np.isfinite(p[..., 2]) & (p[..., 2] >= table_height)
        ids.append(np.unique(obs.mask[v][ok]))
    return np.unique(np.concatenate(ids)).astype(int)


def run(episodes: int, steps: int) -> None:
    r = load_recipe(overrides=["cameras.num_views=8"])
    rows = []
    with Scene(r.sim, r.cameras) as scene:
        bg = scene.render_background()
        fit_cams = [scene.cameras[i] for i in FIT]
        held = scene.cameras[HELD]
        vm, K = cameras_to_tensors([held])
        bgr = torch.from_numpy(bg.rgb[HELD : HELD + 1]).float() / 255
        bgd = torch.from_numpy(bg.depth[HELD : HELD + 1]).float()
        for e in range(episodes):
            rng = np.random.default_rng([123, e])
            scene.random_pile(rng)
            z = None
            for t in range(steps + 1):
                if t:
                    pos, _ = scene.particle_states()
                    scene.push(collector_push(rng, pos, r.sim))
                obs = scene.render()
                t0 = time.perf_counter()
                z, m = fit_frame(obs.rgb[FIT], obs.depth[FIT], fit_cams, r.splat, r.sim.workspace,
                                 background=(bg.rgb[FIT], bg.depth[FIT]), init=z)
                sec = time.perf_counter() - t0
                with torch.no_grad():
                    out = render(z, vm, K, held.width, held.height, bgr, bgd)
                held_psnr = psnr((out.rgb[0].numpy() * 255).clip(0, 255).round().astype(np.uint8), obs.rgb[HELD])
                pos, _ = scene.particle_states()
                P = torch.tensor(pos, dtype=torch.float32)
                d = torch.cdist(z.means, P)
                seen = seen_particles(obs, fit_cams, r.splat.table_height)
                rows.append({
                    "warm": t > 0, "s": sec, "psnr_fit": m["psnr_mean"], "psnr_fit_min": min(m["psnr"]),
                    "psnr_held": held_psnr, "kept": len(z),
                    "g2p_max_mm": 1000 * float(d.min(1).values.max()) if len(z) else float("nan"),
                    "filled": m["num_filled"], "carved": m["num_carved"],
                    "p2g_max_mm": 1000 * float(d.min(0).values[seen].max()) if len(seen) else 0.0,
                })
    n = len(rows)
    cold = [x["s"] for x in rows if not x["warm"]]
    warm = [x["s"] for x in rows if x["warm"]]
    print(f"{n} frames ({episodes} episodes x {steps + 1}), 4 fitted views + 1 held-out, 128x128, 50 cubes")
    print(f"fit seconds: cold {np.mean(cold):.2f} (max {np.max(cold):.2f}), warm {np.mean(warm):.2f} (max {np.max(warm):.2f})")
    print(f"PSNR fitted views: mean {np.mean([x['psnr_fit'] for x in rows]):.2f} dB, worst view "
          f"{np.min([x['psnr_fit_min'] for x in rows]):.2f} dB")
    print(f"PSNR held-out camera: mean {np.mean([x['psnr_held'] for x in rows]):.2f} dB, worst "
          f"{np.min([x['psnr_held'] for x in rows]):.2f} dB")
    print(f"kept Gaussians: mean {np.mean([x['kept'] for x in rows]):.0f}; per frame gap filling added "
          f"{np.mean([x['filled'] for x in rows]):.1f}, carving removed {np.mean([x['carved'] for x in rows]):.1f}")
    print(f"max distance kept Gaussian -> nearest particle centre: {np.max([x['g2p_max_mm'] for x in rows]):.1f} mm")
    print(f"max distance seen particle -> nearest kept Gaussian: {np.max([x['p2g_max_mm'] for x in rows]):.1f} mm")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("episodes", type=int, nargs="?", default=4, help="episodes of simulated frames (cold fit on the first, warm starts after) (default 4)")
    ap.add_argument("steps", type=int, nargs="?", default=4, help="random pushes per episode (default 4)")
    a = ap.parse_args()
    run(a.episodes, a.steps)


if __name__ == "__main__":
    main()
