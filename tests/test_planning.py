"""Tests of the planning stage: density field and cost, gradient MPC on a toy problem, baselines."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from workbench.config import from_dict
from workbench.errors import ConfigError
from workbench.perception.gaussians import Gaussians, quat_multiply
from workbench.planning.config import PlanConfig
from workbench.planning.density import (
    DensityField,
    GridDensityField,
    balance_cost,
    density_cost,
    density_dense,
    density_slice_image,
    grid_query_points,
    leak_cost,
    material_query_points,
    outside_weights,
    target_cells,
)
from workbench.planning.heuristics import FarthestToTargetPolicy, RandomPushPolicy
from workbench.dynamics.analytic import SweepDynamics
from workbench.planning.mpc import GradientMPC, frozen_parameters, project_pushes, pushes_feasible

BOUNDS = (0.35, 0.65, -0.15, 0.15)
MAX_LEN, MIN_LEN = 0.15, 0.005


pytestmark = pytest.mark.usefixtures("one_thread")


def pile(n: int, centre=(0.5, 0.0), radius=0.03, seed=0, dtype=torch.float32) -> Gaussians:
    """A disc-shaped pile of n randomly rotated anisotropic Gaussians of 2-5 mm."""
    g = torch.Generator().manual_seed(seed)
    th = torch.rand(n, generator=g) * 2 * math.pi
    r = radius * torch.sqrt(torch.rand(n, generator=g))
    means = torch.stack([centre[0] + r * torch.cos(th), centre[1] + r * torch.sin(th),
                         0.005 + 0.0015 * torch.randn(n, generator=g)], 1)
    q = torch.randn(n, 4, generator=g)
    q = q / q.norm(dim=1, keepdim=True)
    scales = 0.002 + 0.003 * torch.rand(n, 3, generator=g)
    opac = 0.4 + 0.6 * torch.rand(n, generator=g)
    colors = torch.rand(n, 3, generator=g)
    return Gaussians(*(t.to(dtype) for t in (means, q, scales, opac, colors)))


def with_anisotropic(g: Gaussians) -> Gaussians:
    """Append one long thin Gaussian, yawed 30 deg and tilted 20 deg about x."""
    a, b = math.radians(30) / 2, math.radians(20) / 2
    qz = torch.tensor([math.cos(a), 0.0, 0.0, math.sin(a)])
    qx = torch.tensor([math.cos(b), math.sin(b), 0.0, 0.0])
    q = quat_multiply(qz, qx)[None].to(g.dtype)
    extra = Gaussians(torch.tensor([[0.505, 0.004, 0.006]], dtype=g.dtype), q,
                      torch.tensor([[0.012, 0.0015, 0.003]], dtype=g.dtype), torch.tensor([0.9], dtype=g.dtype),
                      torch.zeros(1, 3, dtype=g.dtype))
    return Gaussians(**{k: torch.cat([getattr(g, k), getattr(extra, k)]) for k in
                        ("means", "quats", "scales", "opacities", "colors")})


def chamfer(a: torch.Tensor, b: torch.Tensor) -> float:
    d = torch.cdist(a.double(), b.double())
    return 0.5 * float(d.min(1).values.mean() + d.min(0).values.mean())


# ---------------------------------------------------------------------------- density field


def test_grid_query_points_cover_the_workspace():
    P = grid_query_points(BOUNDS, 0.01, heights=(0.003, 0.007), margin=0.02)
    assert P.shape[1] == 3 and P.dtype == torch.float32
    assert torch.allclose(torch.unique(P[:, 2]), torch.tensor([0.003, 0.007]))
    assert P[:, 0].min() >= BOUNDS[0] - 0.02 - 1e-6 and P[:, 0].max() <= BOUNDS[1] + 0.02 + 1e-6
    assert P[:, 1].min() >= BOUNDS[2] - 0.02 - 1e-6 and P[:, 1].max() <= BOUNDS[3] + 0.02 + 1e-6
    assert P[:, 0].min() <= BOUNDS[0] - 0.01  # the margin is used
    f = GridDensityField.over(BOUNDS, 0.01, (0.003, 0.007), margin=0.02)
    assert torch.allclose(f.points, P, atol=1e-7)


@pytest.mark.parametrize("heights", [(0.002, 0.005, 0.009), (0.005,)], ids=["3-heights", "1-height"])
@pytest.mark.parametrize("min_scale", [0.0, 0.003])
def test_density_matches_brute_force(min_scale, heights):
    g = with_anisotropic(pile(40, radius=0.02, seed=1, dtype=torch.float64))
    gen = torch.Generator().manual_seed(2)
    pts = torch.rand(3000, 3, generator=gen, dtype=torch.float64) * torch.tensor([0.08, 0.08, 0.012]) \
        + torch.tensor([0.46, -0.04, 0.0])
    dense = density_dense(g, pts, min_scale=min_scale)
    # huge cut-off: the sparse evaluators must reproduce the exact field
    exact = DensityField(pts, min_scale=min_scale, cutoff_sigmas=12.0, cell=0.007)(g)
    assert torch.allclose(exact, dense, rtol=1e-9, atol=1e-12)
    grid = GridDensityField.over((0.46, 0.54, -0.04, 0.04), 0.002, heights, min_scale=min_scale,
                                 cutoff_sigmas=12.0)  # one height: the planner's one-height kernel
    dense_g = density_dense(g, grid.points64, min_scale=min_scale)
    assert torch.allclose(grid(g), dense_g, rtol=1e-9, atol=1e-12)
    # the anisotropic Gaussian matters: it changes the field by much more than the tolerance
    assert (density_dense(g.index(torch.arange(40)), pts, min_scale) - dense).abs().max() > 0.1


@pytest.mark.parametrize("heights", [(0.003, 0.007), (0.005,)], ids=["2-heights", "1-height"])
def test_batched_scenes_match_single_scenes(heights):
    scenes = [pile(30, seed=3, dtype=torch.float64), with_anisotropic(pile(25, seed=4, dtype=torch.float64)),
              pile(10, centre=(0.6, 0.1), seed=5, dtype=torch.float64)]
    batch = Gaussians.collate(scenes)
    grid = GridDensityField.over(BOUNDS, 0.006, heights)
    hashed = DensityField(grid.points64)
    out_g, out_h = grid(batch), hashed(batch)
    assert out_g.shape == (3, grid.M)
    for i, s in enumerate(scenes):
        assert torch.allclose(out_g[i], grid(s)[0], atol=1e-12)
        assert torch.allclose(out_h[i], out_g[i], atol=1e-12)


@pytest.mark.parametrize("min_scale", [0.0, None])
def test_default_cutoff_loses_less_than_1e4(min_scale):
    cfg = PlanConfig()
    ms = cfg.density_min_scale if min_scale is None else min_scale
    g = with_anisotropic(pile(300, seed=6, dtype=torch.float64))
    field = GridDensityField.over(BOUNDS, cfg.query_spacing, cfg.query_heights, cfg.query_margin, min_scale=ms,
                                  cutoff_sigmas=cfg.density_cutoff_sigmas)
    sparse = field(g)[0]
    dense = density_dense(g, field.points64, min_scale=ms)[0]
    err = (sparse - dense).abs()
    assert float(err.sum() / dense.abs().sum()) < 1e-4
    assert float(err.max() / dense.abs().max()) < 1e-4
    assert torch.all(sparse <= dense + 1e-12)  # the cut-off only removes mass


def test_fixed_cutoff_radius_grid_and_hash_agree():
    g = with_anisotropic(pile(60, seed=7, dtype=torch.float64))
    grid = GridDensityField.over(BOUNDS, 0.005, (0.004,), cutoff_radius=0.03)
    hashed = DensityField(grid.points64, cutoff_radius=0.03)
    assert torch.allclose(grid(g), hashed(g), atol=1e-12)
    dense = density_dense(g, grid.points64, min_scale=0.004)
    diff = grid(g) - dense
    # the cut-off only drops terms, each at most sigma exp(-r_c^2 / (2 lambda_max)) (the long thin
    # Gaussian's 6 % dominates: its tail beyond 3 cm); over the grid 1 % of the mass
    lam = torch.linalg.eigvalsh(g.covariances() + 0.004**2 * torch.eye(3, dtype=g.dtype))[:, -1]
    bound = float((g.opacities * torch.exp(-0.5 * 0.03**2 / lam)).sum())
    assert float(diff.max()) <= 1e-12 and float(diff.abs().max()) <= bound
    assert float(diff.abs().sum() / dense.sum()) < 0.02


def test_cost_is_zero_for_identical_sets_and_positive_otherwise():
    g = pile(120, seed=8)
    field = GridDensityField.over(BOUNDS, 0.0075, (0.003, 0.007))
    d = field(g)[0]
    assert float(density_cost(field(g), d)[0]) == 0.0
    K = field(g.repeat(5))
    assert torch.equal(density_cost(K, d), torch.zeros(5))
    moved = g.replace(means=g.means + torch.tensor([0.01, 0.0, 0.0]))
    assert float(density_cost(field(moved), d)[0]) > 1e-3
    assert density_cost(d, d).dim() == 0


def test_cost_gradient_matches_finite_differences():
    g = with_anisotropic(pile(50, radius=0.02, seed=9, dtype=torch.float64))
    target = pile(50, centre=(0.51, 0.005), radius=0.02, seed=10, dtype=torch.float64)
    field = GridDensityField.over((0.44, 0.56, -0.06, 0.06), 0.004, (0.003, 0.007))
    d_t = field(target)[0]

    def cost(means):
        return density_cost(field(g.replace(means=means)), d_t)[0]

    m = g.means.clone().requires_grad_(True)
    cost(m).backward()
    grad = m.grad
    gen = torch.Generator().manual_seed(11)
    coords = torch.randperm(m.numel(), generator=gen)[:24].tolist() + [m.numel() - 3, m.numel() - 2, m.numel() - 1]
    h = 1e-6
    fd = []
    for c in coords:
        e = torch.zeros(m.numel(), dtype=torch.float64)
        e[c] = h
        e = e.view_as(m)
        fd.append(float((cost(g.means + e) - cost(g.means - e)) / (2 * h)))
    fd = torch.tensor(fd, dtype=torch.float64)
    an = grad.reshape(-1)[coords]
    assert float((an - fd).norm() / fd.norm()) < 1e-5
    assert torch.allclose(an, fd, rtol=1e-4, atol=1e-4 * float(fd.abs().max()))


@pytest.mark.parametrize("heights", [(0.003, 0.007), (0.005,)], ids=["2-heights", "1-height"])
def test_gradcheck_all_gaussian_parameters(heights):
    g = with_anisotropic(pile(10, radius=0.01, seed=12, dtype=torch.float64))
    grid = GridDensityField.over((0.48, 0.52, -0.02, 0.02), 0.004, heights, min_scale=0.002, cutoff_sigmas=3.0)
    hashed = DensityField(grid.points64, min_scale=0.002, cutoff_sigmas=3.0)
    for f in (grid, hashed):
        proj = torch.randn(f.M, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)

        def fn(m, q, s, o):
            return f(Gaussians(m, q, s, o, g.colors))[0] @ proj  # 3 random projections of the field

        args = [t.clone().requires_grad_(True) for t in (g.means, g.quats, g.scales, g.opacities)]
        assert torch.autograd.gradcheck(fn, args, eps=1e-7, atol=1e-5, rtol=1e-3)


def test_one_height_kernel_equals_the_general_kernel():
    """On a one-height grid the planner's _FlatBoxKernel gives the general _BoxKernel's field and
    gradients (all Gaussian parameters; several scenes; boxes cut at the grid's edge)."""
    scenes = [with_anisotropic(pile(30, centre=(0.36, -0.14), seed=15, dtype=torch.float64)),
              pile(20, seed=16, dtype=torch.float64)]
    g = Gaussians.collate(scenes)
    grid = GridDensityField.over(BOUNDS, 0.006, (0.005,), min_scale=0.004, cutoff_sigmas=3.0)
    proj = torch.randn(2, grid.M, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    out = []
    for flat in (True, False):
        grid.one_height_kernel = flat
        args = [t.clone().requires_grad_(True) for t in (g.means, g.quats, g.scales, g.opacities)]
        d = grid(Gaussians(*args, g.colors, batch=g.batch, num_scenes=2))
        (d * proj).sum().backward()
        out.append([d.detach()] + [a.grad for a in args])
    for a, b in zip(*out):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12 * float(b.abs().max()))
    assert out[0][0].abs().sum() > 0


@pytest.mark.parametrize("heights", [(0.003, 0.007), (0.005,)], ids=["2-heights", "1-height"])
def test_material_query_points_and_near_grid(heights):
    g = pile(50, seed=13)
    t = pile(50, centre=(0.6, 0.1), seed=14)
    P = material_query_points([g, t], BOUNDS, 0.0075, heights, radius=0.03)
    full = GridDensityField.over(BOUNDS, 0.0075, heights)
    near = full.near([g, t], radius=0.03)
    assert near.M == P.shape[0] and 0 < near.M < full.M
    assert torch.allclose(near.points, P, atol=1e-7)
    # the restricted field equals the full one at the kept points
    d_full, d_near = full(g)[0], near(g)[0]
    keep = torch.nonzero(near.col_map >= 0).squeeze(1)
    assert torch.allclose(d_full[keep], d_near, atol=1e-6)
    full.one_height_kernel = False  # a restricted grid keeps the kernel switch
    assert full.near([g, t], radius=0.03).one_height_kernel is False and near.one_height_kernel is True


def test_density_slice_image_orientation():
    g = Gaussians(torch.tensor([[0.37, 0.13, 0.005]]), torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), 0.004),
                  torch.ones(1), torch.zeros(1, 3))
    img = density_slice_image(g, BOUNDS, z=0.005, pixel=0.005)
    assert img.shape == (60, 60) and img.dtype == np.float32
    i, j = np.unravel_index(np.argmax(img), img.shape)
    assert i < 10 and j < 10  # near x_min (left) and y_max (top)
    assert 0.5 < img.max() <= 1.0 + 1e-6


