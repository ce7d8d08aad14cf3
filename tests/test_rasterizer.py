"""The sparse rasterizer against the dense reference, finite differences, gsplat's projection and SSIM."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from workbench.geometry import PinholeCamera, intrinsics_from_fov, look_at
from workbench.perception.gaussians import Gaussians
from workbench.perception.rasterizer import RenderOutput, cameras_to_tensors, project, render, render_dense
from workbench.perception.ssim import ssim, ssim_hwc, ssim_map

TARGET = np.array([0.5, 0.0, 0.0])


pytestmark = pytest.mark.usefixtures("one_thread")


def make_cameras(n: int, res: int, dist: float = 0.5, elev_deg: float = 60.0, fov: float = 40.0, width=None):
    cams = []
    w = width or res
    for k in range(n):
        az = 2 * math.pi * k / n + 0.3
        el = math.radians(elev_deg)
        eye = TARGET + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        cams.append(PinholeCamera(f"cam{k}", intrinsics_from_fov(w, res, fov), look_at(eye, TARGET), w, res))
    return cams


def random_gaussians(n: int, seed: int, spread: float = 0.04, dtype=torch.float32, opacity=(0.1, 0.95),
                     scale=(0.002, 0.012)) -> Gaussians:
    gen = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=gen, dtype=torch.float64) * spread + torch.tensor([0.5, 0.0, 0.02])
    q = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    s = torch.rand(n, 3, generator=gen, dtype=torch.float64) * (scale[1] - scale[0]) + scale[0]
    o = torch.rand(n, generator=gen, dtype=torch.float64) * (opacity[1] - opacity[0]) + opacity[0]
    c = torch.rand(n, 3, generator=gen, dtype=torch.float64)
    return Gaussians(means, q, s, o, c).to(dtype=dtype)


def _render_and_grads(fn, g: Gaussians, cams, bg: bool, seed: int = 0):
    vm, K = cameras_to_tensors(cams, dtype=g.dtype)
    V, H, W = len(cams), cams[0].height, cams[0].width
    params = {k: v.clone().requires_grad_(True) for k, v in g.tensors().items()}
    gen = torch.Generator().manual_seed(seed)
    kw = {}
    if bg:
        kw = dict(background_rgb=torch.rand(V, H, W, 3, generator=gen).to(g.dtype),
                  background_depth=(0.4 + 0.2 * torch.rand(V, H, W, generator=gen)).to(g.dtype))
    out = fn(Gaussians(**params), vm, K, W, H, **kw)
    wr = torch.randn(out.rgb.shape, generator=gen).to(g.dtype)
    wd = torch.randn(out.depth.shape, generator=gen).to(g.dtype)
    wa = torch.randn(out.alpha.shape, generator=gen).to(g.dtype)
    loss = (out.rgb * wr).sum() + (out.depth * wd).sum() + (out.alpha * wa).sum()
    grads = torch.autograd.grad(loss, list(params.values()), allow_unused=True)
    return out, dict(zip(params, grads))


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-12))


SCENES = {
    "spread": dict(n=50, seed=1, spread=0.04),
    "overlapping": dict(n=50, seed=2, spread=0.008),  # heavy overlap inside one small blob
    "opaque_stack": dict(n=50, seed=3, spread=0.006, opacity=(0.9, 0.999)),  # exercises the T < 1e-4 stop
}


@pytest.mark.parametrize("name", sorted(SCENES))
@pytest.mark.parametrize("bg", [False, True])
def test_sparse_matches_dense(name, bg):
    g = random_gaussians(**SCENES[name])
    cams = make_cameras(2, 32)
    a, ga = _render_and_grads(render, g, cams, bg)
    b, gb = _render_and_grads(render_dense, g, cams, bg)
    a, b = (RenderOutput(o.rgb.detach(), o.depth.detach(), o.alpha.detach(), o.num_pairs) for o in (a, b))
    assert a.rgb.shape == (2, 32, 32, 3) and a.depth.shape == (2, 32, 32) and a.alpha.shape == (2, 32, 32)
    for x, y in [(a.rgb, b.rgb), (a.depth, b.depth), (a.alpha, b.alpha)]:
        assert float((x - y).abs().max() / y.abs().max()) <= 1e-4
    for k in gb:
        assert torch.isfinite(ga[k]).all()
        assert _rel(ga[k], gb[k]) <= 1e-4, k
    assert a.num_pairs > 0
    if name == "opaque_stack":
        assert float(a.alpha.max()) > 1 - 2e-4  # saturated pixels: the 1e-4 stop was reached


def test_batched_scenes_match_single_renders():
    scenes = [random_gaussians(20, seed=s) for s in (4, 5, 6)]
    cams = make_cameras(2, 24)
    vm, K = cameras_to_tensors(cams)
    batch = Gaussians.collate(scenes)
    out = render(batch, vm, K, 24, 24, background_rgb=torch.full((2, 24, 24, 3), 0.2))
    assert out.rgb.shape == (3, 2, 24, 24, 3)
    for i, s in enumerate(scenes):
        one = render(s, vm, K, 24, 24, background_rgb=torch.full((2, 24, 24, 3), 0.2))
        assert torch.allclose(out.rgb[i], one.rgb, atol=1e-6)
        assert torch.allclose(out.depth[i], one.depth, atol=1e-6)


def test_gradcheck_float64():
    g = random_gaussians(4, seed=7, spread=0.01, dtype=torch.float64, opacity=(0.3, 0.8), scale=(0.004, 0.01))
    cams = make_cameras(2, 10, fov=30.0)
    vm, K = cameras_to_tensors(cams, dtype=torch.float64)
    bg = torch.rand(2, 10, 10, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    bgd = torch.full((2, 10, 10), 0.55, dtype=torch.float64)

    def f(means, quats, scales, opacities, colors):
        out = render(Gaussians(means, quats, scales, opacities, colors), vm, K, 10, 10, bg, bgd)
        return out.rgb, out.depth, out.alpha

    inputs = tuple(v.clone().requires_grad_(True) for v in g.tensors().values())
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_projection_matches_gsplat_reference(dtype):
    ti = pytest.importorskip("gsplat.cuda._torch_impl")
    g = random_gaussians(200, seed=8, spread=0.08, dtype=dtype)
    cams = make_cameras(3, 64, width=80)
    vm, K = cameras_to_tensors(cams, dtype=dtype)
    mine = project(g, vm, K, 80, 64)
    radii, means2d, depths, conics, _ = ti._fully_fused_projection(g.means, g.covariances(), vm, K, 80, 64)
    ok = depths > 0.01
    assert ok.sum() > 100
    assert float((mine.means2d - means2d)[ok].abs().max()) <= 1e-4  # pixels
    assert float((mine.depths - depths)[ok].abs().max()) <= 1e-6
    rel = ((mine.conics - conics).abs() / conics.abs().amax(-1, keepdim=True))[ok]
    assert float(rel.max()) <= 1e-4
    # our opacity-aware radius never exceeds gsplat's fixed 3.33-sigma radius
    assert bool((mine.radii <= radii.long() + 1)[ok].all())


def test_pixel_centre_convention():
    cam = make_cameras(1, 16)[0]
    vm, K = cameras_to_tensors([cam])
    # a small Gaussian placed on the ray through the centre of pixel (row 5, col 9)
    ray = cam.pixel_rays()[5, 9] * 0.5
    p = cam.world_from_camera[:3, :3] @ ray + cam.world_from_camera[:3, 3]
    g = Gaussians(torch.tensor(p[None], dtype=torch.float32), torch.tensor([[1.0, 0, 0, 0]]),
                  torch.full((1, 3), 1e-4), torch.tensor([0.9]), torch.ones(1, 3))
    bg, bgd = torch.full((1, 16, 16, 3), 0.2), torch.full((1, 16, 16), 0.8)
    out = render(g, vm, K, 16, 16, bg, bgd)
    i, j = divmod(int(out.alpha[0].argmax()), 16)
    assert (i, j) == (5, 9)
    assert abs(float(out.alpha[0, 5, 9]) - 0.9) < 1e-4  # alpha at the exact centre is the opacity
    uv, z = cam.project(p[None])
    # composited over the background by the transmittance left, 1 - 0.9 (render and render_dense
    # share this last step, so it is checked against the closed form here)
    assert abs(float(out.rgb[0, 5, 9, 0]) - (0.9 * 1.0 + 0.1 * 0.2)) < 1e-4
    assert abs(float(out.depth[0, 5, 9]) - (0.9 * z[0] + 0.1 * 0.8)) < 1e-4
    far = (slice(None), slice(0, 2), slice(0, 2))  # pixels the tiny Gaussian does not reach: background only
    assert torch.allclose(out.rgb[far], bg[far]) and torch.allclose(out.depth[far], bgd[far])
    pr = project(g, vm, K, 16, 16)
    assert np.allclose(pr.means2d[0, 0].numpy(), uv[0], atol=1e-3) and abs(float(pr.depths[0, 0]) - z[0]) < 1e-5


def test_cost_follows_overlaps():
    cams = make_cameras(2, 64)
    vm, K = cameras_to_tensors(cams)
    small = render(random_gaussians(100, seed=9, scale=(0.0005, 0.001)), vm, K, 64, 64)
    big = render(random_gaussians(100, seed=9, scale=(0.005, 0.01)), vm, K, 64, 64)
    assert 0 < small.num_pairs < 100 * 2 * 40  # a few pixels per tiny Gaussian, far from N x pixels
    assert big.num_pairs > 5 * small.num_pairs


def _finite_grads(out, params):
    loss = out.rgb.sum() + out.depth.sum() + out.alpha.sum()
    grads = torch.autograd.grad(loss, list(params.values()), allow_unused=True)
    return all(gr is None or bool(torch.isfinite(gr).all()) for gr in grads)


@pytest.mark.parametrize("case", ["empty", "behind", "at_camera", "tiny", "huge", "transparent", "faint", "offscreen"])
def test_degenerate_inputs_are_nan_free(case):
    cams = make_cameras(2, 16)
    vm, K = cameras_to_tensors(cams)
    g = random_gaussians(10, seed=10)
    if case == "empty":
        g = Gaussians.empty()
    elif case == "behind":
        cam_pos = torch.tensor(cams[0].position, dtype=torch.float32)
        g = g.replace(means=cam_pos + (cam_pos - torch.tensor(TARGET, dtype=torch.float32)) * 0.5 + g.means * 0.01)
    elif case == "at_camera":
        g = g.replace(means=torch.tensor(cams[0].position, dtype=torch.float32).expand(10, 3).clone())
    elif case == "tiny":
        g = g.replace(scales=torch.full((10, 3), 1e-9))
    elif case == "huge":
        g = g.replace(scales=torch.full((10, 3), 10.0))
    elif case == "transparent":
        g = g.replace(opacities=torch.zeros(10))
    elif case == "faint":  # above the opacity cut but point-like: only pixel centres within ~0.3 px of
        # a centre reach 1/255 (the all-below case is test_every_candidate_pair_below_threshold)
        g = g.replace(opacities=torch.full((10,), 0.0045), scales=torch.full((10, 3), 1e-5))
    elif case == "offscreen":
        g = g.replace(means=g.means + torch.tensor([0.0, 0.0, 5.0]))
    params = {k: v.clone().requires_grad_(True) for k, v in g.tensors().items()}
    bg = torch.full((2, 16, 16, 3), 0.25)
    bgd = torch.full((2, 16, 16), 0.6)
    out = render(Gaussians(**params), vm, K, 16, 16, bg, bgd)
    for t in (out.rgb, out.depth, out.alpha):
        assert torch.isfinite(t).all()
    assert _finite_grads(out, params)
    if case in ("empty", "behind", "transparent", "offscreen"):
        assert torch.allclose(out.rgb, bg) and torch.allclose(out.depth, bgd)
        assert float(out.alpha.detach().abs().max()) == 0
    dense = render_dense(Gaussians(**g.tensors()), vm, K, 16, 16, bg, bgd)
    assert torch.isfinite(dense.rgb).all()
    if case not in ("at_camera",):
        assert torch.allclose(out.rgb, dense.rgb, atol=1e-5)


def test_every_candidate_pair_below_threshold():
    """A faint point-like Gaussian on a pixel corner: candidates exist but none reaches 1/255."""
    cam = make_cameras(1, 16)[0]  # principal point (8, 8) is a pixel corner
    vm, K = cameras_to_tensors([cam])
    p = cam.world_from_camera[:3, 3] + 0.5 * cam.world_from_camera[:3, 2]  # on the optical axis
    params = dict(means=torch.tensor(p[None], dtype=torch.float32), quats=torch.tensor([[1.0, 0, 0, 0]]),
                  scales=torch.full((1, 3), 1e-6), opacities=torch.tensor([0.008]), colors=torch.ones(1, 3))
    params = {k: v.requires_grad_(True) for k, v in params.items()}
    out = render(Gaussians(**params), vm, K, 16, 16, torch.full((1, 16, 16, 3), 0.5))
    assert out.num_pairs == 0 and float(out.alpha.detach().abs().max()) == 0
    assert torch.allclose(out.rgb, torch.full_like(out.rgb, 0.5))
    assert _finite_grads(out, params)


# ------------------------------------------------------------------------------------------ SSIM


def _naive_ssim(x: np.ndarray, y: np.ndarray, size=11, sigma=1.5, L=1.0) -> float:
    """Explicit window sums with zero padding (the Inria convention), float64."""
    ax = np.arange(size) - (size - 1) / 2
    g1 = np.exp(-(ax**2) / (2 * sigma**2))
    g1 /= g1.sum()
    win = np.outer(g1, g1)
    c1, c2 = (0.01 * L) ** 2, (0.03 * L) ** 2
    B, C, H, W = x.shape
    r = size // 2
    xp = np.pad(x, ((0, 0), (0, 0), (r, r), (r, r)))
    yp = np.pad(y, ((0, 0), (0, 0), (r, r), (r, r)))
    vals = []
    for b in range(B):
        for c in range(C):
            for i in range(H):
                for j in range(W):
                    wx = xp[b, c, i:i + size, j:j + size]
                    wy = yp[b, c, i:i + size, j:j + size]
                    mx, my = (win * wx).sum(), (win * wy).sum()
                    sxx = (win * wx * wx).sum() - mx * mx
                    syy = (win * wy * wy).sum() - my * my
                    sxy = (win * wx * wy).sum() - mx * my
                    vals.append(((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2)))
    return float(np.mean(vals))


def test_ssim_identical_is_one():
    x = torch.rand(2, 3, 20, 24, generator=torch.Generator().manual_seed(0))
    assert abs(float(ssim(x, x)) - 1.0) < 1e-6
    assert abs(float(ssim(x, x, padding="valid")) - 1.0) < 1e-6


def test_ssim_matches_naive_reference_and_is_differentiable():
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(1, 2, 14, 17, generator=gen, dtype=torch.float64)
    y = (x + 0.2 * torch.randn(1, 2, 14, 17, generator=gen, dtype=torch.float64)).clamp(0, 1)
    ref = _naive_ssim(x.numpy(), y.numpy())
    assert abs(float(ssim(x, y)) - ref) < 1e-10
    assert ssim_map(x, y).shape == x.shape
    yy = y.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: ssim(x, t), (yy,), eps=1e-6, atol=1e-6, fast_mode=True)
    # channels-last helper equals the channels-first call
    hwc = ssim_hwc(x.permute(0, 2, 3, 1), y.permute(0, 2, 3, 1))
    assert abs(float(hwc) - float(ssim(x, y))) < 1e-12
