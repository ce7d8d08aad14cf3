"""h(O_t): fit Gaussians Z_t to one multi-view RGB-D frame.

World frame: the table top is z = 0, z up, metres. :func:`fit_frame` runs

1. **lift** every view's valid depth pixels (finite, > 0) to world points with their pixel colours;
2. **crop** to the workspace ``bounds`` (x0, x1, y0, y1) grown by ``cfg.region_margin`` (material pushed
   out of the push workspace stays in the state) and ``z in [-0.005, cfg.max_height]``;
3. **table removal** by height: points with ``z < cfg.table_height`` (2 mm) are the table. The cameras
   are calibrated in the table frame, so the plane is known exactly; a RANSAC plane fit
   (``segment_plane``) was not used because on a wide flat pile it can lock onto the pile's top;
4. **outliers**: open3d ``remove_statistical_outlier`` (``cfg.outlier_neighbors``, ``cfg.outlier_std``);
5. **farthest-point sampling** (:func:`farthest_point_sample`) down to ``cfg.num_points`` = M;
6. **init**: one Gaussian per sample, colour from its pixel, isotropic std
   ``cfg.init_scale_factor`` x the mean distance to its 3 nearest samples, identity rotation,
   opacity ``cfg.init_opacity``;
7. **optimise** with Adam ``(1 - beta) L1 + beta (1 - SSIM) + depth_weight L1(depth) / depth_unit``
   over all views (beta = ``cfg.ssim_weight``; depth on pixels with valid observed depth), the render
   composited over the background (below), on a per-view box around the material
   (``cfg.crop_margin``); learning rates decay exponentially to ``cfg.lr_final_ratio`` of their start;
   Adam eps 1e-15 as in Inria/gsplat. Their rates (means 1.6e-4 x scene scale, log-scales 5e-3, quats
   1e-3, opacity logits 0.025-0.05, colours 2.5e-3) are for ~30k iterations; a ~100-iteration fit
   of a ~0.3 m scene needs larger steps (defaults: means 6e-4 m, log-scales 0.05, quats 0.01, opacity
   logits 0.05, colours 0.03), chosen by PSNR on simulated frames;
8. **prune** to Z_t: drop opacity < ``cfg.min_opacity``, centres below ``cfg.min_height`` (1 mm) or
   outside the grown workspace bounds;
9. **gap filling** (:func:`fill_uncovered`): observed material points (before the statistical outlier
   filter, which deletes lone cubes that only 2-12 pixels see) farther than ``cfg.fill_distance`` from every
   kept centre (``cfg.fill_distance_unfitted`` for the points that filter removed) get a small new
   Gaussian on the medoid of each such cluster that has at least ``cfg.fill_min_points`` points
   (isolated noise pixels get none), after dropping the points that another camera looks through (flying
   pixels at depth edges). Z_t then covers every seen particle, however few pixels see it.
   New centres sit ``cfg.fill_depth`` behind the surface point along its viewing ray.
10. **free-space carving** (:func:`carve_free_space`): drop Gaussians whose centre lies more than
   ``cfg.carve_tolerance`` in front of the observed surface in some view -- the camera sees *through*
   that spot, so nothing is there. The photometric fit alone leaves a few such "floaters" beside lone
   cubes (up to ~10.5 mm from any particle centre before this step). It runs after filling, so it
   also checks the new Gaussians.

Background: ``background = (rgb (V,H,W,3) uint8, depth (V,H,W))`` is the empty-workspace capture of
each camera (the simulator's ``render_background``; 0 / NaN depth = nothing hit). The Gaussians model
only the material and are composited over it, so the table needs no Gaussians. Without a background
the table plane z = 0 is used: its analytic depth per pixel and, per view, the median colour of the
observed table points (those removed in step 3).

Warm start (``init`` given, e.g. Z_{t-1}): start from ``init`` minus the Gaussians with no point of the
new cloud within ``cfg.drop_distance`` (material that was pushed away); where at least
``cfg.reseed_min_points`` points are farther than ``cfg.reseed_distance`` from every centre (uncovered
material), add Gaussians farthest-point-sampled there (``max(cfg.reseed_max, M - kept)`` of them, so
the count stays near M); when kept + re-seeded exceed ``cfg.warm_count_cap`` x M, farthest-point-sample
them down to that (redundant, overlapping Gaussians go first); run ``cfg.iters_warm`` iterations.

Never uses segmentation masks or particle poses. Inputs with a view without any valid depth raise
:class:`~workbench.errors.DataError`; an empty workspace returns an empty :class:`Gaussians` with a
warning.
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
import torch

from workbench.errors import DataError
from workbench.geometry import PinholeCamera
from workbench.perception.config import SplatConfig
from workbench.perception.gaussians import Gaussians
from workbench.perception.rasterizer import cameras_to_tensors, render
from workbench.perception.ssim import ssim_hwc
from workbench.threads import cpu_share, torch_threads

Z_CROP_MIN = -0.005


# ------------------------------------------------------------------------------------- point cloud


def warm_start(cfg: SplatConfig, frame: int, prev: Gaussians | None) -> Gaussians | None:
    """The ``init`` of frame ``frame`` of an episode: the previous fit, or None (a cold fit) for
    frame 0, when there is no previous fit, and on every ``cfg.cold_every``-th frame."""
    if prev is None or frame == 0 or (cfg.cold_every > 0 and frame % cfg.cold_every == 0):
        return None
    return prev


def lift_points(rgb: np.ndarray, depth: np.ndarray, cameras: list[PinholeCamera]) -> tuple[np.ndarray, np.ndarray]:
    """World points (P, 3) and colours (P, 3) in [0, 1] of every valid depth pixel of every view."""
    pts, cols = [], []
    for v, cam in enumerate(cameras):
        d = depth[v].astype(np.float64)
        ok = np.isfinite(d) & (d > 0)
        if not ok.any():
            continue
        p = cam.backproject(np.where(ok, d, 0.0))[ok]
        pts.append(p)
        cols.append(rgb[v][ok].astype(np.float64) / 255.0)
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(pts), np.concatenate(cols)


def crop_points(pts, cols, bounds, z_min: float, z_max: float):
    x0, x1, y0, y1 = bounds
    keep = (
        (pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)
        & (pts[:, 2] >= z_min) & (pts[:, 2] <= z_max)
    )
    return pts[keep], cols[keep]


def inlier_indices(pts: np.ndarray, neighbors: int, std_ratio: float) -> np.ndarray:
    """Indices of the points that open3d's statistical outlier removal keeps (all when there are too few)."""
    if len(pts) <= neighbors:
        return np.arange(len(pts))
    try:
        import open3d as o3d
    except ImportError as e:  # Ctrl-C during open3d's first import surfaces as "initialization failed"
        if isinstance(e.__context__, KeyboardInterrupt) or isinstance(e.__cause__, KeyboardInterrupt):
            raise KeyboardInterrupt from None
        raise

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    _, idx = pc.remove_statistical_outlier(nb_neighbors=int(neighbors), std_ratio=float(std_ratio))
    return np.asarray(idx, dtype=np.int64)


