"""Forward + backward time of the sparse rasterizer vs the dense reference, and of SSIM.

    python benchmarks/bench_rasterizer.py [--repeats 10] [--threads 1,2]

Scene: a pile-like cloud of Gaussians (centres within ~4 cm of (0.5, 0, 0.01), std 2-6 mm, the sizes a
fit of 1 cm cubes produces) seen by 4 cameras at 0.5 m, elevation 60 deg, fov 40 deg, 128 x 128.
Times are wall-clock minima (and medians) over the repeats, for each torch intra-op thread count
given; on a shared 2-core machine the 2-thread numbers can stall when another process holds a core.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from workbench.geometry import PinholeCamera, intrinsics_from_fov, look_at  # noqa: E402
from workbench.perception.gaussians import Gaussians  # noqa: E402
from workbench.perception.rasterizer import cameras_to_tensors, render, render_dense  # noqa: E402
from workbench.perception.ssim import ssim_hwc  # noqa: E402


def cameras(n=4, res=128):
    target = np.array([0.5, 0.0, 0.0])
    out = []
    for k in range(n):
        az, el = 2 * math.pi * k / n + 0.4, math.radians(60)
        eye = target + 0.5 * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        out.append(PinholeCamera(f"c{k}", intrinsics_from_fov(res, res, 40.0), look_at(eye, target), res, res))
    return out


def pile(n, seed=0):
    gen = torch.Generator().manual_seed(seed)
    r = 0.04 * torch.rand(n, generator=gen).sqrt()
    th = 2 * math.pi * torch.rand(n, generator=gen)
    z = 0.004 + 0.012 * torch.rand(n, generator=gen) * (1 - r / 0.045)
    means = torch.stack([0.5 + r * torch.cos(th), r * torch.sin(th), z], -1)
    q = torch.nn.functional.normalize(torch.randn(n, 4, generator=gen), dim=-1)
    s = 0.002 + 0.004 * torch.rand(n, 3, generator=gen)
    o = 0.5 + 0.45 * torch.rand(n, generator=gen)
    c = torch.rand(n, 3, generator=gen)
    return Gaussians(means, q, s, o, c)


def fwd_bwd(fn, g, vm, K, res, bg):
    params = {k: v.clone().requires_grad_(True) for k, v in g.tensors().items()}
    out = fn(Gaussians(**params), vm, K, res, res, background_rgb=bg)
    loss = out.rgb.square().sum() + out.depth.sum()
    loss.backward()
    return out


def timeit(f, repeats):
    f()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return min(ts), float(np.median(ts))


def run(threads: int, repeats: int, dense_repeats: int) -> None:
    torch.set_num_threads(threads)
    res, V = 128, 4
    vm, K = cameras_to_tensors(cameras(V, res))
    bg = torch.full((V, res, res, 3), 0.4)
    print(f"--- {torch.get_num_threads()} thread(s); {V} views at {res}x{res}; min (median) of the repeats")

    g300 = pile(300)
    out = fwd_bwd(render, g300, vm, K, res, bg)
    ref = fwd_bwd(render_dense, g300, vm, K, res, bg)
    err = float((out.rgb - ref.rgb).detach().abs().max())
    sp, sp_med = timeit(lambda: fwd_bwd(render, g300, vm, K, res, bg), repeats)
    de, de_med = timeit(lambda: fwd_bwd(render_dense, g300, vm, K, res, bg), dense_repeats)
    with torch.no_grad():
        fw, _ = timeit(lambda: render(g300, vm, K, res, res, background_rgb=bg), repeats)
    print(f"N=300   sparse fwd+bwd {sp * 1e3:8.1f} ms ({sp_med * 1e3:.1f})   fwd only {fw * 1e3:.1f} ms   "
          f"{out.num_pairs} pairs ({sp / max(out.num_pairs, 1) * 1e9:.0f} ns/pair)")
    print(f"N=300   dense  fwd+bwd {de * 1e3:8.1f} ms ({de_med * 1e3:.1f})")
    print(f"N=300   speed-up dense/sparse = {de / sp:.1f}x   (max |rgb sparse - dense| {err:.1e})")

    g1000 = pile(1000, seed=1)
    out = fwd_bwd(render, g1000, vm, K, res, bg)
    s1, s1_med = timeit(lambda: fwd_bwd(render, g1000, vm, K, res, bg), repeats)
    print(f"N=1000  sparse fwd+bwd {s1 * 1e3:8.1f} ms ({s1_med * 1e3:.1f})   {out.num_pairs} pairs "
          f"({s1 / max(out.num_pairs, 1) * 1e9:.0f} ns/pair)")

    x = torch.rand(V, res, res, 3)
    y = torch.rand(V, res, res, 3)

    def ssim_fb():
        yy = y.clone().requires_grad_(True)
        (1 - ssim_hwc(x, yy)).backward()

    ss, ss_med = timeit(ssim_fb, repeats)
    print(f"SSIM    fwd+bwd on {V}x3x{res}x{res}: {ss * 1e3:.1f} ms ({ss_med * 1e3:.1f})")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--dense-repeats", type=int, default=2)
    ap.add_argument("--threads", default="1,2", help="comma-separated torch thread counts to measure")
    args = ap.parse_args()
    print(f"torch {torch.__version__}")
    for t in [int(x) for x in args.threads.split(",") if x.strip()]:
        run(t, args.repeats, args.dense_repeats)


if __name__ == "__main__":
    main()
