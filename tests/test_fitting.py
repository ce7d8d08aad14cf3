"""h(O_t) on a synthetic RGB-D frame rendered with the workbench rasterizer."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from workbench.errors import DataError
from workbench.geometry import PinholeCamera, intrinsics_from_fov, look_at
from workbench.perception.config import SplatConfig
from workbench.perception.fitting import (carve_free_space, farthest_point_sample, fill_uncovered, fit_frame,
                                          plane_background)
from workbench.perception.gaussians import Gaussians
from workbench.perception.rasterizer import cameras_to_tensors, render

CENTER = np.array([0.5, 0.0, 0.0])
BOUNDS = (0.35, 0.65, -0.15, 0.15)
RES = 128


pytestmark = pytest.mark.usefixtures("one_thread")


def ring(n=4, res=RES, dist=0.5, elev=60.0, fov=40.0, az0=0.0):
    cams = []
    for k in range(n):
        az = math.radians(az0 + 360.0 * k / n)
        el = math.radians(elev)
        eye = CENTER + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        cams.append(PinholeCamera(f"cam{k}", intrinsics_from_fov(res, res, fov), look_at(eye, CENTER), res, res))
    return cams


def table_background(cams):
    """Empty workspace: the textured table plane z = 0 (analytic depth, 2 cm checker colours)."""
    V = len(cams)
    rgb = np.zeros((V, RES, RES, 3), np.uint8)
    depth = np.zeros((V, RES, RES), np.float32)
    for v, cam in enumerate(cams):
        rays = cam.pixel_rays()
        R, t = cam.world_from_camera[:3, :3], cam.world_from_camera[:3, 3]
        lam = -t[2] / (rays @ R[2])
        p = (rays * lam[..., None]) @ R.T + t
        check = ((np.floor(p[..., 0] / 0.02) + np.floor(p[..., 1] / 0.02)) % 2)[..., None]
        col = np.array([0.35, 0.38, 0.42]) + 0.08 * check
        rgb[v] = np.round(np.clip(col, 0, 1) * 255).astype(np.uint8)
        depth[v] = lam
    return rgb, depth


def cube_pile(n_cubes=40, seed=0, size=0.01, radius=0.04):
    """A pile of small cubes (two layers near the middle), each a 3 x 3 x 3 block of Gaussians.

    Returns (Gaussians, (n, 3) cube centres)."""
    rng = np.random.default_rng(seed)
    centres = []
    tries = 0
    while len(centres) < n_cubes and tries < 100000:
        tries += 1
        c = CENTER[:2] + rng.uniform(-radius, radius, 2)
        if np.linalg.norm(c - CENTER[:2]) > radius:
            continue
        layer = [d for d in centres if np.linalg.norm(c - d[:2]) < 1.05 * size]
        if not layer:
            centres.append(np.array([c[0], c[1], size / 2]))
        elif len(layer) == 1 and layer[0][2] < size and np.linalg.norm(c - CENTER[:2]) < radius / 2:
            centres.append(np.array([layer[0][0], layer[0][1], 1.5 * size]))  # stacked on top
    centres = np.array(centres)
    palette = np.clip(np.array([0.9, 0.55, 0.15]) + rng.uniform(-0.25, 0.25, (len(centres), 3)), 0, 1)
    g = np.linspace(-size / 3, size / 3, 3)
    offs = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    means = (centres[:, None, :] + offs[None]).reshape(-1, 3)
    cols = np.repeat(palette, len(offs), axis=0)
    n = len(means)
    gs = Gaussians(
        torch.tensor(means, dtype=torch.float32),
        torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        torch.full((n, 3), size / 6),
        torch.full((n,), 0.97),
        torch.tensor(cols, dtype=torch.float32),
    )
    return gs, centres


def observe(gs, cams, bg):
    vm, K = cameras_to_tensors(cams)
    with torch.no_grad():
        out = render(gs, vm, K, RES, RES, torch.tensor(bg[0] / 255.0, dtype=torch.float32),
                     torch.tensor(bg[1]))
    rgb = np.round(out.rgb.clamp(0, 1).numpy() * 255).astype(np.uint8)
    return rgb, out.depth.numpy().astype(np.float32)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) / 255 - b.astype(np.float64) / 255) ** 2)
    return 10 * math.log10(1 / mse)


def render_uint8(z, cams, bg):
    return observe(z, cams, bg)[0]


@pytest.fixture(scope="module")
def scene():
    cams = ring(4)
    held = ring(1, elev=45.0, az0=45.0)
    gs, centres = cube_pile()
    bg = table_background(cams)
    bg_held = table_background(held)
    rgb, depth = observe(gs, cams, bg)
    rgb_held, _ = observe(gs, held, bg_held)
    return dict(cams=cams, held=held, gs=gs, centres=centres, bg=bg, bg_held=bg_held, rgb=rgb, depth=depth,
                rgb_held=rgb_held)


@pytest.fixture(scope="module")
def cold_fit(scene):
    torch.manual_seed(0)
    cfg = SplatConfig()
    log = []
    z, m = fit_frame(scene["rgb"], scene["depth"], scene["cams"], cfg, BOUNDS, background=scene["bg"],
                     on_iter=lambda i, d: log.append(d))
    return z, m, log


def test_cold_fit_reconstructs_views_and_centres(scene, cold_fit):
    z, m, log = cold_fit
    assert z.is_finite() and 0 < len(z) <= SplatConfig().num_points + m["num_filled"]
    assert m["num_filled"] <= 0.1 * SplatConfig().num_points  # gap filling only patches holes
    assert m["iters"] == SplatConfig().iters_cold and len(log) == m["iters"]
    assert log[-1]["loss"] < log[0]["loss"]
    assert min(m["psnr"]) >= 30.0, m
    held = render_uint8(z, scene["held"], scene["bg_held"])[0]
    assert psnr(held, scene["rgb_held"][0]) >= 25.0
    assert m["depth_l1"] < 0.002
    # every kept centre lies on (or just around) a true cube, and every cube is covered
    c = torch.tensor(scene["centres"], dtype=torch.float32)
    d_box = (z.means[:, None, :] - c[None]).abs().amax(-1)  # Chebyshev distance to each cube centre
    assert float((d_box.min(1).values < 0.005 + 0.003).float().mean()) >= 0.95
    cover = d_box.min(0).values  # per cube: the nearest kept centre
    assert float((cover < 0.006).float().mean()) >= 0.9 and float(cover.max()) < 0.012
    assert float(z.means[:, 2].min()) >= SplatConfig().min_height


def test_warm_start_tracks_a_moved_cube(scene, cold_fit):
    """A ground cube slid 12 mm into free space: the warm-started fit puts Gaussians where it went
    (none were there before) and takes them from where it was. The cube and direction are chosen so
    that no other cube lies near the new place (an earlier version slid a cube towards its
    neighbours and counted 2 or 3 Gaussians at the target depending on the CPU's rounding)."""
    z0, _, _ = cold_fit
    gs, centres = scene["gs"], scene["centres"]
    size, step = 0.01, 0.012
    dirs = [np.array([math.cos(a), math.sin(a), 0.0]) for a in np.linspace(0, 2 * math.pi, 16, endpoint=False)]
    best = None
    for i, c in enumerate(centres):
        if c[2] > size or any(np.linalg.norm(o[:2] - c[:2]) < 1e-6 and o[2] > size for o in centres):
            continue  # stacked, or carrying a stacked cube
        others = np.delete(centres, i, axis=0)
        for e in dirs:
            clear = float(np.abs(others - (c + step * e)).max(1).min())  # Chebyshev, to the nearest other cube
            if best is None or clear > best[0]:
                best = (clear, i, e)
    clear, i, e = best
    assert clear >= 1.5 * size
    moved = gs.means.clone()
    moved[27 * i: 27 * (i + 1)] += torch.tensor(step * e, dtype=torch.float32)
    rgb, depth = observe(gs.replace(means=moved), scene["cams"], scene["bg"])
    cfg = SplatConfig()
    z1, m = fit_frame(rgb, depth, scene["cams"], cfg, BOUNDS, background=scene["bg"], init=z0)
    assert m["iters"] == cfg.iters_warm
    assert min(m["psnr"]) >= 30.0, m
    new_c = torch.tensor(centres[i] + step * e, dtype=torch.float32)
    old_c = torch.tensor(centres[i], dtype=torch.float32)
    near = lambda z, c: int(((z.means - c).abs().amax(1) < 0.006).sum())  # noqa: E731  on or at the cube's faces
    assert near(z0, new_c) == 0 and near(z1, new_c) >= 3
    assert near(z1, old_c) < near(z0, old_c)


def test_repeated_warm_fits_of_a_static_frame_do_not_inflate(scene, cold_fit):
    """Re-fitting one unchanged frame must not pile up Gaussians: the render saturates, but the
    planner's density field adds them up. Capped (default) the count and opacity mass stay at the
    cold fit's; uncapped (warm_count_cap = 0) they grow with every fit."""
    z0, m0, _ = cold_fit
    mass0 = float(z0.opacities.sum())
    runs = {}
    for cap in (1.0, 0.0):
        cfg = SplatConfig(warm_count_cap=cap, iters_warm=20)
        z, counts, masses = z0, [], []
        for _ in range(4):
            z, m = fit_frame(scene["rgb"], scene["depth"], scene["cams"], cfg, BOUNDS, background=scene["bg"], init=z)
            counts.append(len(z))
            masses.append(float(z.opacities.sum()))
            assert min(m["psnr"]) >= 30.0, m
        runs[cap] = (counts, masses)
    counts, masses = runs[1.0]
    assert max(counts) <= SplatConfig().num_points + m0["num_filled"] + 10
    assert max(abs(x / mass0 - 1) for x in masses) < 0.08, (mass0, masses)
    counts_u, masses_u = runs[0.0]
    assert counts_u[-1] > counts[-1] + 20 and masses_u[-1] > masses[-1]  # the failure the cap prevents


def test_scale_floor_bounds_every_std(scene, cold_fit):
    """``min_scale`` is a floor on every standard deviation of a fit (warm re-fits otherwise flatten
    Gaussians onto the cube faces), and a floor at or above ``max_scale`` is refused."""
    from workbench.config import ConfigError, from_dict

    z0, _, _ = cold_fit
    floor = 0.0012
    assert float(z0.scales.min()) < floor  # the cold fit has thinner axes: the floor has work to do
    cfg = SplatConfig(min_scale=floor, iters_warm=10)
    z, m = fit_frame(scene["rgb"], scene["depth"], scene["cams"], cfg, BOUNDS, background=scene["bg"], init=z0)
    assert float(z.scales.min()) >= floor * (1 - 1e-5), float(z.scales.min())
    assert min(m["psnr"]) >= 30.0, m
    with pytest.raises(ConfigError, match="min_scale"):
        from_dict(SplatConfig, {"min_scale": 0.03, "max_scale": 0.02})


def test_fit_does_not_depend_on_the_thread_count(scene, cold_fit):
    """``threads`` only changes how fast a fit runs: 1 and 2 intra-op threads give the same
    Gaussians bit for bit (so ``threads = 0``, the process's share of the CPUs, is safe to default)."""
    z0, _, _ = cold_fit
    fits = []
    for n in (1, 2):
        cfg = SplatConfig(iters_warm=8, threads=n)
        fits.append(fit_frame(scene["rgb"], scene["depth"], scene["cams"], cfg, BOUNDS, background=scene["bg"],
                              init=z0)[0])
    a, b = fits
    assert len(a) == len(b) > 0
    for f in ("means", "quats", "scales", "opacities", "colors"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f
    assert torch.get_num_threads() == 1  # the fit restores the caller's thread count


def test_warm_start_schedule():
    """Frame t of an episode starts from the previous fit, except frame 0, a missing previous fit and
    (``cold_every = N``) every N-th frame, which are fitted cold."""
    from workbench.perception.fitting import warm_start

    prev = object()
    never = SplatConfig()
    assert warm_start(never, 0, prev) is None and warm_start(never, 1, None) is None
    assert all(warm_start(never, t, prev) is prev for t in range(1, 30))
    every4 = SplatConfig(cold_every=4)
    assert [warm_start(every4, t, prev) is None for t in range(9)] == [True, False, False, False, True,
                                                                       False, False, False, True]


def test_fit_without_background_uses_the_table_plane(scene):
    cfg = SplatConfig(iters_cold=30, num_points=150)
    z, m = fit_frame(scene["rgb"], scene["depth"], scene["cams"], cfg, BOUNDS)
    assert z.is_finite() and len(z) > 0 and m["iters"] == 30
    bg_rgb, bg_depth = plane_background(scene["cams"], scene["rgb"], scene["depth"], BOUNDS, 0.002)
    assert np.allclose(bg_depth, scene["bg"][1], atol=1e-4)
    # per view one colour, each channel the median of the checker's two colours of the table
    dark, light = np.array([0.35, 0.38, 0.42]), np.array([0.43, 0.46, 0.50])
    flat = bg_rgb.reshape(len(bg_rgb), -1, 3)
    assert np.all(flat == flat[:, :1]) and np.all((flat >= dark - 1 / 255) & (flat <= light + 1 / 255))
    # the fit composites over it: the table's depth is the plane's (a zero-depth background gives
    # depth_l1 ~0.49 m) and its colour near the table's (a black one gives 7.6 dB; the checker
    # texture the median cannot hold keeps it near 25 dB, against 42 dB over the true background)
    assert m["depth_l1"] < 1e-3 and min(m["psnr"]) > 20.0, m


def test_degenerate_inputs(scene):
    cfg = SplatConfig(iters_cold=5, num_points=50)
    rgb, depth, cams = scene["rgb"], scene["depth"].copy(), scene["cams"]
    bad = depth.copy()
    bad[2] = 0.0
    with pytest.raises(DataError, match="no valid depth"):
        fit_frame(rgb, bad, cams, cfg, BOUNDS)
    nan = depth.copy()
    nan[2] = np.nan
    with pytest.raises(DataError):
        fit_frame(rgb, nan, cams, cfg, BOUNDS)
    with pytest.raises(DataError):
        fit_frame(rgb[:3], depth[:3], cams, cfg, BOUNDS)
    # scattered NaN pixels are simply invalid
    some = depth.copy()
    some[:, ::7, ::5] = np.nan
    z, m = fit_frame(rgb, some, cams, cfg, BOUNDS, background=scene["bg"])
    assert z.is_finite() and all(np.isfinite(m["psnr"]))
    # empty workspace: the background itself
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        z, m = fit_frame(scene["bg"][0], scene["bg"][1], cams, cfg, BOUNDS, background=scene["bg"])
    assert len(z) == 0 and m["num_gaussians"] == 0 and any("no material" in str(x.message) for x in w)
    # warm start into an empty workspace
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        z2, _ = fit_frame(scene["bg"][0], scene["bg"][1], cams, cfg, BOUNDS, background=scene["bg"],
                          init=scene["gs"])
    assert z2.is_finite()


def test_farthest_point_sample_spreads_points():
    gen = torch.Generator().manual_seed(0)
    pts = torch.rand(2000, 3, generator=gen)
    idx = farthest_point_sample(pts, 50)
    assert len(set(idx.tolist())) == 50
    sub = pts[idx]
    d = torch.cdist(sub, sub) + torch.eye(50) * 10
    rnd = pts[torch.randperm(2000, generator=gen)[:50]]
    dr = torch.cdist(rnd, rnd) + torch.eye(50) * 10
    assert float(d.min()) > 2 * float(dr.min())  # far more even than random sampling
    assert torch.equal(farthest_point_sample(pts[:10], 50), torch.arange(10))


def _single(means, scale=0.003):
    m = torch.tensor(means, dtype=torch.float32).reshape(-1, 3)
    n = len(m)
    q = torch.zeros(n, 4)
    q[:, 0] = 1
    return Gaussians(m, q, torch.full((n, 3), scale), torch.full((n,), 0.8), torch.full((n, 3), 0.5))


def test_carving_drops_centres_in_observed_free_space(scene):
    """A centre between a camera and the surface it sees is carved; one on the surface, one hidden
    behind it and one outside every image are kept."""
    cams, depth = scene["cams"], scene["bg"][1]  # the empty table: every ray sees z = 0
    on_table = [0.5, 0.0, 0.0]
    floating = [0.5, 0.0, 0.02]  # 2 cm above the table: every camera looks through it
    below = [0.5, 0.0, -0.01]  # behind the observed surface: occluded, not free space
    far = [5.0, 5.0, 0.02]  # outside every image: no evidence
    keep = carve_free_space(_single([on_table, floating, below, far]), depth, cams, 0.002)
    assert keep.tolist() == [True, False, True, True]
    # a centre within the tolerance in front of the surface is kept
    assert carve_free_space(_single([[0.5, 0.0, 0.001]]), depth, cams, 0.002).tolist() == [True]


def test_gap_filling_covers_lone_clusters_and_ignores_noise():
    cfg = SplatConfig()
    g = _single([[0.5, 0.0, 0.005]])
    rng = np.random.default_rng(0)
    covered = torch.tensor([0.5, 0.0, 0.008]) + 0.002 * torch.tensor(rng.normal(size=(20, 3)), dtype=torch.float32)
    lone = torch.tensor([0.56, 0.03, 0.01]) + 0.001 * torch.tensor(rng.normal(size=(4, 3)), dtype=torch.float32)
    noise = torch.tensor([[0.45, -0.05, 0.01]])  # a single stray pixel
    pts = torch.cat([covered, lone, noise])
    cols = torch.full_like(pts, 0.3)
    rays = torch.tensor([0.0, 0.0, -1.0]).expand_as(pts)  # looking straight down
    fitted = torch.zeros(len(pts), dtype=torch.bool)
    fitted[:20] = True  # the lone cluster and the stray pixel were removed by the outlier filter
    out, added = fill_uncovered(g, pts, cols, cfg, fitted=fitted, rays=rays)
    assert added == 1 and len(out) == 2
    new = out.means[1]
    assert float((new[:2] - lone[:, :2].mean(0)).norm()) < 0.003  # on the lone cluster ...
    assert float(new[2]) < float(lone[:, 2].min())  # ... and behind its surface (cfg.fill_depth)
    assert torch.allclose(out.colors[1], torch.full((3,), 0.3))
    # nothing uncovered -> nothing added; an empty state gets Gaussians on its clusters
    assert fill_uncovered(g, covered, cols[:20], cfg, fitted=torch.ones(20, dtype=torch.bool))[1] == 0
    assert fill_uncovered(Gaussians.empty(), lone, cols[:4], cfg)[1] == 1


@pytest.mark.slow
def test_fit_on_a_simulated_frame():
    """The real thing: a settled PyBullet pile of 50 1-cm cubes seen by the default 4-camera rig."""
    pytest.importorskip("pybullet")
    from workbench.sim.config import CameraConfig, SimConfig
    from workbench.sim.scene import Scene

    sim = SimConfig()
    with Scene(sim, CameraConfig()) as sc:
        sc.random_pile(np.random.default_rng(0))
        bg = sc.render_background()
        obs = sc.render()
        pos, _ = sc.particle_states()
        cams = sc.cameras
    z, m = fit_frame(obs.rgb, obs.depth, cams, SplatConfig(), sim.workspace, background=(bg.rgb, bg.depth))
    assert z.is_finite() and min(m["psnr"]) >= 30.0, m
    d = torch.cdist(torch.tensor(pos, dtype=torch.float32), z.means).min(1).values
    assert float((d < 0.008).float().mean()) >= 0.9 and float(d.max()) < 0.015  # cubes are covered
