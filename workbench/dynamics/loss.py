"""Chamfer losses and metrics over (batched) Gaussians.

The training loss is the paper's L_dyna: a Chamfer distance whose ground cost between a predicted
Gaussian n_hat and an observed one n is L_gaussian(n, n_hat) = ||g - g_hat||_2 + lambda (1 - |r . r_hat|)
(the absolute value makes q and -q the same rotation). Both directions are a mean of minima and are
summed; for a batch the per-scene values are averaged. Scenes are padded into ``(B, N, M)`` cost
blocks to find nearest partners (no gradient); the costs of the matched pairs are then recomputed
exactly and differentiably, so backward is linear in the number of Gaussians.
"""

from __future__ import annotations

import torch

from workbench.dynamics.graph import scene_layout
from workbench.perception.gaussians import Gaussians

_PAD = 1.0e6  # cost given to padded pairs; larger than any real cost


def _pad(x: torch.Tensor, batch: torch.Tensor | None, num_scenes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, D) rows of ``num_scenes`` scenes -> (B, N_max, D) padded block and its (B, N_max) mask."""
    n = x.shape[0]
    perm, counts, _, local = scene_layout(batch, n, x.device)
    if counts.numel() < num_scenes:
        counts = torch.cat([counts, counts.new_zeros(num_scenes - counts.numel())])
    if counts.numel() > num_scenes:
        raise ValueError(f"batch vector names {counts.numel()} scenes, expected {num_scenes}")
    xs = x[perm] if perm is not None else x
    b = torch.repeat_interleave(torch.arange(num_scenes, device=x.device), counts)
    n_max = int(counts.max()) if n else 0
    out = x.new_zeros(num_scenes, n_max, x.shape[1])
    out = out.index_put((b, local), xs)
    mask = torch.zeros(num_scenes, n_max, dtype=torch.bool, device=x.device)
    mask[b, local] = True
    return out, mask


def _check_nonempty(ma: torch.Tensor, mb: torch.Tensor) -> None:
    if bool((ma.sum(1) == 0).any()) or bool((mb.sum(1) == 0).any()):
        raise ValueError("Chamfer distance of an empty scene is undefined")


def _nearest(pa, ma, pb, mb, qa=None, qb=None, rot_weight: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of the cheapest partner of every a in b (B, N) and of every b in a (B, M), found
    without gradient. Both sets are shifted by the mean of a so that the fast matmul distance form
    is accurate (~1e-8 m) whatever the absolute position."""
    with torch.no_grad():
        w = ma.to(pa.dtype)[..., None]
        centre = (pa * w).sum(1, keepdim=True) / w.sum(1, keepdim=True)
        cost = torch.cdist(pa - centre, pb - centre)
        if qa is not None and rot_weight > 0:
            cost = cost + rot_weight * (1.0 - torch.bmm(qa, qb.transpose(1, 2)).abs())
        cost.masked_fill_(~(ma[:, :, None] & mb[:, None, :]), _PAD)
        return cost.argmin(dim=2), cost.argmin(dim=1)


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    return x.gather(1, idx[..., None].expand(-1, -1, x.shape[-1]))


def _pair_cost(pa, pb, qa=None, qb=None, rot_weight: float = 0.0) -> torch.Tensor:
    """Exact, differentiable L_gaussian of matched pairs (same shapes (B, N, .))."""
    c = (pa - pb).norm(dim=-1)
    if qa is not None and rot_weight > 0:
        c = c + rot_weight * (1.0 - (qa * qb).sum(-1).abs())
    return c


def _masked_mean(c: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    return c.masked_fill(~m, 0.0).sum(1) / m.sum(1)


def _chamfer(pa, ma, pb, mb, qa=None, qb=None, rot_weight: float = 0.0) -> torch.Tensor:
    """Per-scene symmetric Chamfer (B,). The minimum is found without gradient and its cost then
    recomputed for the matched pairs only: the same value and gradient as differentiating the
    minimum of the full (B, N, M) cost, at O(N + M) backward cost instead of O(N M)."""
    _check_nonempty(ma, mb)
    ia, ib = _nearest(pa, ma, pb, mb, qa, qb, rot_weight)
    use_rot = qa is not None and rot_weight > 0
    ca = _pair_cost(pa, _gather(pb, ia), qa, _gather(qb, ia) if use_rot else None, rot_weight)
    cb = _pair_cost(pb, _gather(pa, ib), qb, _gather(qa, ib) if use_rot else None, rot_weight)
    return _masked_mean(ca, ma) + _masked_mean(cb, mb)


def gaussian_chamfer_per_scene(pred: Gaussians, target: Gaussians, rot_weight: float) -> torch.Tensor:
    """(num_scenes,) L_dyna of each scene."""
    if pred.num_scenes != target.num_scenes:
        raise ValueError(f"pred has {pred.num_scenes} scenes, target {target.num_scenes}")
    b = pred.num_scenes
    pa, ma = _pad(pred.means, pred.batch, b)
    pb, mb = _pad(target.means, target.batch, b)
    if rot_weight > 0:
        qa, _ = _pad(pred.quats, pred.batch, b)
        qb, _ = _pad(target.quats, target.batch, b)
        return _chamfer(pa, ma, pb, mb, qa, qb, rot_weight)
    return _chamfer(pa, ma, pb, mb)


def gaussian_chamfer(pred: Gaussians, target: Gaussians, rot_weight: float) -> torch.Tensor:
    """Scalar L_dyna averaged over the scenes of a batch (paper, "Learning a Visual Dynamics Model")."""
    return gaussian_chamfer_per_scene(pred, target, rot_weight).mean()


def position_chamfer_batched(a: torch.Tensor, a_batch: torch.Tensor | None, b: torch.Tensor,
                             b_batch: torch.Tensor | None, num_scenes: int) -> torch.Tensor:
    """(num_scenes,) symmetric position Chamfer (metres) between two batched point sets."""
    pa, ma = _pad(a, a_batch, num_scenes)
    pb, mb = _pad(b, b_batch, num_scenes)
    return _chamfer(pa, ma, pb, mb)


def position_chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean nearest-neighbour distance from a (N, 3) to b (M, 3) plus from b to a, in metres."""
    return position_chamfer_batched(a, None, b, None, 1)[0]


def carried_loss_per_scene(pred: Gaussians, means: torch.Tensor, quats: torch.Tensor, valid: torch.Tensor,
                           rot_weight: float) -> torch.Tensor:
    """(num_scenes,) mean over the valid Gaussians of each scene of L_gaussian between every
    predicted Gaussian and its own target (rows aligned: no matching): ||g - g*|| + lambda (1 - |r . r*|).
    The targets are Z_t carried by the particles (``dataset.carried_targets``); a scene without a
    valid Gaussian contributes 0."""
    c = (pred.means - means).norm(dim=-1)
    if rot_weight > 0:
        c = c + rot_weight * (1.0 - (pred.quats * quats).sum(-1).abs())
    b = pred.num_scenes
    idx = pred.batch if pred.batch is not None else torch.zeros(len(c), dtype=torch.long, device=c.device)
    w = valid.to(c.dtype)
    total = c.new_zeros(b).index_add(0, idx, c * w)
    count = c.new_zeros(b).index_add(0, idx, w)
    return total / count.clamp_min(1.0)
