"""The end-game finisher: objects estimated from Gaussians, the target's support, finishing pushes, and
the choice by simulation on the perceived state."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from workbench.errors import DataError, PhysicsError
from workbench.perception.gaussians import Gaussians
from workbench.planning.config import PlanConfig
from workbench.planning.finisher import (PhysicsFinisher, TargetSupport, estimate_objects, finishing_candidates,
                                         relax_overlaps, support_score, transfer_candidates)
from workbench.sim.config import SimConfig
from workbench.threads import cpu_share

SIZE = 0.01


def cube_surface(centres: np.ndarray, per: int = 24, seed: int = 0) -> Gaussians:
    """Gaussians on the visible faces of cubes of edge SIZE at ``centres``, as a fit makes them: the top,
    unless another cube rests on it, and the sides that no neighbour within 1.5 SIZE hides."""
    rng = np.random.default_rng(seed)
    pts = []
    dirs = ((0, 1), (0, -1), (1, 1), (1, -1))
    for c in centres:
        other = centres[np.linalg.norm(centres - c, axis=1) > 1e-9]
        rel = other - c
        same = np.abs(rel[:, 2]) < 0.5 * SIZE
        covered = bool(np.any((np.linalg.norm(rel[:, :2], axis=1) < SIZE) & (rel[:, 2] > 0.5 * SIZE)))
        faces = ([] if covered else [0]) + [f for f, (ax, sgn) in zip((1, 2, 3, 4), dirs)
                                            if not np.any(same & (sgn * rel[:, ax] > 0) & (sgn * rel[:, ax] < 1.5 * SIZE)
                                                          & (np.abs(rel[:, 1 - ax]) < SIZE))]
        face = rng.choice(faces, per) if faces else np.zeros(per, int)
        uv = rng.uniform(-0.5, 0.5, (per, 2)) * SIZE
        p = np.zeros((per, 3))
        p[face == 0] = np.c_[uv[face == 0], np.full((face == 0).sum(), 0.5 * SIZE)]
        for f, (ax, sgn) in zip((1, 2, 3, 4), dirs):
            m = face == f
            q = np.c_[uv[m], np.zeros(m.sum())]
            q = q[:, [2, 0, 1]] if ax == 0 else q[:, [0, 2, 1]]
            q[:, ax] = sgn * 0.5 * SIZE
            p[m] = q
        pts.append(c + p)
    m = torch.tensor(np.concatenate(pts), dtype=torch.float32)
    n = len(m)
    q = torch.zeros(n, 4)
    q[:, 0] = 1.0
    return Gaussians(m, q, torch.full((n, 3), 0.002), torch.full((n,), 0.8), torch.full((n, 3), 0.5))


def grid_centres(origin, nx, ny, pitch=0.014, z=0.5 * SIZE) -> np.ndarray:
    return np.array([[origin[0] + i * pitch, origin[1] + j * pitch, z] for i in range(nx) for j in range(ny)])


def test_estimate_objects_recovers_cube_centres_and_layers():
    packed = grid_centres((0.45, -0.03), 4, 4)  # 4 mm gaps: their sides are hidden
    apart = grid_centres((0.45, -0.03), 3, 3, pitch=0.025)
    stacked = np.concatenate([apart, [[0.45, -0.03, 1.5 * SIZE], [0.475, 0.02, 1.5 * SIZE]]])  # two on top of others
    for centres, tol in ((packed, 0.005), (stacked, 0.003)):
        for seed in range(2):
            est = estimate_objects(cube_surface(centres, seed=seed), len(centres), SIZE)
            d = np.linalg.norm(est[:, None, :] - centres[None], axis=-1)
            # every cube found once, near its centre (the visible faces' centroid leans toward the open sides)
            assert sorted(d.argmin(1).tolist()) == list(range(len(centres)))
            assert d.min(1).max() < tol
    assert np.allclose(np.sort(est[:, 2])[-2:], 1.5 * SIZE) and np.allclose(np.sort(est[:, 2])[:-2], 0.5 * SIZE)
    with pytest.raises(DataError, match="cannot estimate"):
        estimate_objects(cube_surface(packed[:1], per=3), 5, SIZE)


def test_relax_overlaps_separates_one_layer_only():
    p = np.array([[0.5, 0.0, 0.005], [0.504, 0.0, 0.005], [0.502, 0.001, 0.015]])
    out = relax_overlaps(p, SIZE)
    assert np.linalg.norm(out[0, :2] - out[1, :2]) >= SIZE - 1e-6  # the two on the table are apart
    assert np.allclose(out[2], p[2])  # the one on top of them is left alone
    assert np.allclose(out[:2, :2].mean(0), p[:2, :2].mean(0))  # symmetric corrections


def disc_target(centre=(0.5, 0.0), r=0.03) -> Gaussians:
    """Cubes packed in a disc of radius r (the target arrangement)."""
    c = grid_centres((centre[0] - r, centre[1] - r), 6, 6, pitch=2 * r / 5)
    c = c[np.linalg.norm(c[:, :2] - np.asarray(centre), axis=1) <= r - 0.006]
    return cube_surface(c, seed=1)


def test_target_support_signed_distance():
    sup = TargetSupport(disc_target(), (0.35, 0.65, -0.15, 0.15), PlanConfig())
    pts = np.array([[0.5, 0.0], [0.5, 0.06], [0.6, 0.0]])
    sd = sup.signed_distance(pts)
    assert sd[0] < -0.015  # the centre is deep inside
    assert sd[1] > 0.0 and sd[2] > sd[1]  # outside, farther is larger
    # the support ends near the outermost cubes' faces: about 0.03 m from the centre
    assert 0.02 < 0.06 - sd[1] < 0.04 and 0.02 < 0.1 - sd[2] < 0.04
    deep = sup.nearest_deep(pts[2:], 0.007)
    assert sup.signed_distance(deep)[0] <= -0.007 and deep[0, 0] < 0.6


def test_finishing_candidates_carry_a_stray_object_into_the_support():
    sim = SimConfig()
    sup = TargetSupport(disc_target(), sim.workspace, PlanConfig())
    objs = np.array([[0.5, 0.0, 0.005], [0.58, 0.0, 0.005]])  # one inside, one 5 cm out along +x
    c = finishing_candidates(objs, sup, sim, depth=0.007, margin=0.0)
    assert c.shape == (6, 4)  # 3 offsets x 2 set-down distances, for the stray object only
    d = c[:, 2:] - c[:, :2]
    e = d / np.linalg.norm(d, axis=1, keepdims=True)
    assert np.allclose(e, e[0]) and e[0, 0] < -0.98  # one direction, toward the disc (-x, up to the grid)
    side = np.array([-e[0, 1], e[0, 0]])
    rel = c[:, :2] - objs[1, :2]
    assert sorted(np.round(rel @ side, 4).tolist()) == [-0.03, -0.03, 0.0, 0.0, 0.03, 0.03]  # along the blade
    assert sorted(np.round(-(rel @ e[0]), 4).tolist()) == [0.012, 0.012, 0.012, 0.02, 0.02, 0.02]  # behind it
    # the object's centre ends finish_depth inside the edge: blade front = end + (thickness/2 + size/2) e
    front = c[:, 2:] - objs[1, :2] + (0.5 * sim.pusher_thickness + 0.5 * sim.particle_size) * e
    centre_end = objs[1, :2] + (front @ e[0])[:, None] * e[0]
    assert np.all(sup.signed_distance(centre_end) < -0.006)
    assert len(finishing_candidates(objs[:1], sup, sim, 0.007, 0.0)) == 0  # nothing stray: nothing to push
    assert len(finishing_candidates(objs, sup, sim, 0.007, 0.0, max_candidates=4)) == 4


@pytest.mark.parametrize("twin", [{"finish_lift": 0.0, "finish_iterations": 0}, {}, {"finish_yaw": True},
                                  {"finish_workers": 1}],
                         ids=["full-twin", "cheap-twin", "estimated-yaws", "one-twin"])
def test_finisher_simulates_the_candidates_and_brings_the_stray_cube_home(twin):
    sim = SimConfig(num_particles=3)
    cfg = PlanConfig(finish_stray=3, finish_candidates=6, **twin)
    zt = disc_target()
    objs = np.array([[0.49, -0.01, 0.005], [0.51, 0.012, 0.005], [0.575, 0.02, 0.005]])
    z = cube_surface(objs, seed=3)
    from workbench.sim.config import CameraConfig

    with PhysicsFinisher(sim, CameraConfig(), cfg) as fin:
        # 0 = the simulator's; the default is the cheap twin (2.5 cm lift, 20 solver iterations)
        assert fin.twin.lift_height == (twin.get("finish_lift", 0.025) or sim.lift_height)
        assert fin.twin.solver_iterations == (twin.get("finish_iterations", 20) or sim.solver_iterations)
        assert fin.pool.workers == min(cfg.finish_workers or 99, cpu_share())
        est, n = fin.stray(z, zt)
        assert not fin.pool.started  # counting the stray objects builds no twin
        assert n == 1
        assert (fin.yaws is not None) == cfg.finish_yaw  # axis-aligned test cubes: yaw 0 (mod 90 deg)
        if cfg.finish_yaw:
            assert np.all(np.minimum(fin.yaws, 0.5 * np.pi - fin.yaws) < np.radians(10))
        u_bad = np.array([0.40, -0.10, 0.42, -0.10])  # the "MPC's" push: far from everything
        u, info = fin.step(z, zt, u_bad)
        assert fin.pool.started and fin.pool.local.scene.cfg is fin.twin  # built by the first engaged push
        assert info["engaged"] and info["num_candidates"] == 6 and info["index"] > 0
        assert info["mpc_score"] == pytest.approx(info["score_now"], abs=2e-4)  # touching nothing changes nothing
        assert info["score"] < 0.25 * info["score_now"]  # the chosen push brings the cube in (simulated)
        assert np.linalg.norm(u[2:] - u[:2]) > 0.04 and u[2] < u[0]
        # without the MPC's push (plan.finish_skip_mpc) the same candidates, the same best one
        u3, info3 = fin.finish(fin.assess(z, zt), zt, None)
        assert info3["engaged"] and not info3["with_mpc"] and info3["mpc_score"] is None
        assert info3["num_candidates"] == 6 and info3["index"] == info["index"] - 1 and np.array_equal(u3, u)
        assert info3["score"] == pytest.approx(info["score"]) and info3["finish_s"] >= info3["assess_s"] > 0
        # engaged only for 1..finish_stray objects outside
        fin.cfg = PlanConfig(finish_stray=0)
        u2, info2 = fin.step(z, zt, u_bad)
        assert not info2["engaged"] and np.array_equal(u2, u_bad) and info2["stray"] == 1


def test_support_score_counts_distance_and_fraction_outside():
    sup = TargetSupport(disc_target(), (0.35, 0.65, -0.15, 0.15), PlanConfig())
    inside = np.array([[0.5, 0.0, 0.005], [0.505, 0.005, 0.005]])
    assert support_score(inside, sup, 0.0) == 0.0
    out = np.array([[0.5, 0.0, 0.005], [0.6, 0.0, 0.005]])
    sd = sup.signed_distance(out[1:, :2])[0]
    assert support_score(out, sup, 0.0) == pytest.approx(0.5 * sd + 0.01 * 0.5)
    assert support_score(inside, sup, 0.0, ["fell"]) == 1.0
    assert math.isfinite(support_score(np.zeros((0, 3)), sup, 0.0))


def test_signed_distance_on_the_edge_columns_equals_brute_force():
    """The edge-column distances equal the nearest of all inside / outside columns (ring-like target)."""
    ring = np.array([[0.5 + r * math.cos(a), 0.02 + r * math.sin(a), 0.005]
                     for r in (0.05, 0.062) for a in np.linspace(0, 2 * math.pi, 28, endpoint=False)])
    sup = TargetSupport(cube_surface(ring, seed=2), (0.35, 0.65, -0.15, 0.15), PlanConfig())
    xy = np.random.default_rng(0).uniform([0.4, -0.08], [0.6, 0.12], (400, 2))
    d_in = np.linalg.norm(xy[:, None] - sup.inside_cols[None], axis=-1).min(1)
    d_out = np.linalg.norm(xy[:, None] - sup.outside_cols[None], axis=-1).min(1)
    h = 0.5 * sup.pitch
    brute = np.where(d_in <= d_out, -(d_out - h).clip(min=0.0), (d_in - h).clip(min=0.0))
    assert np.allclose(sup.signed_distance(xy), brute, atol=1e-12)
    assert (brute < 0).sum() > 40 and (brute > 0).sum() > 40  # both sides sampled
    assert sup.signed_distance(np.array([[0.5, 0.02]]))[0] > 0.03  # the hole is outside


def test_support_holes_and_the_hole_weight_in_the_score():
    """The ring's inside is a hole of its support, the outside beyond its outer edge is not, a disc has
    none; ``hole_weight`` multiplies only the objects in the hole (both the distance and the count)."""
    ring = np.array([[0.5 + r * math.cos(a), 0.02 + r * math.sin(a), 0.005]
                     for r in (0.05, 0.062) for a in np.linspace(0, 2 * math.pi, 28, endpoint=False)])
    sup = TargetSupport(cube_surface(ring, seed=2), (0.35, 0.65, -0.15, 0.15), PlanConfig())
    hole_pt, far_pt, band_pt = [0.5, 0.02], [0.5, 0.12], [0.556, 0.02]
    assert sup.in_hole(np.array([hole_pt, far_pt, band_pt])).tolist() == [True, False, False]
    # every hole column is outside the support and lies nearer the centre than the band
    cols = np.stack(np.meshgrid(sup.grid.xs.numpy(), sup.grid.ys.numpy(), indexing="ij"), -1)[sup.hole]
    assert len(cols) > 100 and np.linalg.norm(cols - [0.5, 0.02], axis=1).max() < 0.05
    disc = TargetSupport(disc_target(), (0.35, 0.65, -0.15, 0.15), PlanConfig())
    assert not disc.hole.any()
    pos = np.array([[*hole_pt, 0.005], [*far_pt, 0.005], [*band_pt, 0.005]])
    sd = sup.signed_distance(pos[:, :2])
    assert sd[0] > 0 and sd[1] > 0 and sd[2] < 0
    plain = support_score(pos, sup, 0.0)
    assert plain == pytest.approx((sd[0] + sd[1]) / 3 + 0.01 * 2 / 3)
    assert support_score(pos, sup, 0.0, hole_weight=1.0) == plain
    assert support_score(pos, sup, 0.0, hole_weight=3.0) == pytest.approx((3 * sd[0] + sd[1]) / 3 + 0.01 * 4 / 3)
    # on the disc nothing is in a hole: the weight changes nothing
    assert support_score(pos, disc, 0.0, hole_weight=3.0) == support_score(pos, disc, 0.0)


def test_hole_weight_acts_only_on_targets_with_a_hole():
    cfg = PlanConfig(finish_hole_weight=2.0)
    assert cfg.for_target(True).finish_hole_weight == 2.0
    assert cfg.for_target(False).finish_hole_weight == 1.0
    base = PlanConfig()
    assert base.for_target(False) is base  # at the default nothing to change


def test_support_parts_and_share_shortfall_of_a_split_target():
    """Two discs of cubes (3 x 3 and 3 x 2) are two parts with the target's shares 9/15 and 6/15; the
    shortfall counts objects, with the slack; a one-part target has none."""
    a, b = grid_centres((0.42, -0.02), 3, 3), grid_centres((0.56, 0.0), 3, 2)
    sup = TargetSupport(cube_surface(np.concatenate([a, b]), seed=4), (0.35, 0.65, -0.15, 0.15), PlanConfig())
    assert sup.labels.max() == 2 and np.allclose(sorted(sup.shares), [0.4, 0.6], atol=0.03)
    ka, kb = sup.labels_at(a[:1, :2])[0], sup.labels_at(b[:1, :2])[0]
    assert {ka, kb} == {1, 2} and np.all(sup.labels_at(a[:, :2]) == ka) and np.all(sup.labels_at(b[:, :2]) == kb)
    assert sup.labels_at(np.array([[0.5, 0.12]]))[0] == 0  # outside both
    t_b = sup.shares[kb - 1]
    assert sup.share_shortfall(a[:, :2], 0.1) == pytest.approx(t_b - 0.1)  # all in disc a: b short by its share
    assert sup.share_shortfall(np.concatenate([a, b])[:, :2], 0.1) == 0.0
    s0 = support_score(a, sup, 0.0)
    assert support_score(a, sup, 0.0, (), 0.1, 0.1) == pytest.approx(s0 + 0.1 * (t_b - 0.1))
    one = TargetSupport(cube_surface(a, seed=4), (0.35, 0.65, -0.15, 0.15), PlanConfig())
    assert one.labels.max() == 1 and one.share_shortfall(b[:, :2], 0.1) == 0.0


def _split_target():
    """Two discs of cubes, a (3 x 3, left) and b (3 x 2, right): shares 0.6 / 0.4."""
    a, b = grid_centres((0.42, -0.02), 3, 3), grid_centres((0.56, 0.0), 3, 2)
    sup = TargetSupport(cube_surface(np.concatenate([a, b]), seed=4), (0.35, 0.65, -0.15, 0.15), PlanConfig())
    return a, b, sup, sup.labels_at(a[:1, :2])[0], sup.labels_at(b[:1, :2])[0]


def test_short_parts_and_the_nearest_deep_column_of_one_part():
    a, b, sup, ka, kb = _split_target()
    assert sup.short_parts(np.concatenate([a, b])[:, :2], 0.1) == []
    assert sup.short_parts(np.concatenate([a, b[:2]])[:, :2], 0.1) == [kb]  # b: 2/11 < 0.4 - 0.1
    assert np.allclose(sup.part_fractions(np.concatenate([a, b[:2]])[:, :2])[[ka - 1, kb - 1]], [9 / 11, 2 / 11])
    xy = np.concatenate([a, b[:2]])[:, :2]  # the label-level steps agree with the point-level ones
    assert np.array_equal(sup.fractions_of(sup.labels_at(xy)), sup.part_fractions(xy))
    assert sup.short_of(sup.part_fractions(xy), 0.1) == sup.short_parts(xy, 0.1) and sup.short_parts(xy[:0], 0.1) == []
    p = a[:1, :2]  # a point of disc a: its nearest deep column is in a, the nearest of b's is in b
    assert sup.labels_at(sup.nearest_deep(p, 0.004))[0] == ka
    q = sup.nearest_deep(p, 0.004, part=kb)
    assert sup.labels_at(q)[0] == kb and sup.signed_distance(q)[0] <= -0.004
    assert np.array_equal(sup.nearest_deep(p, 0.004), sup.nearest_deep(p, 0.004, part=None))
    with pytest.raises(ValueError, match="no part 7"):
        sup.nearest_deep(p, 0.004, part=7)


def test_transfer_candidates_carry_objects_into_the_part_short_of_its_share():
    sim = SimConfig()
    a, b, sup, ka, kb = _split_target()
    stray = np.array([[0.485, 0.06, 0.005]])  # outside both discs, nearer to a
    objs = np.concatenate([a, b[:3], stray])  # b holds 3/13 < 0.4 - 0.1: short
    assert sup.labels_at(stray[:, :2])[0] == 0
    # the finishing pushes carry the stray to the nearest disc, a
    fin = finishing_candidates(objs, sup, sim, 0.007, 0.0)
    assert len(fin) and np.all(sup.labels_at(fin[:, 2:]) != kb)
    c = transfer_candidates(objs, sup, sim, depth=0.004, slack=0.1, per_part=3)
    # donors: the stray and a's objects, a holding 9/13 > its share; the 3 nearest b, 6 pushes each
    assert c.shape == (18, 4)
    d = c[:, 2:] - c[:, :2]
    b_centre = b[:, :2].mean(0)
    # every push heads for disc b and ends nearer it than it started
    assert np.all(np.einsum("ij,ij->i", d, b_centre - c[:, :2]) > 0)
    assert np.all(np.linalg.norm(c[:, 2:] - b_centre, axis=1) < np.linalg.norm(c[:, :2] - b_centre, axis=1))
    assert np.all(np.linalg.norm(d, axis=1) <= sim.max_push_length + 1e-9)
    # nothing short: nothing to transfer; a one-part target never has a short part
    assert len(transfer_candidates(np.concatenate([a, b]), sup, sim, 0.004, 0.1)) == 0
    one = TargetSupport(cube_surface(a, seed=4), (0.35, 0.65, -0.15, 0.15), PlanConfig())
    assert len(transfer_candidates(objs, one, sim, 0.004, 0.1)) == 0
    assert len(transfer_candidates(objs, sup, sim, 0.004, 0.1, max_candidates=5)) == 5


def test_finisher_with_transfers_engages_on_a_short_disc_and_fills_it():
    """Every object inside a support part, but disc b short of its share: only with ``finish_transfers``
    does the finisher engage, and its simulated choice moves an object from a into b."""
    from workbench.sim.config import CameraConfig

    a, b, _, _, _ = _split_target()
    zt = cube_surface(np.concatenate([a, b]), seed=4)
    objs = np.concatenate([a, b[:3]])  # 9 / 3: b holds 0.25 < 0.4 - 0.1
    z = cube_surface(objs, seed=5)
    sim = SimConfig(num_particles=len(objs))
    cfg = PlanConfig(finish_stray=3, finish_share_weight=0.1, finish_transfers=True, finish_candidates=6)
    u_none = np.array([0.40, -0.12, 0.42, -0.12])  # the "MPC's" push: touches nothing
    with PhysicsFinisher(sim, CameraConfig(), cfg) as fin:
        info = fin.assess(z, zt)
        assert info["stray"] == 0 and info["short_parts"] == 1 and info["engaged"]
        u, info = fin.finish(info, zt, u_none)
        assert info["index"] > 0 and info["score"] < info["mpc_score"]  # a transfer beats doing nothing
        assert u[2] > u[0]  # toward b (to the right of a)
        # simulated: doing nothing leaves b 0.4 - 0.1 - 3/12 short (0.1 m per unit), the chosen push
        # moves an object into b (4/12 >= 0.3) and leaves every object inside a disc
        assert info["mpc_score"] == pytest.approx(0.1 * (0.3 - 3 / 12), abs=3e-3) and info["score"] < 1e-4
        for off in ({"finish_transfers": False}, {"finish_share_weight": 0.0}):  # either off: not engaged
            fin.cfg = dataclasses.replace(cfg, **off)
            assert not fin.assess(z, zt)["engaged"]


def test_estimate_yaws_of_rotated_cubes():
    """Isolated cubes at random yaws (every face visible): the yaw mod 90 deg within a few degrees."""
    rng = np.random.default_rng(0)
    c = grid_centres((0.45, -0.05), 5, 5, pitch=0.02)
    yaw = rng.uniform(0.0, 0.5 * math.pi, len(c))
    pts = []
    for i, (ci, y) in enumerate(zip(c, yaw)):
        m = cube_surface(ci[None], per=30, seed=i).means.numpy().astype(np.float64) - ci
        rot = np.array([[math.cos(y), -math.sin(y), 0.0], [math.sin(y), math.cos(y), 0.0], [0.0, 0.0, 1.0]])
        pts.append(m @ rot.T + ci)
    m = torch.tensor(np.concatenate(pts), dtype=torch.float32)
    q = torch.zeros(len(m), 4)
    q[:, 0] = 1.0
    z = Gaussians(m, q, torch.full((len(m), 3), 0.002), torch.full((len(m),), 0.8), torch.full((len(m), 3), 0.5))
    est, est_yaw = estimate_objects(z, len(c), SIZE, yaws=True)
    j = np.linalg.norm(est[:, None, :2] - c[None, :, :2], axis=-1).argmin(1)
    assert len(set(j.tolist())) == len(c)  # one estimate per cube
    err = np.abs(np.mod(est_yaw - yaw[j] + math.pi / 4, math.pi / 2) - math.pi / 4)
    assert np.degrees(np.median(err)) < 2.0 and np.degrees(err.max()) < 10.0  # random yaws: a median 22.5 deg
    assert np.all((est_yaw >= 0) & (est_yaw < math.pi / 2))


def test_twin_outcomes_depend_on_neither_order_nor_worker():
    """A simulated push's outcome is a function of the state and the push: the same in any order, on a
    twin that simulated other states before, and from a pool of two processes (plan.finish_workers)."""
    from workbench.planning.twin import Twin, TwinPool
    from workbench.sim.config import CameraConfig

    sim = SimConfig(num_particles=6)
    pos = np.array([[0.48 + 0.012 * i, 0.01 * (i % 2), 0.005] for i in range(6)])
    yaw = np.random.default_rng(0).uniform(0.0, 1.5, 6)
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], 1)
    # the last push reaches only some cubes (the others held static): the case that used to leak state
    cands = np.array([[0.45, 0.0, 0.52, 0.0], [0.58, 0.0, 0.5, 0.01], [0.5, -0.05, 0.5, 0.03],
                      [0.45, 0.01, 0.5, 0.01], [0.6, 0.05, 0.55, 0.0]])
    twin = Twin(sim, CameraConfig(), reach=0.025)
    try:
        start, ends, issues = twin.run(pos, quat, cands)
        assert ends.shape == (5, 6, 3) and len(issues) == 5
        assert np.abs(ends - start).max() > 0.02  # the pushes move cubes
        assert np.array_equal(twin.run(pos, quat, cands[::-1])[1][::-1], ends)
        assert np.array_equal(twin.run(pos, quat, cands[3:])[1], ends[3:])  # after another state
    finally:
        twin.close()
    idle = TwinPool(sim, CameraConfig(), 0.025, workers=2)
    assert idle.workers == 2 and not idle.started and not idle._procs  # nothing built before the first run
    idle.close()
    with TwinPool(sim, CameraConfig(), 0.025, workers=2) as pool:
        s2, e2, i2 = pool.run(pos, quat, cands)
        assert pool.started and len(pool._procs) == 1 and pool._procs[0].is_alive()
        assert np.array_equal(s2, start) and np.array_equal(e2, ends) and i2 == issues
        s3, e3, _ = pool.run(pos, quat, cands[:1])  # one candidate: the worker's chunk is empty
        assert np.array_equal(e3, ends[:1])
        with pytest.raises(PhysicsError, match="finisher twin: PushError"):
            pool.run(pos, quat, np.vstack([cands[:1], [[0.0, 0.0, 0.1, 0.0]]]))  # the worker's push is refused
        assert np.array_equal(pool.run(pos, quat, cands[:2])[1], ends[:2])  # and the pool still works
        procs = list(pool._procs)
    assert not pool.started and not any(p.is_alive() for p in procs)  # close ends the worker


def test_goal_support_is_tighter_and_engages_on_objects_only_it_calls_stray():
    """plan.finish_goal_level: the goal support lies inside the counting one; an object inside the counting
    support but outside the goal one engages the finisher, whose candidates then aim for the goal support."""
    sim = SimConfig(num_particles=3)
    zt = disc_target()
    cfg = PlanConfig(finish_stray=3, finish_candidates=6, finish_goal_level=0.5, finish_workers=1)
    from workbench.sim.config import CameraConfig

    with PhysicsFinisher(sim, CameraConfig(), cfg) as fin:
        count, goal = fin.support(zt), fin.goal_support(zt)
        assert goal is not count and goal is fin.goal_support(zt)  # built once per target
        assert goal.inside.sum() < count.inside.sum() and not np.any(goal.inside & ~count.inside)
        xs = np.linspace(0.5, 0.56, 241)
        line = np.c_[xs, np.zeros_like(xs)]
        between = (count.signed_distance(line) < -0.001) & (goal.signed_distance(line) > 0.001)
        assert between.any()  # a band a few mm wide along the counting support's edge
        x = float(np.median(xs[between]))
        objs = np.array([[0.49, -0.01, 0.005], [0.505, 0.012, 0.005], [x, 0.0, 0.005]])
        z = cube_surface(objs, seed=3)
        info = fin.assess(z, zt)
        assert info["stray"] == 0 and info["goal_stray"] >= 1 and info["engaged"]
        u, info = fin.finish(info, zt, np.array([0.40, -0.10, 0.42, -0.10]))
        assert info["num_candidates"] >= 1 and info["index"] > 0 and u[2] < u[0]  # pushed inward
        fin.cfg = PlanConfig(finish_stray=3, finish_goal_level=0.0, finish_workers=1)  # off: as before
        assert fin.goal_support(zt) is fin.support(zt)
        info = fin.assess(z, zt)
        assert "goal_stray" not in info and not info["engaged"]


def test_true_state_replaces_the_estimate():
    """plan.finish_true_state (a diagnostic): the finisher counts and simulates the true poses it is handed,
    not the objects estimated from the fit, and goes back to the estimate without them."""
    sim = SimConfig(num_particles=3)
    cfg = PlanConfig(finish_stray=3, finish_candidates=6, finish_workers=1, finish_true_state=True)
    zt = disc_target()
    seen = np.array([[0.49, -0.01, 0.005], [0.51, 0.012, 0.005], [0.505, -0.012, 0.005]])
    z = cube_surface(seen, seed=3)  # what the fit shows: every cube inside
    true = seen.copy()
    true[2] = [0.575, 0.02, 0.005]  # what is: the third one out
    yaw = np.array([0.0, 0.3, 0.6])
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], 1)
    from workbench.sim.config import CameraConfig

    with PhysicsFinisher(sim, CameraConfig(), cfg) as fin:
        assert fin.assess(z, zt)["stray"] == 0 and fin.quats is None
        info = fin.assess(z, zt, (true, quat))
        assert info["stray"] == 1 and info["engaged"] and np.array_equal(info["objects"], true)
        assert np.array_equal(fin.quats, quat) and fin.yaws is None
        u, info = fin.finish(info, zt, np.array([0.40, -0.10, 0.42, -0.10]))
        assert info["index"] > 0 and info["score"] < 0.25 * info["score_now"] and u[2] < u[0]  # brought home
        assert not fin.assess(z, zt)["engaged"] and fin.quats is None  # the estimate again


def test_goal_region_replaces_the_fitted_support():
    """plan.finish_goal_region: the support is the region's columns, so a cube inside the
    fitted support's few mm past the region counts as stray."""
    zt = disc_target()  # cubes within 2.4 cm of (0.5, 0): the fitted support reaches past a 2.8 cm disc
    disc = lambda xy: np.linalg.norm(np.asarray(xy)[:, :2] - [0.5, 0.0], axis=1) <= 0.028  # noqa: E731
    bounds = (0.35, 0.65, -0.15, 0.15)
    fitted, region = TargetSupport(zt, bounds, PlanConfig()), TargetSupport(zt, bounds, PlanConfig(), region=disc)
    X, Y = np.meshgrid(region.grid.xs.numpy(), region.grid.ys.numpy(), indexing="ij")
    assert np.array_equal(region.inside, disc(np.c_[X.ravel(), Y.ravel()]).reshape(X.shape))
    edge = np.array([[0.531, 0.0]])  # 3 mm past the region, inside the fitted support
    assert fitted.signed_distance(edge)[0] < 0 < region.signed_distance(edge)[0]
    sim = SimConfig(num_particles=3)
    objs = np.array([[0.49, -0.01, 0.005], [0.505, 0.012, 0.005], [0.531, 0.0, 0.005]])
    z = cube_surface(objs, seed=3)
    from workbench.sim.config import CameraConfig

    cfg = PlanConfig(finish_stray=3, finish_workers=1)
    with PhysicsFinisher(sim, CameraConfig(), cfg) as fin, PhysicsFinisher(sim, CameraConfig(), cfg, region=disc) as tru:
        assert np.array_equal(tru.support(zt).inside, region.inside)
        est = fin.objects(z)
        assert fin._outside(fin.support(zt), est) == 0 and tru._outside(tru.support(zt), est) == 1