# ---------------------------------------------------------------------------- limits


def test_project_pushes_respects_limits():
    gen = torch.Generator().manual_seed(15)
    u = torch.rand(4000, 4, generator=gen, dtype=torch.float64) * 1.0 - 0.25
    u[:, [0, 2]] += 0.5
    u[:100, 2:] = u[:100, :2] + 1e-4  # too short
    u[100:110] = u[100:110, :1]  # zero length
    u[110:115, 0] = float("nan")
    p = project_pushes(u, BOUNDS, MAX_LEN, MIN_LEN)
    assert pushes_feasible(p, BOUNDS, MAX_LEN, MIN_LEN)
    assert pushes_feasible(p.float(), BOUNDS, MAX_LEN, MIN_LEN)
    assert torch.allclose(project_pushes(p, BOUNDS, MAX_LEN, MIN_LEN), p, atol=1e-12)
    ok = torch.tensor([[0.4, 0.0, 0.5, 0.05]], dtype=torch.float64)
    assert torch.equal(project_pushes(ok, BOUNDS, MAX_LEN, MIN_LEN), ok)
    long = torch.tensor([[0.36, 0.0, 0.64, 0.0]], dtype=torch.float64)
    pl = project_pushes(long, BOUNDS, MAX_LEN, MIN_LEN)[0]
    assert pl[:2].tolist() == [0.36, 0.0] and pl[3] == 0.0 and pl[2] == pytest.approx(0.36 + MAX_LEN, abs=2e-5)


# ---------------------------------------------------------------------------- MPC on a toy problem


@pytest.fixture(scope="module")
def toy_problem():
    dyn = SweepDynamics()
    z0 = pile(200, seed=16)
    u_star = torch.tensor([[0.50, -0.01, 0.52, 0.09]])
    with torch.no_grad():
        zt = dyn(z0, u_star)
    return dyn, z0, zt, u_star


def test_sweep_dynamics_is_batched_and_differentiable(toy_problem):
    dyn, z0, _, _ = toy_problem
    u = torch.tensor([[0.45, 0.0, 0.55, 0.0], [0.5, -0.05, 0.5, 0.05]], requires_grad=True)
    z = dyn(z0.repeat(2), u)
    assert z.num_scenes == 2 and len(z) == 2 * len(z0)
    assert torch.allclose(z.scene(0).means, dyn(z0, u[:1]).means)
    assert torch.allclose(z.scene(1).means, dyn(z0, u[1:]).means)  # each scene under its own push
    assert not torch.allclose(z.scene(0).means, z.scene(1).means)
    z.means.sum().backward()
    assert torch.isfinite(u.grad).all() and u.grad.abs().sum() > 0


def test_sweep_dynamics_carries_swept_gaussians_to_the_blade_front():
    """The ``sweep`` baseline's model: a Gaussian in the swept rectangle ends on the blade's final front
    face (push end + half the blade thickness); beside the blade, behind its start or beyond its end
    front it stays; heights, rotations and opacities never change."""
    from types import SimpleNamespace

    dyn = SweepDynamics.for_sim(SimpleNamespace(pusher_length=0.10, pusher_thickness=0.008))
    assert (dyn.width, dyn.front) == (0.10, 0.004) and dyn.describe() == "analytic-w100mm-f4mm-tau2mm"
    xy = torch.tensor([[0.52, 0.00], [0.55, 0.03], [0.52, 0.08], [0.45, 0.0], [0.60, 0.0]], dtype=torch.float64)
    n = len(xy)
    z = Gaussians(means=torch.cat([xy, torch.full((n, 1), 0.005, dtype=torch.float64)], 1),
                  quats=torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64).repeat(n, 1),
                  scales=torch.full((n, 3), 0.004, dtype=torch.float64),
                  opacities=torch.full((n,), 0.9, dtype=torch.float64),
                  colors=torch.full((n, 3), 0.5, dtype=torch.float64))
    u = torch.tensor([0.50, 0.0, 0.56, 0.0], dtype=torch.float64)  # 6 cm along +x
    out = dyn(z, u)
    moved = out.means[:, 0] - z.means[:, 0]
    assert torch.allclose(out.means[:2, 0], torch.tensor([0.564, 0.564], dtype=torch.float64), atol=1e-4)
    assert moved[2:].abs().max() < 1e-4  # beside the blade (8 cm across), behind the start, beyond the end
    assert torch.equal(out.means[:, 1:], z.means[:, 1:]) and torch.equal(out.quats, z.quats)
    assert torch.equal(out.opacities, z.opacities) and torch.equal(out.scales, z.scales)
    with pytest.raises(ValueError, match="width > 0"):
        SweepDynamics(width=0.0)


def test_mpc_recovers_a_known_push(toy_problem):
    dyn, z0, zt, u_star = toy_problem
    calls = []

    def counted(z, u):
        calls.append(z.num_scenes)
        return dyn(z, u)

    # the hidden push starts inside the pile, which the toy model allows: no landing penalty here;
    # the paper's cost (no leak term), whose optimum is c = 0 -- with the leak term see below
    cfg = PlanConfig(num_samples=16, num_iters=20, horizon=1, landing_weight=0.0, leak_weight=0.0, hole_weight=0.0, coarse_scale=0.0,
                     candidate_groups=1)
    mpc = GradientMPC(counted, cfg, BOUNDS, MAX_LEN, MIN_LEN)
    r = mpc.plan(z0, zt, torch.Generator().manual_seed(0))
    K, N, T = 16, 20, 1
    # batched: one call per horizon step and iterate (+ the chosen rollout), never one per candidate
    assert calls.count(K) == (N + 1) * T and calls.count(1) == T and len(calls) == (N + 1) * T + T
    assert r.cost_history.shape == (N + 1, K) and torch.isfinite(r.cost_history).all()
    assert r.initial_actions.shape == (K, T, 4) and r.final_actions.shape == (K, T, 4)
    assert r.actions.shape == (T, 4) and len(r.rollout) == T + 1 and len(r.init_kinds) == K
    assert r.best_sequence is r.actions and r.final_sequences is r.final_actions and r.best_cost == r.cost
    assert r.cost == pytest.approx(float(r.cost_history.min()), rel=1e-6)
    assert r.cost == pytest.approx(float(r.cost_history[r.best_iter, r.best_index]), rel=1e-6)
    # far below the cost of doing nothing and of the best initial sample
    assert r.cost < 0.01 * r.cost_now
    assert r.cost < 0.2 * float(r.cost_history[0].min())
    # the chosen push reproduces the effect of the hidden one
    assert chamfer(z0.means, zt.means) > 0.015
    assert chamfer(r.rollout[-1].means, zt.means) < 0.003
    with torch.no_grad():
        again = dyn(z0, torch.as_tensor(r.action, dtype=torch.float32)[None])
    assert chamfer(again.means, zt.means) < 0.003
    # limits hold for every candidate, before and after optimisation
    for u in (r.initial_actions, r.final_actions, r.actions):
        assert pushes_feasible(u, BOUNDS, MAX_LEN, MIN_LEN)
    assert r.plan_s > 0 and set(r.timings) == {"init_s", "optimise_s", "rollout_s", "rounds", "fallback"}
    assert r.timings["rounds"] == 1.0 and r.timings["fallback"] == 0.0
    # with the default leak term the optimum keeps the target's own fringe as cost, and the same push is found
    leaky = GradientMPC(dyn, PlanConfig(num_samples=16, num_iters=20, landing_weight=0.0), BOUNDS, MAX_LEN, MIN_LEN)
    assert leaky.leak is not None
    r2 = leaky.plan(z0, zt, torch.Generator().manual_seed(0))
    assert r2.cost < 0.2 * r2.cost_now and chamfer(r2.rollout[-1].means, zt.means) < 0.003


def test_landing_penalty_counts_material_under_the_put_down_blade():
    z = pile(60, centre=(0.5, 0.0), radius=0.02, seed=3)
    mpc = GradientMPC(SweepDynamics(), PlanConfig(), BOUNDS, MAX_LEN, MIN_LEN, pusher_length=0.10,
                      pusher_thickness=0.008)
    on = torch.tensor([[0.5, 0.0, 0.6, 0.0]])  # blade put down across the middle of the pile
    behind = torch.tensor([[0.45, 0.0, 0.55, 0.0]])  # 3 cm behind the pile's edge
    side = torch.tensor([[0.5, 0.09, 0.6, 0.09]])  # beside it: the 10 cm blade spans y in [0.04, 0.14]
    assert float(mpc.landing(z, on)) == pytest.approx(1.0)
    assert float(mpc.landing(z, behind)) < 1e-6 and float(mpc.landing(z, side)) < 1e-6
    # the gradient moves a start at the pile's edge off the material (towards -x here)
    with torch.no_grad():
        xs = [x for x in np.arange(0.45, 0.50, 0.0005) if 0.05 < float(mpc.landing(z, torch.tensor([[x, 0.0, x + 0.1, 0.0]]))) < 0.95]
    assert xs, "no partial overlap found"
    edge = torch.tensor([[xs[0], 0.0, xs[0] + 0.1, 0.0]], dtype=torch.float32, requires_grad=True)
    lv = mpc.landing(z, edge)
    lv.sum().backward()
    assert float(edge.grad[0, 0]) > 0  # increasing x0 would put more material under the blade


def test_mpc_avoids_putting_the_pusher_down_on_material():
    """The hidden push starts 1 cm behind the pile; pushes that land on the pile can reach a similar
    state in the toy model, but the landing penalty steers the planner to an off-material start."""
    dyn = SweepDynamics()
    z0 = pile(200, seed=16)
    u_star = torch.tensor([[0.46, 0.0, 0.505, 0.0]])
    with torch.no_grad():
        zt = dyn(z0, u_star)
    mpc = GradientMPC(dyn, PlanConfig(num_samples=16, num_iters=20, landing_weight=1.0), BOUNDS, MAX_LEN, MIN_LEN)
    r = mpc.plan(z0, zt, torch.Generator().manual_seed(0))
    assert float(mpc.landing(z0, r.actions[:1])) < 0.34  # at most one Gaussian's worth under the blade
    assert chamfer(r.rollout[-1].means, zt.means) < 0.003  # and it still solves the task
    assert r.cost < 0.05 * r.cost_now


def test_length_penalty_charges_only_the_excess_and_shortens_long_pushes():
    """Two pushes that the toy model maps to the same state (the long one starts further behind the
    pile): without the penalty they score the same; with it the long one pays exactly
    length_penalty * c(Z_0) * excess, and the gradient shortens it (moves its start forward)."""
    z0 = pile(60, centre=(0.47, 0.0), radius=0.015, seed=4, dtype=torch.float64)
    dyn = SweepDynamics()
    short = torch.tensor([[[0.445, 0.0, 0.515, 0.0]]], dtype=torch.float64)  # 7 cm: under length_free
    long_ = torch.tensor([[[0.375, 0.0, 0.515, 0.0]]], dtype=torch.float64)  # 14 cm
    with torch.no_grad():
        zt = dyn(z0, short[:, 0])
    base = dict(landing_weight=0.0, leak_weight=0.0, hole_weight=0.0, coarse_scale=0.0)
    off = GradientMPC(dyn, PlanConfig(**base), BOUNDS, MAX_LEN, MIN_LEN)
    on = GradientMPC(dyn, PlanConfig(length_penalty=0.2, length_free=0.08, **base), BOUNDS, MAX_LEN, MIN_LEN)
    excess = float(on.length_excess(long_[:, 0])[0])
    assert excess == pytest.approx((0.14 - 0.08) / (MAX_LEN - 0.08), rel=1e-6)
    assert float(on.length_excess(short[:, 0])[0]) == 0.0
    d_t = off.density(zt)[0]
    c_now = float(off.cost(z0, d_t)[0])
    with torch.no_grad():
        s_off = [float(off.score(z0.repeat(1), u, d_t, c_now)[0]) for u in (short, long_)]
        s_on = [float(on.score(z0.repeat(1), u, d_t, c_now)[0]) for u in (short, long_)]
    assert s_off[1] == pytest.approx(s_off[0], abs=1e-6 * c_now)  # the same predicted state
    assert s_on[0] == pytest.approx(s_off[0], abs=1e-12)  # no charge within length_free
    assert s_on[1] - s_off[1] == pytest.approx(0.2 * c_now * excess, rel=1e-6)
    u = long_.clone().requires_grad_(True)
    on.score(z0.repeat(1), u, d_t, c_now).sum().backward()
    assert float(u.grad[0, 0, 0]) == pytest.approx(-0.2 * c_now / (MAX_LEN - 0.08), rel=1e-3)