def remove_outliers(pts: np.ndarray, cols: np.ndarray, neighbors: int, std_ratio: float):
    """open3d statistical outlier removal (skipped when there are too few points)."""
    idx = inlier_indices(pts, neighbors, std_ratio)
    return pts[idx], cols[idx]


def farthest_point_sample(points: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of ``k`` farthest-point samples of ``points`` (P, 3); all indices if k >= P.

    Deterministic: starts from the point farthest from the centroid, then repeatedly takes the point
    farthest from everything chosen so far.
    """
    P = points.shape[0]
    if k >= P:
        return torch.arange(P, device=points.device)
    if k <= 0:
        return torch.zeros(0, dtype=torch.long, device=points.device)
    pts = points.to(torch.float64)
    idx = torch.empty(k, dtype=torch.long, device=points.device)
    cur = int(torch.argmax(((pts - pts.mean(0)) ** 2).sum(1)))
    dist = torch.full((P,), math.inf, dtype=torch.float64, device=points.device)
    for i in range(k):
        idx[i] = cur
        dist = torch.minimum(dist, ((pts - pts[cur]) ** 2).sum(1))
        cur = int(torch.argmax(dist))
    return idx


def knn_mean_distance(points: torch.Tensor, k: int = 3) -> torch.Tensor:
    """Mean distance of each point to its ``k`` nearest other points (P,)."""
    P = points.shape[0]
    if P <= 1:
        return torch.full((P,), 0.005, dtype=points.dtype, device=points.device)
    d = torch.cdist(points, points)
    d.fill_diagonal_(math.inf)
    kk = min(k, P - 1)
    return d.topk(kk, dim=1, largest=False).values.mean(1)


def init_gaussians(points: torch.Tensor, colors: torch.Tensor, cfg: SplatConfig) -> Gaussians:
    """Isotropic Gaussians on ``points`` (M, 3) with pixel ``colors`` (M, 3)."""
    M = points.shape[0]
    s = (cfg.init_scale_factor * knn_mean_distance(points)).clamp(5e-4, cfg.max_scale)
    quats = torch.zeros(M, 4, dtype=points.dtype, device=points.device)
    quats[:, 0] = 1.0
    return Gaussians(
        means=points.clone(),
        quats=quats,
        scales=s[:, None].expand(M, 3).clone(),
        opacities=torch.full((M,), cfg.init_opacity, dtype=points.dtype, device=points.device),
        colors=colors.clamp(0, 1).clone(),
    )


# ------------------------------------------------------------------------------------- background


def plane_background(cameras: list[PinholeCamera], rgb: np.ndarray, depth: np.ndarray, bounds,
                     table_height: float) -> tuple[np.ndarray, np.ndarray]:
    """Fallback background: depth of the table plane z = 0 (0 where a ray misses it) and, per view, the
    median colour of the observed table points (z < table_height, inside bounds)."""
    V, H, W = depth.shape
    bg_rgb = np.zeros((V, H, W, 3), np.float32)
    bg_depth = np.zeros((V, H, W), np.float32)
    x0, x1, y0, y1 = bounds
    for v, cam in enumerate(cameras):
        rays = cam.pixel_rays().reshape(-1, 3)  # camera frame, z = 1
        R, t = cam.world_from_camera[:3, :3], cam.world_from_camera[:3, 3]
        dz = rays @ R[2]  # world z component of each ray direction
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = -t[2] / dz  # camera z-depth where the ray meets z = 0
        bg_depth[v] = np.where(np.isfinite(lam) & (lam > 0), lam, 0.0).reshape(H, W)
        d = depth[v].astype(np.float64)
        ok = np.isfinite(d) & (d > 0)
        col = rgb[v].reshape(-1, 3).astype(np.float32) / 255.0
        if ok.any():
            p = cam.backproject(np.where(ok, d, 0.0))
            table = ok & (np.abs(p[..., 2]) < table_height) & (p[..., 0] >= x0) & (p[..., 0] <= x1) \
                & (p[..., 1] >= y0) & (p[..., 1] <= y1)
            if table.sum() >= 10:
                col = rgb[v][table].astype(np.float32) / 255.0
        bg_rgb[v] = np.median(col, axis=0)
    return bg_rgb, bg_depth


# ------------------------------------------------------------------------------------- fitting


class _Adam:
    """Plain Adam (Kingma & Ba) with per-group learning rates and an exponential decay.

    Written out here because ``torch.optim``'s first step imports ``torch._dynamo`` (~1 s once per
    process), which would dominate a warm-started fit."""

    def __init__(self, groups, betas=(0.9, 0.999), eps=1e-15, gamma: float = 1.0):
        self.groups = [(g["params"][0], float(g["lr"])) for g in groups]
        self.b1, self.b2 = betas
        self.eps = eps
        self.gamma = gamma
        self.t = 0
        self.m = [torch.zeros_like(p) for p, _ in self.groups]
        self.v = [torch.zeros_like(p) for p, _ in self.groups]

    @torch.no_grad()
    def step(self) -> None:
        self.t += 1
        c1 = 1.0 - self.b1**self.t
        c2 = 1.0 - self.b2**self.t
        decay = self.gamma ** (self.t - 1)
        for (p, lr), m, v in zip(self.groups, self.m, self.v):
            if p.grad is None:
                continue
            g = p.grad
            m.mul_(self.b1).add_(g, alpha=1.0 - self.b1)
            v.mul_(self.b2).addcmul_(g, g, value=1.0 - self.b2)
            denom = (v / c2).sqrt_().add_(self.eps)
            p.addcdiv_(m, denom, value=-lr * decay / c1)

    def zero_grad(self) -> None:
        for p, _ in self.groups:
            p.grad = None


class _Params:
    """Unconstrained optimisation variables of a Gaussians state."""

    def __init__(self, g: Gaussians, cfg: SplatConfig):
        self.cfg = cfg
        self.means = g.means.detach().clone().requires_grad_(True)
        self.quats = torch.nn.functional.normalize(g.quats.detach(), dim=-1).clone().requires_grad_(True)
        self.log_scales = g.scales.detach().clamp(cfg.min_scale, cfg.max_scale).log().clone().requires_grad_(True)
        o = g.opacities.detach().clamp(1e-4, 1 - 1e-4)
        self.logit_opacities = torch.log(o / (1 - o)).clone().requires_grad_(True)
        self.colors = g.colors.detach().clamp(0, 1).clone().requires_grad_(True)

    def groups(self):
        c = self.cfg
        return [
            {"params": [self.means], "lr": c.lr_means},
            {"params": [self.quats], "lr": c.lr_quats},
            {"params": [self.log_scales], "lr": c.lr_scales},
            {"params": [self.logit_opacities], "lr": c.lr_opacities},
            {"params": [self.colors], "lr": c.lr_colors},
        ]

    def gaussians(self) -> Gaussians:
        return Gaussians(self.means, self.quats, self.log_scales.exp(), torch.sigmoid(self.logit_opacities),
                         self.colors)

    @torch.no_grad()
    def project_(self) -> None:
        """Keep the variables in their valid sets after a step."""
        self.colors.clamp_(0, 1)
        self.log_scales.clamp_(math.log(self.cfg.min_scale), math.log(self.cfg.max_scale))
        self.quats.div_(self.quats.norm(dim=-1, keepdim=True).clamp_min(1e-8))

    def all(self):
        return [self.means, self.quats, self.log_scales, self.logit_opacities, self.colors]


def crop_boxes(points: np.ndarray, cameras: list[PinholeCamera], margin: int) -> tuple[int, int, list[tuple[int, int]]]:
    """One common (h, w) box size and a per-view top-left corner (i0, j0): the bounding box of the
    projected ``points`` (P, 3) in every view, ``margin`` pixels wider, clipped to the image."""
    H, W = cameras[0].height, cameras[0].width
    boxes = []
    for cam in cameras:
        uv, z = cam.project(points)
        uv = uv[z > 1e-3]
        if len(uv) == 0:
            boxes.append((0, H, 0, W))
            continue
        j0 = int(np.clip(np.floor(uv[:, 0].min()) - margin, 0, W))
        j1 = int(np.clip(np.ceil(uv[:, 0].max()) + margin, 0, W))
        i0 = int(np.clip(np.floor(uv[:, 1].min()) - margin, 0, H))
        i1 = int(np.clip(np.ceil(uv[:, 1].max()) + margin, 0, H))
        boxes.append((i0, max(i1, i0 + 1), j0, max(j1, j0 + 1)))
    h = max(b[1] - b[0] for b in boxes)
    w = max(b[3] - b[2] for b in boxes)
    corners = [(min(b[0], H - h), min(b[2], W - w)) for b in boxes]
    return h, w, corners


def _crop_index(H: int, W: int, h: int, w: int, corners, device) -> torch.Tensor:
    """Flat pixel indices (V*h*w,) into (V*H*W) of the per-view (h, w) boxes at ``corners``."""
    i = torch.arange(h, device=device)[:, None]
    j = torch.arange(w, device=device)[None, :]
    return torch.cat([((v * H + i0 + i) * W + j0 + j).reshape(-1) for v, (i0, j0) in enumerate(corners)])


def _crop(x: torch.Tensor, idx: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(V, H, W, ...) -> (V, h, w, ...) by one gather (a cheap backward pass)."""
    V, H, W = x.shape[:3]
    rest = x.shape[3:]
    return x.reshape(V * H * W, *rest).index_select(0, idx).reshape(V, h, w, *rest)


