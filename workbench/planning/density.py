"""The density field of a Gaussian scene and the planner's cost c(Z_t, Z_target).

The paper (Sec. "Planning", after DreamGaussian) defines

    d(x) = sum_i sigma_i exp((x - g_i)^T Sigma_i^{-1} (x - g_i))

which, as printed, grows without bound away from every Gaussian: the exponent lacks the ``-1/2``
(and the minus sign). We use the intended, proper Gaussian kernel

    d(x) = sum_i sigma_i exp(-1/2 (x - g_i)^T Sigma_i^{-1} (x - g_i)),

unnormalised (a lone opaque Gaussian gives d = sigma_i at its centre), with two practical changes,
both exposed as parameters / recipe fields:

* **Covariance floor** ``min_scale`` (s_min): Sigma_i = R diag(s^2) R^T + s_min^2 I
  = R diag(s^2 + s_min^2) R^T. Very thin Gaussians otherwise make the field spiky, and a query
  grid coarser than the Gaussians aliases it (the sampled cost then jumps as a Gaussian moves
  between grid points). ``min_scale = 0`` gives the plain field.
* **Sparse cut-off** ``cutoff_sigmas`` (k): each (point, Gaussian) pair contributes
  sigma_i * max(exp(-m^2/2) - exp(-k^2/2), 0), m the Mahalanobis distance. The kernel is shifted
  down by its value at the cut-off so the field stays *continuous* in every Gaussian parameter
  (pairs entering or leaving the support do not make it jump, which keeps finite differences and the
  optimiser well behaved); the error against the exact field is at most sigma_i exp(-k^2/2) per
  Gaussian (k = 5: 3.7e-6). Pairs are found through a uniform-grid hash of the query points: a
  Gaussian only visits the cells overlapping the ball of radius k * sqrt(max_j s_j^2 + s_min^2)
  (which contains its whole m <= k ellipsoid), or of a fixed ``cutoff_radius`` if one is given (the
  kernel is then cut at that radius instead, with the same shift applied per Gaussian).

Everything is differentiable with torch autograd w.r.t. means, quaternions, scales and opacities
(the pair search itself is integer work without gradients). Batched scenes (a ``batch`` vector)
share one query set: :meth:`DensityField.__call__` returns ``(num_scenes, M)``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from workbench.perception.gaussians import Gaussians, quat_to_matrix

Bounds = tuple[float, float, float, float]  # (x_min, x_max, y_min, y_max)


# ---------------------------------------------------------------------------- query sets


def grid_query_points(bounds: Bounds, spacing: float, heights=(0.003, 0.007), margin: float = 0.0,
                      device="cpu", dtype=torch.float32) -> torch.Tensor:
    """A regular grid over the workspace ``bounds`` (expanded by ``margin`` on every side) at each
    of ``heights``: (M, 3) with M = nx * ny * len(heights). Points are cell centres of a lattice with
    pitch ``spacing``, symmetric about the workspace centre."""
    x0, x1, y0, y1 = bounds
    if spacing <= 0:
        raise ValueError("spacing must be > 0")

    def axis(a, b):
        a, b = a - margin, b + margin
        n = max(1, int(math.floor((b - a) / spacing + 1e-9)) + 1)
        c = 0.5 * (a + b)
        return c + (torch.arange(n, dtype=torch.float64) - (n - 1) / 2) * spacing

    xs, ys = axis(x0, x1), axis(y0, y1)
    zs = torch.as_tensor(list(heights), dtype=torch.float64).reshape(-1)
    X, Y, Z = torch.meshgrid(xs, ys, zs, indexing="ij")
    return torch.stack([X, Y, Z], -1).reshape(-1, 3).to(device=device, dtype=dtype)


def material_query_points(scenes: list[Gaussians], bounds: Bounds, spacing: float, heights=(0.003, 0.007),
                          radius: float = 0.03, margin: float = 0.0) -> torch.Tensor:
    """Grid points (as :func:`grid_query_points`) within ``radius`` (in xy) of any Gaussian mean of
    ``scenes`` (e.g. the current material and the target). Cheaper than the full grid, but material
    pushed *out* of this set is no longer seen by the cost: use a generous radius."""
    ref = scenes[0]
    P = grid_query_points(bounds, spacing, heights, margin, device=ref.device, dtype=ref.dtype)
    means = torch.cat([s.means.detach()[:, :2] for s in scenes if len(s)])
    if len(means) == 0:
        return P
    d = torch.cdist(P[:, :2], means.to(P.dtype))
    return P[(d.min(1).values <= radius)]


# ---------------------------------------------------------------------------- the field


def precisions(g: Gaussians, min_scale: float = 0.0) -> torch.Tensor:
    """(N, 6) unique entries (xx, yy, zz, xy, xz, yz) of (R diag(s^2 + s_min^2) R^T)^-1."""
    R = quat_to_matrix(g.quats)
    inv = 1.0 / (g.scales**2 + min_scale**2)  # (N, 3)
    P = (R * inv[:, None, :]) @ R.transpose(-1, -2)
    return torch.stack([P[:, 0, 0], P[:, 1, 1], P[:, 2, 2], P[:, 0, 1], P[:, 0, 2], P[:, 1, 2]], -1)


class _PairKernel(torch.autograd.Function):
    """Fused sum of sigma_i * max(exp(-m^2/2) - floor, 0) over (Gaussian, point) pairs.

    Inputs: means (N, 3), prec (N, 6) [xx, yy, zz, xy, xz, yz], opac (N,) -- the differentiable
    ones -- and, per pair q: gi (Q,) Gaussian index, px, py (Q,) point x/y, pz (Q, H) or (1, H)
    heights, idx (Q, H) flat output index (-1 = drop), out_size, floor (scalar or (Q, 1)), mask
    (Q, H) bool or None. Returns (out_size,). The backward is written out by hand: autograd over the
    same expression needs about three times the memory traffic.
    """

    @staticmethod
    def forward(ctx, means, prec, opac, gi, px, py, pz, idx, out_size, floor, mask):
        mx, my, mz = means[gi, 0], means[gi, 1], means[gi, 2]
        p = prec[gi]
        dx, dy = px - mx, py - my
        dz = pz - mz[:, None]  # (Q, H)
        qxy = dx * dx * p[:, 0] + dy * dy * p[:, 1] + 2.0 * dx * dy * p[:, 3]
        lin = 2.0 * (dx * p[:, 4] + dy * p[:, 5])
        m2 = qxy[:, None] + dz * (lin[:, None] + p[:, 2, None] * dz)
        e = torch.exp(-0.5 * m2)
        w = (e - floor).clamp_min(0.0)
        if mask is not None:
            w = w * mask
        o = opac[gi]
        val = o[:, None] * w
        valid = idx >= 0
        flat_idx = torch.where(valid, idx, torch.zeros_like(idx)).reshape(-1)
        val_v = (val * valid).reshape(-1)
        out = torch.zeros(out_size, dtype=means.dtype, device=means.device).index_add_(0, flat_idx, val_v)
        ctx.save_for_backward(means, prec, opac, gi, dx, dy, dz, lin, e, w, flat_idx, valid)
        ctx.n = means.shape[0]
        return out

    @staticmethod
    def backward(ctx, grad_out):
        means, prec, opac, gi, dx, dy, dz, lin, e, w, flat_idx, valid = ctx.saved_tensors
        G = grad_out[flat_idx].view_as(w) * valid  # (Q, H)
        o = opac[gi]
        g_o = (G * w).sum(1)
        # d val / d m2 = -o e / 2 where the kernel is positive (w > 0)
        W = G * torch.where(w > 0, -0.5 * e, torch.zeros_like(e)) * o[:, None]
        Wq = W.sum(1)
        Wl = (W * dz).sum(1)
        Wzz = (W * dz * dz).sum(1)
        p = prec[gi]
        g_dx = 2.0 * (Wq * (dx * p[:, 0] + dy * p[:, 3]) + Wl * p[:, 4])
        g_dy = 2.0 * (Wq * (dy * p[:, 1] + dx * p[:, 3]) + Wl * p[:, 5])
        g_mz = -(Wq * lin + 2.0 * p[:, 2] * Wl)
        cols = torch.stack([
            -g_dx, -g_dy, g_mz, g_o,
            Wq * dx * dx, Wq * dy * dy, Wzz, 2.0 * Wq * dx * dy, 2.0 * Wl * dx, 2.0 * Wl * dy,
        ], 1)
        acc = torch.zeros(ctx.n, 10, dtype=cols.dtype, device=cols.device).index_add_(0, gi, cols)
        return acc[:, 0:3], acc[:, 4:10], acc[:, 3], None, None, None, None, None, None, None, None


def _pair_sum(g: Gaussians, prec, gi, px, py, pz, idx, out_size, floor, mask=None) -> torch.Tensor:
    return _PairKernel.apply(g.means, prec, g.opacities, gi, px, py, pz, idx, out_size, floor, mask)


class DensityField:
    """Sparse evaluator of d(x) on a fixed query set P (M, 3); build once, call many times.

    ``field(gaussians) -> (num_scenes, M)``. ``cell`` is the hash cell size (m); the default 1 cm
    suits Gaussians of a few mm with k = 5.
    """

    def __init__(self, points: torch.Tensor, *, min_scale: float = 0.004, cutoff_sigmas: float = 5.0,
                 cutoff_radius: float = 0.0, cell: float = 0.01):
        if points.dim() != 2 or points.shape[1] != 3:
            raise ValueError(f"query points must be (M, 3), got {tuple(points.shape)}")
        if cutoff_sigmas <= 0 or cell <= 0 or min_scale < 0 or cutoff_radius < 0:
            raise ValueError("cutoff_sigmas and cell must be > 0, min_scale and cutoff_radius >= 0")
        self.points = points
        self.min_scale = float(min_scale)
        self.cutoff_sigmas = float(cutoff_sigmas)
        self.cutoff_radius = float(cutoff_radius)
        self.M = points.shape[0]
        self._build_hash(points.detach(), float(cell))

    # -------------------------------------------------------------- hashing
    def _build_hash(self, P: torch.Tensor, cell: float) -> None:
        dev = P.device
        P64 = P.to(torch.float64)
        if self.M == 0:
            self.origin = torch.zeros(3, dtype=torch.float64, device=dev)
            self.dims = torch.ones(3, dtype=torch.long, device=dev)
            self.cell = cell
            self.sorted_idx = torch.zeros(0, dtype=torch.long, device=dev)
            self.cell_start = torch.zeros(1, dtype=torch.long, device=dev)
            self.cell_count = torch.zeros(1, dtype=torch.long, device=dev)
            return
        lo, hi = P64.min(0).values, P64.max(0).values
        # keep the dense cell table small whatever the point spread
        while True:
            dims = torch.floor((hi - lo) / cell).long() + 1
            if int(dims.prod()) <= 2_000_000:
                break
            cell *= 2.0
        self.origin, self.dims, self.cell = lo, dims, cell
        ijk = torch.minimum(torch.floor((P64 - lo) / cell).long(), dims - 1)
        key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
        order = torch.argsort(key, stable=True)
        count = torch.bincount(key, minlength=int(dims.prod()))
        self.sorted_idx = order
        self.cell_count = count
        self.cell_start = torch.cumsum(count, 0) - count

    def support_radius(self, g: Gaussians) -> torch.Tensor:
        """(N,) radius of the ball outside which a Gaussian contributes nothing."""
        if self.cutoff_radius > 0:
            return torch.full((len(g),), self.cutoff_radius, dtype=torch.float64, device=g.device)
        s = g.scales.detach().to(torch.float64).abs().max(1).values
        return self.cutoff_sigmas * torch.sqrt(s**2 + self.min_scale**2)

    @torch.no_grad()
    def pairs(self, g: Gaussians) -> tuple[torch.Tensor, torch.Tensor]:
        """(gaussian index, point index) of every pair with |x - g| < support radius."""
        dev = g.device
        empty = (torch.zeros(0, dtype=torch.long, device=dev),) * 2
        if len(g) == 0 or self.M == 0:
            return empty
        mu = g.means.detach().to(torch.float64)
        r = self.support_radius(g)
        ok = torch.isfinite(mu).all(1) & torch.isfinite(r)
        mu = torch.where(ok[:, None], mu, torch.zeros_like(mu))
        r = torch.where(ok, r, torch.zeros_like(r))
        dims = self.dims
        big = float(dims.max())
        lo_f = torch.floor((mu - r[:, None] - self.origin) / self.cell).clamp(-1.0, big)
        hi_f = torch.floor((mu + r[:, None] - self.origin) / self.cell).clamp(-1.0, big)
        lo_c = lo_f.long().clamp_min(0)
        hi_c = torch.minimum(hi_f.long(), dims - 1)
        n_ax = (hi_c - lo_c + 1).clamp_min(0) * ok[:, None]
        ncell = n_ax.prod(1)
        total = int(ncell.sum())
        if total == 0:
            return empty
        gid = torch.repeat_interleave(torch.arange(len(g), device=dev), ncell)
        first = torch.cumsum(ncell, 0) - ncell
        local = torch.arange(total, device=dev) - torch.repeat_interleave(first, ncell)
        nz, ny = n_ax[gid, 2], n_ax[gid, 1]
        oz = local % nz
        oy = (local // nz) % ny
        ox = local // (nz * ny)
        c = lo_c[gid] + torch.stack([ox, oy, oz], 1)
        key = (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]
        cnt = self.cell_count[key]
        total2 = int(cnt.sum())
        if total2 == 0:
            return empty
        pg = torch.repeat_interleave(gid, cnt)
        first2 = torch.cumsum(cnt, 0) - cnt
        local2 = torch.arange(total2, device=dev) - torch.repeat_interleave(first2, cnt)
        pidx = self.sorted_idx[torch.repeat_interleave(self.cell_start[key], cnt) + local2]
        d2 = ((self.points.detach()[pidx].to(torch.float64) - mu[pg]) ** 2).sum(1)
        keep = d2 < r[pg] ** 2
        return pg[keep], pidx[keep]

    # -------------------------------------------------------------- evaluation
    def __call__(self, g: Gaussians) -> torch.Tensor:
        """(num_scenes, M) density of every scene of ``g`` at the query points."""
        S = g.num_scenes if g.batch is not None else 1
        gi, pi = self.pairs(g)
        out = torch.zeros(S * self.M, dtype=g.dtype, device=g.device)
        if len(gi) == 0:
            # keep the graph connected so .backward() works on a cost of an empty field
            return (out + 0.0 * g.means.sum()).view(S, self.M)
        prec = precisions(g, self.min_scale)
        pts = self.points.to(g.dtype)[pi]
        if self.cutoff_radius > 0:
            s_max2 = (g.scales.detach().max(1).values ** 2 + self.min_scale**2)[gi]
            floor = torch.exp(-0.5 * self.cutoff_radius**2 / s_max2)[:, None]
        else:
            floor = math.exp(-0.5 * self.cutoff_sigmas**2)
        idx = pi if g.batch is None else g.batch[gi] * self.M + pi
        out = _pair_sum(g, prec, gi, pts[:, 0], pts[:, 1], pts[:, 2:3], idx[:, None], S * self.M, floor)
        return out.view(S, self.M)


class GridDensityField:
    """Fast evaluator of d(x) on a regular grid P = xs x ys x zs (optionally a masked subset).

    Pairs are enumerated per (Gaussian, grid column (x, y)) over the tight xy bounding box of the
    Gaussian's m <= k ellipsoid, with no hashing or filtering pass; all heights of a column are
    evaluated together by completing the quadratic form in z. Point order and values match
    :class:`DensityField` on ``self.points`` (``grid_query_points`` order: x slowest, z fastest).
    """

    def __init__(self, xs: torch.Tensor, ys: torch.Tensor, zs: torch.Tensor, *, keep: torch.Tensor | None = None,
                 min_scale: float = 0.004, cutoff_sigmas: float = 5.0, cutoff_radius: float = 0.0):
        if cutoff_sigmas <= 0 or min_scale < 0 or cutoff_radius < 0:
            raise ValueError("cutoff_sigmas must be > 0, min_scale and cutoff_radius >= 0")
        self.xs, self.ys, self.zs = (t.to(torch.float64).reshape(-1) for t in (xs, ys, zs))
        for name, t in (("xs", self.xs), ("ys", self.ys)):
            if len(t) > 1 and not torch.allclose(t[1:] - t[:-1], t[1] - t[0]):
                raise ValueError(f"{name} must be evenly spaced")
        self.nx, self.ny, self.nz = len(self.xs), len(self.ys), len(self.zs)
        self.hx = float(self.xs[1] - self.xs[0]) if self.nx > 1 else 1.0
        self.hy = float(self.ys[1] - self.ys[0]) if self.ny > 1 else 1.0
        self.min_scale = float(min_scale)
        self.cutoff_sigmas = float(cutoff_sigmas)
        self.cutoff_radius = float(cutoff_radius)
        X, Y, Z = torch.meshgrid(self.xs, self.ys, self.zs, indexing="ij")
        full = torch.stack([X, Y, Z], -1).reshape(-1, 3)
        n_full = full.shape[0]
        if keep is None:
            self.col_map = None  # grid index == query index
            pts = full
        else:
            keep = keep.reshape(-1).to(torch.bool).cpu()
            if keep.shape[0] != n_full:
                raise ValueError(f"keep mask has {keep.shape[0]} entries, the grid {n_full}")
            self.col_map = torch.full((n_full,), -1, dtype=torch.long)
            self.col_map[keep] = torch.arange(int(keep.sum()))
            pts = full[keep]
        self.points64 = pts
        self.points = pts.to(torch.float32)
        self.M = pts.shape[0]

    @staticmethod
    def over(bounds: Bounds, spacing: float, heights=(0.003, 0.007), margin: float = 0.0, **kw) -> "GridDensityField":
        """The grid of :func:`grid_query_points` (same points, same order)."""
        P = grid_query_points(bounds, spacing, heights, margin, dtype=torch.float64)
        nz = len(tuple(heights))
        n = P.shape[0] // nz
        xs = torch.unique(P[:, 0])
        ys = torch.unique(P[:, 1])
        assert len(xs) * len(ys) == n
        return GridDensityField(xs, ys, torch.as_tensor(list(heights), dtype=torch.float64), **kw)

    def near(self, scenes: list[Gaussians], radius: float) -> "GridDensityField":
        """The same grid restricted to columns within ``radius`` (xy) of any mean of ``scenes``."""
        means = torch.cat([s.means.detach()[:, :2].cpu().to(torch.float64) for s in scenes if len(s)])
        X, Y = torch.meshgrid(self.xs, self.ys, indexing="ij")
        cols = torch.stack([X, Y], -1).reshape(-1, 2)
        ok = torch.cdist(cols, means).min(1).values <= radius if len(means) else torch.ones(len(cols), dtype=torch.bool)
        keep = ok[:, None].expand(-1, self.nz).reshape(-1)
        return GridDensityField(self.xs, self.ys, self.zs, keep=keep, min_scale=self.min_scale,
                                cutoff_sigmas=self.cutoff_sigmas, cutoff_radius=self.cutoff_radius)

    def _half_extent(self, g: Gaussians) -> tuple[torch.Tensor, torch.Tensor]:
        if self.cutoff_radius > 0:
            r = torch.full((len(g),), self.cutoff_radius, dtype=torch.float64, device=g.device)
            return r, r
        R = quat_to_matrix(g.quats.detach().to(torch.float64))
        v = g.scales.detach().to(torch.float64) ** 2 + self.min_scale**2
        sxx = (R[:, 0, :] ** 2 * v).sum(1)
        syy = (R[:, 1, :] ** 2 * v).sum(1)
        return self.cutoff_sigmas * sxx.sqrt(), self.cutoff_sigmas * syy.sqrt()

    @torch.no_grad()
    def pairs(self, g: Gaussians) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(gaussian index, ix, iy) of every (Gaussian, grid column) pair inside its footprint box."""
        dev = g.device
        z = torch.zeros(0, dtype=torch.long, device=dev)
        if len(g) == 0 or self.M == 0:
            return z, z, z
        mu = g.means.detach().to(torch.float64)
        ex, ey = self._half_extent(g)
        ok = torch.isfinite(mu[:, :2]).all(1) & torch.isfinite(ex) & torch.isfinite(ey)
        mu = torch.where(ok[:, None], mu, torch.zeros_like(mu))
        x0, y0 = float(self.xs[0]), float(self.ys[0])
        lim = float(max(self.nx, self.ny) + 1)
        ix0 = torch.ceil((mu[:, 0] - ex - x0) / self.hx).clamp(-1, lim).long().clamp_min(0)
        ix1 = torch.floor((mu[:, 0] + ex - x0) / self.hx).clamp(-1, lim).long().clamp_max(self.nx - 1)
        iy0 = torch.ceil((mu[:, 1] - ey - y0) / self.hy).clamp(-1, lim).long().clamp_min(0)
        iy1 = torch.floor((mu[:, 1] + ey - y0) / self.hy).clamp(-1, lim).long().clamp_max(self.ny - 1)
        wx = (ix1 - ix0 + 1).clamp_min(0)
        wy = (iy1 - iy0 + 1).clamp_min(0)
        cnt = wx * wy * ok
        total = int(cnt.sum())
        if total == 0:
            return z, z, z
        gid = torch.repeat_interleave(torch.arange(len(g), device=dev), cnt)
        first = torch.cumsum(cnt, 0) - cnt
        local = torch.arange(total, device=dev) - torch.repeat_interleave(first, cnt)
        wyg = wy[gid]
        ox = torch.div(local, wyg, rounding_mode="floor")
        ix = ix0[gid] + ox
        iy = iy0[gid] + (local - ox * wyg)
        if self.col_map is not None:
            q = self.col_map.to(dev)[(ix * self.ny + iy) * self.nz]
            k = q >= 0
            gid, ix, iy = gid[k], ix[k], iy[k]
        return gid, ix, iy

    def __call__(self, g: Gaussians) -> torch.Tensor:
        """(num_scenes, M) density of every scene of ``g`` at the grid points."""
        S = g.num_scenes if g.batch is not None else 1
        dt, dev = g.dtype, g.device
        gi, ix, iy = self.pairs(g)
        out = torch.zeros(S * self.M, dtype=dt, device=dev)
        if len(gi) == 0:
            return (out + 0.0 * g.means.sum()).view(S, self.M)
        prec = precisions(g, self.min_scale)  # (N, 6) with grad
        xs, ys, zs = self.xs.to(dev, dt), self.ys.to(dev, dt), self.zs.to(dev, dt)
        px, py = xs[ix], ys[iy]
        mask = None
        if self.cutoff_radius > 0:
            s_max2 = (g.scales.detach().max(1).values ** 2 + self.min_scale**2)[gi]
            floor = torch.exp(-0.5 * self.cutoff_radius**2 / s_max2)[:, None]
            with torch.no_grad():
                mu = g.means.detach()[gi]
                mask = ((px - mu[:, 0]) ** 2 + (py - mu[:, 1]) ** 2)[:, None] + (zs[None, :] - mu[:, 2, None]) ** 2 \
                    < self.cutoff_radius**2
        else:
            floor = math.exp(-0.5 * self.cutoff_sigmas**2)
        col = (ix * self.ny + iy) * self.nz  # grid index of the column's first height
        idx = col[:, None] + torch.arange(self.nz, device=dev)[None, :]
        if self.col_map is not None:
            idx = self.col_map.to(dev)[idx]
        if g.batch is not None:
            idx = torch.where(idx >= 0, idx + (g.batch[gi] * self.M)[:, None], idx)
        out = _pair_sum(g, prec, gi, px, py, zs[None, :], idx, S * self.M, floor, mask)
        return out.view(S, self.M)