def test_coarse_term_sees_material_far_from_the_target():
    """With a 12 mm density floor the fine cost is flat for a pile 20 cm from its target; the
    coarse term (coarse_scale = 4 cm) gives a gradient that moves the pile towards the target, and
    it keeps c = 0 for identical sets and the fine cost's value with coarse_scale = 0."""
    z = pile(80, centre=(0.42, -0.08), radius=0.015, seed=5, dtype=torch.float64)
    offset = torch.tensor([0.14, 0.15, 0.0], dtype=torch.float64)
    zt = z.replace(means=z.means + offset)
    toward = offset / offset.norm()
    fine = GradientMPC(SweepDynamics(), PlanConfig(leak_weight=0.0, hole_weight=0.0, coarse_scale=0.0), BOUNDS, MAX_LEN, MIN_LEN)
    both = GradientMPC(SweepDynamics(), PlanConfig(coarse_scale=0.04, leak_weight=0.0, hole_weight=0.0), BOUNDS, MAX_LEN, MIN_LEN)
    assert both.density(z).shape[-1] == fine.density(z).shape[-1] + both.coarse.M

    def slope(mpc):
        d_t = mpc.density(zt)[0]
        t = torch.zeros((), dtype=torch.float64, requires_grad=True)
        c = mpc.cost(z.replace(means=z.means + t * toward), d_t)[0]
        (g,) = torch.autograd.grad(c, t)
        return float(g), float(c.detach())

    g_fine, c_fine = slope(fine)
    g_both, c_both = slope(both)
    assert g_both < 0 and abs(g_fine) < 1e-3 * abs(g_both)
    assert c_both > c_fine > 0
    assert float(both.cost(zt, both.density(zt)[0])[0]) == 0.0
    d_t = fine.density(zt)[0]
    assert float(fine.cost(z, d_t)[0]) == float(density_cost(fine.field(z), d_t)[0])


def test_outside_weight_counts_stray_material_more():
    """Query points where the target has no material get weight 1 + outside_weight: identical sets
    still cost 0, a uniform weight gives the plain mean, and a Gaussian left 6 cm outside the
    target raises the cost relative to a shape difference inside it."""
    zt = pile(60, centre=(0.5, 0.0), radius=0.03, seed=2, dtype=torch.float64)
    plain = GradientMPC(SweepDynamics(), PlanConfig(leak_weight=0.0, hole_weight=0.0, coarse_scale=0.0), BOUNDS, MAX_LEN, MIN_LEN)
    heavy = GradientMPC(SweepDynamics(), PlanConfig(outside_weight=3.0, leak_weight=0.0, hole_weight=0.0, coarse_scale=0.0), BOUNDS, MAX_LEN, MIN_LEN)
    d_t = plain.density(zt)[0]
    w = outside_weights(d_t, 3.0, 0.05)
    assert set(torch.unique(w).tolist()) == {1.0, 4.0}
    assert float(w[plain.field.points64[:, :2].sub(torch.tensor([0.5, 0.0], dtype=torch.float64)).norm(dim=1)
                   < 0.02].max()) == 1.0  # inside the pile: weight 1
    d = plain.density(pile(60, centre=(0.51, 0.0), seed=3, dtype=torch.float64))[0]
    assert torch.allclose(density_cost(d, d_t, torch.ones_like(d_t)), density_cost(d, d_t))
    assert float(heavy.cost(zt, d_t)[0]) == 0.0
    stray = zt.replace(means=zt.means.clone())
    stray.means[0, 0] += 0.09  # one Gaussian from the rim to 6 cm outside the pile
    inside = zt.replace(means=zt.means.clone())
    inside.means[0, :2] = torch.tensor([0.5, 0.0], dtype=torch.float64)  # the same one, moved to the centre
    ratio = lambda m: float(m.cost(stray, d_t)[0]) / float(m.cost(inside, d_t)[0])  # noqa: E731
    assert ratio(heavy) > 2.0 * ratio(plain)


def test_leak_term_sees_material_just_outside_the_target():
    """The 12 mm fine cost cannot tell a Gaussian 5 mm beyond the target's rim from one 15 mm
    beyond it; the sharp leak term can, and its gradient pulls the stray one back in. The leak
    field's values follow the fine (and coarse) ones; the "mass" form charges a plan for the
    material of Z_0 not inside the target, so losing, lifting or spreading material outside changes
    nothing (the "squared" form rewards spreading it); leak_weight = 0 leaves the paper's cost."""
    zt = pile(60, centre=(0.5, 0.0), radius=0.03, seed=2, dtype=torch.float64)
    plain = GradientMPC(SweepDynamics(), PlanConfig(leak_weight=0.0, hole_weight=0.0, coarse_scale=0.0), BOUNDS, MAX_LEN, MIN_LEN)
    leak = GradientMPC(SweepDynamics(), PlanConfig(leak_weight=1.0, coarse_scale=0.0), BOUNDS, MAX_LEN, MIN_LEN)
    both = GradientMPC(SweepDynamics(), PlanConfig(leak_weight=1.0, coarse_scale=0.04), BOUNDS, MAX_LEN, MIN_LEN)
    assert plain.leak is None and leak.density(zt).shape[-1] == plain.field.M + leak.leak.M
    assert both.density(zt).shape[-1] == plain.field.M + both.coarse.M + both.leak.M
    assert torch.equal(both.density(zt)[0, -both.leak.M:], leak.leak(zt)[0])

    rim = int(zt.means[:, :2].sub(torch.tensor([0.5, 0.0], dtype=torch.float64)).norm(dim=1).argmax())

    def moved(x: float) -> Gaussians:  # the rim Gaussian put at (x, 0)
        z = zt.replace(means=zt.means.clone())
        z.means[rim, :2] = torch.tensor([x, 0.0], dtype=torch.float64)
        return z

    def cost_and_slope(mpc, x):  # cost, and d cost / dx of the rim Gaussian (> 0: pulled inwards)
        d_t = mpc.density(zt)[0]
        t = torch.zeros((), dtype=torch.float64, requires_grad=True)
        z = moved(x)
        shift = torch.zeros_like(z.means)
        shift[rim, 0] = 1.0
        c = mpc.cost(z.replace(means=z.means + t * shift), d_t)[0]
        (g,) = torch.autograd.grad(c, t)
        return float(c.detach()), float(g)

    near_p, far_p = cost_and_slope(plain, 0.535), cost_and_slope(plain, 0.545)
    near_l, far_l = cost_and_slope(leak, 0.535), cost_and_slope(leak, 0.545)
    assert abs(far_p[0] - near_p[0]) < 0.01 * near_p[0]  # the fine cost: flat beyond the rim
    assert far_l[0] > 1.3 * near_l[0]  # the leak term: farther out costs more
    assert far_l[1] > 30 * abs(far_p[1]) > 0  # ... and pulls it back (88x here)
    assert cost_and_slope(leak, 0.5)[0] < near_l[0]  # at the centre it costs least

    d_t = leak.leak(zt)[0]
    peak = float(d_t.max())
    d = leak.leak(moved(0.55))[0]
    out = d_t <= 0.05 * peak
    assert torch.isclose(leak_cost(d, d_t, 0.05), d[out].sum() / d.numel())
    assert torch.isclose(leak_cost(d, d_t, 0.05, "squared"), (d[out] ** 2).sum() / d.numel())
    assert 0.0 <= float(leak_cost(d_t, d_t, 0.05)) <= 0.05 * peak  # the target: its own fringe only

    # far from the target, power 1 counts material, power 2 rewards scattering it
    far = pile(40, centre=(0.40, -0.10), radius=0.01, seed=4, dtype=torch.float64)
    spread = far.replace(means=far.means + torch.cat([(far.means[:, :2] - far.means[:, :2].mean(0)) * 3.0,
                                                      torch.zeros(len(far), 1, dtype=torch.float64)], 1))
    lin = [float(leak_cost(leak.leak(g)[0], d_t, 0.05)) for g in (far, spread)]
    sq = [float(leak_cost(leak.leak(g)[0], d_t, 0.05, "squared")) for g in (far, spread)]
    assert abs(lin[1] - lin[0]) < 0.02 * lin[0]
    assert sq[1] < 0.5 * sq[0]

    # mass form against the material a plan starts from: lost or lifted material outside still counts
    z0 = moved(0.56)
    mass0 = leak.leak_mass(z0)
    assert mass0 == pytest.approx(float(leak.leak(z0)[0].mean()))
    lost = z0.replace(opacities=z0.opacities.clone())
    lost.opacities[rim] = 0.0
    lifted = z0.replace(means=z0.means.clone())
    lifted.means[rim, 2] += 0.03
    d_tp = leak.density(zt)[0]
    c0 = float(leak.cost(z0, d_tp, mass0)[0])
    assert float(leak.cost(z0, d_tp)[0]) == pytest.approx(c0)  # mass0 of z itself: the same
    for g in (lost, lifted):
        fine_drop = float(plain.cost(z0, plain.density(zt)[0])[0] - plain.cost(g, plain.density(zt)[0])[0])
        assert float(leak.cost(g, d_tp, mass0)[0]) == pytest.approx(c0 - fine_drop, rel=1e-6)
        assert float(leak.cost(g, d_tp)[0]) < c0 - fine_drop  # without mass0, vanishing would pay
    assert float(leak.cost(moved(0.5), d_tp, mass0)[0]) < c0
    off = GradientMPC(SweepDynamics(), PlanConfig(leak_weight=0.0, hole_weight=0.0, coarse_scale=0.0), BOUNDS, MAX_LEN, MIN_LEN)
    d_tp = plain.density(zt)[0]
    assert float(off.cost(moved(0.55), d_tp)[0]) == float(density_cost(plain.field(moved(0.55)), d_tp)[0])


def test_candidate_groups_split_the_batch_and_keep_the_maths(toy_problem):
    """K candidates in candidate_groups batches: one call of f per batch and step, on worker threads
    when allowed; the threads do not change the plan by a bit, and one batch of K gives the same
    plan up to float rounding (the candidates never interact)."""
    import threading

    dyn, z0, zt, _ = toy_problem
    calls, lock = [], threading.Lock()

    def counted(z, u):
        with lock:
            calls.append((z.num_scenes, threading.current_thread().name))
        return dyn(z, u)

    def plan(**kw):
        calls.clear()
        cfg = PlanConfig(num_samples=7, num_iters=4, landing_weight=0.0, **kw)
        return GradientMPC(counted, cfg, BOUNDS, MAX_LEN, MIN_LEN).plan(z0, zt, torch.Generator().manual_seed(3))

    side = plan(candidate_groups=2, group_threads=2)
    sizes = sorted({n for n, _ in calls})
    assert sizes == [1, 3, 4] and sum(n for n, _ in calls) == 7 * 5 + 1  # batches of 4 and 3, (N + 1) calls each
    assert {name for n, name in calls if n > 1} and all(name.startswith("plan") for n, name in calls if n > 1)
    serial = plan(candidate_groups=2, group_threads=1)
    assert all(name == threading.current_thread().name for _, name in calls)
    assert torch.equal(side.cost_history, serial.cost_history) and torch.equal(side.final_actions, serial.final_actions)
    assert torch.equal(side.actions, serial.actions) and side.best_index == serial.best_index
    one = plan(candidate_groups=1)
    assert sorted({n for n, _ in calls}) == [1, 7]
    assert side.cost_history.shape == one.cost_history.shape == (5, 7)
    assert torch.allclose(side.cost_history, one.cost_history, rtol=1e-5, atol=1e-9)
    assert torch.allclose(side.final_actions, one.final_actions, atol=1e-6)
    many = plan(candidate_groups=64)  # more groups than candidates: one candidate per batch
    assert many.cost_history.shape == (5, 7) and torch.allclose(many.final_actions, one.final_actions, atol=1e-6)


def test_group_threads_follow_the_cpu_share():
    from workbench.threads import available_cpus, cpu_share, set_cpu_share

    mpc = GradientMPC(SweepDynamics(), PlanConfig(), BOUNDS, MAX_LEN, MIN_LEN)
    try:
        set_cpu_share(1)
        assert cpu_share() == 1 and mpc.group_threads(2) == 1
        set_cpu_share(None)
        assert cpu_share() == available_cpus() and mpc.group_threads(2) == min(2, available_cpus())
        assert mpc.group_threads(1) == 1
        fixed = GradientMPC(SweepDynamics(), PlanConfig(group_threads=3), BOUNDS, MAX_LEN, MIN_LEN)
        set_cpu_share(1)
        assert fixed.group_threads(2) == 2 and fixed.group_threads(8) == 3  # an explicit count is taken as given
    finally:
        set_cpu_share(None)