PSNR_MAX = 100.0  # reported for a perfect match (keeps the metrics JSON-safe)


def _psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    mse = float(((a - b) ** 2).mean())
    return PSNR_MAX if mse <= 10 ** (-PSNR_MAX / 10) else 10.0 * math.log10(1.0 / mse)


def _check_inputs(rgb, depth, cameras, background):
    rgb = np.asarray(rgb)
    depth = np.asarray(depth)
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise DataError(f"rgb must be (V, H, W, 3), got shape {rgb.shape}")
    if depth.shape != rgb.shape[:3]:
        raise DataError(f"depth shape {depth.shape} does not match rgb {rgb.shape[:3]}")
    V, H, W = depth.shape
    if len(cameras) != V:
        raise DataError(f"{V} views of images but {len(cameras)} cameras")
    for cam in cameras:
        if (cam.width, cam.height) != (W, H):
            raise DataError(f"camera {cam.name} is {cam.width}x{cam.height} but the images are {W}x{H}")
    for v in range(V):
        d = depth[v]
        if not (np.isfinite(d) & (d > 0)).any():
            raise DataError(f"view {v} ({cameras[v].name}) has no valid depth pixel")
    if background is not None:
        brgb, bdepth = (np.asarray(x) for x in background)
        if brgb.shape != rgb.shape or bdepth.shape != depth.shape:
            raise DataError(f"background shapes {brgb.shape}, {bdepth.shape} do not match the frame {rgb.shape}")
    if rgb.dtype != np.uint8:
        if not np.issubdtype(rgb.dtype, np.integer) or rgb.min() < 0 or rgb.max() > 255:
            raise DataError(f"rgb must be uint8 (0-255), got {rgb.dtype}")
        rgb = rgb.astype(np.uint8)
    return rgb, depth.astype(np.float32)


