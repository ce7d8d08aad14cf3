"""Differentiable 3D Gaussian-splatting rasterizer in pure PyTorch (one code path for CPU and CUDA).

Conventions (gsplat 1.5.3 / graphdeco-inria, see ``REFERENCE.md``):

* cameras are OpenCV pinholes (x right, y down, z forward); ``viewmats`` are camera_from_world;
  pixel (row i, column j) is sampled at its centre ``(j + 0.5, i + 0.5)``;
* EWA splatting: ``Sigma2D = J W Sigma W^T J^T + eps2d I`` with the perspective Jacobian ``J``
  (evaluated at the camera-frame mean with x/z, y/z clamped to 1.3x the field of view, as gsplat does),
  ``eps2d = 0.3 px^2``;
* Gaussians with camera depth ``z <= near_plane`` (0.01) are culled, as are those whose screen footprint
  misses the image; the footprint is the opacity-aware box of half-size
  ``ceil(min(3.33, sqrt(2 ln(255 o))) sqrt(Sigma2D_ii))`` per axis, which contains every pixel where
  ``alpha >= 1/255`` (so the footprint is exact, not an approximation);
* per pixel, front-to-back compositing in increasing camera depth:
  ``alpha = min(0.999, o exp(-power))``, ``power = 1/2 d^T Sigma2D^{-1} d``; Gaussians with
  ``alpha < 1/255`` are skipped and compositing stops *before* the Gaussian that would bring the
  transmittance below ``1e-4``;
* outputs: colour ``sum_i w_i c_i + T bg_rgb``, expected depth ``sum_i w_i z_i + T bg_depth`` (``z_i`` is
  the camera-frame depth of the Gaussian centre; no background term when ``background_depth`` is None),
  alpha ``1 - T``, where ``w_i = alpha_i prod_{j<i}(1 - alpha_j)`` and ``T`` is the final transmittance.

Design of :func:`render` (cost grows with the number of (Gaussian, pixel) overlaps, not N x pixels):

1. project all (view, Gaussian) instances and sort them by (image, depth) (a few thousand items);
2. bin each instance's footprint box into 4 x 4-pixel tiles: one (instance, tile) entry per tile the box
   touches, stable-sorted by tile, so every tile holds a depth-ordered list (the per-entry sort is ~16x
   smaller than a sort of all (Gaussian, pixel) pairs);
3. enumerate the candidate pairs pixel-major (each pixel against its tile's list: pixel-contiguous and
   depth-ordered without sorting the pairs), evaluate alpha and compact away the ``alpha < 1/255`` pairs;
4. transmittance per pair from a segment-wise (per-pixel) exclusive sum of ``log(1 - alpha)``, computed
   as ONE global float64 cumulative sum minus its value at the pixel's first pair (a float32 global
   sum loses ~1e-2 over ~1e5 pairs); the ``T < 1e-4`` stop is a mask (``T`` is monotone inside a pixel,
   so "this pair would bring T below 1e-4" means "this and every later pair of the pixel are dropped");
5. index-add the weighted colours and depths into the images. The backward pass of this compositing
   step is hand-written (:class:`_Composite`, reverse suffix sums in float64); projection and
   everything else use autograd.

:func:`render_dense` is a straightforward N x pixels reference (loop over depth-sorted Gaussians, the
Inria per-pixel loop vectorised over pixels) used by the tests and the benchmark.

Batched Gaussians (``g.batch`` set, ``num_scenes = S``) render every scene in every view; outputs then
have a leading scene axis: rgb (S, V, H, W, 3) etc.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from workbench.geometry import PinholeCamera
from workbench.perception.gaussians import Gaussians

EPS2D = 0.3
NEAR_PLANE = 0.01
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.999
T_MIN = 1e-4
EXTEND_MAX = 3.33
TILE = 4  # pixels per side of the tiles that group the per-pixel candidate lists


@dataclass
class RenderOutput:
    """Rendered images. Shapes (V, H, W, ...) or (S, V, H, W, ...) for a batch of S scenes."""

    rgb: Tensor  # (..., H, W, 3)
    depth: Tensor  # (..., H, W) expected depth, composited over background_depth if given
    alpha: Tensor  # (..., H, W) accumulated opacity 1 - T
    num_pairs: int = 0  # (Gaussian, pixel) pairs composited (after the alpha < 1/255 skip)


@dataclass
class Projection:
    """Per (view, Gaussian) screen-space quantities, each (V, N, ...)."""

    means2d: Tensor  # (V, N, 2) pixel coordinates (u, v)
    conics: Tensor  # (V, N, 3) inverse 2D covariance (a, b, c): power = 1/2 (a dx^2 + c dy^2) + b dx dy
    depths: Tensor  # (V, N) camera-frame z
    cov2d: Tensor  # (V, N, 2, 2) including eps2d
    radii: Tensor  # (V, N, 2) int64 footprint half-size in pixels, 0 = culled
    valid: Tensor  # (V, N) bool: in front of the near plane, positive determinant, footprint on screen


def cameras_to_tensors(cams: list[PinholeCamera], device="cpu", dtype=torch.float32) -> tuple[Tensor, Tensor]:
    """(viewmats (V, 4, 4) camera_from_world, Ks (V, 3, 3)) for a list of cameras."""
    vm = np.stack([c.camera_from_world for c in cams]) if cams else np.zeros((0, 4, 4))
    ks = np.stack([c.K for c in cams]) if cams else np.zeros((0, 3, 3))
    return (torch.as_tensor(vm, dtype=dtype, device=device), torch.as_tensor(ks, dtype=dtype, device=device))


# ----------------------------------------------------------------------------------------- projection


# R[i, j] = sum_kl q_k q_l C[k l, i j] for a unit quaternion q = (w, x, y, z): rotation entries are
# quadratic forms of q (R00 = w^2 + x^2 - y^2 - z^2, R01 = 2 (xy - wz), ...)
_QC = np.zeros((4, 4, 3, 3))
for (_k, _l, _i, _j, _v) in [
    (0, 0, 0, 0, 1), (1, 1, 0, 0, 1), (2, 2, 0, 0, -1), (3, 3, 0, 0, -1),
    (0, 0, 1, 1, 1), (1, 1, 1, 1, -1), (2, 2, 1, 1, 1), (3, 3, 1, 1, -1),
    (0, 0, 2, 2, 1), (1, 1, 2, 2, -1), (2, 2, 2, 2, -1), (3, 3, 2, 2, 1),
    (1, 2, 0, 1, 2), (0, 3, 0, 1, -2), (1, 3, 0, 2, 2), (0, 2, 0, 2, 2),
    (1, 2, 1, 0, 2), (0, 3, 1, 0, 2), (2, 3, 1, 2, 2), (0, 1, 1, 2, -2),
    (1, 3, 2, 0, 2), (0, 2, 2, 0, -2), (2, 3, 2, 1, 2), (0, 1, 2, 1, 2),
]:
    _QC[_k, _l, _i, _j] += _v / (2.0 if _k != _l else 1.0)
    if _k != _l:
        _QC[_l, _k, _i, _j] += _v / 2.0
_QC = _QC.reshape(16, 9)
_QC_CACHE: dict = {}


def _rotations(q: Tensor) -> Tensor:
    """(N, 4) quaternions (w, x, y, z), normalised here, to (N, 3, 3) rotations (few autograd nodes)."""
    key = (q.dtype, str(q.device))
    C = _QC_CACHE.get(key)
    if C is None:
        C = _QC_CACHE[key] = torch.as_tensor(_QC, dtype=q.dtype, device=q.device)
    qq = (q[:, :, None] * q[:, None, :]).reshape(-1, 16)
    qq = qq / qq[:, [0, 5, 10, 15]].sum(1, keepdim=True).clamp_min(1e-24)
    return (qq @ C).reshape(-1, 3, 3)


def project(
    g: Gaussians,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    eps2d: float = EPS2D,
    near_plane: float = NEAR_PLANE,
) -> Projection:
    """EWA projection of every Gaussian into every view (differentiable in means, quats, scales)."""
    R = viewmats[:, :3, :3]  # (V, 3, 3)
    pc = g.means @ R.transpose(1, 2) + viewmats[:, None, :3, 3]  # (V, N, 3) camera frame
    z = pc[..., 2]
    zs = torch.where(z.abs() > 1e-6, z, torch.full_like(z, 1e-6))  # guards the division only
    inv_z = 1.0 / zs
    f = torch.stack([Ks[:, 0, 0], Ks[:, 1, 1]], -1)[:, None]  # (V, 1, 2)
    c = Ks[:, None, :2, 2]  # (V, 1, 2)
    xy = pc[..., :2] * inv_z[..., None]  # (V, N, 2) normalised image coordinates
    means2d = f * xy + c
    # the Jacobian is evaluated with x/z, y/z clamped to 1.3x the image extent (gsplat / Inria)
    wh = torch.tensor([float(width), float(height)], dtype=pc.dtype, device=pc.device)
    lim_pos = ((wh - c) + 0.15 * wh) / f
    lim_neg = (c + 0.15 * wh) / f
    xyc = torch.minimum(torch.maximum(xy, -lim_neg), lim_pos)
    # Sigma = (Rg S)(Rg S)^T and J = diag(f / z) [I2 | -xyc], so J R Sigma R^T J^T = A A^T with
    # A = diag(f / z) (T[:2] - xyc T[2]), T = R Rg S
    T = R[:, None] @ (_rotations(g.quats) * g.scales[:, None, :])[None]  # (V, N, 3, 3)
    A = (T[..., :2, :] - xyc[..., None] * T[..., 2:3, :]) * (f * inv_z[..., None])[..., None]
    cov2d = A @ A.transpose(-1, -2) + eps2d * torch.eye(2, dtype=pc.dtype, device=pc.device)
    a, b, cc = cov2d[..., 0, 0], cov2d[..., 0, 1], cov2d[..., 1, 1]
    det = a * cc - b * b
    conics = torch.stack([cc, -b, a], -1) / det.clamp_min(1e-10)[..., None]

    with torch.no_grad():
        o = g.opacities.detach()[None, :, None]
        extend = torch.sqrt(2.0 * torch.log((o / ALPHA_MIN).clamp_min(1.0))).clamp_max(EXTEND_MAX)
        diag = torch.stack([a, cc], -1).detach()
        rad = torch.ceil(extend * diag.clamp_min(0).sqrt()).nan_to_num(0.0).clamp(0, 1e6)  # (V, N, 2)
        m2 = means2d.detach()
        valid = ((m2 + rad > 0) & (m2 - rad < wh)).all(-1) & (rad > 0).any(-1)  # footprint on screen
        valid &= (z.detach() > near_plane) & (det.detach() > 0) & (o[..., 0] >= ALPHA_MIN)
        valid &= torch.isfinite(m2).all(-1) & torch.isfinite(conics.detach()).all(-1)
        radii = rad.to(torch.int64) * valid[..., None]
    return Projection(means2d=means2d, conics=conics, depths=z, cov2d=cov2d, radii=radii, valid=valid)


# ----------------------------------------------------------------------------------------- sparse render


def _prep(g, viewmats, Ks, background_rgb, background_depth, width, height):
    V = viewmats.shape[0]
    S = g.num_scenes if g.batch is not None else 1
    dev, dt = g.device, g.dtype
    if Ks.shape[0] != V:
        raise ValueError(f"got {V} view matrices but {Ks.shape[0]} intrinsics")
    bg = None
    if background_rgb is not None:
        bg = background_rgb.to(dev, dt).expand(V, height, width, 3)
    bgd = None
    if background_depth is not None:
        bgd = background_depth.to(dev, dt).expand(V, height, width)
    return V, S, bg, bgd


def _finish(rgb, depth, T, V, S, H, W, bg, bgd, batched, num_pairs):
    """rgb (I*HW, 3), depth (I*HW,), T (I*HW,) with I = S*V -> RenderOutput."""
    rgb = rgb.reshape(S, V, H, W, 3)
    depth = depth.reshape(S, V, H, W)
    T = T.reshape(S, V, H, W)
    if bg is not None:
        rgb = rgb + T[..., None] * bg[None]
    if bgd is not None:
        depth = depth + T * bgd[None]
    alpha = 1.0 - T
    if not batched:
        rgb, depth, alpha = rgb[0], depth[0], alpha[0]
    return RenderOutput(rgb=rgb, depth=depth, alpha=alpha, num_pairs=num_pairs)


def _empty_output(g, I, HW, V, S, H, W, bg, bgd, batched):
    dev, dt = g.device, g.dtype
    z = sum(v.sum() for v in g.tensors().values()) * 0.0  # keep the graph connected for backward
    rgb = torch.zeros(I * HW, 3, device=dev, dtype=dt) + z
    depth = torch.zeros(I * HW, device=dev, dtype=dt) + z
    T = torch.ones(I * HW, device=dev, dtype=dt) + z
    return _finish(rgb, depth, T, V, S, H, W, bg, bgd, batched, 0)


class _Composite(torch.autograd.Function):
    """Sparse front-to-back compositing with a hand-written backward pass.

    ``table`` (6, M) holds per screen-space instance [u, v, conic_a, conic_b, conic_c, opacity] and
    ``cz`` (4, M) [r, g, b, z]. The candidate pairs are given per pixel: pixel p (of npix) is tested
    against the ``cnt0[p]`` instances ``tile_list[first[p] : first[p] + cnt0[p]]`` (its tile's depth-
    ordered list). Returns (rgbd (4, npix) = sum_i w_i [c_i, z_i], T (npix,) final transmittance).
    """

    @staticmethod
    def forward(ctx, table, cz, tile_list, first, cnt0, pix_xy, stats):
        dt, dev = table.dtype, table.device
        npix = cnt0.shape[0]
        P0 = int(cnt0.sum())
        # ---- enumerate candidate pairs pixel by pixel (so each pixel's pairs are contiguous, in depth order)
        pix = torch.repeat_interleave(torch.arange(npix, device=dev), cnt0, output_size=P0)
        rowstart = torch.cumsum(cnt0, 0) - cnt0
        inst = tile_list.index_select(0, torch.arange(P0, device=dev) + (first - rowstart).index_select(0, pix))
        dx = pix_xy[0].index_select(0, pix) - table[0].index_select(0, inst)
        dy = pix_xy[1].index_select(0, pix) - table[1].index_select(0, inst)
        power = (0.5 * table[2].index_select(0, inst)) * dx * dx + (0.5 * table[4].index_select(0, inst)) * dy * dy
        power = power + table[3].index_select(0, inst) * dx * dy
        raw = table[5].index_select(0, inst) * torch.exp(-power)
        # ---- skip alpha < 1/255: compact the pair list (order is preserved)
        used = raw >= ALPHA_MIN
        sel = torch.nonzero(used).squeeze(1)
        inst, pix, dx, dy, raw = (x.index_select(0, sel) for x in (inst, pix, dx, dy, raw))
        del power, rowstart, sel
        ends0 = torch.cumsum(cnt0, 0)  # one past each pixel's last candidate
        cu = torch.nn.functional.pad(torch.cumsum(used, 0), (1, 0))
        cnt = cu.index_select(0, ends0) - cu.index_select(0, ends0 - cnt0)  # kept pairs per pixel
        del used, cu, ends0
        P = inst.shape[0]
        alpha = raw.clamp_max(ALPHA_MAX)
        # ---- transmittance: segment-wise exclusive sums of log(1 - alpha) from ONE global float64
        # cumulative sum (float32 is not accurate enough over ~1e5 pairs)
        la = torch.log1p(-alpha.double())
        cs = torch.cumsum(la, 0)
        start = torch.cumsum(cnt, 0) - cnt
        base = torch.nn.functional.pad(cs, (1, 0)).index_select(0, start)  # sum before each pixel
        log_t_excl = (cs - la) - base.index_select(0, pix)
        live = (log_t_excl + la) >= math.log(T_MIN)  # stop before T would drop below 1e-4
        w = alpha * torch.exp(log_t_excl).to(dt)
        w = torch.where(live, w, torch.zeros_like(w))
        czk = cz.index_select(1, inst)  # (4, P)
        out = torch.zeros(4, npix, dtype=dt, device=dev).index_add_(1, pix, w * czk)
        log_t = torch.zeros(npix, dtype=torch.float64, device=dev).index_add_(0, pix, torch.where(live, la, 0.0))
        T = torch.exp(log_t).to(dt)
        ctx.save_for_backward(table, czk, inst, pix, dx, dy, alpha, raw, log_t_excl, w, cnt, T)
        stats["pairs"] = int(live.sum()) if P else 0
        return out, T

    @staticmethod
    @once_differentiable
    def backward(ctx, g_out, g_T):
        table, czk, inst, pix, dx, dy, alpha, raw, log_t_excl, w, cnt, T = ctx.saved_tensors
        dt, dev = table.dtype, table.device
        M = table.shape[1]
        if g_out is None:
            g_out = torch.zeros(4, T.shape[0], dtype=dt, device=dev)
        if g_T is None:
            g_T = torch.zeros_like(T)
        gc = g_out.index_select(1, pix)  # (4, P) dL/d[rgb, depth] of each pair's pixel
        # b_i = dL/dC . c_i + dL/dD z_i ; S_i = sum of w_k b_k over the later pairs of the same pixel
        b = (gc * czk).sum(0)
        cs = torch.cumsum((w * b).double(), 0)
        end = torch.cumsum(cnt, 0)  # one past each pixel's last pair
        tot = torch.nn.functional.pad(cs, (1, 0)).index_select(0, end)
        suffix = (tot.index_select(0, pix) - cs).to(dt)
        # dL/dalpha_i = T_i b_i - (S_i + T_final dL/dT_final) / (1 - alpha_i) for composited pairs
        gT = (g_T * T).index_select(0, pix)
        d_alpha = torch.exp(log_t_excl).to(dt) * b - (suffix + gT) / (1.0 - alpha)
        d_alpha = torch.where((w > 0) & (raw < ALPHA_MAX), d_alpha, torch.zeros_like(d_alpha))
        d_power = d_alpha * alpha  # alpha = o exp(-power) below the 0.999 clamp: dalpha/dpower = -alpha
        o, ca, cb, cc = (table[j].index_select(0, inst) for j in (5, 2, 3, 4))
        grads = torch.stack(
            [
                d_power * (ca * dx + cb * dy),
                d_power * (cc * dy + cb * dx),
                -0.5 * d_power * dx * dx,
                -d_power * dx * dy,
                -0.5 * d_power * dy * dy,
                d_power / o,
            ]
        )
        g_table = torch.zeros(6, M, dtype=dt, device=dev).index_add_(1, inst, grads)
        g_cz = torch.zeros(4, M, dtype=dt, device=dev).index_add_(1, inst, w * gc)
        return g_table, g_cz, None, None, None, None, None


def render(
    g: Gaussians,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    background_rgb: Tensor | None = None,
    background_depth: Tensor | None = None,
) -> RenderOutput:
    """Render Gaussians ``g`` into V views (sparse pair-list rasterizer; see the module docstring).

    ``viewmats`` (V, 4, 4) camera_from_world, ``Ks`` (V, 3, 3); ``background_rgb`` (V, H, W, 3) and
    ``background_depth`` (V, H, W) are composited behind the Gaussians with weight T (broadcastable
    shapes are accepted). Differentiable in means, quats, scales, opacities and colours.
    """
    H, W = int(height), int(width)
    V, S, bg, bgd = _prep(g, viewmats, Ks, background_rgb, background_depth, W, H)
    dev, dt = g.device, g.dtype
    HW = H * W
    I = S * V  # noqa: E741  (number of images)
    N = len(g)
    batched = g.batch is not None
    if N == 0 or V == 0 or HW == 0:
        return _empty_output(g, I, HW, V, S, H, W, bg, bgd, batched)

    proj = project(g, viewmats.to(dev, dt), Ks.to(dev, dt), W, H)
    with torch.no_grad():
        # screen-space instances (view, gaussian), flattened as v * N + n, sorted by (image, depth)
        inst = torch.nonzero(proj.valid.reshape(-1)).squeeze(1)
        vi = torch.div(inst, N, rounding_mode="floor")
        ni = inst - vi * N
        img = g.batch_vector().index_select(0, ni) * V + vi
        o1 = torch.argsort(proj.depths.detach().reshape(-1).index_select(0, inst), stable=True)
        order = o1.index_select(0, torch.argsort(img.index_select(0, o1), stable=True))
        inst, ni, img = inst.index_select(0, order), ni.index_select(0, order), img.index_select(0, order)
        m2 = proj.means2d.detach().reshape(-1, 2).index_select(0, inst)
        rad = proj.radii.reshape(-1, 2).index_select(0, inst).to(m2.dtype)
        # footprint box: the pixels whose centre (j + 0.5, i + 0.5) lies within radius of the mean,
        # columns (x, y); then the tiles that box touches
        ts = TILE
        lim = torch.tensor([W, H], device=dev)
        lo = torch.minimum(torch.ceil(m2 - rad - 0.5).clamp_min(0).to(torch.int64), lim)
        hi = torch.minimum(torch.floor(m2 + rad - 0.5).clamp_min(-1).to(torch.int64), lim - 1)
        t0 = torch.div(lo, ts, rounding_mode="floor")
        wt = torch.div(hi, ts, rounding_mode="floor") - t0 + 1
        ntile = torch.where((hi >= lo).all(1), wt[:, 0] * wt[:, 1], 0)
        E = int(ntile.sum())
    if E == 0:
        return _empty_output(g, I, HW, V, S, H, W, bg, bgd, batched)
    with torch.no_grad():
        # (instance, tile) entries, stable-sorted by tile: each tile's list stays depth-ordered.
        # Every pixel is then tested against its tile's list.
        ntx, nty = (W + ts - 1) // ts, (H + ts - 1) // ts
        ent = torch.repeat_interleave(torch.arange(inst.shape[0], device=dev), ntile, output_size=E)
        off = torch.arange(E, device=dev) - (torch.cumsum(ntile, 0) - ntile).index_select(0, ent)
        base = (img * nty + t0[:, 1]) * ntx + t0[:, 0]  # tile of the box's top-left corner
        wtx_e = wt[:, 0].index_select(0, ent)
        dty = torch.div(off, wtx_e, rounding_mode="floor")
        tile = base.index_select(0, ent) + dty * (ntx - wtx_e) + off
        tile, srt = torch.sort(tile, stable=True)
        tile_list = ent.index_select(0, srt)
        L = torch.bincount(tile, minlength=I * ntx * nty)
        pix_tile, pix_xy = _pixel_tiles(I, H, W, ts, dev, dt)
        cnt0 = L.index_select(0, pix_tile)
        first = (torch.cumsum(L, 0) - L).index_select(0, pix_tile)
        del ent, off, wtx_e, dty, tile, srt

    # per-instance attributes, one gather: [u, v, conic a, b, c, opacity | r, g, b, z]
    Vp, Np = proj.depths.shape
    attrs = torch.cat(
        [
            proj.means2d,
            proj.conics,
            g.opacities[None, :, None].expand(Vp, Np, 1),
            g.colors[None].expand(Vp, Np, 3),
            proj.depths[..., None],
        ],
        -1,
    ).reshape(-1, 10)
    packed = attrs.index_select(0, inst).T  # (10, M)
    table, cz = packed[:6].contiguous(), packed[6:].contiguous()
    stats: dict = {}
    out, T = _Composite.apply(table, cz, tile_list, first, cnt0, pix_xy, stats)
    return _finish(out[:3].T, out[3], T, V, S, H, W, bg, bgd, batched, stats.get("pairs", 0))


_PIX_CACHE: dict = {}


def _pixel_tiles(I, H, W, ts, dev, dt):  # noqa: E741
    """Per pixel of I images: its global tile index, and its centre (j + 0.5, i + 0.5) as (2, I*H*W)."""
    key = (I, H, W, ts, str(dev), dt)
    hit = _PIX_CACHE.get(key)
    if hit is None:
        ntx, nty = (W + ts - 1) // ts, (H + ts - 1) // ts
        i = torch.arange(H, device=dev)[:, None].expand(H, W)
        j = torch.arange(W, device=dev)[None, :].expand(H, W)
        t = (torch.div(i, ts, rounding_mode="floor") * ntx + torch.div(j, ts, rounding_mode="floor")).reshape(-1)
        pix_tile = (torch.arange(I, device=dev)[:, None] * (ntx * nty) + t[None]).reshape(-1)
        xy = torch.stack([j.reshape(-1).to(dt) + 0.5, i.reshape(-1).to(dt) + 0.5]).repeat(1, I)
        if len(_PIX_CACHE) > 16:
            _PIX_CACHE.clear()
        hit = _PIX_CACHE[key] = (pix_tile, xy)
    return hit


# ----------------------------------------------------------------------------------------- dense reference


def render_dense(
    g: Gaussians,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    background_rgb: Tensor | None = None,
    background_depth: Tensor | None = None,
) -> RenderOutput:
    """Reference N x pixels rasterizer: the Inria per-pixel loop, vectorised over the pixels.

    Same conventions and outputs as :func:`render`; every pixel evaluates every Gaussian in front of
    the near plane (no footprint boxes), so it also checks the footprint logic of :func:`render`.
    """
    H, W = int(height), int(width)
    V, S, bg, bgd = _prep(g, viewmats, Ks, background_rgb, background_depth, W, H)
    dev, dt = g.device, g.dtype
    HW = H * W
    batched = g.batch is not None
    scene = g.batch_vector()
    jj, ii = torch.meshgrid(torch.arange(W, device=dev, dtype=dt) + 0.5,
                            torch.arange(H, device=dev, dtype=dt) + 0.5, indexing="xy")
    px, py = jj.reshape(-1), ii.reshape(-1)
    if len(g) > 0 and V > 0:
        proj = project(g, viewmats.to(dev, dt), Ks.to(dev, dt), W, H)
    rgbs, deps, Ts = [], [], []
    for s in range(S):
        for v in range(V):
            C = torch.zeros(HW, 3, device=dev, dtype=dt)
            D = torch.zeros(HW, device=dev, dtype=dt)
            T = torch.ones(HW, device=dev, dtype=dt)
            done = torch.zeros(HW, dtype=torch.bool, device=dev)
            if len(g) > 0:
                z = proj.depths[v].detach()
                det = proj.cov2d[v].detach().det()
                cand = torch.nonzero((scene == s) & (z > NEAR_PLANE) & (det > 0)).squeeze(1)
                cand = cand[torch.argsort(z[cand], stable=True)]
                for n in cand.tolist():
                    m, con = proj.means2d[v, n], proj.conics[v, n]
                    dx, dy = px - m[0], py - m[1]
                    power = 0.5 * (con[0] * dx * dx + con[2] * dy * dy) + con[1] * dx * dy
                    a = (g.opacities[n] * torch.exp(-power)).clamp_max(ALPHA_MAX)
                    ok = (a >= ALPHA_MIN) & (power >= 0) & ~done
                    test_t = T * (1.0 - a)
                    stop = ok & (test_t < T_MIN)
                    done = done | stop
                    use = ok & ~stop
                    wgt = torch.where(use, a * T, torch.zeros_like(a))
                    C = C + wgt[:, None] * g.colors[n]
                    D = D + wgt * proj.depths[v, n]
                    T = torch.where(use, test_t, T)
            rgbs.append(C)
            deps.append(D)
            Ts.append(T)
    return _finish(torch.cat(rgbs), torch.cat(deps), torch.cat(Ts), V, S, H, W, bg, bgd, batched, 0)