def density(g: Gaussians, points: torch.Tensor, **kw) -> torch.Tensor:
    """One-off convenience: ``DensityField(points, **kw)(g)`` -> (num_scenes, M)."""
    return DensityField(points, **kw)(g)


def density_dense(g: Gaussians, points: torch.Tensor, min_scale: float = 0.0) -> torch.Tensor:
    """Brute-force reference: the exact (untruncated) field, every pair, (num_scenes, M).
    O(N M) memory; for tests and small problems only."""
    S = g.num_scenes if g.batch is not None else 1
    cov = g.covariances() + min_scale**2 * torch.eye(3, dtype=g.dtype, device=g.device)
    inv = torch.linalg.inv(cov)  # (N, 3, 3)
    diff = points[None, :, :].to(g.dtype) - g.means[:, None, :]  # (N, M, 3)
    m2 = torch.einsum("nmi,nij,nmj->nm", diff, inv, diff)
    val = g.opacities[:, None] * torch.exp(-0.5 * m2)  # (N, M)
    b = g.batch_vector()
    out = torch.zeros(S, points.shape[0], dtype=g.dtype, device=g.device)
    return out.index_add(0, b, val)


# ---------------------------------------------------------------------------- cost


def density_cost(d_pred: torch.Tensor, d_target: torch.Tensor) -> torch.Tensor:
    """c = mean over P of |d_t(x) - d_target(x)|^2. ``d_pred`` (K, M) or (M,), ``d_target`` (M,)
    or (1, M) -> (K,) (a 0-d tensor for a 1-D ``d_pred``)."""
    d_target = d_target.reshape(-1)
    if d_pred.shape[-1] != d_target.shape[0]:
        raise ValueError(f"d_pred has {d_pred.shape[-1]} points, d_target {d_target.shape[0]}")
    return ((d_pred - d_target) ** 2).mean(-1)