def prune(g: Gaussians, cfg: SplatConfig, bounds) -> Gaussians:
    """Z_t: drop transparent Gaussians and those whose centre is not on the material."""
    x0, x1, y0, y1 = bounds
    m = g.means
    keep = (
        (g.opacities >= cfg.min_opacity) & (m[:, 2] >= cfg.min_height) & (m[:, 2] <= cfg.max_height)
        & (m[:, 0] >= x0) & (m[:, 0] <= x1) & (m[:, 1] >= y0) & (m[:, 1] <= y1)
    )
    for t in g.tensors().values():
        keep &= torch.isfinite(t).flatten(1).all(1) if t.dim() > 1 else torch.isfinite(t)
    return g.index(keep)


def nearest_surface_depth(depth: np.ndarray) -> np.ndarray:
    """(V, H, W): per pixel the smallest valid depth of its 3 x 3 neighbourhood (inf where none). A
    point beside a silhouette edge is then not carved because the pixel it lands on happens to see
    the table behind."""
    out = np.empty(depth.shape, np.float64)
    for v in range(depth.shape[0]):
        dv = np.where(np.isfinite(depth[v]) & (depth[v] > 0), depth[v], np.inf)
        pad = np.pad(dv, 1, constant_values=np.inf)
        H, W = dv.shape
        out[v] = np.min([pad[a:a + H, b:b + W] for a in range(3) for b in range(3)], axis=0)
    return out


