"""Radius graphs over batched point sets (no torch-cluster needed).

:func:`radius_graph` connects every point to at most ``max_neighbors`` of its nearest other points
of the *same scene* that lie strictly closer than ``r`` (the paper's "L2 distance smaller than a
threshold omega"). Scenes are padded into a ``(B, N_max, 3)`` block and distances are computed
exactly (no matmul trick, so ``d < r`` decisions are not blurred by cancellation) in chunks of
query rows that bound memory; ``topk`` then keeps the nearest neighbours. Only indices come out,
so the graph carries no gradient.

Edge convention (PyTorch Geometric, ``flow="source_to_target"``): ``edge_index[0]`` is the
neighbour j (source), ``edge_index[1]`` the centre i (target) that aggregates from it.
"""

from __future__ import annotations

import torch

# Upper bound on elements of one (B, chunk, N_max) distance block (about 16 MB in float32).
_BLOCK_ELEMENTS = 4_000_000


def scene_layout(batch: torch.Tensor | None, n: int, device) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor,
                                                                       torch.Tensor]:
    """Return ``(perm, counts, ptr, local)`` for a batch vector.

    ``perm`` sorts the points by scene (None when already sorted), ``counts`` (B,) the points per
    scene, ``ptr`` (B,) the first sorted index of each scene and ``local`` (N,) each sorted point's
    index within its scene.
    """
    if batch is None:
        b = torch.zeros(n, dtype=torch.long, device=device)
    else:
        b = batch.to(device=device, dtype=torch.long)
    perm = None
    if n > 1 and bool((b[1:] < b[:-1]).any()):
        perm = torch.argsort(b, stable=True)
        b = b[perm]
    counts = torch.bincount(b) if n else torch.zeros(0, dtype=torch.long, device=device)
    ptr = torch.cumsum(counts, 0) - counts
    local = torch.arange(n, device=device) - ptr[b]
    return perm, counts, ptr, local


def radius_graph(pos: torch.Tensor, batch: torch.Tensor | None, r: float, max_neighbors: int) -> torch.Tensor:
    """Edges (2, E) between points of the same scene closer than ``r``, nearest ``max_neighbors``
    per target, no self loops. ``pos`` (N, 3); ``batch`` (N,) scene index or None for one scene."""
    pos = pos.detach()
    n = pos.shape[0]
    device = pos.device
    empty = torch.zeros(2, 0, dtype=torch.long, device=device)
    if n < 2 or max_neighbors < 1:
        return empty
    perm, counts, ptr, local = scene_layout(batch, n, device)
    p = pos[perm] if perm is not None else pos
    b_sorted = torch.repeat_interleave(torch.arange(counts.numel(), device=device), counts)
    num_b = counts.numel()
    n_max = int(counts.max())
    if n_max < 2:
        return empty

    padded = pos.new_zeros(num_b, n_max, 3)
    padded[b_sorted, local] = p
    valid = torch.zeros(num_b, n_max, dtype=torch.bool, device=device)
    valid[b_sorted, local] = True

    k = min(max_neighbors, n_max - 1)
    chunk = max(1, min(n_max, _BLOCK_ELEMENTS // max(1, num_b * n_max)))
    inf = torch.tensor(float("inf"), dtype=pos.dtype, device=device)
    srcs, dsts = [], []
    for q0 in range(0, n_max, chunk):
        q1 = min(n_max, q0 + chunk)
        d = torch.cdist(padded[:, q0:q1], padded, compute_mode="donot_use_mm_for_euclid_dist")  # (B, c, N_max)
        rows = torch.arange(q0, q1, device=device)
        bad = ~valid[:, None, :] | (d >= r)
        bad[:, rows - q0, rows] = True  # self loops
        d = torch.where(bad, inf, d)
        vals, idx = torch.topk(d, k, dim=-1, largest=False, sorted=False)  # (B, c, k)
        keep = torch.isfinite(vals) & valid[:, q0:q1, None]
        bi, ri, _ = keep.nonzero(as_tuple=True)
        srcs.append(ptr[bi] + idx[keep])
        dsts.append(ptr[bi] + q0 + ri)
    src = torch.cat(srcs)
    dst = torch.cat(dsts)
    if perm is not None:
        src, dst = perm[src], perm[dst]
    return torch.stack([src, dst])
