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
  Gaussian (k = 5: 3.7e-6; measured relative L1 error on a 300-Gaussian pile: 6e-5). With a fixed
  ``cutoff_radius`` instead, the kernel is cut at that ball and shifted by its largest value on it.

Two evaluators, both differentiable w.r.t. means, quaternions, scales and opacities through a fused
kernel with a hand-written backward (the pair search is integer work without gradients):

* :class:`GridDensityField` -- the planner's: a regular grid (``grid_query_points`` order) or a
  masked subset of one. Each Gaussian visits the dense box of grid columns covering the tight xy
  bounding box of its m <= k ellipsoid, all heights at once; no hashing, no gathers per point.
* :class:`DensityField` -- any point set, through a uniform-grid hash of the points: a Gaussian
  visits the cells overlapping the ball of radius k * sqrt(max_j s_j^2 + s_min^2) (which contains
  its m <= k ellipsoid).

Batched scenes (a ``batch`` vector) share one query set; both return ``(num_scenes, M)``.
:func:`density_dense` is the brute-force reference used by the tests.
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
    """Fused sum of sigma_i * max(exp(-m^2/2) - floor, 0) over a flat list of (Gaussian, point)
    pairs (the generic, hashed path).

    Differentiable inputs: means (N, 3), prec (N, 6) [xx, yy, zz, xy, xz, yz], opac (N,). Per pair q:
    gi (Q,) Gaussian index, px, py, pz (Q,) point coordinates, idx (Q,) flat output index; floor is a
    scalar or (Q,). Returns (out_size,). The backward is written out by hand.
    """

    @staticmethod
    def forward(ctx, means, prec, opac, gi, px, py, pz, idx, out_size, floor):
        mu = means.t().contiguous()
        mx, my, mz = (mu[i].index_select(0, gi) for i in range(3))
        pT = prec.t().contiguous()
        p = [pT[i].index_select(0, gi) for i in range(6)]
        o = opac.index_select(0, gi)
        dx, dy, dz = px - mx, py - my, pz - mz
        lin = 2.0 * (dx * p[4] + dy * p[5])
        m2 = dx * dx * p[0] + dy * dy * p[1] + 2.0 * dx * dy * p[3] + dz * (lin + p[2] * dz)
        e = torch.exp(-0.5 * m2)
        w = (e - floor).clamp_min(0.0)
        out = torch.zeros(out_size, dtype=means.dtype, device=means.device).index_add_(0, idx, o * w)
        ctx.save_for_backward(gi, dx, dy, dz, lin, e, w, o, idx, *p)
        ctx.n = means.shape[0]
        return out

    @staticmethod
    def backward(ctx, grad_out):
        gi, dx, dy, dz, lin, e, w, o, idx, pxx, pyy, pzz, pxy, pxz, pyz = ctx.saved_tensors
        G = grad_out.index_select(0, idx)
        W = G * torch.where(w > 0, e, torch.zeros_like(e)) * (-0.5 * o)  # d out / d m2
        g_dx = 2.0 * W * (dx * pxx + dy * pxy + dz * pxz)
        g_dy = 2.0 * W * (dy * pyy + dx * pxy + dz * pyz)
        g_dz = W * (lin + 2.0 * pzz * dz)
        cols = [-g_dx, -g_dy, -g_dz, G * w,
                W * dx * dx, W * dy * dy, W * dz * dz, 2.0 * W * dx * dy, 2.0 * W * dx * dz, 2.0 * W * dy * dz]
        z = lambda: torch.zeros(ctx.n, dtype=G.dtype, device=G.device)  # noqa: E731
        acc = [z().index_add_(0, gi, c) for c in cols]
        return (torch.stack(acc[0:3], 1), torch.stack(acc[4:10], 1), acc[3],
                None, None, None, None, None, None, None)