def not_in_free_space(points: np.ndarray, depth: np.ndarray, cameras: list[PinholeCamera], tolerance: float,
                      nearest: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: True where a world point (N, 3) is *not* in observed free space.

    A point is in free space in view v when it projects inside the image and its camera depth is
    below ``D - tolerance``, D the smallest valid observed depth of the 3 x 3 pixels around it: that
    camera sees surfaces behind it. Views where it projects outside the image, or onto pixels without
    depth, say nothing. ``nearest``: :func:`nearest_surface_depth` of ``depth``, if already computed.
    """
    n = len(points)
    keep = np.ones(n, bool)
    if n == 0:
        return keep
    dmin = nearest_surface_depth(depth) if nearest is None else nearest
    c = np.asarray(points, dtype=np.float64)
    for v, cam in enumerate(cameras):
        uv, zc = cam.project(c)
        j = np.floor(uv[:, 0]).astype(np.int64)
        i = np.floor(uv[:, 1]).astype(np.int64)
        inside = (zc > 1e-3) & (j >= 0) & (j < cam.width) & (i >= 0) & (i < cam.height)
        d = np.full(n, np.inf)
        d[inside] = dmin[v][i[inside], j[inside]]
        ok = inside & np.isfinite(d)
        keep &= ~(ok & (zc < d - tolerance))
    return keep


def carve_free_space(g: Gaussians, depth: np.ndarray, cameras: list[PinholeCamera], tolerance: float,
                     nearest: np.ndarray | None = None) -> torch.Tensor:
    """(N,) bool mask of the Gaussians whose centre is not in observed free space (:func:`not_in_free_space`)."""
    keep = not_in_free_space(g.means.detach().cpu().numpy(), depth, cameras, tolerance, nearest)
    return torch.as_tensor(keep, device=g.device)


def fill_uncovered(g: Gaussians, points: torch.Tensor, colors: torch.Tensor, cfg: SplatConfig,
                   fitted: torch.Tensor | None = None, rays: torch.Tensor | None = None) -> tuple[Gaussians, int]:
    """Add a Gaussian on every cluster of observed ``points`` that no kept centre covers (step 10 of
    the module docstring). A point counts as uncovered farther than ``cfg.fill_distance`` from every
    centre; points where the bool mask ``fitted`` (P,) is False (not in the cloud the fit was
    initialised from: the statistical filter removed them, so no Gaussian was ever seeded there)
    already farther than
    ``cfg.fill_distance_unfitted``. With ``rays`` (unit viewing direction of every point), the new
    centre sits ``cfg.fill_depth`` behind the medoid along its ray: an observed point is on the
    surface, the material it belongs to lies behind it. Returns (Gaussians, number added)."""
    if len(points) == 0 or cfg.fill_distance <= 0:
        return g, 0
    r = cfg.fill_distance
    if rays is None:
        rays = torch.zeros_like(points)
    if len(g):
        near = torch.cdist(points, g.means.detach().to(points.dtype)).min(1).values
        thr = torch.full_like(near, r)
        if fitted is not None:
            thr = torch.where(fitted.to(torch.bool), thr, torch.full_like(thr, min(r, cfg.fill_distance_unfitted)))
        unc, ucol, uray = points[near > thr], colors[near > thr], rays[near > thr]
    else:
        unc, ucol, uray = points, colors, rays
    means, cols = [], []
    while len(unc):
        # the uncovered point farthest from the kept centres' cover is as good a seed as any: take the
        # first, gather its cluster (points within r), place one Gaussian at the cluster's mean
        d = (unc - unc[0]).norm(dim=1)
        member = d <= r
        if int(member.sum()) >= cfg.fill_min_points:
            # the cluster's medoid (an observed surface point), not its mean, which can fall between cubes
            cl, cc = unc[member], ucol[member]
            k = int(torch.argmin((cl - cl.mean(0)).norm(dim=1)))
            means.append(cl[k] + cfg.fill_depth * uray[member][k])
            cols.append(cc.mean(0))
        unc, ucol, uray = unc[~member], ucol[~member], uray[~member]
    if not means:
        return g, 0
    m = torch.stack(means).to(g.dtype if len(g) else points.dtype)
    k = len(m)
    new = Gaussians(
        means=m,
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=m.dtype, device=m.device).expand(k, 4).clone(),
        scales=torch.full((k, 3), cfg.fill_scale, dtype=m.dtype, device=m.device),
        opacities=torch.full((k,), cfg.init_opacity, dtype=m.dtype, device=m.device),
        colors=torch.stack(cols).to(m.dtype).clamp(0, 1),
    )
    if len(g) == 0:
        return new, k
    return Gaussians(**Gaussians.collate([g.detach(), new]).tensors()), k


def fit_frame(
    rgb: np.ndarray,
    depth: np.ndarray,
    cameras: list[PinholeCamera],
    cfg: SplatConfig,
    bounds: tuple[float, float, float, float],
    background: tuple[np.ndarray, np.ndarray] | None = None,
    init: Gaussians | None = None,
    on_iter=None,
    device: str | torch.device = "cpu",
) -> tuple[Gaussians, dict]:
    """Fit Z_t to one frame (see the module docstring). Returns (Z_t on ``device``, metrics).

    Metrics: ``psnr`` (dB per view, of the pruned Z_t composited over the background), ``psnr_mean``,
    ``depth_l1`` (m, mean over pixels with valid observed depth), ``num_gaussians`` (kept),
    ``num_points`` (cloud after cleaning), ``num_reseeded`` / ``num_dropped`` (warm start),
    ``num_carved`` / ``num_filled`` (steps 10 and 9), ``iters``,
    ``seconds``.
    ``on_iter(i, {"loss", "l1", "ssim", "depth_l1"})`` is called after every iteration.
    """
    x0, x1, y0, y1 = bounds
    m = cfg.region_margin
    region = (x0 - m, x1 + m, y0 - m, y1 + m)
    with torch_threads(cfg.threads or cpu_share()):
        return _fit_frame(rgb, depth, cameras, cfg, region, background, init, on_iter, device)


def _fit_frame(rgb, depth, cameras, cfg, bounds, background, init, on_iter, device):
    t_start = time.perf_counter()
    rgb, depth = _check_inputs(rgb, depth, cameras, background)
    V, H, W = depth.shape
    dt = torch.float32
    dev = torch.device(device)

    # ---- point cloud of the material
    pts, cols = lift_points(rgb, depth, cameras)
    # unit viewing ray of every point (from its camera), carried along for gap filling
    n_valid = [int((np.isfinite(depth[v]) & (depth[v] > 0)).sum()) for v in range(V)]
    origins = np.repeat(np.stack([c.position for c in cameras]), n_valid, axis=0)
    rays = pts - origins
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
    cols = np.concatenate([cols, rays], 1)
    pts, cols = crop_points(pts, cols, bounds, Z_CROP_MIN, cfg.max_height)
    pts, cols = pts[pts[:, 2] >= cfg.table_height], cols[pts[:, 2] >= cfg.table_height]
    raw_points = torch.as_tensor(pts, dtype=dt, device=dev)
    raw_colors = torch.as_tensor(cols[:, :3], dtype=dt, device=dev)
    raw_rays = torch.as_tensor(cols[:, 3:], dtype=dt, device=dev)
    cols = cols[:, :3]
    inl = inlier_indices(pts, cfg.outlier_neighbors, cfg.outlier_std)
    raw_fitted = torch.zeros(len(pts), dtype=torch.bool, device=dev)
    raw_fitted[torch.as_tensor(inl, device=dev)] = True
    pts, cols = pts[inl], cols[inl]
    points = torch.as_tensor(pts, dtype=dt, device=dev)
    colors = torch.as_tensor(cols, dtype=dt, device=dev)

    # ---- background and targets
    if background is not None:
        bg_rgb = np.asarray(background[0], dtype=np.float32) / 255.0
        bg_depth = np.nan_to_num(np.asarray(background[1], dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    else:
        bg_rgb, bg_depth = plane_background(cameras, rgb, depth, bounds, cfg.table_height)
    bg_rgb_t = torch.as_tensor(bg_rgb, dtype=dt, device=dev)
    bg_depth_t = torch.as_tensor(bg_depth, dtype=dt, device=dev)
    target = torch.as_tensor(rgb, device=dev).to(dt) / 255.0
    obs_depth = torch.as_tensor(np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0), dtype=dt, device=dev)
    dmask = (obs_depth > 0).to(dt)
    n_dmask = float(dmask.sum())
    viewmats, Ks = cameras_to_tensors(cameras, device=dev, dtype=dt)

    # ---- initial Gaussians
    reseeded = 0
    dropped = 0
    capped = 0
    if init is None:
        iters = cfg.iters_cold
        if len(points) == 0:
            g0 = Gaussians.empty(device=dev, dtype=dt)
        else:
            idx = farthest_point_sample(points, cfg.num_points)
            g0 = init_gaussians(points[idx], colors[idx], cfg)
    else:
        iters = cfg.iters_warm
        g0 = init.detach().to(device=dev, dtype=dt)
        if g0.batch is not None:
            raise ValueError("init must be a single scene")
        g0 = g0.index(torch.isfinite(g0.means).all(1) & torch.isfinite(g0.scales).all(1))
        if len(points) > 0 and len(g0) > 0:
            # material that left: Gaussians with no observed point within drop_distance are removed
            near_g = torch.cdist(g0.means, points).min(1).values
            dropped = int((near_g > cfg.drop_distance).sum())
            g0 = g0.index(near_g <= cfg.drop_distance)
        if len(points) > 0 and cfg.reseed_max > 0:
            if len(g0) > 0:
                near = torch.cdist(points, g0.means).min(1).values
                uncovered = torch.nonzero(near > cfg.reseed_distance).squeeze(1)
            else:
                uncovered = torch.arange(len(points), device=dev)
            if len(uncovered) >= cfg.reseed_min_points:
                k = min(max(cfg.reseed_max, cfg.num_points - len(g0)), cfg.num_points)
                pick = uncovered[farthest_point_sample(points[uncovered], k)]
                new = init_gaussians(points[pick], colors[pick], cfg)
                g0 = Gaussians(**Gaussians.collate([g0, new]).tensors()) if len(g0) else new
                reseeded = len(pick)
        cap = int(round(cfg.warm_count_cap * cfg.num_points))
        if cfg.warm_count_cap > 0 and len(g0) > cap:
            # redundant Gaussians sit close together: farthest-point sampling removes them first and keeps
            # the spread-out re-seeded ones; the survivors keep their order
            keep = torch.sort(farthest_point_sample(g0.means, cap)).values
            capped = len(g0) - cap
            g0 = g0.index(keep)

    if len(points) == 0:
        warnings.warn("fit_frame: no material points inside the workspace; returning empty Gaussians",
                      stacklevel=2)
        g0 = Gaussians.empty(device=dev, dtype=dt)
        iters = 0

    # ---- loss region: a per-view box around the material (outside it the render is the background, which
    # the caller's background matches, so those pixels only add a constant to L1 and SSIM)
    H_, W_, corners = H, W, [(0, 0)] * V
    if cfg.crop_margin >= 0 and len(g0) > 0:
        anchor = np.concatenate([pts, g0.means.detach().cpu().numpy().astype(np.float64)])
        H_, W_, corners = crop_boxes(anchor, cameras, cfg.crop_margin)
    cidx = _crop_index(H, W, H_, W_, corners, dev)
    tgt_c = _crop(target, cidx, H_, W_)
    od_c = _crop(obs_depth, cidx, H_, W_)
    dm_c = _crop(dmask, cidx, H_, W_)
    n_dm_c = max(float(dm_c.sum()), 1.0)

    # ---- optimise
    done = 0
    if len(g0) > 0 and iters > 0:
        params = _Params(g0, cfg)
        gamma = cfg.lr_final_ratio ** (1.0 / max(iters - 1, 1))
        opt = _Adam(params.groups(), eps=1e-15, gamma=gamma)
        beta = cfg.ssim_weight
        for i in range(iters):
            out = render(params.gaussians(), viewmats, Ks, W, H, bg_rgb_t, bg_depth_t)
            rgb_c = _crop(out.rgb, cidx, H_, W_)
            l1 = (rgb_c - tgt_c).abs().mean()
            loss = (1.0 - beta) * l1
            ss = ssim_hwc(rgb_c, tgt_c) if beta > 0 else torch.ones((), dtype=dt)
            loss = loss + beta * (1.0 - ss)
            dl = ((_crop(out.depth, cidx, H_, W_) - od_c).abs() * dm_c).sum() / n_dm_c
            if cfg.depth_weight > 0:
                loss = loss + cfg.depth_weight * dl / cfg.depth_unit
            opt.zero_grad()
            if torch.isfinite(loss):
                loss.backward()
                for p in params.all():
                    if p.grad is not None:
                        torch.nan_to_num_(p.grad, nan=0.0, posinf=0.0, neginf=0.0)
                opt.step()
                params.project_()
            done = i + 1
            if on_iter is not None:
                on_iter(i, {"loss": float(loss.detach()), "l1": float(l1.detach()), "ssim": float(ss.detach()),
                            "depth_l1": float(dl.detach())})
        g = params.gaussians().detach()
    else:
        g = g0

    # ---- Z_t and metrics
    z = prune(g, cfg, bounds)
    nearest = nearest_surface_depth(depth) if cfg.carve_tolerance > 0 else None
    filled = 0
    if len(raw_points) > 0 and cfg.fill_distance > 0:
        # gap filling sees the points the statistical filter removed, so it needs its own check: a point
        # that another camera looks through (a flying pixel at a depth edge, sensor noise) is dropped
        ok = np.ones(len(raw_points), bool)
        if cfg.carve_tolerance > 0:
            ok = not_in_free_space(raw_points.cpu().numpy(), depth, cameras, cfg.carve_tolerance, nearest)
        okt = torch.as_tensor(ok, device=dev)
        z, filled = fill_uncovered(z, raw_points[okt], raw_colors[okt], cfg, raw_fitted[okt], raw_rays[okt])
        if filled:  # the new centres obey the same rules (height, bounds) as the fitted ones
            n0 = len(z)
            z = prune(z, cfg, bounds)
            filled -= n0 - len(z)
    n_before = len(z)
    if cfg.carve_tolerance > 0 and len(z):
        z = z.index(carve_free_space(z, depth, cameras, cfg.carve_tolerance, nearest))
    carved = n_before - len(z)
    with torch.no_grad():
        out = render(z, viewmats, Ks, W, H, bg_rgb_t, bg_depth_t)
    psnr = [_psnr(out.rgb[v], target[v]) for v in range(V)]
    depth_l1 = float(((out.depth - obs_depth).abs() * dmask).sum() / max(n_dmask, 1.0))
    metrics = {
        "psnr": psnr,
        "psnr_mean": float(np.mean(psnr)),
        "depth_l1": depth_l1,
        "num_gaussians": len(z),
        "num_points": int(len(points)),
        "num_reseeded": reseeded,
        "num_dropped": dropped,
        "num_capped": capped,
        "num_carved": carved,
        "num_filled": filled,
        "iters": done,
        "seconds": time.perf_counter() - t_start,
    }
    return z, metrics