def test_goal_erode_shrinks_the_fitted_support_by_whole_columns():
    """plan.finish_goal_erode: the fitted support eroded by a box (one column per 2.5 mm at the
    default finish_spacing); the target's own cubes stay inside, a cube just past the region does not."""
    from workbench.planning.density import erode_columns

    zt = disc_target()
    bounds = (0.35, 0.65, -0.15, 0.15)
    fitted = TargetSupport(zt, bounds, PlanConfig())
    eroded = TargetSupport(zt, bounds, PlanConfig(finish_goal_erode=0.0025))
    a = fitted.inside
    pad = np.pad(a, 1, constant_values=True)  # a brute-force 3x3 erosion (the grid's edge does not erode)
    want = np.ones_like(a)
    for dx in (0, 1, 2):
        for dy in (0, 1, 2):
            want &= pad[dx: dx + a.shape[0], dy: dy + a.shape[1]]
    assert np.array_equal(eroded.inside, want) and eroded.inside.sum() < fitted.inside.sum()
    lost = fitted.inside.sum() - eroded.inside.sum()
    assert lost == (fitted.inside & ~want).sum() > 0
    edge = np.array([[0.531, 0.0]])  # 3 mm past a 2.8 cm disc: inside as fitted, out once eroded
    assert fitted.signed_distance(edge)[0] < 0 < eroded.signed_distance(edge)[0]
    cubes = zt.means.detach().numpy()[:, :2]
    assert (eroded.signed_distance(cubes) < 0).mean() > 0.9  # the target's own surface mostly inside
    # half a column rounds to none; the function leaves a grid without an edge alone
    assert np.array_equal(TargetSupport(zt, bounds, PlanConfig(finish_goal_erode=0.001)).inside, fitted.inside)
    full = torch.ones(5, 4, dtype=torch.bool)
    assert erode_columns(full, fitted.grid, 0.005).all()
    assert "finish_goal_region" in PlanConfig(finish_goal_erode=0.0025, finish_goal_region=True).check()
