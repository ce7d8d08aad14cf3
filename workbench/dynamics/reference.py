"""A slow, plainly written reference of the GNN's message passing, to check the fast one against.

``GaussianDynamics.forward`` keeps each node's neighbours in a dense (n, k) table, precomputes the
edge part of the messages once per plan and runs the messages in cache-sized chunks with a
recomputing backward. :class:`EdgeByEdgeDynamics` computes the same function the obvious way -- a
scatter-mean over the radius graph's edge list, the edge features' linear map applied at every
forward -- with the same weights. It is what the model computed before 2026-12-22; the tests compare
the two and ``benchmarks/bench_inner_loop.py`` times them.
"""

from __future__ import annotations

import torch
from torch import nn

from workbench.dynamics.graph import radius_graph
from workbench.dynamics.model import GaussianDynamics, edge_features
from workbench.perception.gaussians import Gaussians


class EdgeByEdgeDynamics(nn.Module):
    """``model``'s weights, its message passing written edge by edge (index_add over the edge list).

    Drop-in for the planner: ``edges(z, messages)`` builds the edge list (``messages`` is accepted
    and ignored: nothing is precomputed) and ``forward(z, u, edges)`` returns the next Gaussians.
    """

    def __init__(self, model: GaussianDynamics):
        super().__init__()
        self.model = model
        self.cfg = model.cfg

    def edges(self, z: Gaussians, messages: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        cfg = self.cfg
        src, dst = radius_graph(z.means, z.batch, cfg.radius, cfg.max_neighbors)
        return src, dst, edge_features(z.means, src, dst, cfg.radius)

    def forward(self, z: Gaussians, u: torch.Tensor, edges=None) -> Gaussians:
        m, cfg = self.model, self.cfg
        if u.dim() == 1:
            u = u[None]
        n = len(z)
        pf, gate = m.push_features(z.means, u.to(z.dtype).index_select(0, z.batch_vector()))
        q = m.enc_norm(m.encoder(torch.cat([m.node_features(z), pf], -1)))
        src, dst, feats = self.edges(z) if edges is None else edges
        ef = m.msg_edge(feats)
        deg = torch.zeros(n, dtype=q.dtype).index_add_(0, dst, torch.ones_like(dst, dtype=q.dtype))
        inv_deg = (1.0 / deg.clamp_min(1.0))[:, None]
        mh = cfg.message_hidden
        for s in range(cfg.message_passing_steps):
            msg = torch.nn.functional.silu(m.msg_node[s](q).index_select(0, src) + ef[:, s * mh:(s + 1) * mh])
            agg = q.new_zeros(n, mh).index_add_(0, dst, msg) * inv_deg
            q = m.norms[s](q + m.update[s](torch.cat([q, agg], -1)))
        return m.decode(z, q, pf, gate)