def test_planning_freezes_model_parameters_and_keeps_the_gradient():
    """The planner differentiates w.r.t. the pushes only: under frozen_parameters the gradient of the
    objective w.r.t. u is bit-identical, no weight gradient is made, and requires_grad is restored;
    with the prebuilt graph of Z_0 as well, the whole plan equals the plain one bit for bit."""
    from workbench.dynamics.config import ModelConfig
    from workbench.dynamics.model import GaussianDynamics

    torch.manual_seed(0)
    model = GaussianDynamics(ModelConfig(hidden=16, message_hidden=8, message_passing_steps=2)).eval()
    z0 = pile(40, seed=4)
    zt = pile(40, centre=(0.52, 0.02), seed=5)
    mpc = GradientMPC(model, PlanConfig(num_samples=3, num_iters=2), BOUNDS, MAX_LEN, MIN_LEN)
    d_t = mpc.density(zt)[0]
    u = torch.tensor([[[0.45, 0.0, 0.53, 0.0]], [[0.5, -0.06, 0.5, 0.02]], [[0.56, 0.03, 0.47, 0.0]]],
                     requires_grad=True)

    def grad_u():
        (g,) = torch.autograd.grad(mpc.score(z0.repeat(3), u, d_t, 1.0).sum(), u)
        return g

    g_trainable = grad_u()
    with frozen_parameters(model):
        assert not any(p.requires_grad for p in model.parameters())
        g_frozen = grad_u()
    assert g_trainable.abs().sum() > 0 and torch.equal(g_trainable, g_frozen)
    assert all(p.requires_grad for p in model.parameters())
    fast = mpc.plan(z0, zt, torch.Generator().manual_seed(0))
    assert all(p.requires_grad and p.grad is None for p in model.parameters())
    # a plain callable: trainable weights and the graph rebuilt at every step -- the same plan, bit for bit
    plain = GradientMPC(lambda z, u: model(z, u), mpc.cfg, BOUNDS, MAX_LEN, MIN_LEN)
    slow = plain.plan(z0, zt, torch.Generator().manual_seed(0))
    assert mpc._first_step_edges(z0.repeat(3)) is not None and plain._first_step_edges(z0.repeat(3)) is None
    assert torch.equal(fast.actions, slow.actions) and torch.equal(fast.cost_history, slow.cost_history)


def test_retry_rounds_when_no_push_beats_not_pushing(toy_problem):
    """retry_rounds: a round whose best is no better than not pushing is followed by fresh rounds
    (at z0 == target every push is worse); a round that improves ends the search."""
    dyn, z0, zt, _ = toy_problem
    cfg = PlanConfig(num_samples=4, num_iters=3, landing_weight=0.0, retry_rounds=2)
    mpc = GradientMPC(dyn, cfg, BOUNDS, MAX_LEN, MIN_LEN)
    stuck = mpc.plan(z0, z0, torch.Generator().manual_seed(0))
    assert stuck.timings["rounds"] == 3.0 and stuck.cost_history.shape == (4, 12)
    assert stuck.initial_actions.shape == (12, 1, 4) and len(stuck.init_kinds) == 12
    assert stuck.cost == pytest.approx(float(stuck.cost_history.min()), rel=1e-6)
    assert stuck.cost == pytest.approx(float(stuck.cost_history[stuck.best_iter, stuck.best_index]), rel=1e-6)
    assert pushes_feasible(stuck.final_actions, BOUNDS, MAX_LEN, MIN_LEN)
    solved = mpc.plan(z0, zt, torch.Generator().manual_seed(0))
    assert solved.timings["rounds"] == 1.0 and solved.cost < solved.cost_now
    once = GradientMPC(dyn, PlanConfig(num_samples=4, num_iters=3, landing_weight=0.0), BOUNDS, MAX_LEN, MIN_LEN)
    assert torch.equal(once.plan(z0, zt, torch.Generator().manual_seed(0)).actions, solved.actions)


def test_retry_iters_shortens_only_the_retry_rounds(toy_problem):
    """retry_iters: the first round keeps num_iters steps, each retry round takes retry_iters (its
    history padded with NaN below its last row); a first round that succeeds plans exactly as
    without it."""
    dyn, z0, zt, _ = toy_problem
    base = dict(num_samples=4, num_iters=4, landing_weight=0.0, retry_rounds=2)
    mpc = GradientMPC(dyn, PlanConfig(**base, retry_iters=2), BOUNDS, MAX_LEN, MIN_LEN)
    stuck = mpc.plan(z0, z0, torch.Generator().manual_seed(0))
    h = stuck.cost_history
    assert stuck.timings["rounds"] == 3.0 and h.shape == (5, 12)
    assert torch.isfinite(h[:, :4]).all() and torch.isfinite(h[:3, 4:]).all() and torch.isnan(h[3:, 4:]).all()
    assert stuck.cost == pytest.approx(float(h[torch.isfinite(h)].min()), rel=1e-6)
    assert pushes_feasible(stuck.final_actions, BOUNDS, MAX_LEN, MIN_LEN)
    full = GradientMPC(dyn, PlanConfig(**base), BOUNDS, MAX_LEN, MIN_LEN)
    assert torch.equal(mpc.plan(z0, zt, torch.Generator().manual_seed(0)).actions,
                       full.plan(z0, zt, torch.Generator().manual_seed(0)).actions)


def test_rebalance_samples_move_surplus_to_the_short_region():
    """init_rebalance: with all material in target disc A (twice its share) and disc B empty, every
    rebalance push starts at A's material and ends on B's target Gaussians, 10 cm away (the
    'transfer' kind only sends material that is far from every target Gaussian)."""
    a, b = (0.45, 0.0), (0.55, 0.0)
    ga, gb = pile(40, centre=a, radius=0.02, seed=1), pile(40, centre=b, radius=0.02, seed=2)
    zt = Gaussians(**{k: torch.cat([getattr(ga, k), getattr(gb, k)]) for k in
                      ("means", "quats", "scales", "opacities", "colors")})
    z0 = pile(80, centre=a, radius=0.02, seed=3)
    cfg = PlanConfig(num_samples=12, init_mix=(0.0, 0.0, 0.0), init_rebalance=1.0, init_jitter=0.0)
    mpc = GradientMPC(SweepDynamics(), cfg, BOUNDS, MAX_LEN, MIN_LEN)
    f = mpc.field
    assert torch.equal(f.nearest_index(f.points64), torch.arange(f.M))
    assert torch.equal(f.nearest_index(f.points64 + 0.4 * f.hx), torch.arange(f.M))
    u, kinds = mpc.sample_initial(z0, zt, torch.Generator().manual_seed(0))
    assert kinds == ["rebalance"] * 12 and pushes_feasible(u, BOUNDS, MAX_LEN, MIN_LEN)
    start, end = u[:, 0, :2], u[:, 0, 2:]
    ta, tb = torch.tensor(a), torch.tensor(b)
    assert ((start - ta).norm(dim=1) < 0.02 + cfg.approach_distance + 1e-6).all()
    assert ((end - tb).norm(dim=1) < 0.021).all()
    assert (end[:, 0] > start[:, 0]).all()  # every one pushes from A towards B
    mixed = GradientMPC(SweepDynamics(), PlanConfig(num_samples=12, init_mix=(1.0, 0.0, 0.0), init_rebalance=1.0),
                        BOUNDS, MAX_LEN, MIN_LEN)
    assert mixed.sample_initial(z0, zt)[1] == ["transfer"] * 6 + ["rebalance"] * 6


def test_nudge_samples_carry_a_stray_gaussian_onto_the_nearest_target_gaussian():
    """init_nudge: one stray Gaussian 2 cm right of a target disc (every other Gaussian on the target):
    every nudge push starts 1.2-2 cm behind the stray one on the far side, at most 3 cm off along the
    blade, points at the nearest target Gaussian and ends ~9 mm short of it (the blade face and half a
    cube ahead of the blade's centre line deliver the cube there), or nudge_overshoot farther; a zero
    share draws none."""
    zt = pile(40, centre=(0.5, 0.0), radius=0.02, seed=1)
    stray = torch.tensor([[0.54, 0.0, 0.005]])
    z0 = Gaussians(**{k: torch.cat([getattr(zt, k), getattr(zt, k)[:1]]) for k in
                      ("means", "quats", "scales", "opacities", "colors")})
    z0.means = torch.cat([zt.means, stray])
    cfg = PlanConfig(num_samples=8, init_mix=(0.0, 0.0, 0.0), init_nudge=1.0, init_nudge_where="always",
                     init_jitter=0.0)
    mpc = GradientMPC(SweepDynamics(), cfg, BOUNDS, MAX_LEN, MIN_LEN)
    u, kinds = mpc.sample_initial(z0, zt, torch.Generator().manual_seed(0))
    assert kinds == ["nudge"] * 8 and pushes_feasible(u, BOUNDS, MAX_LEN, MIN_LEN)
    start, end = u[:, 0, :2].double(), u[:, 0, 2:].double()
    a = stray[0, :2].double()
    j = torch.cdist(stray[:, :2], zt.means[:, :2]).argmin()
    b = zt.means[j, :2].double()
    dn = (b - a) / (b - a).norm()
    side = torch.stack([-dn[1], dn[0]])
    back, off = ((a - start) @ dn), ((start - a) @ side)
    assert ((back > 0.012 - 1e-6) & (back < 0.02 + 1e-6)).all() and (off.abs() <= 0.03 + 1e-6).all()
    d = end - start
    assert torch.allclose(d / d.norm(dim=1, keepdim=True), dn.expand(8, 2), atol=1e-5)
    assert torch.allclose((end - a) @ dn, ((b - a).norm() - 0.009).expand(8), atol=1e-5)
    deeper = GradientMPC(SweepDynamics(), dataclasses.replace(cfg, nudge_overshoot=0.005), BOUNDS, MAX_LEN, MIN_LEN)
    u5 = deeper.sample_initial(z0, zt, torch.Generator().manual_seed(0))[0][:, 0].double()
    assert torch.allclose(u5[:, :2], start) and torch.allclose((u5[:, 2:] - a) @ dn, ((end - a) @ dn) + 0.005, atol=1e-5)
    none = GradientMPC(SweepDynamics(), PlanConfig(num_samples=8, init_nudge=0.0), BOUNDS, MAX_LEN, MIN_LEN)
    assert "nudge" not in none.sample_initial(z0, zt)[1]


def test_nudge_tries_keep_the_draw_whose_blade_lands_on_the_least_material():
    """nudge_tries: a stray Gaussian 2 cm right of a target disc, and a wall of target Gaussians 2.6 cm
    behind it where the plain nudge's blade is put down (across the push, 10 cm long). Every candidate
    keeps, of its draws, one with at most as many Gaussians under the blade as its plain (first) draw,
    fewer on the whole; its direction turns by at most nudge_max_turn_deg and it still carries the stray
    Gaussian towards the disc. One try draws exactly the plain nudges."""
    disc = pile(40, centre=(0.5, 0.0), radius=0.02, seed=1)
    wall_xy = torch.stack([torch.full((21,), 0.566), torch.linspace(-0.05, 0.05, 21)], 1)
    wall = Gaussians(means=torch.cat([wall_xy, torch.full((21, 1), 0.005)], 1), quats=disc.quats[:21],
                     scales=disc.scales[:21], opacities=disc.opacities[:21], colors=disc.colors[:21])
    keys = ("means", "quats", "scales", "opacities", "colors")
    zt = Gaussians(**{k: torch.cat([getattr(disc, k), getattr(wall, k)]) for k in keys})
    z0 = Gaussians(**{k: torch.cat([getattr(zt, k), getattr(zt, k)[:1]]) for k in keys})
    z0.means = torch.cat([zt.means, torch.tensor([[0.54, 0.0, 0.005]])])
    base = dict(num_samples=16, init_mix=(0.0, 0.0, 0.0), init_nudge=1.0, init_nudge_where="always", init_jitter=0.0)

    def draw(**kw):
        mpc = GradientMPC(SweepDynamics(), PlanConfig(**base, **kw), BOUNDS, MAX_LEN, MIN_LEN)
        u = mpc.sample_initial(z0, zt, torch.Generator().manual_seed(0))[0][:, 0]
        return mpc, u

    mpc, plain = draw()
    assert torch.equal(draw(nudge_tries=1)[1], plain)
    _, tried = draw(nudge_tries=8, nudge_max_turn_deg=40.0)
    assert pushes_feasible(tried[:, None], BOUNDS, MAX_LEN, MIN_LEN)
    means, opac = z0.means[None].expand(16, -1, -1), z0.opacities[None].expand(16, -1)
    n_plain, n_tried = mpc._under_blade(means, opac, plain), mpc._under_blade(means, opac, tried)
    assert (n_tried <= n_plain + 1e-9).all() and n_tried.sum() < 0.5 * n_plain.sum() and (n_plain > 0).sum() >= 12
    a = z0.means[-1, :2]
    b = zt.means[torch.cdist(a[None], zt.means[:, :2]).argmin(), :2]
    assert b[0] < 0.52  # the nudge heads for the disc, not for the wall
    d = tried[:, 2:] - tried[:, :2]
    cos = (d / d.norm(dim=1, keepdim=True)) @ ((b - a) / (b - a).norm())
    assert (cos >= math.cos(math.radians(40.0)) - 1e-5).all()
    assert (((a - tried[:, :2]) * d / d.norm(dim=1, keepdim=True)).sum(1) > 0.005).all()  # the blade put down behind it: it is carried