# ---------------------------------------------------------------------------- display


def density_slice_image(g: Gaussians, bounds: Bounds, z: float = 0.005, pixel: float = 0.002,
                        scene: int = 0, min_scale: float = 0.004, cutoff_sigmas: float = 5.0) -> np.ndarray:
    """A top-down (H, W) float32 image of d at height ``z`` over ``bounds``, for display.

    Pixel (i, j) samples x = x_min + (j + 0.5) * pixel, y = y_max - (i + 0.5) * pixel: x grows to the
    right, y grows *up* the image (row 0 is the +y edge).
    """
    x0, x1, y0, y1 = bounds
    W = max(1, int(round((x1 - x0) / pixel)))
    H = max(1, int(round((y1 - y0) / pixel)))
    xs = x0 + (torch.arange(W, dtype=torch.float64) + 0.5) * (x1 - x0) / W
    ys = y1 - (torch.arange(H, dtype=torch.float64) + 0.5) * (y1 - y0) / H
    Y, X = torch.meshgrid(ys, xs, indexing="ij")
    P = torch.stack([X, Y, torch.full_like(X, z)], -1).reshape(-1, 3).to(g.dtype)
    one = g.scene(scene) if g.batch is not None else g
    with torch.no_grad():
        d = DensityField(P, min_scale=min_scale, cutoff_sigmas=cutoff_sigmas)(one.detach())[0]
    return d.reshape(H, W).cpu().numpy().astype(np.float32)