class DensityField:
    """Sparse evaluator of d(x) on an arbitrary fixed query set P (M, 3); build once, call often.

    ``field(gaussians) -> (num_scenes, M)``. Pairs are found through a uniform-grid hash of P with
    cell size ``cell`` (m). For a regular grid use the faster :class:`GridDensityField`.
    """

    def __init__(self, points: torch.Tensor, *, min_scale: float = 0.004, cutoff_sigmas: float = 5.0,
                 cutoff_radius: float = 0.0, cell: float = 0.01):
        if points.dim() != 2 or points.shape[1] != 3:
            raise ValueError(f"query points must be (M, 3), got {tuple(points.shape)}")
        if cutoff_sigmas <= 0 or cell <= 0 or min_scale < 0 or cutoff_radius < 0:
            raise ValueError("cutoff_sigmas and cell must be > 0, min_scale and cutoff_radius >= 0")
        self.points = points.detach()
        self.min_scale = float(min_scale)
        self.cutoff_sigmas = float(cutoff_sigmas)
        self.cutoff_radius = float(cutoff_radius)
        self.M = points.shape[0]
        self._build_hash(self.points, float(cell))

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
        while True:  # keep the dense cell table small whatever the point spread
            dims = torch.floor((hi - lo) / cell).long() + 1
            if int(dims.prod()) <= 2_000_000:
                break
            cell *= 2.0
        self.origin, self.dims, self.cell = lo, dims, cell
        ijk = torch.minimum(torch.floor((P64 - lo) / cell).long(), dims - 1)
        key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
        count = torch.bincount(key, minlength=int(dims.prod()))
        self.sorted_idx = torch.argsort(key, stable=True)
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
        lo_c = torch.floor((mu - r[:, None] - self.origin) / self.cell).clamp(-1.0, big).long().clamp_min(0)
        hi_c = torch.minimum(torch.floor((mu + r[:, None] - self.origin) / self.cell).clamp(-1.0, big).long(), dims - 1)
        n_ax = (hi_c - lo_c + 1).clamp_min(0) * ok[:, None]
        ncell = n_ax.prod(1)
        total = int(ncell.sum())
        if total == 0:
            return empty
        gid = torch.repeat_interleave(torch.arange(len(g), device=dev), ncell)
        local = torch.arange(total, device=dev) - torch.repeat_interleave(torch.cumsum(ncell, 0) - ncell, ncell)
        nz, ny = n_ax[gid, 2], n_ax[gid, 1]
        c = lo_c[gid] + torch.stack([local // (nz * ny), (local // nz) % ny, local % nz], 1)
        key = (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]
        cnt = self.cell_count[key]
        total2 = int(cnt.sum())
        if total2 == 0:
            return empty
        pg = torch.repeat_interleave(gid, cnt)
        local2 = torch.arange(total2, device=dev) - torch.repeat_interleave(torch.cumsum(cnt, 0) - cnt, cnt)
        pidx = self.sorted_idx[torch.repeat_interleave(self.cell_start[key], cnt) + local2]
        d2 = ((self.points[pidx].to(torch.float64) - mu[pg]) ** 2).sum(1)
        keep = d2 < r[pg] ** 2
        return pg[keep], pidx[keep]

    def __call__(self, g: Gaussians) -> torch.Tensor:
        """(num_scenes, M) density of every scene of ``g`` at the query points."""
        S = g.num_scenes if g.batch is not None else 1
        gi, pi = self.pairs(g)
        if len(gi) == 0:  # keep the graph connected so .backward() works on an empty field
            return torch.zeros(S, self.M, dtype=g.dtype, device=g.device) + 0.0 * g.means.sum()
        prec = precisions(g, self.min_scale)
        pts = self.points.to(g.dtype)[pi]
        if self.cutoff_radius > 0:
            s_max2 = (g.scales.detach().max(1).values ** 2 + self.min_scale**2)[gi]
            floor = torch.exp(-0.5 * self.cutoff_radius**2 / s_max2)
        else:
            floor = math.exp(-0.5 * self.cutoff_sigmas**2)
        idx = pi if g.batch is None else g.batch[gi] * self.M + pi
        out = _PairKernel.apply(g.means, prec, g.opacities, gi, pts[:, 0], pts[:, 1], pts[:, 2], idx,
                                S * self.M, floor)
        return out.view(S, self.M)


def _scatter_box(val: torch.Tensor, idx: torch.Tensor, out_size: int) -> torch.Tensor:
    """(out_size,) sums of the box values ``val`` at their flat output indices ``idx`` (index
    ``out_size``: a dummy slot for box points off the grid, dropped)."""
    out = torch.zeros(out_size + 1, dtype=val.dtype, device=val.device)
    out.index_add_(0, idx.reshape(-1), val.reshape(-1))
    return out[:out_size]


def _gather_box(grad_out: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """The output gradient at every box point (flat; 0 at the dummy slot): the backward of
    :func:`_scatter_box`."""
    return torch.cat([grad_out, grad_out.new_zeros(1)]).index_select(0, idx.reshape(-1))


class _BoxKernel(torch.autograd.Function):
    """Fused density of n Gaussians over dense (Bx, By, H) boxes of grid points (the grid path).

    Differentiable inputs: mu (n, 3), prec (n, 6) [xx, yy, zz, xy, xz, yz], opac (n,). ax (n, Bx) and
    ay (n, By) are the x / y coordinates of each Gaussian's box columns, zs (H,) the heights, idx
    (n, Bx, By, H) the flat output index of every box point (``out_size`` = a dummy slot for points
    off the grid); floor is a scalar or (n, 1, 1, 1); mask None or (n, Bx, By, H). The quadratic form
    is assembled from per-axis pieces and the backward reduces per axis, so the work per box point
    is a handful of flops and no gathers of Gaussian parameters.
    """

    @staticmethod
    def forward(ctx, mu, prec, opac, ax, ay, zs, idx, out_size, floor, mask):
        pxx, pyy, pzz, pxy, pxz, pyz = (c[:, None] for c in prec.unbind(1))
        dx = ax - mu[:, 0:1]  # (n, Bx)
        dy = ay - mu[:, 1:2]  # (n, By)
        dz = zs[None, :] - mu[:, 2:3]  # (n, H)
        q = (2.0 * pxy * dx)[:, :, None] * dy[:, None, :] + (dx * dx * pxx)[:, :, None] + (dy * dy * pyy)[:, None, :]
        lin = (2.0 * pxz * dx)[:, :, None] + (2.0 * pyz * dy)[:, None, :]  # (n, Bx, By)
        m2 = q[..., None] + dz[:, None, None, :] * (lin[..., None] + (pzz * dz)[:, None, None, :])
        e = torch.exp(m2.mul_(-0.5))
        w = (e - floor).clamp_min_(0.0)
        if mask is not None:
            w = w * mask
        val = w * opac[:, None, None, None]
        ctx.save_for_backward(prec, opac, dx, dy, dz, e, w, idx)
        return _scatter_box(val, idx, out_size)

    @staticmethod
    def backward(ctx, grad_out):
        prec, opac, dx, dy, dz, e, w, idx = ctx.saved_tensors
        G = _gather_box(grad_out, idx).view_as(w)
        g_o = (G * w).sum((1, 2, 3))
        W = G * torch.where(w > 0, e, torch.zeros_like(e)) * (-0.5 * opac)[:, None, None, None]  # d / d m2
        Wq = W.sum(3)  # (n, Bx, By)
        Wl = (W * dz[:, None, None, :]).sum(3)
        Wzz = (W * (dz * dz)[:, None, None, :]).sum((1, 2, 3))
        Wq_a, Wq_b = Wq.sum(2), Wq.sum(1)  # (n, Bx), (n, By)
        Wl_a, Wl_b = Wl.sum(2), Wl.sum(1)
        Sx, Sy, Sl = (Wq_a * dx).sum(1), (Wq_b * dy).sum(1), Wl_a.sum(1)
        pxx, pyy, pzz, pxy, pxz, pyz = prec.unbind(1)
        g_prec = torch.stack([
            (Wq_a * dx * dx).sum(1),
            (Wq_b * dy * dy).sum(1),
            Wzz,
            2.0 * ((Wq * dy[:, None, :]).sum(2) * dx).sum(1),
            2.0 * (Wl_a * dx).sum(1),
            2.0 * (Wl_b * dy).sum(1),
        ], 1)
        g_mu = torch.stack([
            -2.0 * (pxx * Sx + pxy * Sy + pxz * Sl),
            -2.0 * (pyy * Sy + pxy * Sx + pyz * Sl),
            -2.0 * (pxz * Sx + pyz * Sy + pzz * Sl),
        ], 1)
        return g_mu, g_prec, g_o, None, None, None, None, None, None, None


class _FlatBoxKernel(torch.autograd.Function):
    """:class:`_BoxKernel` for a grid of one height z (every field of the default planner), with no
    mask. ax (n, Bx), ay (n, By), z a 0-d tensor, idx (n, Bx, By). With one height the exponent is
    A_a + B_b + C dx_a dy_b per box point, so the forward builds it as one batched rank-3 product
    and the backward's reductions over the box are batched products too: about half the passes
    over the box of the general kernel (same values up to float rounding)."""

    @staticmethod
    def forward(ctx, mu, prec, opac, ax, ay, z, idx, out_size, floor):
        pxx, pyy, pzz, pxy, pxz, pyz = (c[:, None] for c in prec.unbind(1))
        dx = ax - mu[:, 0:1]  # (n, Bx)
        dy = ay - mu[:, 1:2]  # (n, By)
        dz = z - mu[:, 2:3]  # (n, 1)
        a = -0.5 * (dx * (pxx * dx + 2.0 * pxz * dz) + pzz * dz * dz)  # (n, Bx)
        b = -0.5 * (dy * (pyy * dy + 2.0 * pyz * dz))  # (n, By)
        one_x, one_y = torch.ones_like(dx), torch.ones_like(dy)
        left = torch.stack([a, one_x, -pxy * dx], 2)  # (n, Bx, 3)
        right = torch.stack([one_y, b, dy], 1)  # (n, 3, By)
        e = torch.bmm(left, right).exp_()  # exp(-m^2 / 2), (n, Bx, By)
        w = (e - floor).clamp_min_(0.0)
        val = w * opac[:, None, None]
        ctx.save_for_backward(prec, opac, dx, dy, dz, e, w, idx)
        return _scatter_box(val, idx, out_size)

    @staticmethod
    def backward(ctx, grad_out):
        prec, opac, dx, dy, dz, e, w, idx = ctx.saved_tensors
        n = w.shape[0]
        G = _gather_box(grad_out, idx).view_as(w)
        g_o = torch.bmm(G.view(n, 1, -1), w.view(n, -1, 1)).view(n)
        Ge = (G * e).masked_fill_(w <= 0, 0.0)  # d / d m2 = -opac / 2 * Ge
        r = torch.bmm(Ge, torch.stack([torch.ones_like(dy), dy], 2))  # (n, Bx, 2): sum_b Ge, sum_b Ge dy
        Sa, Sady = r[..., 0], r[..., 1]
        Sb = torch.bmm(torch.ones_like(dx)[:, None, :], Ge).squeeze(1)  # (n, By): sum_a Ge
        k = -0.5 * opac
        S0 = Sa.sum(1)
        Sx, Sxx = (Sa * dx).sum(1), (Sa * dx * dx).sum(1)
        Sy, Syy = (Sb * dy).sum(1), (Sb * dy * dy).sum(1)
        Sxy = (Sady * dx).sum(1)
        dz1 = dz[:, 0]
        g_prec = torch.stack([Sxx, Syy, dz1 * dz1 * S0, 2.0 * Sxy, 2.0 * dz1 * Sx, 2.0 * dz1 * Sy], 1) * k[:, None]
        Sz = dz1 * S0
        pxx, pyy, pzz, pxy, pxz, pyz = prec.unbind(1)
        g_mu = torch.stack([
            pxx * Sx + pxy * Sy + pxz * Sz,
            pyy * Sy + pxy * Sx + pyz * Sz,
            pxz * Sx + pyz * Sy + pzz * Sz,
        ], 1) * (-2.0 * k)[:, None]
        return g_mu, g_prec, g_o, None, None, None, None, None, None


# box sizes (grid columns per axis) are rounded up to one of these levels; Gaussians of one level
# are evaluated together, so one very large Gaussian does not inflate everyone's box
_BOX_LEVELS = (2, 3, 4, 6, 8, 11, 16, 23, 32, 45, 64, 91, 128, 181, 256, 362, 512, 724, 1024, 1448, 2048)


class GridDensityField:
    """Fast evaluator of d(x) on a regular grid P = xs x ys x zs, or a masked subset of one.

    Each Gaussian visits the dense box of grid columns (x, y) covering the tight xy bounding box of
    its m <= k ellipsoid (or of the ball of ``cutoff_radius``), all heights at once. Point order and
    values match :class:`DensityField` on ``self.points`` (``grid_query_points`` order: x slowest,
    z fastest).
    """

    def __init__(self, xs: torch.Tensor, ys: torch.Tensor, zs: torch.Tensor, *, keep: torch.Tensor | None = None,
                 min_scale: float = 0.004, cutoff_sigmas: float = 5.0, cutoff_radius: float = 0.0):
        if cutoff_sigmas <= 0 or min_scale < 0 or cutoff_radius < 0:
            raise ValueError("cutoff_sigmas must be > 0, min_scale and cutoff_radius >= 0")
        self.xs, self.ys, self.zs = (torch.as_tensor(t, dtype=torch.float64).reshape(-1).cpu() for t in (xs, ys, zs))
        for name, t in (("xs", self.xs), ("ys", self.ys)):
            if len(t) == 0:
                raise ValueError(f"{name} is empty")
            if len(t) > 1 and not torch.allclose(t[1:] - t[:-1], t[1] - t[0], rtol=1e-6, atol=1e-9):
                raise ValueError(f"{name} must be evenly spaced and increasing")
        if len(self.zs) == 0:
            raise ValueError("zs is empty")
        self.nx, self.ny, self.nz = len(self.xs), len(self.ys), len(self.zs)
        self.hx = float(self.xs[1] - self.xs[0]) if self.nx > 1 else 1.0
        self.hy = float(self.ys[1] - self.ys[0]) if self.ny > 1 else 1.0
        if self.hx <= 0 or self.hy <= 0:
            raise ValueError("xs and ys must be increasing")
        self.min_scale = float(min_scale)
        self.cutoff_sigmas = float(cutoff_sigmas)
        self.cutoff_radius = float(cutoff_radius)
        X, Y, Z = torch.meshgrid(self.xs, self.ys, self.zs, indexing="ij")
        full = torch.stack([X, Y, Z], -1).reshape(-1, 3)
        if keep is None:
            self.col_map = None  # grid index == query index
            pts = full
        else:
            keep = torch.as_tensor(keep).reshape(-1).to(torch.bool).cpu()
            if keep.shape[0] != full.shape[0]:
                raise ValueError(f"keep mask has {keep.shape[0]} entries, the grid {full.shape[0]}")
            self.col_map = torch.full((full.shape[0],), -1, dtype=torch.long)
            self.col_map[keep] = torch.arange(int(keep.sum()))
            pts = full[keep]
        self.points64 = pts
        self.points = pts.to(torch.float32)
        self.M = pts.shape[0]
        self._cache: dict = {}
        self.one_height_kernel = True  # use _FlatBoxKernel on one-height grids (False: the general kernel, for benchmarks)

    @staticmethod
    def over(bounds: Bounds, spacing: float, heights=(0.003, 0.007), margin: float = 0.0, **kw) -> "GridDensityField":
        """The grid of :func:`grid_query_points` (same points, same order)."""
        P = grid_query_points(bounds, spacing, heights, margin, dtype=torch.float64)
        zs = torch.as_tensor(list(heights), dtype=torch.float64).reshape(-1)
        xs = P[:: len(zs), 0].unique()
        ys = P[:: len(zs), 1].unique()
        return GridDensityField(xs, ys, zs, **kw)

    def near(self, scenes: list[Gaussians], radius: float) -> "GridDensityField":
        """The same grid restricted to columns within ``radius`` (xy) of any mean of ``scenes``.
        Material pushed out of this set is no longer seen by the cost: use a generous radius."""
        means = [s.means.detach()[:, :2].cpu().to(torch.float64) for s in scenes if len(s)]
        X, Y = torch.meshgrid(self.xs, self.ys, indexing="ij")
        cols = torch.stack([X, Y], -1).reshape(-1, 2)
        if means:
            ok = torch.cdist(cols, torch.cat(means)).min(1).values <= radius
        else:
            ok = torch.ones(len(cols), dtype=torch.bool)
        keep = ok[:, None].expand(-1, self.nz).reshape(-1)
        sub = GridDensityField(self.xs, self.ys, self.zs, keep=keep, min_scale=self.min_scale,
                               cutoff_sigmas=self.cutoff_sigmas, cutoff_radius=self.cutoff_radius)
        sub.one_height_kernel = self.one_height_kernel
        return sub

    def _consts(self, dev, dt):
        key = (str(dev), dt)
        if key not in self._cache:
            cm = self.col_map.to(dev) if self.col_map is not None else None
            self._cache[key] = (self.zs.to(dev, dt), cm)
        return self._cache[key]

    @torch.no_grad()
    def boxes(self, g: Gaussians) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per Gaussian: (ok, ix0, iy0, wx, wy), its box of grid columns clipped to the grid."""
        mu = g.means.detach().to(torch.float64)
        if self.cutoff_radius > 0:
            ex = ey = torch.full((len(g),), self.cutoff_radius, dtype=torch.float64, device=g.device)
        else:
            R = quat_to_matrix(g.quats.detach().to(torch.float64))
            v = g.scales.detach().to(torch.float64) ** 2 + self.min_scale**2
            ex = self.cutoff_sigmas * (R[:, 0, :] ** 2 * v).sum(1).sqrt()
            ey = self.cutoff_sigmas * (R[:, 1, :] ** 2 * v).sum(1).sqrt()
        ok = torch.isfinite(mu[:, :2]).all(1) & torch.isfinite(ex) & torch.isfinite(ey)
        mu = torch.where(ok[:, None], mu, torch.zeros_like(mu))
        lim = float(max(self.nx, self.ny) + 1)
        x0, y0 = float(self.xs[0]), float(self.ys[0])
        ix0 = torch.ceil((mu[:, 0] - ex - x0) / self.hx).clamp(-1, lim).long().clamp_min(0)
        ix1 = torch.floor((mu[:, 0] + ex - x0) / self.hx).clamp(-1, lim).long().clamp_max(self.nx - 1)
        iy0 = torch.ceil((mu[:, 1] - ey - y0) / self.hy).clamp(-1, lim).long().clamp_min(0)
        iy1 = torch.floor((mu[:, 1] + ey - y0) / self.hy).clamp(-1, lim).long().clamp_max(self.ny - 1)
        wx, wy = ix1 - ix0 + 1, iy1 - iy0 + 1
        ok = ok & (wx > 0) & (wy > 0)
        return ok, ix0, iy0, wx.clamp_min(0), wy.clamp_min(0)

    def num_pairs(self, g: Gaussians) -> int:
        """Number of (Gaussian, grid point) pairs actually evaluated (box padding included)."""
        ok, _, _, wx, wy = self.boxes(g)
        return int(((wx * wy) * ok).sum()) * self.nz

    def nearest_index(self, pts: torch.Tensor) -> torch.Tensor:
        """(...,) index into this field's values of the grid point nearest to each of ``pts``
        (..., 3) (clamped to the grid; -1 where that grid point is not a query point)."""
        p = pts.detach().to(torch.float64).cpu()
        ix = ((p[..., 0] - float(self.xs[0])) / self.hx).round().long().clamp(0, self.nx - 1)
        iy = ((p[..., 1] - float(self.ys[0])) / self.hy).round().long().clamp(0, self.ny - 1)
        iz = (p[..., 2:3] - self.zs).abs().argmin(-1)
        flat = (ix * self.ny + iy) * self.nz + iz
        if self.col_map is not None:
            flat = self.col_map[flat]
        return flat.to(pts.device)

    def __call__(self, g: Gaussians) -> torch.Tensor:
        """(num_scenes, M) density of every scene of ``g`` at the grid points."""
        S = g.num_scenes if g.batch is not None else 1
        dt, dev = g.dtype, g.device
        out = torch.zeros(S * self.M, dtype=dt, device=dev) + 0.0 * g.means.sum()  # graph stays connected
        if len(g) == 0 or self.M == 0:
            return out.view(S, self.M)
        zs, col_map = self._consts(dev, dt)
        ok, ix0, iy0, wx, wy = self.boxes(g)
        if not bool(ok.any()):
            return out.view(S, self.M)
        prec = precisions(g, self.min_scale)  # (N, 6), differentiable
        levels = torch.as_tensor(_BOX_LEVELS, device=dev)
        lvl = torch.bucketize(torch.maximum(wx, wy), levels)
        lvl = torch.where(ok, lvl, torch.full_like(lvl, -1))
        hz = torch.arange(self.nz, device=dev)
        x0, y0 = float(self.xs[0]), float(self.ys[0])
        flat = self.one_height_kernel and self.nz == 1 and self.cutoff_radius == 0  # the one-height kernel
        for L in torch.unique(lvl[ok]).tolist():
            sel = torch.nonzero(lvl == L).squeeze(1)
            bx, by = int(wx[sel].max()), int(wy[sel].max())
            ix = ix0[sel, None] + torch.arange(bx, device=dev)  # (n, bx)
            iy = iy0[sel, None] + torch.arange(by, device=dev)  # (n, by)
            ax = (x0 + ix.to(torch.float64) * self.hx).to(dt)
            ay = (y0 + iy.to(torch.float64) * self.hy).to(dt)
            over = bool((ix[:, -1] >= self.nx).any() or (iy[:, -1] >= self.ny).any())  # boxes cut at the grid's edge
            dummy = S * self.M  # the output slot of box points off the grid
            if col_map is None:  # the flat index ((ix * ny + iy) * nz + h) + scene * M, in broadcast adds
                row = ix * (self.ny * self.nz)
                if g.batch is not None:
                    row = row + (g.batch[sel] * self.M)[:, None]
                col = iy * self.nz
                if over:  # off the grid: at least the dummy slot, then clamped to it
                    row = torch.where(ix < self.nx, row, dummy)
                    col = torch.where(iy < self.ny, col, dummy)
                idx = row[:, :, None] + col[:, None, :]  # (n, bx, by)
                if not flat:
                    idx = idx[..., None] + hz  # (n, bx, by, H)
                if over:
                    idx.clamp_max_(dummy)
            else:
                idx = (ix.clamp_max(self.nx - 1) * self.ny)[:, :, None] + iy.clamp_max(self.ny - 1)[:, None, :]
                idx = col_map[idx[..., None] * self.nz + hz]  # -1 off the kept columns
                valid = ((ix < self.nx)[:, :, None] & (iy < self.ny)[:, None, :])[..., None] & (idx >= 0)
                if g.batch is not None:
                    idx = idx + (g.batch[sel] * self.M)[:, None, None, None]
                idx = torch.where(valid, idx, torch.full_like(idx, dummy))
                if flat:
                    idx = idx[..., 0]
            mask = None
            if self.cutoff_radius > 0:
                sm2 = g.scales.detach()[sel].max(1).values ** 2 + self.min_scale**2
                floor = torch.exp(-0.5 * self.cutoff_radius**2 / sm2)[:, None, None, None]
                mu = g.means.detach()[sel]
                d2 = (((ax - mu[:, 0:1]) ** 2)[:, :, None, None] + ((ay - mu[:, 1:2]) ** 2)[:, None, :, None]
                      + ((zs[None, :] - mu[:, 2:3]) ** 2)[:, None, None, :])
                mask = d2 < self.cutoff_radius**2
            else:
                floor = math.exp(-0.5 * self.cutoff_sigmas**2)
            one = len(sel) == len(g)
            means = g.means if one else g.means.index_select(0, sel)
            pr = prec if one else prec.index_select(0, sel)
            op = g.opacities if one else g.opacities.index_select(0, sel)
            if flat:
                out = out + _FlatBoxKernel.apply(means, pr, op, ax, ay, zs[0], idx, S * self.M, floor)
            else:
                out = out + _BoxKernel.apply(means, pr, op, ax, ay, zs, idx, S * self.M, floor, mask)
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


def density_cost(d_pred: torch.Tensor, d_target: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """c = mean over P of |d_t(x) - d_target(x)|^2. ``d_pred`` (K, M) or (M,), ``d_target`` (M,)
    or (1, M) -> (K,) (a 0-d tensor for a 1-D ``d_pred``). With ``weight`` (M,) >= 0 the mean is
    weighted: sum_P w |d_t - d_target|^2 / sum_P w (a non-uniform query set)."""
    d_target = d_target.reshape(-1)
    if d_pred.shape[-1] != d_target.shape[0]:
        raise ValueError(f"d_pred has {d_pred.shape[-1]} points, d_target {d_target.shape[0]}")
    if weight is None:
        return ((d_pred - d_target) ** 2).mean(-1)
    weight = weight.reshape(-1).to(d_pred.dtype)
    return ((d_pred - d_target) ** 2 * weight).sum(-1) / weight.sum().clamp_min(1e-30)


def outside_weights(d_target: torch.Tensor, weight: float, level: float) -> torch.Tensor:
    """(M,) query weights 1 + ``weight`` where the target's density is below ``level`` times its
    peak (outside the target), 1 elsewhere: density there is material where none should be."""
    d_target = d_target.reshape(-1)
    return 1.0 + weight * outside_mask(d_target, level).to(d_target.dtype)


def outside_mask(d_target: torch.Tensor, level: float) -> torch.Tensor:
    """(M,) bool: the query points where the target's density is at most ``level`` times its peak."""
    d_target = d_target.reshape(-1)
    peak = d_target.abs().max() if d_target.numel() else d_target.new_zeros(())
    return d_target <= level * peak


def grid_box_mean(values: torch.Tensor, field: "GridDensityField", width: float) -> torch.Tensor:
    """Values (M,) on a full grid ``field`` averaged over a ``width`` x ``width`` box of columns
    around each point, at each height (the box is cut at the grid's edges). (M,) -> (M,)."""
    if field.col_map is not None:
        raise ValueError("grid_box_mean needs a full grid (no keep mask)")
    v = values.reshape(field.nx, field.ny, field.nz).permute(2, 0, 1)  # (nz, nx, ny)
    return _box_mean(v, field.hx, field.hy, width).permute(1, 2, 0).reshape(-1)


def _box_mean(v: torch.Tensor, hx: float, hy: float, width: float) -> torch.Tensor:
    """(B, nx, ny) maps of pitch hx x hy averaged over a ``width`` box of 2 round(width / 2h) + 1
    cells around each cell (cut at the edges)."""
    kx = 2 * int(round(0.5 * width / hx)) + 1
    ky = 2 * int(round(0.5 * width / hy)) + 1
    return torch.nn.functional.avg_pool2d(v[:, None], (kx, ky), stride=1, padding=(kx // 2, ky // 2),
                                          count_include_pad=False)[:, 0]


def flood_fill(seed: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
    """(nx, ny) bool: the cells of ``free`` (nx, ny) bool that an 8-connected chain of free cells joins to
    ``seed`` (nx, ny) bool (seed cells that are not free are dropped)."""
    reach = seed & free
    while True:
        grown = torch.nn.functional.max_pool2d(reach[None, None].to(torch.float64), 3, stride=1, padding=1)[0, 0] > 0
        grown &= free
        if torch.equal(grown, reach):
            return reach
        reach = grown


def support_columns(d_target: torch.Tensor, field: "GridDensityField", level: float, seal: float = 0.0
                    ) -> torch.Tensor:
    """(nx, ny) bool: the columns of the full grid ``field`` where the target's density ``d_target``
    (M,) is above ``level`` times its peak at some height (not :func:`outside_mask`). ``seal`` > 0
    closes that support (dilation, then erosion) by a box of that half-width."""
    inside = (~outside_mask(d_target, level)).reshape(field.nx, field.ny, field.nz).any(-1)
    if seal > 0:  # dilated, then eroded by the same box
        dilated = _box_mean(inside.to(torch.float64)[None], field.hx, field.hy, 2 * seal)[0] > 1e-9
        inside = erode_columns(dilated, field, seal)
    return inside


def erode_columns(inside: torch.Tensor, field: "GridDensityField", half_width: float) -> torch.Tensor:
    """(nx, ny) bool: the columns of ``inside`` (nx, ny) bool whose whole box of half-width
    ``half_width`` (m, rounded to whole columns of ``field``) is inside; the grid's edge does not erode."""
    if half_width <= 0:
        return inside
    return _box_mean(inside.to(torch.float64)[None], field.hx, field.hy, 2 * half_width)[0] > 1 - 1e-9


def target_holes(d_target: torch.Tensor, field: "GridDensityField", level: float, seal: float = 0.0) -> torch.Tensor:
    """(M,) bool: the target's holes on the full grid ``field`` -- grid columns outside its support
    (:func:`support_columns`) that no chain of such columns joins to the grid's edge (8-connected
    flood fill from the edge). ``seal`` > 0 first closes the support by a box of that half-width, so
    a narrow break does not open a hole to the outside."""
    hole = enclosed(~support_columns(d_target, field, level, seal))  # (nx, ny) columns outside the support
    return hole[..., None].expand(field.nx, field.ny, field.nz).reshape(-1)


def enclosed(free: torch.Tensor) -> torch.Tensor:
    """(nx, ny) bool: the cells of ``free`` (nx, ny) bool that no 8-connected chain of free cells joins
    to the grid's edge -- the holes of the region the other cells make."""
    edge = torch.zeros_like(free)
    edge[0, :], edge[-1, :], edge[:, 0], edge[:, -1] = True, True, True, True
    return free & ~flood_fill(edge, free)


def leak_cost(d_pred: torch.Tensor, d_target: torch.Tensor, level: float, kind: str = "mass",
              mass0: torch.Tensor | float | None = None, cap: torch.Tensor | None = None) -> torch.Tensor:
    """Material outside the target: at the points where the target's density is below ``level``
    times its peak ("outside"). (K, M) or (M,) -> (K,) or 0-d.

    ``kind = "squared"``: mean over P of d^2 at the outside points (spreading material out there
    also lowers it). ``kind = "mass"``: ``mass0`` minus the mean over P of d at the inside points,
    ``mass0`` = the mean of d over every point of the state the material comes from (default: of
    ``d_pred`` itself, which makes it the mean of d at the outside points): material that is moved,
    spread, lifted or lost anywhere but into the target changes nothing. For the target itself
    either is only its own fringe below the level.

    ``kind = "capped"``: the target's credit minus the state's, credit = mean over P of min(d, cap)
    at the inside points, ``cap`` (M,) = the target's density smoothed (:func:`grid_box_mean`):
    material inside the target earns credit only up to the target's local density, so overfilling
    one region earns nothing and its surplus can leave it for free. Zero for the target itself."""
    d_target = d_target.reshape(-1)
    if d_pred.shape[-1] != d_target.shape[0]:
        raise ValueError(f"d_pred has {d_pred.shape[-1]} points, d_target {d_target.shape[0]}")
    out = outside_mask(d_target, level).to(d_pred.dtype)
    if kind == "capped":
        if cap is None:
            raise ValueError("the capped leak term needs cap")
        cap = cap.reshape(-1).to(d_pred.dtype)
        inside = 1.0 - out
        return (torch.minimum(d_target, cap) * inside).mean() - (torch.minimum(d_pred, cap) * inside).mean(-1)
    if kind == "squared":
        return (d_pred ** 2 * out).mean(-1)
    if kind != "mass":
        raise ValueError(f"unknown leak kind {kind!r}")
    if mass0 is None:
        return (d_pred * out).mean(-1)
    return mass0 - (d_pred * (1.0 - out)).mean(-1)


def target_cells(points: torch.Tensor, d_target: torch.Tensor, spacing: float, level: float = 0.2,
                 min_share: float = 0.1) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Partition the query points by the target's regions, for the balance term.

    The target's support (``d_target`` above ``level`` times its peak) is split into connected
    components (query points closer than 1.5 ``spacing`` in xy are linked); components holding less
    than ``min_share`` of the target's mass there are dropped. Every query point then belongs to the
    cell of the nearest kept component (a Voronoi partition of the workspace by region). Returns
    ``(labels (M,) long, shares (C,))``, shares = the target's fraction of its mass in each cell,
    or None when fewer than two regions remain (the term is then constant)."""
    pts = points.detach().to(torch.float64).cpu()
    dt = d_target.detach().reshape(-1).to(torch.float64).cpu()
    if dt.numel() != pts.shape[0]:
        raise ValueError(f"d_target has {dt.numel()} values for {pts.shape[0]} points")
    if dt.numel() == 0 or float(dt.max()) <= 0:
        return None
    sup = torch.nonzero(dt > level * float(dt.max())).reshape(-1)
    xy = pts[sup, :2]
    near = torch.cdist(xy, xy) < 1.5 * spacing
    comp = torch.full((len(sup),), -1, dtype=torch.long)
    n = 0
    for i in range(len(sup)):  # flood fill over the support's links
        if comp[i] >= 0:
            continue
        comp[i] = n
        front = torch.tensor([i])
        while len(front):
            nb = torch.nonzero(near[front].any(0) & (comp < 0)).reshape(-1)
            comp[nb] = n
            front = nb
        n += 1
    mass = torch.zeros(n, dtype=torch.float64).index_add_(0, comp, dt[sup])
    keep = torch.nonzero(mass >= min_share * mass.sum()).reshape(-1)
    if len(keep) < 2:
        return None
    kept = torch.isin(comp, keep)
    remap = torch.full((n,), -1, dtype=torch.long)
    remap[keep] = torch.arange(len(keep))
    labels = remap[comp[kept]][torch.cdist(pts[:, :2], xy[kept]).argmin(1)]
    shares = torch.zeros(len(keep), dtype=torch.float64).index_add_(0, labels, dt)
    return labels, shares / shares.sum()


def balance_cost(d_pred: torch.Tensor, labels: torch.Tensor, shares: torch.Tensor,
                 slack: float | None = None) -> torch.Tensor:
    """sum_c (f_c - t_c)^2: f_c the fraction of the state's density mass over the query points in
    cell c of :func:`target_cells`, t_c the target's. With ``slack`` only shortfalls beyond it count:
    sum_c max(t_c - slack - f_c, 0)^2. (K, M) or (M,) -> (K,) or 0-d; differentiable."""
    one_hot = torch.nn.functional.one_hot(labels.to(d_pred.device), len(shares)).to(d_pred.dtype)
    m = d_pred @ one_hot
    f = m / m.sum(-1, keepdim=True).clamp_min(1e-30)
    gap = shares.to(d_pred.device, d_pred.dtype) - f
    if slack is not None:
        gap = (gap - slack).clamp_min(0.0)
    return (gap ** 2).sum(-1)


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
    ys = y0 + (torch.arange(H, dtype=torch.float64) + 0.5) * (y1 - y0) / H
    one = g.scene(scene) if g.batch is not None else g
    field = GridDensityField(xs, ys, torch.tensor([float(z)]), min_scale=min_scale, cutoff_sigmas=cutoff_sigmas)
    with torch.no_grad():
        d = field(one.detach())[0].reshape(W, H)  # (x, y)
    img = d.t().flip(0)  # row 0 = largest y
    return img.cpu().numpy().astype(np.float32)