def test_retry_rounds_only_for_one_region_targets_and_the_finisher_everywhere():
    """PlanConfig.for_regions: the retry rounds run on one-region targets (collect, redistribute) and are
    dropped for split's two discs (retry_max_regions = 0 keeps them everywhere); the finisher runs on every
    target (finish_max_regions = 0, schema 6; 1 drops it on split). The balance term and the finisher's
    shares and transfers are dropped for one region (where they are constant) and kept for two."""
    cfg = PlanConfig()
    assert cfg.retry_rounds == 2 and cfg.retry_max_regions == 1 and cfg.balance_weight == 8.0
    assert cfg.finish_stray == 3 and cfg.finish_max_regions == 0
    assert cfg.finish_share_weight == 0.1 and cfg.finish_transfers
    one = cfg.for_regions(1)
    assert one.retry_rounds == 2 and one.balance_weight == 0.0 and one.num_samples == cfg.num_samples
    assert one.finish_stray == 3 and one.finish_share_weight == 0.0 and not one.finish_transfers
    two = cfg.for_regions(2)
    assert two.retry_rounds == 0 and two.num_samples == cfg.num_samples and cfg.retry_rounds == 2
    assert two.balance_weight == 8.0 and two.finish_stray == 3 and two.finish_transfers
    assert dataclasses.replace(one, balance_weight=cfg.balance_weight, finish_share_weight=0.1,
                               finish_transfers=True) == cfg  # nothing else changes
    assert dataclasses.replace(two, retry_rounds=2) == cfg
    schema5 = PlanConfig(finish_max_regions=1)
    assert schema5.for_regions(2).finish_stray == 0 and schema5.for_regions(1).finish_stray == 3
    always = PlanConfig(retry_max_regions=0)
    assert always.for_regions(2).retry_rounds == 2
    assert PlanConfig(retry_rounds=0).for_regions(1).retry_rounds == 0


def test_finish_stray_hole_only_on_targets_with_a_hole():
    """PlanConfig.for_target: finish_stray_hole replaces finish_stray on a target with a hole and
    nowhere else; 0 (or the finisher off) leaves the section as it is. The default (schema 7): up to
    8 strays and three copies per candidate on a ring, 3 and one copy elsewhere."""
    off = PlanConfig(finish_stray_hole=0, finish_samples_hole=0, finish_goal_region_hole=False)  # before schema 7
    assert off.for_target(True) == off and off.for_target(False) == off
    cfg = dataclasses.replace(off, finish_stray_hole=8)
    assert cfg.for_target(True).finish_stray == 8 and cfg.for_target(False).finish_stray == 3
    assert dataclasses.replace(cfg.for_target(True), finish_stray=3) == cfg  # nothing else changes
    assert PlanConfig(finish_stray=0).for_target(True) == PlanConfig(finish_stray=0)
    full = dataclasses.replace(off, finish_full_twin_hole=True)  # the full twin on a ring only
    assert (full.for_target(True).finish_lift, full.for_target(True).finish_iterations) == (0.0, 0)
    assert full.for_target(False) == full and full.for_target(True).finish_stray == 3
    assert dataclasses.replace(full.for_target(True), finish_lift=0.025, finish_iterations=20) == full
    copies = dataclasses.replace(off, finish_samples_hole=3)  # more copies of the estimate on a ring only
    assert copies.for_target(True).finish_samples == 3 and copies.for_target(False) == copies
    assert dataclasses.replace(copies.for_target(True), finish_samples=1) == copies
    assert PlanConfig(finish_stray=0).for_target(True).finish_samples == 1
    goal = dataclasses.replace(off, finish_goal_region_hole=True)  # the region as the goal on a ring only
    assert goal.for_target(True).finish_goal_region and goal.for_target(False) == goal
    assert dataclasses.replace(goal.for_target(True), finish_goal_region=False) == goal
    assert not PlanConfig(finish_stray=0).for_target(True).finish_goal_region  # the finisher off stays off
    d = PlanConfig()
    assert (d.for_target(True).finish_stray, d.for_target(True).finish_samples) == (8, 3)
    assert (d.for_target(False).finish_stray, d.for_target(False).finish_samples) == (3, 1)
    assert d.for_target(True).finish_goal_region and not d.for_target(False).finish_goal_region  # schema 8


def test_hole_fields_act_through_for_target_on_a_ring_only():
    """HOLE_FIELDS (what compose and the eval signature treat as ring-only): each is a [plan] field
    whose non-default value changes the finisher's settings on a target with a hole and nowhere else,
    and at its listed value changes nothing."""
    from workbench.planning.config import HOLE_FIELDS

    base = PlanConfig(**HOLE_FIELDS)
    assert base.for_target(True) == base and base.for_target(False) == base
    on = {"finish_stray_hole": 8, "finish_full_twin_hole": True, "finish_samples_hole": 3,
          "finish_goal_region_hole": True}
    assert set(on) == set(HOLE_FIELDS)
    for k, v in on.items():
        cfg = dataclasses.replace(base, **{k: v})
        assert cfg.for_target(True) != cfg, k
        assert cfg.for_target(False) == cfg, k
        assert dataclasses.replace(cfg.for_target(True), **{k: HOLE_FIELDS[k]}) != base, k  # it set another field


def test_hole_max_push_length_limits_the_planned_pushes_on_a_ring_only(toy_problem):
    """plan.hole_max_push_length: the planner's limit on a target with a hole where at most hole_cap_stray
    objects are estimated out (the simulator's elsewhere, or where it is longer); a limited planner's
    candidates, before and after optimisation, keep it."""
    cfg = PlanConfig(hole_max_push_length=0.06, hole_cap_stray=12)
    assert cfg.max_push_length_for(True, MAX_LEN) == 0.06 and cfg.max_push_length_for(False, MAX_LEN) == MAX_LEN
    assert cfg.max_push_length_for(True, MAX_LEN, stray=12) == 0.06
    assert cfg.max_push_length_for(True, MAX_LEN, stray=13) == MAX_LEN  # many out: long pushes still spread the pile
    assert cfg.max_push_length_for(False, MAX_LEN, stray=2) == MAX_LEN
    always = dataclasses.replace(cfg, hole_cap_stray=0)
    assert always.max_push_length_for(True, MAX_LEN, stray=40) == 0.06
    assert PlanConfig().max_push_length_for(True, MAX_LEN, stray=0) == MAX_LEN  # 0 = off
    assert PlanConfig(hole_max_push_length=0.5).max_push_length_for(True, MAX_LEN) == MAX_LEN
    dyn, z0, zt, _ = toy_problem
    base = dict(num_samples=8, num_iters=5, landing_weight=0.0, leak_weight=0.0, hole_weight=0.0, coarse_scale=0.0,
                candidate_groups=1)
    free = GradientMPC(dyn, PlanConfig(**base), BOUNDS, MAX_LEN, MIN_LEN)
    r_free = free.plan(z0, zt, torch.Generator().manual_seed(0))
    assert float((r_free.final_actions[..., 2:] - r_free.final_actions[..., :2]).norm(dim=-1).max()) > 0.07
    short = GradientMPC(dyn, PlanConfig(**base), BOUNDS, MAX_LEN, MIN_LEN)
    short.set_push_length_limit(0.06)
    assert short.max_push_length == 0.06
    r = short.plan(z0, zt, torch.Generator().manual_seed(0))
    for u in (r.initial_actions, r.final_actions, r.actions):
        assert pushes_feasible(u, BOUNDS, 0.06, MIN_LEN)
    short.set_push_length_limit(1.0)  # back to the simulator's limit, never beyond it, never below its minimum
    assert short.max_push_length == MAX_LEN
    short.set_push_length_limit(0.0)
    assert short.max_push_length == MIN_LEN


def test_coarse_fallback_round_when_no_push_beats_not_pushing(toy_problem):
    """fallback_coarse_scale: when no candidate beats not pushing (at z0 == target none can), one
    more round on the cost plus the coarse term runs and its best is executed; the result reports that
    push's objective on the planner's own cost. A round that improves never falls back."""
    dyn, z0, zt, _ = toy_problem
    base = dict(num_samples=4, num_iters=3, landing_weight=0.0, coarse_scale=0.0,  # the fallback's own coarse term
                retry_rounds=0)
    plain = GradientMPC(dyn, PlanConfig(**base), BOUNDS, MAX_LEN, MIN_LEN)
    fb = GradientMPC(dyn, PlanConfig(**base, fallback_coarse_scale=0.04), BOUNDS, MAX_LEN, MIN_LEN)
    assert fb.fallback is not None and fb.fallback.coarse is not None and fb.coarse is None
    r = fb.plan(z0, z0, torch.Generator().manual_seed(0))
    assert r.timings["fallback"] == 1.0 and r.timings["rounds"] == 2.0
    assert r.cost_history.shape == (4, 8) and len(r.init_kinds) == 8
    assert all(k.startswith("coarse:") for k in r.init_kinds[4:]) and r.best_index >= 4
    assert pushes_feasible(r.final_actions, BOUNDS, MAX_LEN, MIN_LEN) and pushes_feasible(r.actions, BOUNDS, MAX_LEN,
                                                                                            MIN_LEN)
    d0 = plain.density(z0)[0]
    assert r.cost == pytest.approx(float(plain.score(z0.repeat(1), r.actions[None], d0, r.cost_now)[0]), rel=1e-5)
    solved = fb.plan(z0, zt, torch.Generator().manual_seed(0))
    assert solved.timings["fallback"] == 0.0 and solved.cost < solved.cost_now
    assert torch.equal(solved.actions, plain.plan(z0, zt, torch.Generator().manual_seed(0)).actions)


def test_fallback_round_after_longer_retry_rounds(toy_problem):
    """retry_iters above num_iters and a coarse fallback together: the histories of different lengths
    are padded with NaN into one (iters + 1, K) table, and the plan is still feasible."""
    dyn, z0, _, _ = toy_problem
    cfg = PlanConfig(num_samples=4, num_iters=2, landing_weight=0.0, coarse_scale=0.0, retry_rounds=1,
                     retry_iters=4, fallback_coarse_scale=0.04)
    r = GradientMPC(dyn, cfg, BOUNDS, MAX_LEN, MIN_LEN).plan(z0, z0, torch.Generator().manual_seed(0))
    h = r.cost_history
    assert r.timings["fallback"] == 1.0 and h.shape == (5, 12) and len(r.init_kinds) == 12
    assert torch.isfinite(h[:, 4:8]).all() and torch.isnan(h[3:, :4]).all() and torch.isnan(h[3:, 8:]).all()
    assert pushes_feasible(r.actions, BOUNDS, MAX_LEN, MIN_LEN)


def test_mpc_horizon_two_and_warm_start(toy_problem):
    dyn, z0, zt, u_star = toy_problem
    cfg = PlanConfig(num_samples=6, num_iters=5, horizon=2, lr=0.005, landing_weight=0.0)  # u_star lands on the pile
    mpc = GradientMPC(dyn, cfg, BOUNDS, MAX_LEN, MIN_LEN)
    warm = torch.tensor([[0.50, -0.01, 0.52, 0.09], [0.2, 0.0, 0.9, 0.0]])  # 2nd step infeasible: projected
    r = mpc.plan(z0, zt, torch.Generator().manual_seed(1), warm_start=warm)
    assert r.actions.shape == (2, 4) and len(r.rollout) == 3 and r.init_kinds[-1] == "warm"
    for u in (r.initial_actions, r.final_actions):
        assert pushes_feasible(u, BOUNDS, MAX_LEN, MIN_LEN)
    # the warm sequence, projected into the limits, is the last candidate's start, and it starts
    # below every sampled candidate
    assert torch.allclose(r.initial_actions[-1], mpc.project(warm), atol=1e-6)
    assert float(r.initial_actions[-1, 1, 2]) < 0.9 - 1e-3  # its infeasible second push was shortened
    assert float(r.cost_history[0, -1]) < float(r.cost_history[0, :-1].min())
    assert r.cost < 0.1 * r.cost_now  # the warm start is already (nearly) optimal


