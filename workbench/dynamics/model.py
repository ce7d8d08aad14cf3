"""The GNN visual dynamics model f(Z_t, u_t) -> Z_{t+1} over Gaussians (paper, "Learning a Visual
Dynamics Model").

Graph: one node per Gaussian, edges to the ``max_neighbors`` nearest Gaussians of the same scene
closer than ``radius`` (omega). The graph is rebuilt from the (detached) means at every step.

Node features. The paper's node features (c, sigma, R, g, s) plus the push u, encoded so that the
model is **equivariant to translations in the table plane**: no absolute x or y is ever fed. Per
node i with mean g_i = (x_i, y_i, z_i) and push u = (x0, y0, x1, y1), with e the unit push
direction, L the push length and n = (-e_y, e_x):

* appearance / shape (translation invariant): colour (3), opacity (1), the rotation matrix of r_i
  (9 entries; continuous and blind to the q / -q sign ambiguity), log(s_i / 5 mm) (3);
* height z_i / pos_scale (1), absolute: the table is at z = 0, so height is meaningful;
* push, relative to the node, all divided by ``pos_scale``:
  push start minus node (2), push end minus node (2), e (2), L (1),
  a = (g_i - start) . e (along the sweep), b = (g_i - start) . n (across it), a - L (3),
  a soft indicator inside_i that |b| < pusher_width / 2 (1), the "swept displacement"
  w = sigmoid(a / 3 mm) * relu(L - a) * inside_i, i.e. how far the pusher face would carry the
  node if it were a free particle (1), and w * e (2);
* the push gate k_i itself (1).

Why relative: the dynamics of a pile on a uniform table do not depend on where the pile is, so
feeding absolute x, y would only let the network overfit to the training workspace. Offsets to the
push ends and the along / across coordinates let it decide which nodes the pusher touches; w and
w * e give it, in one linear step, the kinematic answer "carried to the pusher's final face".
Height stays absolute (support from the table vs. from other cubes matters).

Locality. k_i is a smooth, compactly supported kernel of the node's distance to the swept
rectangle (a in [0, L], |b| <= pusher_width / 2): 1 within ``gate_margin``, then
(1 - t^2)^3 with t = (dist - gate_margin) / gate_width, and exactly 0 (with zero derivative)
beyond ``gate_margin + gate_width``. All push features are multiplied by k_i, and the predicted
motion (translation and rotation) of node i is multiplied by k_i as well. Hence a push whose
sweep stays more than margin + width (8 cm by default) away from every Gaussian predicts exactly
no motion and has exactly zero gradient, and "far nodes do not move" needs no learning.

Edges carry (g_j - g_i) / radius and |g_j - g_i| / radius (translation invariant).

Network: f_enc (MLP) -> Gamma rounds of mean-aggregation message passing
q_i <- LN(q_i + f_msg([q_i, mean_{j in N(i)} m(q_j, g_j - g_i)])), with a one-hidden-layer
message m(q_j, e_ij) = SiLU(A q_j + C e_ij) of width ``message_hidden`` (its output layer is folded
into f_msg: mean and a linear map commute), so per edge there is only a gather, an add and an
activation. The messages sit in a dense (n, k) table of neighbour slots (k = the largest degree,
empty slots give exactly 0), so the mean is a sum over slots instead of a scatter over edges, computed
in cache-sized chunks of nodes whose backward recomputes the block (:class:`_MeanMessages`); the
planner also precomputes the edge part C e_ij once per plan (:meth:`GaussianDynamics.edges` with
``messages``) -> f_dec (MLP) plus a linear skip from the push features -> (dg, da) per node.
Delta g = k_i * delta_scale * dg (metres; the network predicts in cm-ish units);
Delta r = normalise(1, k_i * rot_scale * da / 2), a unit quaternion near identity (first-order
exponential map of the axis-angle vector). g' = g + Delta g, r' = normalise(Delta r * r);
colour, opacity and scale are carried over.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from workbench.dynamics.config import ModelConfig
from workbench.dynamics.graph import radius_graph
from workbench.perception.gaussians import Gaussians, quat_multiply, quat_to_matrix

NODE_DIM = 16  # colour 3, opacity 1, rotation 9, log-scale 3
PUSH_DIM = 16  # start 2, end 2, dir 2, length 1, along/across/along-L 3, inside 1, w 1, w*e 2, gate 1, z 1
EDGE_DIM = 4
SCALE_REF = 0.005  # metres; log-scale features are log(s / SCALE_REF)
SOFT_STEP = 0.003  # metres; softness of the sweep's start edge and side edges


_EMPTY_SLOT = -1.0e4  # the message input A q of an empty neighbour slot: SiLU of it is exactly 0


class EdgeGraph(NamedTuple):
    """A radius graph of Gaussians for :class:`GaussianDynamics` (see :meth:`GaussianDynamics.edges`),
    as a table of neighbour slots: ``nbr`` (n, k) the neighbour j of each target i's slot (k = the
    largest degree; n in empty slots), ``feats`` (n, k, EDGE_DIM) the slot's edge features (0 in
    empty slots), ``inv_deg`` (n, 1) 1 / degree (1 for isolated nodes); ``edge_messages`` the
    precomputed edge part of each round's messages, :meth:`GaussianDynamics.edge_messages` (frozen
    weights only), or None.
    """

    nbr: torch.Tensor
    feats: torch.Tensor
    inv_deg: torch.Tensor
    edge_messages: tuple[torch.Tensor, ...] | None


def edge_features(means: torch.Tensor, src: torch.Tensor, dst: torch.Tensor, radius: float) -> torch.Tensor:
    """(E, EDGE_DIM) features of the edges src -> dst: (g_j - g_i) / radius and its norm."""
    # index_select (backward: index_add) is much faster on CPU than tensor[idx] (index_put)
    rel = (means.index_select(0, src) - means.index_select(0, dst)) / radius
    return torch.cat([rel, rel.norm(dim=-1, keepdim=True)], -1)


_CHUNK_BYTES = 256 * 1024  # the (nodes, k, m) block of messages one chunk of _MeanMessages works on


def _chunk_nodes(a: torch.Tensor, k: int) -> int:
    """Nodes per chunk of :class:`_MeanMessages`: a cache-sized block on the CPU; on an accelerator
    one chunk (its kernels are launched per chunk, and its memory is not the bottleneck)."""
    if a.device.type != "cpu":
        return max(1, a.shape[0])
    return max(1, _CHUNK_BYTES // max(1, k * a.shape[1] * a.element_size()))


class _MeanMessages(torch.autograd.Function):
    """agg_i = inv_deg_i * sum over slots s of SiLU(a[nbr[i, s]] + ef[i, s]): a (n + 1, m) (row n: the
    empty slots' input), ef (n, k, m), nbr (n, k), inv_deg (n, 1) -> (n, m).

    The same arithmetic as ``silu(a[nbr] + ef).sum(1) * inv_deg`` under autograd (bit for bit), but
    over chunks of nodes whose (chunk, k, m) block stays in cache, and the backward recomputes the
    block instead of keeping the whole (n, k, m) pre-activation: on CPU these edge-sized passes are
    bound by memory traffic, not arithmetic."""

    @staticmethod
    def forward(ctx, a, ef, nbr, inv_deg):
        n, k = nbr.shape
        m = a.shape[1]
        step = _chunk_nodes(a, k)
        out = a.new_empty(n, m)
        for c0 in range(0, n, step):
            c1 = min(n, c0 + step)
            pre = a.index_select(0, nbr[c0:c1].reshape(-1)).view(c1 - c0, k, m)
            pre += ef[c0:c1]
            torch.sum(torch.nn.functional.silu(pre, inplace=True), 1, out=out[c0:c1])
        out *= inv_deg
        ctx.save_for_backward(a, ef, nbr, inv_deg)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        a, ef, nbr, inv_deg = ctx.saved_tensors
        n, k = nbr.shape
        m = a.shape[1]
        need_a, need_ef = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        gs = grad_out * inv_deg
        grad_a = torch.zeros_like(a) if need_a else None
        grad_ef = ef.new_empty(n, k, m) if need_ef else None
        if need_a or need_ef:
            step = _chunk_nodes(a, k)
            for c0 in range(0, n, step):
                c1 = min(n, c0 + step)
                idx = nbr[c0:c1].reshape(-1)
                pre = a.index_select(0, idx).view(c1 - c0, k, m)
                pre += ef[c0:c1]
                d = torch.ops.aten.silu_backward(gs[c0:c1, None, :].expand(-1, k, -1), pre)
                if need_a:
                    grad_a.index_add_(0, idx, d.view(-1, m))
                if need_ef:
                    grad_ef[c0:c1] = d
        return grad_a, grad_ef, None, None


def _mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.SiLU(), nn.Linear(h, o))


def push_gate(dist: torch.Tensor, margin: float, width: float) -> torch.Tensor:
    """1 for dist <= margin, (1 - t^2)^3 in between, exactly 0 for dist >= margin + width (C1)."""
    t = ((dist - margin) / width).clamp(0.0, 1.0)
    return (1.0 - t * t) ** 3


class GaussianDynamics(nn.Module):
    """f(Z_t, u_t): predicts per-Gaussian translation and rotation. See the module docstring."""

    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        cfg = cfg or ModelConfig()
        self.cfg = cfg
        h = cfg.hidden
        self.encoder = _mlp(NODE_DIM + PUSH_DIM, h, h)
        self.enc_norm = nn.LayerNorm(h) if cfg.layer_norm else nn.Identity()
        steps, m = cfg.message_passing_steps, cfg.message_hidden
        self.msg_node = nn.ModuleList([nn.Linear(h, m) for _ in range(steps)])
        self.msg_edge = nn.Linear(EDGE_DIM, m * steps, bias=False) if steps else None
        self.update = nn.ModuleList([_mlp(h + m, h, h) for _ in range(steps)])
        self.norms = nn.ModuleList(
            [nn.LayerNorm(h) if cfg.layer_norm else nn.Identity() for _ in range(cfg.message_passing_steps)]
        )
        self.decoder = _mlp(h, h, 6)
        self.skip = nn.Linear(PUSH_DIM, 6)
        with torch.no_grad():
            self.decoder[-1].weight.mul_(0.1)
            self.decoder[-1].bias.zero_()
            self.skip.weight.zero_()
            self.skip.bias.zero_()

    # ------------------------------------------------------------------ features
    def push_features(self, means: torch.Tensor, u_node: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, PUSH_DIM) gated push features and the gate (N,). ``u_node`` is (N, 4)."""
        cfg = self.cfg
        s = 1.0 / cfg.pos_scale
        start, end = u_node[:, 0:2], u_node[:, 2:4]
        d = end - start
        length = torch.sqrt((d * d).sum(-1) + 1e-12)
        e = d / length[:, None]
        n = torch.stack([-e[:, 1], e[:, 0]], -1)
        rel = means[:, 0:2] - start
        along = (rel * e).sum(-1)
        across = (rel * n).sum(-1)
        half = 0.5 * cfg.pusher_width
        da = torch.relu(-along) + torch.relu(along - length)
        dc = torch.relu(across.abs() - half)
        dist = torch.sqrt(da * da + dc * dc + 1e-12)
        gate = push_gate(dist, cfg.gate_margin, cfg.gate_width)
        inside = torch.sigmoid((half - across.abs()) / SOFT_STEP)
        w = torch.sigmoid(along / SOFT_STEP) * torch.relu(length - along) * inside
        feats = torch.cat(
            [
                (start - means[:, 0:2]) * s,
                (end - means[:, 0:2]) * s,
                e,
                (length * s)[:, None],
                (along * s)[:, None],
                (across * s)[:, None],
                ((along - length) * s)[:, None],
                (w * s)[:, None],
                e * (w * s)[:, None],
                inside[:, None],
            ],
            dim=-1,
        )
        feats = feats * gate[:, None]
        z = (means[:, 2:3] * s)
        return torch.cat([feats, gate[:, None], z], -1), gate

    def node_features(self, z: Gaussians) -> torch.Tensor:
        rot = quat_to_matrix(z.quats).reshape(-1, 9)
        logs = torch.log(z.scales.clamp_min(1e-6) / SCALE_REF)
        return torch.cat([z.colors, z.opacities[:, None], rot, logs], -1)

    # ------------------------------------------------------------------ forward
    def edges(self, z: Gaussians, messages: bool = False) -> EdgeGraph:
        """The radius graph of z with its edge features and neighbour table (:class:`EdgeGraph`).
        It depends on z's means only, so a caller that steps the same state under many pushes (the
        planner's K candidates over N iterations) can build it once and pass it to :meth:`forward`.
        ``messages``: also store the edge part of every round's messages, C e_ij -- fixed by the
        weights, so only for a caller that keeps them frozen while it uses the graph (the planner)."""
        cfg = self.cfg
        edges = radius_graph(z.means, z.batch, cfg.radius, cfg.max_neighbors)
        src, dst = edges[0], edges[1]
        feats = edge_features(z.means, src, dst, cfg.radius)
        n = len(z)
        deg = torch.bincount(dst, minlength=n)
        k = int(deg.max()) if len(dst) else 0
        order = torch.argsort(dst, stable=True)  # radius_graph lists each target's edges together already
        src, dst, feats = src[order], dst[order], feats[order]
        slot = torch.arange(len(dst), device=dst.device) - (torch.cumsum(deg, 0) - deg)[dst]
        nbr = torch.full((n, k), n, dtype=torch.long, device=dst.device)
        nbr[dst, slot] = src
        slot_feats = feats.new_zeros(n, k, EDGE_DIM).index_put((dst, slot), feats)
        inv_deg = (1.0 / deg.clamp_min(1).to(z.dtype))[:, None]
        g = EdgeGraph(nbr, slot_feats, inv_deg, None)
        if messages and cfg.message_passing_steps > 0:
            with torch.no_grad():
                g = g._replace(edge_messages=self.edge_messages(g))
        return g

    def edge_messages(self, g: EdgeGraph) -> tuple[torch.Tensor, ...]:
        """Per round s, (n, k, message_hidden): C_s e_ij at each target's neighbour slots (0 in
        empty slots: their features are 0 and ``msg_edge`` has no bias). One linear map per round on
        its rows of ``msg_edge``'s weight, so that each round's block is contiguous and training's
        backward never pads a round's gradient to all rounds."""
        m = self.cfg.message_hidden
        w = self.msg_edge.weight  # (steps * m, EDGE_DIM)
        return tuple(torch.nn.functional.linear(g.feats, w[s * m:(s + 1) * m])
                     for s in range(self.cfg.message_passing_steps))

    def forward(self, z: Gaussians, u: torch.Tensor,
                edges: EdgeGraph | None = None) -> Gaussians:
        """One step. ``u`` is (num_scenes, 4) (or (4,) for a single scene); returns Z_{t+1}.
        ``edges``: :meth:`edges` of this very z, if already built."""
        cfg = self.cfg
        if u.dim() == 1:
            u = u[None]
        if u.shape != (z.num_scenes, 4):
            raise ValueError(f"u has shape {tuple(u.shape)}, expected ({z.num_scenes}, 4)")
        n = len(z)
        if n == 0:
            return z.clone()
        u = u.to(dtype=z.dtype, device=z.device)
        batch = z.batch_vector()
        means = z.means
        pf, gate = self.push_features(means, u.index_select(0, batch))
        x = torch.cat([self.node_features(z), pf], -1)
        q = self.enc_norm(self.encoder(x))

        if cfg.message_passing_steps > 0:
            g = self.edges(z) if edges is None else edges
            em = g.edge_messages if g.edge_messages is not None else self.edge_messages(g)
            m = cfg.message_hidden
            empty = q.new_full((1, m), _EMPTY_SLOT)
            for s in range(cfg.message_passing_steps):
                # mean over each target's neighbour slots of SiLU(A q_j + C e_ij) (an empty slot
                # reads the extra row n, whose large negative A q makes its SiLU exactly 0)
                a = torch.cat([self.msg_node[s](q), empty])
                agg = _MeanMessages.apply(a, em[s], g.nbr, g.inv_deg)
                q = self.norms[s](q + self.update[s](torch.cat([q, agg], -1)))

        return self.decode(z, q, pf, gate)

    def decode(self, z: Gaussians, q: torch.Tensor, pf: torch.Tensor, gate: torch.Tensor) -> Gaussians:
        """Z_{t+1} from the node states q after message passing, the gated push features pf and
        the gate: the decoder plus the linear skip, scaled by the gate, applied to z."""
        cfg = self.cfg
        out = self.decoder(q) + self.skip(pf)
        dg = out[:, 0:3] * (cfg.delta_scale * gate[:, None])
        da = out[:, 3:6] * (cfg.rot_scale * gate[:, None])
        dq = torch.cat([torch.ones_like(da[:, :1]), 0.5 * da], -1)
        dq = dq / dq.norm(dim=-1, keepdim=True)
        r = quat_multiply(dq, z.quats)
        r = r / r.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return z.replace(means=z.means + dg, quats=r)

    def rollout(self, z: Gaussians, us: torch.Tensor) -> list[Gaussians]:
        """Open-loop rollout: ``us`` (num_scenes, T, 4) (or (T, 4) for one scene); returns the T
        predicted states Z_1 .. Z_T (Z_0 = ``z`` is not included)."""
        if us.dim() == 2:
            us = us[None]
        out = []
        for t in range(us.shape[1]):
            z = self(z, us[:, t])
            out.append(z)
        return out
