"""Radius graphs over batched point sets (no torch-cluster needed).

:func:`radius_graph` connects every point to at most ``max_neighbors`` of its nearest other points
of the *same scene* that lie strictly closer than ``r`` (the paper's "L2 distance smaller than a
threshold omega"). Scenes are padded into a ``(B, N_max, 3)`` block and distances are computed in chunks of
query rows that bound memory; ``topk`` then keeps the nearest neighbours. Each scene is centred
on its mean first, so the fast ``|a|^2 + |b|^2 - 2 a.b`` distance form is accurate to ~1e-8 m and
the graph is independent of where the scene sits (translation invariance of the model). Only indices come out,
so the graph carries no gradient.

Edge convention (PyTorch Geometric, ``flow="source_to_target"``): ``edge_index[0]`` is the
neighbour j (source), ``edge_index[1]`` the centre i (target) that aggregates from it.
"""

from __future__ import annotations

import torch

# Upper bound on elements of one (B, chunk, N_max) distance block (about 16 MB in float32).
_BLOCK_ELEMENTS = 4_000_000
_FAR = 1.0e3  # metres; where padding points are put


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

    # Identical scenes (the planner's z.repeat(K) at its first step): build one graph and offset it.
    if num_b > 1 and bool((counts == counts[0]).all()):
        per = int(counts[0])
        blocks = p.reshape(num_b, per, 3)
        if torch.equal(blocks, blocks[:1].expand_as(blocks)):
            first = blocks[:1] - blocks[:1].mean(dim=1, keepdim=True)
            one = _scene_graph(first, torch.ones(1, per, dtype=torch.bool, device=device), r, max_neighbors)
            offs = (torch.arange(num_b, device=device) * per).repeat_interleave(one.shape[1])
            src, dst = one[0].repeat(num_b) + offs, one[1].repeat(num_b) + offs
            if perm is not None:
                src, dst = perm[src], perm[dst]
            return torch.stack([src, dst])

    # Centre each scene: distances via the fast matmul form are then accurate to ~1e-8 m, and the
    # graph does not depend on where the scene sits. Padding sits far away (never within r).
    sums = torch.zeros(num_b, 3, dtype=p.dtype, device=device).index_add_(0, b_sorted, p)
    centred = p - (sums / counts[:, None].to(p.dtype)).index_select(0, b_sorted)
    padded = pos.new_full((num_b, n_max, 3), _FAR)
    padded[b_sorted, local] = centred
    valid = torch.zeros(num_b, n_max, dtype=torch.bool, device=device)
    valid[b_sorted, local] = True
    edges = _scene_graph(padded, valid, r, max_neighbors)
    src, dst = edges[0], edges[1]
    # _scene_graph numbers points b * n_max + local; map back to sorted global indices.
    sb, sl = src // n_max, src % n_max
    db, dl = dst // n_max, dst % n_max
    src = ptr[sb] + sl
    dst = ptr[db] + dl
    if perm is not None:
        src, dst = perm[src], perm[dst]
    return torch.stack([src, dst])


def _scene_graph(padded: torch.Tensor, valid: torch.Tensor, r: float, max_neighbors: int) -> torch.Tensor:
    """Edges over a padded (B, N, 3) block (padding far away), numbered b * N + local index."""
    num_b, n_max, _ = padded.shape
    device = padded.device
    k = min(max_neighbors, n_max - 1)
    chunk = max(1, min(n_max, _BLOCK_ELEMENTS // max(1, num_b * n_max)))
    srcs, dsts = [], []
    for q0 in range(0, n_max, chunk):
        q1 = min(n_max, q0 + chunk)
        d = torch.cdist(padded[:, q0:q1], padded)  # (B, c, N)
        d.masked_fill_(d >= r, float("inf"))
        rows = torch.arange(q0, q1, device=device)
        d[:, rows - q0, rows] = float("inf")  # no self loops
        vals, idx = torch.topk(d, k, dim=-1, largest=False, sorted=False)  # (B, c, k)
        keep = torch.isfinite(vals) & valid[:, q0:q1, None]
        bi, ri, _ = keep.nonzero(as_tuple=True)
        srcs.append(bi * n_max + idx[keep])
        dsts.append(bi * n_max + q0 + ri)
    return torch.stack([torch.cat(srcs), torch.cat(dsts)])