def test_mpc_survives_degenerate_inputs():
    dyn = SweepDynamics()
    cfg = PlanConfig(num_samples=4, num_iters=2)
    mpc = GradientMPC(dyn, cfg, BOUNDS, MAX_LEN, MIN_LEN)
    z0 = pile(30, centre=(0.64, 0.14), radius=0.01, seed=17)  # a pile in a corner
    r = mpc.plan(z0, Gaussians.empty(), torch.Generator().manual_seed(2))  # an empty target
    assert pushes_feasible(r.final_actions, BOUNDS, MAX_LEN, MIN_LEN) and math.isfinite(r.cost)
    r = mpc.plan(Gaussians.empty(), z0, torch.Generator().manual_seed(3))  # nothing to push
    assert pushes_feasible(r.final_actions, BOUNDS, MAX_LEN, MIN_LEN)


def test_query_grid_covers_everything_that_is_reconstructed():
    """Material pushed beyond the workspace stays in Z_t up to splat.region_margin; if the density
    grid stopped short of that, pushing material off the grid would lower the cost."""
    from workbench.perception.config import SplatConfig

    assert PlanConfig().query_margin >= SplatConfig().region_margin


def test_plan_config_fields_from_recipe_tables():
    cfg = from_dict(PlanConfig, {"num_samples": 8, "query_heights": [0.005], "init_mix": [1, 0, 0]})
    assert cfg.query_heights == (0.005,) and cfg.init_mix == (1.0, 0.0, 0.0)
    with pytest.raises(ConfigError):
        from_dict(PlanConfig, {"init_mix": [0, 0, 0]})  # the default nudges come only on targets with a hole
    with pytest.raises(ConfigError):
        from_dict(PlanConfig, {"init_mix": [0, 0, 0], "init_nudge": 0.0})
    assert from_dict(PlanConfig, {"init_mix": [0, 0, 0], "init_nudge_where": "always"}).init_nudge > 0
    with pytest.raises(ConfigError):
        from_dict(PlanConfig, {"lr": 0})


# ---------------------------------------------------------------------------- baselines


def _disc(centre, r):
    c = np.asarray(centre)
    return lambda xy: np.linalg.norm(np.asarray(xy)[:, :2] - c, axis=1) <= r


def test_baseline_policies_respect_limits():
    rng = np.random.default_rng(0)
    policies = [RandomPushPolicy(), FarthestToTargetPolicy()]
    for trial in range(200):
        n = int(rng.integers(1, 60))
        pts = np.c_[rng.uniform(0.3, 0.7, n), rng.uniform(-0.2, 0.2, n), np.full(n, 0.005)]
        centre = rng.uniform([0.4, -0.1], [0.6, 0.1])
        for p in policies:
            u = p.act(pts, _disc(centre, 0.04), centre[None], BOUNDS, MAX_LEN, rng)
            assert u.shape == (4,) and u.dtype == np.float64
            assert pushes_feasible(torch.as_tensor(u), BOUNDS, MAX_LEN, MIN_LEN)


def test_farthest_to_target_pushes_the_stray_particle_home():
    rng = np.random.default_rng(1)
    centre = np.array([[0.45, -0.05], [0.58, 0.08]])
    contains = lambda xy: _disc(centre[0], 0.03)(xy) | _disc(centre[1], 0.03)(xy)  # noqa: E731
    pts = np.array([[0.45, -0.05, 0.005], [0.46, -0.04, 0.005], [0.52, 0.07, 0.005], [0.55, -0.08, 0.005]])
    u = FarthestToTargetPolicy(approach=0.02).act(pts, contains, centre, BOUNDS, MAX_LEN, rng)
    # (0.55, -0.08) is the farthest from its nearest centre (0.45, -0.05): push it there from behind
    p, c = pts[3, :2], centre[0]
    d = (c - p) / np.linalg.norm(c - p)
    assert np.allclose(u[:2], p - 0.02 * d, atol=1e-4)
    assert np.allclose(u[2:], c, atol=1e-4)
    # everything inside: a short tidy push, still feasible
    u2 = FarthestToTargetPolicy().act(pts[:2], contains, centre, BOUNDS, MAX_LEN, rng)
    assert pushes_feasible(torch.as_tensor(u2), BOUNDS, MAX_LEN, MIN_LEN)
    # a long way home: shortened to the limit, keeping the start behind the particle
    far = np.array([[0.36, 0.14, 0.005]])
    u3 = FarthestToTargetPolicy().act(far, _disc((0.64, -0.14), 0.03), np.array([[0.64, -0.14]]), BOUNDS, MAX_LEN, rng)
    assert np.linalg.norm(u3[2:] - u3[:2]) == pytest.approx(MAX_LEN, abs=1e-4)
    assert pushes_feasible(torch.as_tensor(u3), BOUNDS, MAX_LEN, MIN_LEN)


def test_random_policy_goes_through_material():
    rng = np.random.default_rng(2)
    pts = np.array([[0.5, 0.0, 0.005]])
    for _ in range(20):
        u = RandomPushPolicy().act(pts, _disc((0.4, 0.1), 0.03), np.array([[0.4, 0.1]]), BOUNDS, MAX_LEN, rng)
        s, e = u[:2], u[2:]
        d = (e - s) / np.linalg.norm(e - s)
        rel = pts[0, :2] - s
        along, across = rel @ d, abs(rel @ np.array([-d[1], d[0]]))
        assert across < 1e-6 and 0.02 - 1e-9 <= along <= 0.05 + 1e-9  # starts behind the particle


def _union(*gs: Gaussians) -> Gaussians:
    return Gaussians(*(torch.cat([getattr(g, f) for g in gs]) for f in ("means", "quats", "scales", "opacities",
                                                                          "colors")))


