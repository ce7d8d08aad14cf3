"""Tests of the GNN dynamics: radius graph, Chamfer losses, model symmetries and locality, training."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from workbench.dynamics.config import ModelConfig, TrainConfig
from workbench.dynamics.dataset import GSDataset
from workbench.dynamics.graph import radius_graph
from workbench.dynamics.loss import gaussian_chamfer, gaussian_chamfer_per_scene, position_chamfer
from workbench.dynamics.model import GaussianDynamics
from workbench.dynamics.reference import EdgeByEdgeDynamics
from workbench.errors import DataError
from workbench.perception.gaussians import Gaussians

PILE_LO = torch.tensor([0.46, -0.04, 0.0])
PILE_SIZE = torch.tensor([0.08, 0.08, 0.02])


def random_scene(n: int, gen: torch.Generator, lo=PILE_LO, size=PILE_SIZE) -> Gaussians:
    means = torch.rand(n, 3, generator=gen) * size + lo
    q = torch.randn(n, 4, generator=gen)
    q = q / q.norm(dim=-1, keepdim=True)
    scales = torch.rand(n, 3, generator=gen) * 0.004 + 0.001
    return Gaussians(means, q, scales, torch.rand(n, generator=gen), torch.rand(n, 3, generator=gen))


def model(seed: int = 0, **kw) -> GaussianDynamics:
    torch.manual_seed(seed)
    return GaussianDynamics(ModelConfig(**kw)).eval()


THROUGH = torch.tensor([0.42, 0.0, 0.53, 0.01])  # sweeps through the pile


# ---------------------------------------------------------------------------- graph


def brute_force_graph(pos: torch.Tensor, batch: torch.Tensor, r: float, k: int) -> set[tuple[int, int]]:
    p = pos.double()
    edges = set()
    for i in range(len(p)):
        d = (p - p[i]).norm(dim=-1)
        cand = [(float(d[j]), j) for j in range(len(p)) if j != i and batch[j] == batch[i] and d[j] < r]
        for _, j in sorted(cand)[:k]:
            edges.add((j, i))
    return edges


@pytest.mark.parametrize("k", [4, 100])
def test_radius_graph_matches_brute_force(k):
    gen = torch.Generator().manual_seed(1)
    scenes = [random_scene(n, gen).means for n in (60, 1, 35, 80)]
    pos = torch.cat(scenes)
    batch = torch.cat([torch.full((len(s),), i) for i, s in enumerate(scenes)])
    perm = torch.randperm(len(pos), generator=gen)  # non-contiguous batch vector
    pos, batch = pos[perm], batch[perm]
    e = radius_graph(pos, batch, 0.02, k)
    got = {(int(a), int(b)) for a, b in e.t()}
    assert len(got) == e.shape[1], "duplicate edges"
    assert got == brute_force_graph(pos, batch, 0.02, k)
    assert all(a != b for a, b in got)


def test_radius_graph_identical_scenes_and_edge_cases():
    gen = torch.Generator().manual_seed(2)
    z = random_scene(50, gen)
    zk = z.repeat(3)  # identical scenes take a shortcut
    e = radius_graph(zk.means, zk.batch, 0.02, 8)
    assert {(int(a), int(b)) for a, b in e.t()} == brute_force_graph(zk.means, zk.batch, 0.02, 8)
    assert radius_graph(z.means[:1], None, 0.02, 8).shape == (2, 0)
    assert radius_graph(z.means[:0], None, 0.02, 8).shape == (2, 0)
    far = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    assert radius_graph(far, None, 0.02, 8).shape == (2, 0)


# ---------------------------------------------------------------------------- loss


def test_gaussians_reject_inconsistent_batches():
    """A batch vector that names scenes outside 0..num_scenes-1 (or is not integer, or is missing for
    several scenes) is refused where the Gaussians are made, not deep inside a scatter."""
    gen = torch.Generator().manual_seed(5)
    a, b = random_scene(4, gen), random_scene(3, gen)
    z = Gaussians.collate([a, b])
    assert z.num_scenes == 2 and z.replace(num_scenes=3).num_scenes == 3  # an empty trailing scene is allowed
    cases = {"outside 0..1": dict(num_scenes=2, batch=torch.tensor([0, 0, 0, 0, 1, 1, 2])),
             "outside 0..1 ": dict(num_scenes=2, batch=torch.tensor([0, 0, 0, 0, 1, 1, -1])),
             "integer scene indices": dict(num_scenes=2, batch=z.batch.float()),
             "need a batch vector": dict(num_scenes=2, batch=None),
             "at least 1": dict(num_scenes=0)}
    for msg, kw in cases.items():
        with pytest.raises(ValueError, match=msg.strip()):
            z.replace(**kw)


def test_chamfer_zero_for_identical_and_symmetric():
    gen = torch.Generator().manual_seed(3)
    a, b = random_scene(40, gen), random_scene(55, gen)
    assert float(gaussian_chamfer(a, a, 0.5)) == pytest.approx(0.0, abs=1e-7)
    flipped = a.replace(quats=-a.quats)  # q and -q are the same rotation
    assert float(gaussian_chamfer(a, flipped, 0.5)) == pytest.approx(0.0, abs=1e-7)
    assert float(gaussian_chamfer(a, b, 0.5)) == pytest.approx(float(gaussian_chamfer(b, a, 0.5)), rel=1e-6)
    assert float(gaussian_chamfer(a, b, 0.5)) > float(gaussian_chamfer(a, b, 0.0)) > 0
    # against the full (N, M) cost matrix, minimised both ways: L = |g - g'| + lambda (1 - |<q, q'>|)
    c = torch.cdist(a.means, b.means) + 0.5 * (1 - (a.quats @ b.quats.T).abs())
    brute = c.min(1).values.mean() + c.min(0).values.mean()
    assert float(gaussian_chamfer(a, b, 0.5)) == pytest.approx(float(brute), rel=1e-5)
    assert float(position_chamfer(a.means, b.means)) == pytest.approx(float(position_chamfer(b.means, a.means)))
    pa = torch.zeros(1, 3)
    pb = torch.tensor([[1.0, 0, 0], [2.0, 0, 0]])
    assert float(position_chamfer(pa, pb)) == pytest.approx(1.0 + 1.5)


def test_chamfer_batched_is_mean_of_scenes_and_differentiable():
    gen = torch.Generator().manual_seed(4)
    preds = [random_scene(n, gen) for n in (20, 30, 25)]
    targets = [random_scene(n, gen) for n in (22, 18, 25)]
    singles = torch.stack([gaussian_chamfer(p, t, 0.1) for p, t in zip(preds, targets)])
    pb, tb = Gaussians.collate(preds), Gaussians.collate(targets)
    assert torch.allclose(gaussian_chamfer_per_scene(pb, tb, 0.1), singles, atol=1e-6)
    means = pb.means.clone().requires_grad_()
    loss = gaussian_chamfer(pb.replace(means=means), tb, 0.1)
    loss.backward()
    assert torch.isfinite(means.grad).all() and means.grad.abs().sum() > 0
    same = gaussian_chamfer(pb.replace(means=means), pb.detach(), 0.1)
    (g,) = torch.autograd.grad(same, means)
    assert torch.isfinite(g).all()


# ---------------------------------------------------------------------------- model


def test_rotations_stay_unit_and_appearance_is_carried():
    gen = torch.Generator().manual_seed(5)
    z = random_scene(120, gen)
    m = model()
    with torch.no_grad():
        for p in m.decoder[-1].parameters():  # make rotations non-trivial
            p.normal_(0, 1.0)
        outs = m.rollout(z, torch.stack([THROUGH, THROUGH + 0.01, THROUGH - 0.01]))
    assert len(outs) == 3
    for o in outs:
        assert torch.allclose(o.quats.norm(dim=-1), torch.ones(len(o)), atol=1e-6)
        assert torch.equal(o.colors, z.colors) and torch.equal(o.scales, z.scales)
        assert torch.equal(o.opacities, z.opacities)
    assert not torch.allclose(outs[0].quats.abs(), z.quats.abs(), atol=1e-4)


def test_translation_in_table_plane_is_equivariant():
    gen = torch.Generator().manual_seed(6)
    z = random_scene(200, gen)
    m = model()
    shift = torch.tensor([0.071, -0.043, 0.0])
    z2 = z.replace(means=z.means + shift)
    u2 = THROUGH + shift[[0, 1, 0, 1]]
    with torch.no_grad():
        a = m(z, THROUGH)
        b = m(z2, u2)
    assert (a.means - z.means).abs().max() > 1e-4  # the push does move things
    assert torch.allclose(b.means, a.means + shift, atol=1e-5)
    assert torch.allclose(b.quats, a.quats, atol=1e-5)


def test_push_gradient_is_local():
    gen = torch.Generator().manual_seed(7)
    z = random_scene(150, gen)
    m = model()
    u = THROUGH.clone().requires_grad_()
    (g,) = torch.autograd.grad(m(z, u).means.sum(), u)
    assert g.abs().max() > 1e-3
    # Pusher covers y in [0.15, 0.25]: every Gaussian (y <= 0.04) is more than 10 cm from the sweep.
    far = torch.tensor([0.40, 0.20, 0.60, 0.20], requires_grad=True)
    out = m(z, far)
    (g_far,) = torch.autograd.grad(out.means.sum() + out.quats.sum(), far)
    assert torch.equal(g_far, torch.zeros(4))
    assert torch.equal(out.means, z.means)


def test_batched_forward_equals_single_forwards():
    gen = torch.Generator().manual_seed(8)
    scenes = [random_scene(n, gen) for n in (90, 60, 120, 75)]
    us = torch.stack([THROUGH, THROUGH + 0.01, torch.tensor([0.55, 0.05, 0.47, -0.02]), THROUGH - 0.005])
    m = model()
    with torch.no_grad():
        batched = m(Gaussians.collate(scenes), us).split()
        for s, u, b in zip(scenes, us, batched):
            single = m(s, u)
            assert torch.allclose(single.means, b.means, atol=1e-6)
            assert torch.allclose(single.quats, b.quats, atol=1e-6)
        # the planner's K candidates of one scene
        rep = m(scenes[0].repeat(4), us).split()
        for u, b in zip(us, rep):
            assert torch.allclose(m(scenes[0], u).means, b.means, atol=1e-6)
    with pytest.raises(ValueError):
        m(Gaussians.collate(scenes), us[:2])


def test_dense_neighbour_table_matches_edge_by_edge_message_passing():
    """The forward's dense (n, k) neighbour table (empty slots for nodes of fewer neighbours,
    isolated nodes, several scenes) gives the edge-by-edge scatter-mean's result; the graph with
    the precomputed edge messages (the planner's, frozen weights) gives the plain forward's result
    and gradient bit for bit."""
    gen = torch.Generator().manual_seed(21)
    scenes = [random_scene(70, gen), random_scene(40, gen, size=torch.tensor([0.2, 0.2, 0.02])),
              random_scene(3, gen, lo=torch.tensor([0.3, 0.1, 0.0]), size=torch.tensor([0.1, 0.1, 0.01]))]
    z = Gaussians.collate(scenes)
    us = torch.stack([THROUGH, torch.tensor([0.55, 0.05, 0.47, -0.02]), torch.tensor([0.28, 0.12, 0.36, 0.16])])
    m = model(seed=3)
    g = m.edges(z)
    deg = (g.nbr < len(z)).sum(1)  # empty slots point at row n
    assert deg.max() == g.nbr.shape[1] and (deg < deg.max()).any() and (deg == 0).any()  # empty slots, isolated nodes
    with torch.no_grad():
        ref = EdgeByEdgeDynamics(m)(z, us)
        out = m(z, us)
        assert torch.allclose(out.means, ref.means, atol=1e-6) and torch.allclose(out.quats, ref.quats, atol=1e-6)
    # the hand-written backward of the messages against autograd through the edge-by-edge reference:
    # the gradients of the pushes and of every weight
    grads = []
    for net in (m, EdgeByEdgeDynamics(m)):
        m.zero_grad(set_to_none=True)
        u = us.clone().requires_grad_(True)
        out = net(z, u)
        ((out.means * torch.linspace(-1, 1, 3)).sum() + out.quats[:, 1].sum()).backward()
        grads.append([u.grad] + [p.grad.clone() for p in m.parameters()])
    for a, b in zip(*grads):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6)
    assert grads[0][0].abs().sum() > 0 and m.msg_edge.weight.grad.abs().sum() > 0
    for p in m.parameters():
        p.requires_grad_(False)
    prepared = m.edges(z, messages=True)
    assert prepared.edge_messages is not None and g.edge_messages is None
    results = []
    for edges in (None, g, prepared):
        u = us.clone().requires_grad_(True)
        out = m(z, u, edges=edges)
        (grad,) = torch.autograd.grad((out.means * torch.linspace(-1, 1, 3)).sum() + out.quats[:, 1].sum(), u)
        results.append((out.means, out.quats, grad))
    for other in results[1:]:
        assert all(torch.equal(a, b) for a, b in zip(results[0], other))
    assert results[0][2].abs().sum() > 0


def test_chunked_messages_equal_one_block(monkeypatch):
    """_MeanMessages over many small chunks of nodes gives the one-block result and gradients bit for
    bit (the edge part with and without a gradient: the planner's and training's cases)."""
    import workbench.dynamics.model as model_module

    gen = torch.Generator().manual_seed(22)
    z = Gaussians.collate([random_scene(90, gen), random_scene(50, gen)])
    u = torch.stack([THROUGH, torch.tensor([0.55, 0.05, 0.47, -0.02])])
    m = model(seed=4)

    def run():
        m.zero_grad(set_to_none=True)
        uu = u.clone().requires_grad_(True)
        out = m(z, uu)
        (out.means.sum() + out.quats[:, 2].sum()).backward()
        return out.means.detach(), uu.grad, m.msg_edge.weight.grad.clone(), m.msg_node[0].weight.grad.clone()

    monkeypatch.setattr(model_module, "_CHUNK_BYTES", 1 << 30)
    whole = run()  # 140 nodes in one chunk
    monkeypatch.setattr(model_module, "_CHUNK_BYTES", 7 * m.cfg.max_neighbors * m.cfg.message_hidden * 4)
    assert model_module._chunk_nodes(torch.zeros(141, m.cfg.message_hidden), m.cfg.max_neighbors) == 7
    chunked = run()
    assert all(torch.equal(a, b) for a, b in zip(whole, chunked))
    assert whole[2].abs().sum() > 0


def test_gradient_reaches_every_candidate_push():
    gen = torch.Generator().manual_seed(9)
    z = random_scene(80, gen)
    m = model()
    us = torch.stack([THROUGH, THROUGH + 0.005]).requires_grad_()
    traj = m.rollout(z.repeat(2), us[:, None].expand(2, 2, 4))
    (g,) = torch.autograd.grad(traj[-1].means.sum(), us)
    assert torch.isfinite(g).all() and (g.abs().sum(dim=1) > 0).all()


# ---------------------------------------------------------------------------- data + training


def make_synthetic_dgs(root: Path, episodes: int = 30, pushes: int = 4, cubes: int = 20, per_cube: int = 4,
                       seed: int = 0, carry: bool = False, quats: bool = True) -> Path:
    """A tiny D_GS: cubes of 4 Gaussians in a pile; a push translates every cube whose centre lies
    in the swept rectangle (10 cm pusher) by the push vector (``carry``: to the pusher's final
    face instead, as a real pusher would). ``quats`` also writes the particles' (identity)
    orientations, which ``train.target = "particles"`` needs."""
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    names = []
    for e in range(episodes):
        name = f"episode_{e:05d}"
        names.append(name)
        d = root / name
        d.mkdir()
        centres = np.stack([rng.uniform(0.46, 0.54, cubes), rng.uniform(-0.04, 0.04, cubes), np.full(cubes, 0.005)], 1)
        offs = rng.uniform(-0.004, 0.004, (cubes, per_cube, 3))
        n = cubes * per_cube
        q = rng.normal(size=(n, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        rest = [torch.tensor(x, dtype=torch.float32) for x in
                (q, rng.uniform(0.002, 0.004, (n, 3)), rng.uniform(0.5, 1.0, n), rng.uniform(0, 1, (n, 3)))]

        def save(t: int) -> None:
            m = torch.tensor((centres[:, None, :] + offs).reshape(-1, 3), dtype=torch.float32)
            Gaussians(m, *rest).save(d / f"z_{t:03d}.safetensors")

        us, parts = [], [centres.copy()]
        save(0)
        for t in range(pushes):
            ang = rng.uniform(0, 2 * math.pi)
            e_dir = np.array([math.cos(ang), math.sin(ang)])
            start = centres[:, :2].mean(0) - e_dir * rng.uniform(0.05, 0.08) + rng.normal(0, 0.02, 2)
            length = rng.uniform(0.04, 0.10)
            rel = centres[:, :2] - start
            along, across = rel @ e_dir, rel @ np.array([-e_dir[1], e_dir[0]])
            inside = (along >= 0) & (along <= length) & (np.abs(across) <= 0.05)
            if carry:
                centres[inside, :2] += e_dir * (length - along[inside] + 0.005)[:, None]
            else:
                centres[inside, :2] += e_dir * length
            us.append([*start, *(start + e_dir * length)])
            parts.append(centres.copy())
            save(t + 1)
        (d / "episode.json").write_text(json.dumps({"pushes": us, "num_frames": pushes + 1}))
        np.save(d / "particles.npy", np.stack(parts).astype(np.float32))
        if quats:  # the synthetic cubes only translate
            np.save(d / "particle_quats.npy", np.tile(np.float32([1, 0, 0, 0]), (pushes + 1, cubes, 1)))
    (root / "manifest.json").write_text(json.dumps({"episodes": names, "source": "synthetic"}))
    return root


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> Path:
    return make_synthetic_dgs(tmp_path_factory.mktemp("dgs") / "gs", carry=True)




def test_training_beats_no_motion_baseline(synthetic, tmp_path, one_thread):
    from workbench.dynamics.train import load_checkpoint, train

    seen = []
    cfg = TrainConfig(epochs=12, lr=3e-3, batch_size=16, progress=False, eval_horizons=[1, 3])
    res = train(synthetic, tmp_path / "run", ModelConfig(), cfg, on_metrics=lambda s, m: seen.append((s, m)))
    assert res["epoch"] == 12
    assert res["val/chamfer_h1"] < 0.7 * res["val/baseline_h1"], res
    assert res["val/chamfer_h3"] < res["val/baseline_h3"], res
    assert res["val/particles_h1"] < res["val/particles_baseline_h1"], res
    assert any("train/loss" in m for _, m in seen) and any("val/chamfer_h1" in m for _, m in seen)
    m, meta = load_checkpoint(tmp_path / "run")
    assert meta["epoch"] == 12 and meta["data"]["manifest_sha256"]
    assert meta["code"]["dynamics_source_sha256"]
    assert (tmp_path / "run" / "checkpoints" / "best.safetensors").exists()
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["final"]["epoch"] == 12


def _random_rotation_quat(gen: torch.Generator, n: int) -> torch.Tensor:
    q = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    return q / q.norm(dim=-1, keepdim=True)


def test_carried_targets_follow_each_particle_rigidly():
    from workbench.dynamics.dataset import carried_targets
    from workbench.perception.gaussians import quat_multiply, quat_to_matrix

    gen = torch.Generator().manual_seed(3)
    centres = torch.tensor([[0.50, 0.00, 0.005], [0.53, 0.01, 0.005], [0.47, -0.02, 0.005]], dtype=torch.float64)
    q_t = _random_rotation_quat(gen, 3)
    # two Gaussians per particle, within 4 mm of its centre, and one stray 5 cm away from all
    offs = (torch.rand(6, 3, generator=gen, dtype=torch.float64) - 0.5) * 0.008
    owner = torch.tensor([0, 0, 1, 1, 2, 2])
    means = torch.cat([centres[owner] + offs, torch.tensor([[0.50, 0.08, 0.0]], dtype=torch.float64)])
    gq = _random_rotation_quat(gen, 7)
    z = Gaussians(means, gq, torch.full((7, 3), 0.003, dtype=torch.float64), torch.ones(7, dtype=torch.float64),
                  torch.zeros(7, 3, dtype=torch.float64))
    # frame k: each particle moved and turned by its own rigid motion
    dq = _random_rotation_quat(gen, 3)
    q_k = quat_multiply(dq, q_t)
    c_k = centres + torch.tensor([[0.02, 0.0, 0.0], [0.0, -0.01, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    out = carried_targets(z, centres, q_t, c_k, q_k, max_dist=0.012)
    assert out.valid.tolist() == [True] * 6 + [False]
    expect = c_k[owner] + (quat_to_matrix(dq)[owner] @ offs[..., None])[..., 0]
    assert torch.allclose(out.means[:6], expect, atol=1e-12)
    # a Gaussian's own rotation turns with its particle (q and -q are the same rotation)
    expect_q = quat_multiply(dq[owner], gq[:6])
    assert torch.allclose((out.quats[:6] * expect_q).sum(-1).abs(), torch.ones(6, dtype=torch.float64), atol=1e-12)
    # a particle that does not move carries its Gaussians nowhere
    same = carried_targets(z, centres, q_t, centres, q_t, max_dist=0.012)
    assert torch.allclose(same.means, means, atol=1e-12)


def test_carried_loss_is_zero_at_the_target_and_ignores_invalid_rows():
    from workbench.dynamics.loss import carried_loss_per_scene

    gen = torch.Generator().manual_seed(4)
    z = Gaussians.collate([random_scene(5, gen), random_scene(4, gen)])
    valid = torch.ones(9, dtype=torch.bool)
    zero = carried_loss_per_scene(z, z.means, z.quats, valid, rot_weight=0.1)
    assert torch.allclose(zero, torch.zeros(2), atol=1e-6)
    means = z.means.clone()
    means[0, 0] += 0.01                      # scene 0, valid: 1 cm error over 5 rows
    means[6, 1] += 1.0                       # scene 1, marked invalid below: ignored
    valid[6] = False
    loss = carried_loss_per_scene(z, means, z.quats, valid, rot_weight=0.1)
    assert torch.allclose(loss, torch.tensor([0.002, 0.0]), atol=1e-6)
    # -q is the same rotation as q
    assert torch.allclose(carried_loss_per_scene(z, z.means, -z.quats, valid, 0.1), torch.zeros(2), atol=1e-6)


@pytest.mark.parametrize("target", ["particles", "both"])
def test_training_on_particle_carried_targets(synthetic, tmp_path, one_thread, target):
    from workbench.dynamics.train import load_checkpoint, train

    cfg = TrainConfig(epochs=12, lr=3e-3, batch_size=16, progress=False, eval_horizons=[1], target=target)
    res = train(synthetic, tmp_path / "run", ModelConfig(), cfg)
    assert res["val/carried_h1"] < 0.5 * res["val/carried_baseline_h1"], res
    assert res["val/chamfer_h1"] < 0.7 * res["val/baseline_h1"], res
    _, meta = load_checkpoint(tmp_path / "run" / "checkpoints" / "best.safetensors")
    assert meta["train_config"]["target"] == target
    # without the particles' orientations the carried targets cannot be made: a clear error
    bare = make_synthetic_dgs(tmp_path / "bare", episodes=4, quats=False)
    with pytest.raises(DataError, match="particle_quats.npy"):
        train(bare, tmp_path / "run2", ModelConfig(), cfg)


def test_resume_and_checkpoint_compatibility(synthetic, tmp_path, one_thread):
    from safetensors.torch import save_file

    from workbench.dynamics.train import load_checkpoint, read_checkpoint_meta, train

    cfg = TrainConfig(epochs=1, batch_size=32, progress=False, eval_horizons=[1])
    small = ModelConfig(hidden=16, message_hidden=8, message_passing_steps=1)
    out = tmp_path / "run"
    train(synthetic, out, small, cfg)
    with pytest.raises(DataError, match="already holds a checkpoint"):
        train(synthetic, out, small, cfg)
    with pytest.raises(DataError, match="different \\[model\\] config"):
        train(synthetic, out, ModelConfig(hidden=32, message_hidden=8, message_passing_steps=1), cfg, resume=True)
    from workbench.config import SEED_MAX  # the largest seed a recipe takes trains (no overflow)

    train(synthetic, tmp_path / "bigseed", small, dataclasses.replace(cfg, seed=SEED_MAX))
    stale = out / "checkpoints" / ".last.train.pt.x1y2z3.tmp"  # a write a SIGKILL cut short
    stale.write_bytes(b"half")
    seen = []  # a resumed run reports the epochs before it too (its recording is the whole run)
    res = train(synthetic, out, small, TrainConfig(epochs=2, batch_size=32, progress=False, eval_horizons=[1]),
                resume=True, on_metrics=lambda step, m: seen.append(m.get("epoch")))
    assert res["epoch"] == 2 and not stale.exists()
    assert [e for e in seen if e is not None] == [1, 2]
    hist = json.loads((out / "metrics.json").read_text())["history"]
    assert [h["epoch"] for h in hist] == [1, 2]

    # stopped between the training state and the weights of epoch 3: epoch 2's weights, epoch 3's state
    ckpt = out / "checkpoints" / "last.safetensors"
    two, hist2 = ckpt.read_bytes(), (out / "metrics.json").read_text()
    cfg3 = TrainConfig(epochs=3, batch_size=32, progress=False, eval_horizons=[1])
    train(synthetic, out, small, cfg3, resume=True)
    ckpt.write_bytes(two)
    (out / "metrics.json").write_text(hist2)
    assert train(synthetic, out, small, cfg3, resume=True)["epoch"] == 3
    assert [h["epoch"] for h in json.loads((out / "metrics.json").read_text())["history"]] == [1, 2, 3]
    # stopped after the weights of epoch 3, before metrics.json: the epoch comes back from the weights
    (out / "metrics.json").write_text(hist2)
    res = train(synthetic, out, small, cfg3, resume=True)
    hist = json.loads((out / "metrics.json").read_text())["history"]
    assert [h["epoch"] for h in hist] == [1, 2, 3] and res == hist[-1] == read_checkpoint_meta(ckpt)["metrics"]
    (out / "checkpoints" / "last.train.pt").write_bytes(b"cut short")
    with pytest.raises(DataError, match="unreadable training state"):
        train(synthetic, out, small, cfg3, resume=True)

    ckpt = out / "checkpoints" / "last.safetensors"
    with pytest.raises(DataError, match="differs from the requested"):
        load_checkpoint(ckpt, expected=ModelConfig())
    m, _ = load_checkpoint(ckpt, expected=small)
    meta = read_checkpoint_meta(ckpt)
    state = {k: v.contiguous() for k, v in m.state_dict().items()}
    bad = tmp_path / "bad.safetensors"
    save_file(state, str(bad), metadata={"workbench": json.dumps(dict(meta, model_config=dict(
        meta["model_config"], bogus=1)))})
    with pytest.raises(DataError, match="incompatible model config"):
        load_checkpoint(bad)
    save_file(state, str(bad), metadata={"workbench": json.dumps(dict(meta, model_config=dict(
        meta["model_config"], hidden=24)))})
    with pytest.raises(DataError, match="weights do not match"):
        load_checkpoint(bad)
    save_file(state, str(bad))
    with pytest.raises(DataError, match="not a workbench dynamics checkpoint"):
        load_checkpoint(bad)


def test_dataset_errors(synthetic, tmp_path):
    ds = GSDataset(synthetic)
    train_eps, val_eps = ds.split(0.2, seed=0)
    assert len(val_eps) == 6 and not set(train_eps) & set(val_eps)
    assert ds.split(0.2, seed=0) == (train_eps, val_eps)
    ep = ds.episode(train_eps[0])
    assert len(ep.frames) == ep.num_pushes + 1 and ep.particles.shape[0] == ep.num_pushes + 1
    with pytest.raises(DataError, match="D_GS directory not found"):
        GSDataset(tmp_path / "nope")
    rgbd = tmp_path / "rgbd"  # a collection where fitted Gaussians are expected
    rgbd.mkdir()
    (rgbd / "manifest.json").write_text(json.dumps({"format": "gs-mpc-rgbd", "episodes": ["episode_00000"]}))
    with pytest.raises(DataError, match="not a D_GS dataset .*'gs-mpc-rgbd'; fit it with `workbench splat` first"):
        GSDataset(rgbd)
    root = tmp_path / "broken"
    (root / "episode_00000").mkdir(parents=True)
    (root / "manifest.json").write_text(json.dumps({"episodes": ["episode_00000"]}))
    (root / "episode_00000" / "episode.json").write_text(json.dumps({"pushes": [[0.4, 0, 0.5, 0]], "num_frames": 3}))
    with pytest.raises(DataError, match="num_frames"):
        GSDataset(root).episode("episode_00000")
    (root / "episode_00000" / "episode.json").write_text(json.dumps({"pushes": [[0.4, 0, 0.5, 0]], "num_frames": 2}))
    with pytest.raises(DataError, match="missing frame"):
        GSDataset(root).episode("episode_00000")
    # particle orientations of the wrong shape are refused with the file's name
    import shutil
    bad = tmp_path / "badquats"
    shutil.copytree(synthetic, bad)
    name = GSDataset(bad).episode_names[0]
    np.save(bad / name / "particle_quats.npy", np.zeros((2, 3, 4), np.float32))
    with pytest.raises(DataError, match="particle_quats.npy: shape"):
        GSDataset(bad).episode(name)


def test_several_dgs_directories_read_as_one_dataset(synthetic, tmp_path, one_thread):
    from workbench.dynamics.train import load_checkpoint, train

    other = make_synthetic_dgs(tmp_path / "short" / "gs", episodes=5, pushes=3, seed=1)
    one = GSDataset(synthetic)
    both = GSDataset([synthetic, other])
    assert len(both.episode_names) == len(one.episode_names) + 5
    a, b = synthetic.as_posix(), other.as_posix()
    assert both.episode_names[0] == f"{a}/episode_00000" and both.episode_names[-1] == f"{b}/episode_00004"
    # the episode is read from its own directory: the second one's have 3 pushes, the first's 4
    assert both.episode(f"{b}/episode_00000").num_pushes == 3 and both.episode(f"{a}/episode_00000").num_pushes == 4
    assert both.episode_dir(f"{b}/episode_00002") == other / "episode_00002"
    # the validation fraction is held out of each directory, and a directory alone splits as before
    train_eps, val_eps = both.split(0.2, seed=0)
    assert sum(e.startswith(b + "/") for e in val_eps) == 1 and sum(e.startswith(a + "/") for e in val_eps) == 6
    assert [f"{a}/{e}" for e in one.split(0.2, seed=0)[1]] == [e for e in val_eps if e.startswith(a + "/")]
    assert not set(train_eps) & set(val_eps) and len(train_eps) + len(val_eps) == 35
    # provenance names every directory; the combined hash differs from each and depends on the order
    prov = both.provenance()
    assert [s["num_episodes"] for s in prov["sources"]] == [30, 5]
    assert prov["manifest_sha256"] not in {s["manifest_sha256"] for s in prov["sources"]}
    assert GSDataset([other, synthetic]).manifest_sha256() != prov["manifest_sha256"]
    assert one.provenance()["manifest_sha256"] == prov["sources"][0]["manifest_sha256"]
    with pytest.raises(DataError, match="given twice"):
        GSDataset([synthetic, synthetic.parent / ".." / synthetic.parent.name / "gs"])
    with pytest.raises(DataError, match="no episode"):
        both.episode("episode_00000")
    # train.extra_data adds the second directory to the command's one
    cfg = TrainConfig(epochs=1, batch_size=32, progress=False, eval_horizons=[1], extra_data=[str(other)])
    train(synthetic, tmp_path / "run", ModelConfig(hidden=16, message_hidden=8, message_passing_steps=1), cfg)
    _, meta = load_checkpoint(tmp_path / "run")
    assert meta["data"]["num_episodes"] == 35 and len(meta["data"]["gs_dirs"]) == 2
    assert any(e.startswith(b + "/") for e in meta["data"]["train_episodes"])
    # a resume that spells a directory otherwise says so (not that the split's settings changed)
    respelled = dataclasses.replace(cfg, epochs=2, extra_data=[str(tmp_path / "short" / ".." / "short" / "gs")])
    with pytest.raises(DataError, match="spelled otherwise .*short/gs"):
        train(synthetic, tmp_path / "run", ModelConfig(hidden=16, message_hidden=8, message_passing_steps=1),
              respelled, resume=True)


def test_load_gs_episode_by_number_position_or_name(tmp_path):
    """rollout.episode: i names episode_{i:05d} in numbered data, the i-th episode where the names are
    not numbered (the planner's transitions); a bad index or frame is a one-line DataError."""
    from workbench.dynamics.rollout import load_gs_episode

    root = make_synthetic_dgs(tmp_path / "gs", episodes=3, pushes=2, cubes=4)
    name, zs, pushes, parts = load_gs_episode(root, 2)
    assert name == "episode_00002" and len(zs) == 3 and pushes.shape == (2, 4) and parts.shape == (3, 4, 3)
    with pytest.raises(DataError, match="episode 3 is not in"):
        load_gs_episode(root, 3)
    names = ["episode_split_s1000003_p0", "episode_split_s1000001_p0"]
    for old, new in zip(["episode_00000", "episode_00001"], names):
        (root / old).rename(root / new)
    (root / "manifest.json").write_text(json.dumps({"episodes": names}))
    assert load_gs_episode(root, 1)[0] == names[1] and load_gs_episode(root, names[0])[0] == names[0]
    with pytest.raises(DataError, match="episode 2 is not in"):
        load_gs_episode(root, 2)
    (root / names[0] / "z_001.safetensors").write_bytes(b"cut")
    with pytest.raises(DataError, match="unreadable Gaussians"):
        load_gs_episode(root, 0)
