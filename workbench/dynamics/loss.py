"""Chamfer losses and metrics over (batched) Gaussians.

The training loss is the paper's L_dyna: a Chamfer distance whose ground cost between a predicted
Gaussian n_hat and an observed one n is L_gaussian(n, n_hat) = ||g - g_hat||_2 + lambda (1 - |r . r_hat|)
(the absolute value makes q and -q the same rotation). Both directions are a mean of minima and are
summed; for a batch the per-scene values are averaged. Distances are computed exactly per scene
(padded ``(B, N, M)`` blocks, no matmul trick, which would lose ~0.1 mm to cancellation at 0.5 m).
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


def _chamfer_from_cost(cost: torch.Tensor, ma: torch.Tensor, mb: torch.Tensor) -> torch.Tensor:
    """Per-scene symmetric Chamfer (B,) from a (B, N, M) cost block and the two masks."""
    if bool((ma.sum(1) == 0).any()) or bool((mb.sum(1) == 0).any()):
        raise ValueError("Chamfer distance of an empty scene is undefined")
    invalid = ~(ma[:, :, None] & mb[:, None, :])
    cost = cost.masked_fill(invalid, _PAD)
    a_to_b = cost.min(dim=2).values.masked_fill(~ma, 0.0).sum(1) / ma.sum(1)
    b_to_a = cost.min(dim=1).values.masked_fill(~mb, 0.0).sum(1) / mb.sum(1)
    return a_to_b + b_to_a


def _dist(pa: torch.Tensor, pb: torch.Tensor) -> torch.Tensor:
    return torch.cdist(pa, pb, compute_mode="donot_use_mm_for_euclid_dist")


def gaussian_chamfer_per_scene(pred: Gaussians, target: Gaussians, rot_weight: float) -> torch.Tensor:
    """(num_scenes,) L_dyna of each scene."""
    if pred.num_scenes != target.num_scenes:
        raise ValueError(f"pred has {pred.num_scenes} scenes, target {target.num_scenes}")
    b = pred.num_scenes
    pa, ma = _pad(pred.means, pred.batch, b)
    pb, mb = _pad(target.means, target.batch, b)
    cost = _dist(pa, pb)
    if rot_weight > 0:
        qa, _ = _pad(pred.quats, pred.batch, b)
        qb, _ = _pad(target.quats, target.batch, b)
        cost = cost + rot_weight * (1.0 - torch.bmm(qa, qb.transpose(1, 2)).abs())
    return _chamfer_from_cost(cost, ma, mb)


def gaussian_chamfer(pred: Gaussians, target: Gaussians, rot_weight: float) -> torch.Tensor:
    """Scalar L_dyna averaged over the scenes of a batch (paper, "Learning a Visual Dynamics Model")."""
    return gaussian_chamfer_per_scene(pred, target, rot_weight).mean()


def position_chamfer_batched(a: torch.Tensor, a_batch: torch.Tensor | None, b: torch.Tensor,
                             b_batch: torch.Tensor | None, num_scenes: int) -> torch.Tensor:
    """(num_scenes,) symmetric position Chamfer (metres) between two batched point sets."""
    pa, ma = _pad(a, a_batch, num_scenes)
    pb, mb = _pad(b, b_batch, num_scenes)
    return _chamfer_from_cost(_dist(pa, pb), ma, mb)


def position_chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean nearest-neighbour distance from a (N, 3) to b (M, 3) plus from b to a, in metres."""
    return position_chamfer_batched(a, None, b, None, 1)[0]