def test_grid_box_mean_matches_a_brute_force_average():
    from workbench.planning.density import grid_box_mean

    f = GridDensityField.over((0.0, 0.04, 0.0, 0.03), 0.005, (0.005, 0.015))
    v = torch.rand(f.M, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    got = grid_box_mean(v, f, 0.01)  # a 3 x 3 box of columns
    pts = f.points64
    for i in range(0, f.M, 7):
        near = ((pts[:, :2] - pts[i, :2]).abs().max(1).values <= 0.005 + 1e-9) & (pts[:, 2] == pts[i, 2])
        assert float(got[i]) == pytest.approx(float(v[near].mean()))
    with pytest.raises(ValueError, match="full grid"):
        grid_box_mean(v[:10], f.near([pile(3)], 0.01), 0.01)


def test_capped_leak_term_lets_surplus_leave_an_overfilled_region():
    """Split-like target: two discs of 30 Gaussians. In a state with 45 / 15, moving 8 Gaussians of
    the overfilled disc towards the other costs more under the "mass" form alone (they leave the
    target) but less under the "capped" form (the overfilled disc's surplus earns no credit) and
    under the default, mass form plus coarse term; the capped term is zero for the target itself
    and still charges material left outside."""
    dt = torch.float64
    a, b, mid = (0.43, 0.0), (0.57, 0.0), (0.50, 0.0)
    zt = _union(pile(30, a, 0.03, 1, dt), pile(30, b, 0.03, 2, dt))
    over = _union(pile(45, a, 0.03, 13, dt), pile(15, b, 0.03, 14, dt))
    moved = _union(pile(37, a, 0.03, 13, dt), pile(8, mid, 0.01, 15, dt), pile(15, b, 0.03, 14, dt))
    balanced = _union(pile(37, a, 0.03, 13, dt), pile(23, b, 0.03, 16, dt))
    costs = {}
    for kind in ("mass", "capped", "mass+coarse"):
        cfg = PlanConfig(leak_weight=1.0, leak_kind=kind.split("+")[0], coarse_scale=0.04 if "coarse" in kind else 0.0,
                         balance_weight=0.0)  # the leak forms alone
        m = GradientMPC(SweepDynamics(), cfg, BOUNDS, MAX_LEN, MIN_LEN)
        d_t = m.density(zt)[0]
        costs[kind] = [float(m.cost(s, d_t, m.leak_mass(over))[0]) for s in (zt, over, moved, balanced)]
        d_l = m.leak(zt)[0]
        if kind == "capped":
            assert float(leak_cost(d_l, d_l, m.cfg.leak_level, "capped", cap=m._leak_cap(d_l))) == 0.0
            with pytest.raises(ValueError, match="needs cap"):
                leak_cost(d_l, d_l, 0.05, "capped")
    mass, capped = costs["mass"], costs["capped"]
    assert capped[0] == pytest.approx(0.0, abs=1e-12)
    assert mass[2] > mass[1]  # the mass form: a barrier between the regions
    assert capped[2] < 0.95 * capped[1]  # the capped form: downhill towards balance
    assert capped[3] < capped[2] < capped[1] and mass[3] < mass[1]
    # the default (mass form plus the 4 cm coarse term, which sees the far disc's deficit): downhill too
    both = costs["mass+coarse"]
    assert both[3] < both[2] < 0.95 * both[1]
    # material left far outside is still charged by the capped term
    far = _union(pile(37, a, 0.03, 13, dt), pile(23, (0.57, 0.12), 0.01, 16, dt))
    m = GradientMPC(SweepDynamics(), PlanConfig(leak_weight=1.0, leak_kind="capped", coarse_scale=0.0), BOUNDS,
                    MAX_LEN, MIN_LEN)
    plain = GradientMPC(SweepDynamics(), PlanConfig(leak_weight=0.0, hole_weight=0.0, coarse_scale=0.0), BOUNDS, MAX_LEN, MIN_LEN)
    d_t, d_p = m.density(zt)[0], plain.density(zt)[0]
    extra = lambda s: float(m.cost(s, d_t)[0] - plain.cost(s, d_p)[0])  # noqa: E731
    assert extra(far) > extra(balanced) + 0.1


def test_eval_signature_holds_the_plan_the_episodes_run():
    """Results are compared like with like through the recipe signature: on split (two regions) the
    retry rounds do not run, so a recipe with them and one without are the same experiment; on
    collect they differ."""
    from workbench.evaluation.eval import _signature
    from workbench.recipe import load_recipe
    from workbench.sim.tasks import num_target_regions

    def sig(task, *ov):
        return _signature(load_recipe(overrides=[f"task.name={task}", *ov]))["plan"]

    assert num_target_regions(load_recipe(overrides=["task.name=split"]).task) == 2
    assert sig("split") == sig("split", "plan.retry_rounds=0")
    assert sig("split")["retry_rounds"] == 0
    assert sig("collect") != sig("collect", "plan.retry_rounds=0")
    assert sig("split", "plan.retry_max_regions=0")["retry_rounds"] == 2
    # the candidate batches are part of the experiment (float rounding), the threads that run them are not
    assert sig("split") != sig("split", "plan.candidate_groups=1")
    assert sig("split") == sig("split", "plan.group_threads=1") and "group_threads" not in sig("split")
    # nor do a fit's threads (bit for bit the same Gaussians): results made with threads = 1 resume under 0
    splat = lambda *ov: _signature(load_recipe(overrides=list(ov)))["splat"]  # noqa: E731
    assert splat() == splat("splat.threads=1") and splat() != splat("splat.iters_warm=39")
    # the gating of the retry rounds is held by its effect: the rounds that run on this task
    assert sig("collect", "plan.retry_rounds=0") == sig("collect", "plan.retry_rounds=0", "plan.retry_max_regions=0")
    assert sig("collect") == sig("collect", "plan.retry_max_regions=0")  # one region: the rounds run either way
    assert sig("split") != sig("split", "plan.retry_max_regions=0") and "retry_max_regions" not in sig("split")
    # the finisher likewise: where it is off (split with finish_max_regions = 1, schema 5) none of its
    # settings count; where it runs they do, but not where its candidates are simulated, and on one
    # region not its shares (for_regions drops them)
    assert sig("split", "plan.finish_max_regions=1") == sig("split", "plan.finish_stray=0", "plan.finish_lift=0")
    assert not any(k.startswith("finish_") for k in sig("split", "plan.finish_max_regions=1"))
    assert sig("split") != sig("split", "plan.finish_max_regions=1") and sig("split")["finish_transfers"]
    assert sig("split") != sig("split", "plan.finish_transfers=false")
    assert sig("collect") == sig("collect", "plan.finish_share_weight=0", "plan.finish_transfers=false")
    assert sig("collect") != sig("collect", "plan.finish_stray=0") and "finish_max_regions" not in sig("collect")
    assert sig("collect") == sig("collect", "plan.finish_max_regions=1", "plan.finish_workers=1")
    assert sig("collect") != sig("collect", "plan.finish_lift=0")
    assert sig("collect", "plan.finish_stray=0") == sig("collect", "plan.finish_stray=0", "plan.finish_lift=0")
    # finish_stray_hole (8 by default) acts only where a target can have a hole: not on collect's or split's discs
    assert sig("split") == sig("split", "plan.finish_stray_hole=0") and "finish_stray_hole" not in sig("split")
    assert sig("redistribute") != sig("redistribute", "plan.finish_stray_hole=0")
    assert sig("split") == sig("split", "plan.finish_full_twin_hole=true")  # nor the full twin on a ring
    assert sig("redistribute") != sig("redistribute", "plan.finish_full_twin_hole=true")
    assert sig("split") == sig("split", "plan.finish_samples_hole=0")  # nor more copies on a ring
    assert sig("redistribute") != sig("redistribute", "plan.finish_samples_hole=0")
    assert sig("split") == sig("split", "plan.finish_goal_region_hole=false")  # nor the region on a ring
    assert sig("redistribute") != sig("redistribute", "plan.finish_goal_region_hole=false")
    assert sig("redistribute", "task.pattern=line") == sig("redistribute", "task.pattern=line",
                                                              "plan.finish_stray_hole=0")  # a rectangle has none
    assert sig("redistribute", "task.pattern=corner") != sig("redistribute", "task.pattern=corner",
                                                                "plan.finish_stray_hole=0")  # a polyline may close
    # without nudges, where they would go is no part of the experiment (a row made before the field resumes)
    off = ("plan.init_nudge=0", "plan.hole_weight=0")
    assert sig("redistribute", *off) == sig("redistribute", *off, "plan.init_nudge_where=always")
    assert sig("redistribute") != sig("redistribute", "plan.init_nudge_where=always")
    # the ring's push cap likewise: nothing on split's discs, and its gate nothing without the cap
    assert sig("split") == sig("split", "plan.hole_max_push_length=0.08") and "hole_max_push_length" not in sig("split")
    assert sig("redistribute") != sig("redistribute", "plan.hole_max_push_length=0.08")
    assert sig("redistribute") == sig("redistribute", "plan.hole_cap_stray=0") and "hole_cap_stray" not in sig("redistribute")
    cap = "plan.hole_max_push_length=0.08"
    assert sig("redistribute", cap) != sig("redistribute", cap, "plan.hole_cap_stray=0")


def test_contact_gate_counts_material_in_the_swept_rectangle():
    z = pile(60, centre=(0.5, 0.0), radius=0.02, seed=3)  # x in [0.48, 0.52]
    mpc = GradientMPC(SweepDynamics(), PlanConfig(contact_gate=True), BOUNDS, MAX_LEN, MIN_LEN,
                      pusher_length=0.10, pusher_thickness=0.008)
    through = torch.tensor([[0.44, 0.0, 0.50, 0.0]])  # the blade ends in the middle of the pile
    short = torch.tensor([[0.40, 0.0, 0.46, 0.0]])  # its front face stops at 0.464, 1.6 cm short
    beside = torch.tensor([[0.44, 0.09, 0.56, 0.09]])  # the 10 cm blade spans y in [0.04, 0.14]
    away = torch.tensor([[0.53, 0.0, 0.60, 0.0]])  # its back face starts 6 mm beyond the pile and leaves it
    grazing = torch.tensor([[0.44, 0.0695, 0.56, 0.0695]])  # its end passes 0.5 mm from the pile's edge
    assert float(mpc.contact(z, through)) == pytest.approx(1.0)
    for u in (short, beside, away):
        assert float(mpc.contact(z, u)) < 1e-4
    assert 0.0 < float(mpc.contact(z, grazing)) <= 1.0  # within contact_margin: counted as touched
    # batched: one value per scene, and a gradient that pulls a near-miss onto the material
    zk = z.repeat(2)
    both = mpc.contact(zk, torch.cat([through, short]))
    assert both.shape == (2,) and float(both[0]) == pytest.approx(1.0) and float(both[1]) < 1e-6
    near = torch.tensor([[0.40, 0.0, 0.4745, 0.0]], requires_grad=True)  # front face 1.5 mm short of x = 0.48
    mpc.contact(z, near).sum().backward()
    assert float(near.grad[0, 2]) > 0  # pushing further would touch more


class _Hallucinating:
    """A model that moves every Gaussian 1 cm along +x whatever the push (a stand-in for motion
    predicted beside the blade)."""

    def __call__(self, z, u):
        return z.replace(means=z.means + torch.tensor([0.01, 0.0, 0.0]), quats=z.quats.flip(-1))


def test_contact_gate_makes_a_push_that_touches_nothing_a_no_op():
    z = pile(40, centre=(0.5, 0.0), radius=0.02, seed=5)
    air = torch.tensor([[0.40, 0.0, 0.46, 0.0]])
    hit = torch.tensor([[0.44, 0.0, 0.50, 0.0]])
    gated = GradientMPC(_Hallucinating(), PlanConfig(contact_gate=True), BOUNDS, MAX_LEN, MIN_LEN)
    plain = GradientMPC(_Hallucinating(), PlanConfig(contact_gate=False), BOUNDS, MAX_LEN, MIN_LEN)
    with torch.no_grad():
        still = gated.step(z, air)
        moved = gated.step(z, hit)
        free = plain.step(z, air)
    assert torch.allclose(still.means, z.means, atol=1e-7) and torch.allclose(still.quats, z.quats, atol=1e-6)
    assert torch.allclose(moved.means, z.means + torch.tensor([0.01, 0.0, 0.0]), atol=1e-6)
    assert torch.allclose(free.means, z.means + torch.tensor([0.01, 0.0, 0.0]), atol=1e-6)
    # the whole objective: an air push scores as not pushing, with the gate
    zt = z.replace(means=z.means + torch.tensor([0.01, 0.0, 0.0]))
    with torch.no_grad():
        d_t = gated.density(zt)[0]
        now = float(gated.cost(z, d_t)[0])
        s_air = float(gated.score(z.repeat(1), air[:, None], d_t, now)[0])
        s_plain = float(plain.score(z.repeat(1), air[:, None], d_t, now)[0])
    assert s_air == pytest.approx(now, rel=1e-5) and s_plain < 0.5 * now
    # with contact_weight, an air push also pays that many times the cost of not pushing
    weighted = GradientMPC(_Hallucinating(), PlanConfig(contact_gate=True, contact_weight=1.0), BOUNDS, MAX_LEN,
                           MIN_LEN)
    with torch.no_grad():
        s_w = float(weighted.score(z.repeat(1), air[:, None], d_t, now)[0])
        s_hit = float(weighted.score(z.repeat(1), hit[:, None], d_t, now)[0])
    assert s_w == pytest.approx(2 * now, rel=1e-5) and s_hit < 0.5 * now


def test_mpc_with_the_contact_gate_still_solves_a_push_task():
    dyn = SweepDynamics()
    z0 = pile(200, seed=16)
    with torch.no_grad():
        zt = dyn(z0, torch.tensor([[0.46, 0.0, 0.505, 0.0]]))
    mpc = GradientMPC(dyn, PlanConfig(num_samples=16, num_iters=20, contact_gate=True), BOUNDS, MAX_LEN, MIN_LEN)
    r = mpc.plan(z0, zt, torch.Generator().manual_seed(0))
    assert float(mpc.contact(z0, r.actions[:1])) == pytest.approx(1.0)
    assert chamfer(r.rollout[-1].means, zt.means) < 0.003


def test_target_cells_split_the_workspace_by_region():
    """Two discs -> two cells (every query point in the nearer disc's), equal shares; a stray
    target Gaussian is no region of its own; one region -> None (the balance term is off)."""
    a, b = (0.44, 0.0), (0.58, 0.05)
    stray = pile(1, centre=(0.5, -0.12), radius=0.0, seed=9)
    zt = _union(pile(40, centre=a, radius=0.02, seed=1), pile(40, centre=b, radius=0.02, seed=2), stray)
    mpc = GradientMPC(SweepDynamics(), PlanConfig(balance_weight=1.0), BOUNDS, MAX_LEN, MIN_LEN)
    f = mpc.field
    labels, shares = target_cells(f.points64, f(zt)[0], mpc.cfg.query_spacing)
    assert len(shares) == 2 and shares.sum().item() == pytest.approx(1.0)
    assert shares.min().item() > 0.45
    xy = f.points64[:, :2]
    nearer_b = (xy - torch.tensor(b, dtype=xy.dtype)).norm(dim=1) < (xy - torch.tensor(a, dtype=xy.dtype)).norm(dim=1)
    clear = ((xy - torch.tensor(a, dtype=xy.dtype)).norm(dim=1) - (xy - torch.tensor(b, dtype=xy.dtype)).norm(dim=1)).abs() > 0.03
    la = labels[(xy - torch.tensor(a, dtype=xy.dtype)).norm(dim=1).argmin()]
    assert torch.equal(labels[clear] != la, nearer_b[clear])
    assert target_cells(f.points64, f(pile(40, centre=a, radius=0.02, seed=1))[0], mpc.cfg.query_spacing) is None


def test_balance_term_charges_a_lopsided_split_and_pays_for_crossing_over():
    """balance_weight: zero for the target itself; a state with all material at disc A costs more
    than one with half of it at each disc; moving the material across the midline towards the short
    disc lowers the term before it reaches that disc, and its gradient points that way. Off (0),
    or with one target region, the cost is the former one."""
    a, b = (0.42, 0.0), (0.60, 0.0)
    zt = _union(pile(40, centre=a, radius=0.02, seed=1), pile(40, centre=b, radius=0.02, seed=2))
    on = GradientMPC(SweepDynamics(), PlanConfig(balance_weight=1.0, balance_slack=-1.0), BOUNDS, MAX_LEN, MIN_LEN)
    off = GradientMPC(SweepDynamics(), PlanConfig(balance_weight=0.0), BOUNDS, MAX_LEN, MIN_LEN)
    dt = on.density(zt)[0]
    assert float(on.cost(zt, dt)) == pytest.approx(float(off.cost(zt, dt)), abs=1e-9)  # the term is 0 there
    lop = _union(pile(60, centre=a, radius=0.025, seed=3), pile(20, centre=b, radius=0.015, seed=4))
    cells = on._cells(dt[: on.field.M])
    mf = on.field.M
    term = lambda z: float(balance_cost(on.density(z)[0][:mf], *cells))  # noqa: E731
    crossing = lop.replace(means=lop.means + torch.tensor([0.10, 0.0, 0.0]) * (torch.arange(80) < 20)[:, None])
    assert term(lop) > 0.05 and term(crossing) < 0.5 * term(lop)  # 20 of A's 60 now past the midline, not in B
    assert float(on.cost(lop, dt)) > float(off.cost(lop, dt))
    # the term's gradient lives at the cells' border: a Gaussian of A's (surplus) side 1 cm before the
    # midline is pulled across it, deep inside A's cell the pull is nil
    edge = _union(lop, pile(1, centre=(0.50, 0.0), radius=0.0, seed=5))
    m = edge.means.clone().requires_grad_(True)
    balance_cost(on.density(edge.replace(means=m))[0][:mf], *cells).backward()
    assert m.grad[-1, 0] < 0 and m.grad[-1, 0].abs() > 100 * m.grad[:60, 0].abs().max()
    one = pile(40, centre=a, radius=0.02, seed=1)
    d1 = on.density(one)[0]
    assert float(on.cost(lop, d1)) == float(off.cost(lop, d1))


def test_balance_slack_charges_only_shortfalls_beyond_it():
    """balance_slack: a region within the slack of its share costs nothing (the end game is left to
    the other terms); beyond it only the short region pays, quadratically in the excess shortfall."""
    labels = torch.tensor([0, 0, 1, 1])
    shares = torch.tensor([0.5, 0.5], dtype=torch.float64)
    d = torch.tensor([[0.45, 0.0, 0.55, 0.0], [0.25, 0.0, 0.75, 0.0], [0.5, 0.0, 0.5, 0.0]], dtype=torch.float64)
    sym = balance_cost(d, labels, shares)
    assert sym.tolist() == pytest.approx([2 * 0.05 ** 2, 2 * 0.25 ** 2, 0.0])
    hinge = balance_cost(d, labels, shares, slack=0.1)
    assert hinge.tolist() == pytest.approx([0.0, 0.15 ** 2, 0.0])
    assert balance_cost(d, labels, shares, slack=0.0).tolist() == pytest.approx([0.05 ** 2, 0.25 ** 2, 0.0])


def test_policy_streams_keep_seed_zero_and_redraw_otherwise():
    from workbench.planning.episode import policy_streams

    rng0, gen0 = policy_streams(1000003, 0)  # the streams of every committed row
    assert np.array_equal(rng0.random(4), np.random.default_rng([1000003, 104729]).random(4))
    assert torch.equal(torch.rand(4, generator=gen0), torch.rand(4, generator=torch.Generator().manual_seed(1000003)))
    draws = {}
    for ps in (0, 1, 2):
        rng, gen = policy_streams(1000003, ps)
        again_rng, again_gen = policy_streams(1000003, ps)
        a, b = torch.rand(8, generator=gen), torch.rand(8, generator=again_gen)
        assert torch.equal(a, b) and np.array_equal(rng.random(3), again_rng.random(3))  # reproducible
        draws[ps] = a
    assert not torch.equal(draws[0], draws[1]) and not torch.equal(draws[1], draws[2])
    # another task seed with the same policy seed is another stream too
    assert not torch.equal(draws[1], torch.rand(8, generator=policy_streams(1000004, 1)[1]))


def test_policy_seed_redraws_an_episodes_pushes():
    from workbench.planning.episode import run_episode
    from workbench.recipe import load_recipe

    first = {}
    for ps in (0, 1):
        r = load_recipe(overrides=["task.name=split", "sim.num_particles=12", "cameras.width=64", "cameras.height=64",
                                   "cameras.num_views=2", "episode.policy=random", "episode.max_pushes=1",
                                   f"episode.policy_seed={ps}", "splat.iters_cold=20", "splat.iters_warm=5"])
        s = run_episode(r, progress=False)
        assert s["policy_seed"] == ps and s["seed"] == r.task.seed
        first[ps] = s["log"][0]["push"]
    assert not np.allclose(first[0], first[1])


def test_checkpoint_field_names_the_shipped_checkpoint_as_empty(tmp_path):
    from workbench.planning.episode import DEFAULT_CHECKPOINT, checkpoint_field

    assert checkpoint_field("") == "" and checkpoint_field(None) == ""
    assert checkpoint_field(DEFAULT_CHECKPOINT) == "" and checkpoint_field(str(DEFAULT_CHECKPOINT.resolve())) == ""
    # the shipped file of a clone that is not here (absolute paths in configs written before 2026-12-18)
    assert checkpoint_field("/elsewhere/clone/workbench/assets/default-model.safetensors") == ""
    other = tmp_path / "model.safetensors"
    other.write_bytes(DEFAULT_CHECKPOINT.read_bytes())
    assert checkpoint_field(other) == str(other)  # a copy elsewhere is a checkpoint of its own
    # a real file that happens to sit under such a path is kept
    mine = tmp_path / "workbench" / "assets" / "default-model.safetensors"
    mine.parent.mkdir(parents=True)
    mine.write_bytes(b"x")
    assert checkpoint_field(mine) == str(mine)
    assert checkpoint_field("results/models/none.safetensors") == "results/models/none.safetensors"


def _ring_of_points(centre=(0.5, 0.0), radii=(0.05, 0.06, 0.07), arc=0.012, dtype=torch.float64) -> Gaussians:
    """Small isotropic Gaussians on three circles of a ring's band (4.5-7.5 cm), ~1.2 cm apart."""
    pts = []
    for r in radii:
        n = int(round(2 * math.pi * r / arc))
        pts += [(centre[0] + r * math.cos(2 * math.pi * k / n), centre[1] + r * math.sin(2 * math.pi * k / n), 0.005)
                for k in range(n)]
    n = len(pts)
    return Gaussians(torch.tensor(pts, dtype=dtype), torch.tensor([[1.0, 0, 0, 0]] * n, dtype=dtype),
                     torch.full((n, 3), 0.003, dtype=dtype), torch.full((n,), 0.9, dtype=dtype),
                     torch.full((n, 3), 0.5, dtype=dtype))


def test_target_holes_find_a_rings_hole_and_nothing_in_a_disc():
    from workbench.planning.density import target_holes

    m = GradientMPC(SweepDynamics(), PlanConfig(hole_weight=1.0, coarse_scale=0.0), BOUNDS, MAX_LEN, MIN_LEN)
    f = m.leak
    r = (f.points64[:, :2] - torch.tensor([0.5, 0.0], dtype=torch.float64)).norm(dim=1)
    holes = target_holes(m.leak(_ring_of_points())[0], f, m.cfg.leak_level, m.cfg.hole_seal)
    assert bool(holes[r < 0.03].all()) and not bool(holes[r > 0.045].any())  # the hole, nothing of the band or beyond
    assert not bool(target_holes(m.leak(pile(60, radius=0.04, dtype=torch.float64))[0], f, 0.05, 0.01).any())
    # a break in the band wider than the seal opens the hole to the outside; a narrow one is sealed
    ring = _ring_of_points()
    ang = torch.atan2(ring.means[:, 1], ring.means[:, 0] - 0.5).abs()
    for half_gap, has_hole in ((0.004, True), (0.05, False)):
        keep = ang > half_gap / 0.06
        cut = ring.index(keep)
        got = target_holes(m.leak(cut)[0], f, m.cfg.leak_level, m.cfg.hole_seal)
        assert bool(got[r < 0.03].all()) == has_hole, half_gap


def test_nudge_where_holes_draws_nudges_only_for_a_target_with_a_hole():
    """init_nudge_where = 'holes': a disc target draws exactly the samples of init_nudge = 0 (same kinds,
    same pushes from the same generator), a ring target draws the nudge share; the check works on a
    planner without a leak field and leaves its cost's fields alone."""
    disc, ring = pile(60, radius=0.04, dtype=torch.float64), _ring_of_points()
    z0 = pile(60, centre=(0.45, 0.05), radius=0.03, seed=4, dtype=torch.float64)
    base = dict(num_samples=8, init_mix=(1.0, 1.0, 1.0), coarse_scale=0.0, hole_weight=0.0)
    assert PlanConfig().init_nudge_where == "holes" and PlanConfig().init_nudge > 0  # the defaults
    for leak in (1.0, 0.0):
        off = GradientMPC(SweepDynamics(), PlanConfig(**base, leak_weight=leak, init_nudge=0.0), BOUNDS, MAX_LEN,
                          MIN_LEN)
        on = GradientMPC(SweepDynamics(), PlanConfig(**base, leak_weight=leak, init_nudge=1.0,
                                                     init_nudge_where="holes"), BOUNDS, MAX_LEN, MIN_LEN)
        u0, k0 = off.sample_initial(z0, disc, torch.Generator().manual_seed(3))
        u1, k1 = on.sample_initial(z0, disc, torch.Generator().manual_seed(3))
        assert k1 == k0 and "nudge" not in k1 and torch.equal(u1, u0)
        assert on.sample_initial(z0, ring, torch.Generator().manual_seed(3))[1].count("nudge") == 2
        assert (on.leak is None) == (leak == 0) and on.density(z0).shape == off.density(z0).shape
    always = GradientMPC(SweepDynamics(), PlanConfig(**base, init_nudge=1.0, init_nudge_where="always"), BOUNDS,
                         MAX_LEN, MIN_LEN)
    assert always.sample_initial(z0, disc)[1].count("nudge") == 2


def test_hole_term_charges_material_in_the_hole_only():
    """hole_weight: a Gaussian moved from the band into the ring's hole costs more than without the
    term; one moved beyond the band costs the same either way; the target itself costs the same."""
    zt = _ring_of_points()
    into, beyond = zt.means.clone(), zt.means.clone()
    into[0, :2] = torch.tensor([0.51, 0.0], dtype=torch.float64)  # 1 cm from the centre
    beyond[0, :2] = torch.tensor([0.60, 0.0], dtype=torch.float64)  # 10 cm out, the band ends at 7.5
    costs = {}
    for w in (0.0, 2.0):
        m = GradientMPC(SweepDynamics(), PlanConfig(hole_weight=w, coarse_scale=0.0), BOUNDS, MAX_LEN, MIN_LEN)
        d_t = m.density(zt)[0]
        costs[w] = [float(m.cost(zt.replace(means=x), d_t)[0]) for x in (zt.means, into, beyond)]
    assert costs[2.0][0] == pytest.approx(costs[0.0][0], abs=1e-12)
    assert costs[2.0][1] > costs[0.0][1] + 0.5 * (costs[0.0][1] - costs[0.0][0])
    assert costs[2.0][2] == pytest.approx(costs[0.0][2], rel=1e-9)


def test_chord_samples_carry_a_gaussian_in_a_hole_out_sideways():
    """init_chord: a ring target (band 4.5-7.5 cm around (0.5, 0)) and one stray Gaussian 3.5 cm from the
    centre, in the hole. Every chord push lays the blade along the line from the hole's centre through
    the stray Gaussian (the push runs across it), covers the Gaussian, starts 1.2-2 cm behind it and carries
    it to the nearest target Gaussian's distance from the centre plus 3 mm; the hole found is centred on the
    ring. A disc target (no hole) draws none, and a zero share draws exactly the samples it drew before."""
    zt = _ring_of_points()
    keys = ("means", "quats", "scales", "opacities", "colors")
    z0 = Gaussians(**{k: torch.cat([getattr(zt, k), getattr(zt, k)[:1]]) for k in keys})
    ang = 0.7
    a = torch.tensor([0.5 + 0.035 * math.cos(ang), 0.035 * math.sin(ang)], dtype=torch.float64)
    z0.means = torch.cat([zt.means, torch.cat([a, a.new_tensor([0.005])])[None]])
    cfg = PlanConfig(num_samples=8, init_mix=(0.0, 0.0, 0.0), init_nudge=0.0, init_chord=1.0, init_jitter=0.0,
                     init_nudge_where="always")
    mpc = GradientMPC(SweepDynamics(), dataclasses.replace(cfg, init_mix=(1e-9, 0.0, 0.0)), BOUNDS, MAX_LEN, MIN_LEN)
    u, kinds = mpc.sample_initial(z0, zt, torch.Generator().manual_seed(0))
    assert kinds == ["chord"] * 8 and pushes_feasible(u, BOUNDS, MAX_LEN, MIN_LEN)
    holes = mpc._hole_parts(zt)
    assert len(holes["centre"]) == 1 and torch.allclose(holes["centre"][0], a.new_tensor([0.5, 0.0]), atol=2e-3)
    reach = float((zt.means[:, :2] - a.new_tensor([0.5, 0.0])).norm(dim=1).min()) + 0.003
    assert abs(float(holes["reach"][0]) - reach) < 2e-3
    e_r = (a - a.new_tensor([0.5, 0.0])) / 0.035
    start, end = u[:, 0, :2].double(), u[:, 0, 2:].double()
    d = (end - start) / (end - start).norm(dim=1, keepdim=True)
    assert (d @ e_r).abs().max() < 1e-5  # moves across the radial line: the blade lies along it
    back = ((a - start) * d).sum(1)
    assert ((back > 0.012 - 1e-6) & (back < 0.02 + 1e-6)).all()
    along = (start - a) @ e_r  # the Gaussian's place along the blade: covered, at least 5 mm from its end
    assert (along.abs() <= 0.045 + 1e-6).all() and (((start - a.new_tensor([0.5, 0.0])) @ e_r) <= 1e-6).all()
    carried = a + ((end - a) * d).sum(1, keepdim=True) * d + 0.009 * d  # the cube ahead of the blade's face
    assert torch.allclose((carried - a.new_tensor([0.5, 0.0])).norm(dim=1), torch.full((8,), float(holes["reach"][0]),
                                                                                      dtype=torch.float64), atol=1e-4)
    assert {int(s) for s in torch.sign(d @ torch.stack([-e_r[1], e_r[0]]))} == {-1, 1}  # either way round
    disc = pile(60, radius=0.04, dtype=torch.float64)
    assert "chord" not in mpc.sample_initial(z0, disc, torch.Generator().manual_seed(0))[1]
    off = GradientMPC(SweepDynamics(), PlanConfig(num_samples=8), BOUNDS, MAX_LEN, MIN_LEN)
    with_zero = GradientMPC(SweepDynamics(), PlanConfig(num_samples=8, init_chord=0.0), BOUNDS, MAX_LEN, MIN_LEN)
    u0, k0 = off.sample_initial(z0, zt, torch.Generator().manual_seed(5))
    u1, k1 = with_zero.sample_initial(z0, zt, torch.Generator().manual_seed(5))
    assert k0 == k1 and torch.equal(u0, u1)


def test_transitions_of_an_interrupted_push_keep_only_the_complete_pushes(tmp_path):
    """A Ctrl-C between the appends of one push (its fit kept, its particle state not yet): the
    episode's transitions are written with the pushes whose fit and particle state both exist."""
    import json
    from workbench.planning.episode import _save_transitions

    frames = [pile(20, seed=i) for i in range(3)]
    pos = [np.zeros((4, 3), np.float32) + i for i in range(2)]
    quat = [np.tile(np.array([0, 0, 0, 1], np.float32), (4, 1)) for _ in range(2)]
    pushes = [np.array([0.4, 0.0, 0.5, 0.0]), np.array([0.5, 0.0, 0.6, 0.0])]
    summary = {"task": "split", "seed": 3, "policy": "mpc", "policy_seed": 0, "checkpoint": "ck", "success": False,
               "regions": ["a", "b"], "interrupted": True}
    path = _save_transitions(tmp_path, summary, frames, pushes, pos, quat)
    meta = json.loads((path / "episode.json").read_text())
    assert meta["num_frames"] == 2 and meta["pushes"] == [[0.4, 0.0, 0.5, 0.0]] and meta["interrupted"]
    assert np.load(path / "particles.npy").shape == (2, 4, 3)
    assert sorted(p.name for p in path.glob("z_*.safetensors")) == ["z_000.safetensors", "z_001.safetensors"]
    assert json.loads((tmp_path / "manifest.json").read_text())["episodes"] == [path.name]
