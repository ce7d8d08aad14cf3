"""Forward + backward timings of the Gaussian dynamics model (default ModelConfig).

    python benchmarks/bench_dynamics.py [--n 300] [--k 16] [--threads 2] [--repeats 30]

Cases: one scene of N Gaussians and K candidate pushes of one scene (``z.repeat(K)``, the
planner's batch), each as forward + backward to the pushes (planning) and forward + Chamfer loss +
backward to the weights (training, K distinct scenes). Also the radius graph alone. Prints median
and best times in ms. Target: <= 10 ms for one scene of 300 Gaussians on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from workbench.dynamics.config import ModelConfig
from workbench.dynamics.graph import radius_graph
from workbench.dynamics.loss import gaussian_chamfer
from workbench.dynamics.model import GaussianDynamics
from workbench.perception.gaussians import Gaussians


def pile(n: int, gen: torch.Generator) -> Gaussians:
    """N Gaussians on ~50 one-centimetre cubes heaped in an 8 x 8 cm pile up to 3 layers high."""
    cubes = 50
    centres = torch.rand(cubes, 3, generator=gen) * torch.tensor([0.08, 0.08, 0.0]) + torch.tensor([0.46, -0.04, 0.005])
    centres[:, 2] += torch.randint(0, 3, (cubes,), generator=gen) * 0.01
    which = torch.randint(0, cubes, (n,), generator=gen)
    means = centres[which] + (torch.rand(n, 3, generator=gen) - 0.5) * 0.01
    q = torch.randn(n, 4, generator=gen)
    q = q / q.norm(dim=-1, keepdim=True)
    return Gaussians(means, q, torch.rand(n, 3, generator=gen) * 0.003 + 0.001, torch.rand(n, generator=gen),
                     torch.rand(n, 3, generator=gen))


def timeit(fn, repeats: int) -> tuple[float, float]:
    for _ in range(3):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e3, min(ts) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--k", type=int, default=16)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: leave torch's default)")
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    cfg = ModelConfig()
    torch.manual_seed(0)
    model = GaussianDynamics(cfg)
    z = pile(args.n, gen)
    u = torch.tensor([0.42, 0.0, 0.55, 0.01])
    n_edges = radius_graph(z.means, None, cfg.radius, cfg.max_neighbors).shape[1]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; N = {args.n}, K = {args.k}, "
          f"{n_edges} edges per scene; {sum(p.numel() for p in model.parameters())} parameters; {cfg}")

    def plan(zz: Gaussians, uu: torch.Tensor):
        uu = uu.clone().requires_grad_()
        torch.autograd.grad(model(zz, uu).means.sum(), uu)

    zk = z.repeat(args.k)
    uk = u.repeat(args.k, 1) + torch.randn(args.k, 4, generator=gen) * 0.01
    distinct = Gaussians.collate([pile(args.n, gen) for _ in range(args.k)])
    target = Gaussians.collate([s.replace(means=s.means + 0.001) for s in distinct.split()])

    def train_step(zz: Gaussians, uu: torch.Tensor, tt: Gaussians):
        model.zero_grad(set_to_none=True)
        gaussian_chamfer(model(zz, uu), tt, 0.01).backward()

    rows = [
        ("radius graph, 1 scene", lambda: radius_graph(z.means, None, cfg.radius, cfg.max_neighbors)),
        ("forward (no grad), 1 scene", lambda: torch.no_grad()(model)(z, u)),
        ("forward + backward to u, 1 scene", lambda: plan(z, u[None])),
        ("forward + loss + backward to weights, 1 scene",
         lambda: train_step(z, u[None], z.replace(means=z.means + 0.001))),
        (f"radius graph, {args.k} distinct scenes",
         lambda: radius_graph(distinct.means, distinct.batch, cfg.radius, cfg.max_neighbors)),
        (f"forward + backward to u, K = {args.k} candidates", lambda: plan(zk, uk)),
        (f"forward + backward to u, {args.k} distinct scenes", lambda: plan(distinct, uk)),
        (f"forward + loss + backward to weights, batch of {args.k}", lambda: train_step(distinct, uk, target)),
    ]
    for name, fn in rows:
        med, best = timeit(fn, args.repeats)
        print(f"{name:<55s} median {med:8.2f} ms   best {best:8.2f} ms")


if __name__ == "__main__":
    main()
