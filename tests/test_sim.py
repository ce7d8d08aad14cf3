"""Camera model, task metrics and determinism of the simulator."""

import numpy as np
import pytest

from workbench.recipe import load_recipe
from workbench.sim.config import Shape, TaskConfig
from workbench.sim.scene import Scene
from workbench.sim.tasks import CHAMFER_READINGS, Region, TaskInstance, chamfer_np, chamfer_readings, make_task, task_metrics


@pytest.fixture(scope="module")
def scene():
    r = load_recipe(overrides=["sim.num_particles=1"])
    s = Scene(r.sim, r.cameras)
    yield s
    s.close()


def test_world_point_projects_where_renderer_draws_it(scene):
    """A single cube at a known place: its mask centroid is the projection of its top-face centre."""
    h = scene.cfg.particle_size
    for xy in [(0.5, 0.0), (0.42, 0.08), (0.58, -0.1)]:
        scene.spawn_particles(np.array([[xy[0], xy[1], h / 2]]), np.array([[1.0, 0, 0, 0]]), np.array([[0.9, 0.5, 0.1]]))
        obs = scene.render()
        for v, cam in enumerate(scene.cameras):
            ii, jj = np.nonzero(obs.mask[v] == 0)
            assert len(ii) > 3
            centroid = np.array([jj.mean() + 0.5, ii.mean() + 0.5])
            # the visible blob is the top face plus the sides facing the camera: project the cube's
            # visible-surface centre approximately by the centroid of its 8 corners' projections
            corners = np.array([[xy[0] + dx, xy[1] + dy, h / 2 + dz] for dx in (-h / 2, h / 2)
                                for dy in (-h / 2, h / 2) for dz in (-h / 2, h / 2)])
            uv, _ = cam.project(corners)
            assert np.all((uv[:, 0] >= jj.min() - 1) & (uv[:, 0] <= jj.max() + 2))
            assert np.all((uv[:, 1] >= ii.min() - 1) & (uv[:, 1] <= ii.max() + 2))
            assert np.linalg.norm(centroid - uv.mean(0)) < 1.0


def test_depth_backprojects_within_2mm(scene):
    h = scene.cfg.particle_size
    scene.spawn_particles(np.array([[0.5, 0.0, h / 2]]), np.array([[1.0, 0, 0, 0]]), np.array([[0.9, 0.5, 0.1]]))
    obs = scene.render()
    for v, cam in enumerate(scene.cameras):
        pts = cam.backproject(obs.depth[v])
        table = (obs.mask[v] < 0) & (obs.depth[v] > 0)
        assert np.nanmax(np.abs(pts[table][:, 2])) < 0.002  # table top is z = 0
        cube = pts[obs.mask[v] == 0]
        # every cube pixel lies on the cube surface: inside the box grown by 2 mm
        lo = np.array([0.5 - h / 2, -h / 2, 0.0]) - 0.002
        hi = np.array([0.5 + h / 2, h / 2, h]) + 0.002
        assert np.all((cube >= lo) & (cube <= hi))
        top = cube[cube[:, 2] > h - 0.003]
        assert len(top) and np.max(np.abs(top[:, 2] - h)) < 0.002


def test_refused_pushes(scene):
    from workbench.errors import PushError

    with pytest.raises(PushError, match="outside the workspace"):
        scene.check_push([0.0, 0.0, 0.5, 0.0])
    with pytest.raises(PushError, match="exceeds max_push_length"):
        scene.check_push([0.36, 0.0, 0.64, 0.0])
    with pytest.raises(PushError, match="4 finite numbers"):
        scene.check_push([0.4, 0.0, float("nan"), 0.0])


def _toy_task(regions, target):
    return TaskInstance("split", 0, regions, target, None, target, None, None)


def _two_disc_split():
    """A split task by hand: discs of 2 cm at x = 0.4 and 0.6, one target particle at each centre."""
    a = Region([Shape(kind="disc", radius=0.02)], np.array([0.4, 0.0]))
    b = Region([Shape(kind="disc", radius=0.02)], np.array([0.6, 0.0]))
    cfg = load_recipe(overrides=["task.name=split"]).task
    target = np.array([[0.4, 0.0, 0.005], [0.6, 0.0, 0.005]])
    return _toy_task([a, b], target), cfg, target


def test_metrics_hand_made():
    task, cfg, target = _two_disc_split()
    # both in (one each): success, zero error
    m = task_metrics(target.copy(), task, cfg)
    assert m["success"] and m["fraction_in_target"] == 1.0 and m["state_error"] == pytest.approx(0.0)
    # both in region a only: all inside but split needs >= 30 % per region
    both_a = np.array([[0.4, 0.0, 0.005], [0.41, 0.0, 0.005]])
    m = task_metrics(both_a, task, cfg)
    assert m["fraction_in_target"] == 1.0 and not m["success"]
    # one outside: fraction 0.5; Chamfer by hand
    p = np.array([[0.4, 0.0, 0.005], [0.5, 0.0, 0.005]])
    m = task_metrics(p, task, cfg)
    assert m["fraction_in_target"] == 0.5 and not m["success"]
    # A->B: 0 and 0.1 -> mean 0.05; B->A: 0 and 0.1 -> 0.05; total 0.1
    assert m["state_error"] == pytest.approx(0.1)
    assert chamfer_np(p, target) == pytest.approx(chamfer_np(target, p))
    # the other readings of the same distance, by hand: nearest-neighbour distances 0, 0.1 each way
    r = m["state_error_readings"]
    assert set(r) == set(CHAMFER_READINGS) and r["summed"] == pytest.approx(m["state_error"])
    assert r["averaged"] == pytest.approx(0.05) and r["one_way"] == pytest.approx(0.05)
    assert r["squared"] == pytest.approx(0.01) and r["rms"] == pytest.approx(np.sqrt(0.005))


def test_chamfer_readings_against_brute_force():
    """Each reading of the Chamfer distance against a loop over the points, on sets of unequal size;
    one_way goes from the target to the state, so it is not symmetric."""
    rng = np.random.default_rng(0)
    t, st = rng.normal(size=(7, 3)), rng.normal(size=(11, 3))
    nn = lambda a, b: np.array([min(np.linalg.norm(x - y) for y in b) for x in a])  # noqa: E731
    t2s, s2t = nn(t, st), nn(st, t)
    r = chamfer_readings(t, st)
    assert r["summed"] == pytest.approx(t2s.mean() + s2t.mean()) == pytest.approx(chamfer_np(st, t))
    assert r["averaged"] == pytest.approx(r["summed"] / 2) and r["one_way"] == pytest.approx(t2s.mean())
    assert r["squared"] == pytest.approx((t2s ** 2).mean() + (s2t ** 2).mean())
    assert r["rms"] == pytest.approx(np.sqrt(r["squared"] / 2))
    assert chamfer_readings(st, t)["one_way"] == pytest.approx(s2t.mean()) != pytest.approx(r["one_way"])
    assert chamfer_readings(t, st[:0])["summed"] == float("inf")


def test_region_shapes():
    ring = Region([Shape(kind="ring", radius=0.05, inner_radius=0.03)], np.array([0.5, 0.0]))
    assert list(ring.contains(np.array([[0.5, 0.0], [0.54, 0.0], [0.56, 0.0]]))) == [False, True, False]
    rect = Region([Shape(kind="rect", size=(0.1, 0.02), angle_deg=90)], np.array([0.5, 0.0]))
    assert list(rect.contains(np.array([[0.5, 0.04], [0.54, 0.0]]))) == [True, False]
    line = Region([Shape(kind="polyline", points=[(0, 0), (0.1, 0)], width=0.02)], np.array([0.4, 0.0]))
    assert list(line.contains(np.array([[0.45, 0.005], [0.45, 0.02]]))) == [True, False]
    assert ring.area() == pytest.approx(np.pi * (0.05**2 - 0.03**2), rel=0.05)
    # outside the ring: in its hole (the centre, 2.9 cm out) or beyond it (5.1 cm out); in the band neither
    assert list(ring.in_hole(np.array([[0.5, 0.0], [0.529, 0.0], [0.54, 0.0], [0.551, 0.0]]))) == [True, True, False, False]
    assert not rect.in_hole(np.array([[0.5, 0.0], [0.7, 0.0]])).any()  # shapes without a hole have none
    dot = Region([Shape(kind="disc", radius=0.01)], np.array([0.5, 0.0]))  # a second region inside the hole
    task = _toy_task([ring, dot], np.zeros((1, 3)))
    assert list(task.in_hole(np.array([[0.5, 0.0], [0.515, 0.0], [0.6, 0.0]]))) == [False, True, False]


def test_region_distance_matches_geometry():
    """Distance to a region: 0 inside, the exact geometric distance outside."""
    ring = Region([Shape(kind="ring", radius=0.05, inner_radius=0.03)], np.array([0.5, 0.0]))
    pts = np.array([[0.54, 0.0], [0.5, 0.0], [0.57, 0.0], [0.5, -0.08], [0.5 + 0.06 / np.sqrt(2), 0.06 / np.sqrt(2)]])
    want = [0.0, 0.03, 0.02, 0.03, 0.01]
    assert ring.distance(pts) == pytest.approx(want, abs=1e-12)
    a = Region([Shape(kind="disc", radius=0.02)], np.array([0.4, 0.0]))
    b = Region([Shape(kind="rect", size=(0.02, 0.04))], np.array([0.6, 0.0]))
    task = _toy_task([a, b], np.zeros((1, 3)))
    # nearest region wins: 3 cm from the disc edge / 1 cm from the rect's left side
    assert task.distance(np.array([[0.45, 0.0], [0.58, 0.0], [0.6, 0.0]])) == pytest.approx([0.03, 0.01, 0.0], abs=1e-12)


def test_region_distance_matches_brute_force_for_every_pattern():
    """The analytic distance to each default pattern (ring, rotated rect, polyline band) equals the
    distance to the nearest inside sample of a fine grid, to the grid's resolution."""
    rng = np.random.default_rng(3)
    for pat in TaskConfig().patterns:
        reg = Region(pat.shapes, np.array([0.5, 0.0]), pat.name)
        x0, x1, y0, y1 = reg.bbox()
        h = 0.0004
        g = np.stack(np.meshgrid(np.arange(x0 - h, x1 + 2 * h, h), np.arange(y0 - h, y1 + 2 * h, h)), -1).reshape(-1, 2)
        ins = g[reg.contains(g)]
        pts = np.stack([rng.uniform(x0 - 0.03, x1 + 0.03, 200), rng.uniform(y0 - 0.03, y1 + 0.03, 200)], 1)
        want = np.sqrt(((pts[:, None] - ins[None]) ** 2).sum(-1)).min(1)
        want[reg.contains(pts)] = 0.0
        assert reg.distance(pts) == pytest.approx(want, abs=1.5 * h), pat.name  # <= h*sqrt(2) off


@pytest.mark.parametrize("task", ["collect", "split", "redistribute"])
def test_task_targets_are_inside_and_deterministic(task):
    r = load_recipe(overrides=[f"task.name={task}", "sim.num_particles=20", "cameras.width=48",
                               "cameras.height=48", "cameras.num_views=2"])
    with Scene(r.sim, r.cameras) as s1:
        t1 = make_task(s1, r.task, seed=5)
    with Scene(r.sim, r.cameras) as s2:
        t2 = make_task(s2, r.task, seed=5)
    np.testing.assert_array_equal(t1.target_positions, t2.target_positions)
    np.testing.assert_array_equal(t1.target_obs.rgb, t2.target_obs.rgb)
    m = task_metrics(t1.target_positions, t1, r.task)
    assert m["success"] and m["state_error"] == 0.0
    assert not task_metrics(t1.init_positions, t1, r.task)["success"]
    assert t1.target_obs.rgb.shape == (2, 48, 48, 3)
    # the initial pile starts task.start_margin inside the workspace (pushable from every side)
    x0, x1, y0, y1 = r.sim.workspace
    c = t1.init_positions[:, :2].mean(0)
    m = r.task.start_margin - 0.01  # the settled pile's mean may shift by a few mm
    assert x0 + m <= c[0] <= x1 - m and y0 + m <= c[1] <= y1 - m


@pytest.mark.parametrize("shape", ["sphere", "capsule"])
def test_other_particle_shapes_survive_pushes(shape):
    """Spheres and capsules stay on the table through pushes across the pile (PyBullet's capsule
    primitive used to be launched through the table by the box pusher on the first push)."""
    r = load_recipe(overrides=[f"sim.particle_shape={shape}", "sim.num_particles=30"])
    with Scene(r.sim, r.cameras) as sc:
        sc.random_pile(np.random.default_rng(0))
        c = sc.particle_states()[0][:, :2].mean(0)
        for k in range(2):
            res = sc.push(np.array([c[0] - 0.06, c[1] + 0.01 * k, c[0] + 0.04, c[1] + 0.01 * k]))
            assert not [i for i in res.issues if "table" in i], res.issues
        pos = sc.particle_states()[0]
        assert pos[:, 2].min() > 0.0 and pos[:, 2].max() < 0.05


@pytest.mark.parametrize("name", ["collect", "split", "redistribute"])
def test_num_target_regions_matches_the_drawn_regions(name):
    """num_target_regions (used where no task is drawn, e.g. the evaluation's recipe signature) says
    how many regions task_regions draws, for every task and every redistribute pattern."""
    from workbench.sim.tasks import num_target_regions, task_regions

    r = load_recipe(overrides=[f"task.name={name}"])
    patterns = [p.name for p in r.task.patterns] if name == "redistribute" else [r.task.pattern]
    for pat in patterns:
        cfg = load_recipe(overrides=[f"task.name={name}", f"task.pattern={pat}"]).task
        for seed in range(3):
            regions = task_regions(cfg, r.sim, np.random.default_rng(seed))
            assert len(regions) == num_target_regions(cfg)


def test_oracle_score_is_zero_exactly_at_success():
    from workbench.sim.tasks import oracle_score

    task, cfg, target = _two_disc_split()
    assert oracle_score(target, task, cfg) == 0.0
    # one particle 3 cm right of disc a (1 cm outside it): mean distance 0.005 + 0.01 * 1/2, and
    # region b now holds none of the two (shortfall 0.3 of split_min_fraction)
    p = np.array([[0.4, 0.0, 0.005], [0.43, 0.0, 0.005]])
    assert oracle_score(p, task, cfg) == pytest.approx(0.005 + 0.005 + 0.1 * 0.3)
    # closer is better
    q = np.array([[0.4, 0.0, 0.005], [0.425, 0.0, 0.005]])
    assert oracle_score(q, task, cfg) < oracle_score(p, task, cfg)
    # a push that raised a physics issue ranks after every clean outcome
    assert oracle_score(target, task, cfg, ["1 particle(s) fell through the table"]) == 1.0


def test_oracle_select_keeps_the_best_true_outcome_and_restores_exactly():
    """oracle_select tries each push on a snapshot: the scene ends in the state the best push produces
    when executed directly from the same start, and the other tries leave no trace."""
    from workbench.planning.episode import oracle_select
    from workbench.sim.tasks import oracle_score

    r = load_recipe(overrides=["sim.num_particles=6", "task.name=collect"])
    goal = Region([Shape(kind="disc", radius=0.03)], np.array([0.56, 0.0]))
    with Scene(r.sim, r.cameras) as sc:
        sc.spawn_particles(np.array([[0.48 + 0.012 * i, 0.0, 0.005] for i in range(6)]),
                           np.tile([1.0, 0, 0, 0], (6, 1)), np.full((6, 3), 0.6))
        sc.settle()
        start_pos, start_quat = sc.particle_states()
        task = TaskInstance("collect", 0, [goal], start_pos, start_quat, start_pos, start_quat, None)
        away = np.array([0.60, 0.06, 0.48, 0.06])  # sweeps empty table: nothing moves
        toward = np.array([0.44, 0.0, 0.52, 0.0])  # pushes the row into the disc
        for order in ([away, toward], [toward, away]):  # the best try first or last
            sc.set_particle_states(start_pos, start_quat)
            k, res, scores = oracle_select(sc, np.stack(order), task, r.task)
            pos, _ = sc.particle_states()
            best = 0 if order[0] is toward else 1
            assert k == best and scores[best] < scores[1 - best] and not res.issues
            assert oracle_score(pos, task, r.task) == pytest.approx(scores[best])
            assert scores[1 - best] == pytest.approx(oracle_score(start_pos, task, r.task), abs=1e-3)
            # the same push executed directly from the same start gives the same end state
            sc.set_particle_states(start_pos, start_quat)
            sc.push(toward)
            direct, _ = sc.particle_states()
            assert np.abs(direct - pos).max() < 1e-3


def test_collect_landing_fraction_lets_the_pusher_land_on_material():
    """collect.landing_fraction: 0 (the default) never puts the pusher down on material and draws the
    same pushes as before the option existed; 1 lets some pushes start on the pile."""
    from workbench.sim.collect import footprint_hits, sample_push

    sim = load_recipe().sim
    rng = np.random.default_rng(0)
    pile = np.concatenate([rng.uniform([0.45, -0.05], [0.55, 0.05], (60, 2)), np.full((60, 1), 0.005)], 1)

    def draws(frac, n=40, seed=1):
        g = np.random.default_rng(seed)
        return [sample_push(g, pile, sim, 0.9, (0.0, 0.01), (0.02, 0.06), frac) for _ in range(n)]

    def lands(u):
        d = (u[2:] - u[:2]) / np.linalg.norm(u[2:] - u[:2])
        return footprint_hits(u[:2], d, pile, sim)

    g = np.random.default_rng(1)  # the call without the option, on the same stream: the same 40 draws
    never, legacy = draws(0.0), [sample_push(g, pile, sim, 0.9, (0.0, 0.01), (0.02, 0.06)) for _ in range(40)]
    assert not any(lands(u) for u in never) and all(np.array_equal(a, b) for a, b in zip(never, legacy))
    assert sum(lands(u) for u in draws(1.0)) >= 10


def test_arranging_in_a_region_too_small_is_a_config_error():
    """A target region that cannot hold its particles (no spot for one, or a tower of them) is a
    one-line ConfigError, not an endless loop; one with room is filled."""
    from workbench.errors import ConfigError
    from workbench.sim.tasks import MAX_LAYERS, arrange_in_regions

    rng = np.random.default_rng(0)
    tiny = Region([Shape(kind="disc", radius=0.006)], np.array([0.5, 0.0]), name="tiny")
    with pytest.raises(ConfigError, match="target region tiny cannot hold 3 particles") as e:
        arrange_in_regions([tiny], 3, 0.01, rng, 0.005)
    assert "\n" not in str(e.value)
    narrow = Region([Shape(kind="disc", radius=0.012)], np.array([0.5, 0.0]))
    with pytest.raises(ConfigError, match=r"cannot hold 50 particles .*placed (\d+)"):
        arrange_in_regions([narrow], 50, 0.01, rng, 0.005)  # a few per layer: taller than MAX_LAYERS
    with pytest.raises(ConfigError, match="no area"):
        arrange_in_regions([Region([Shape(kind="disc", radius=0.0)], np.array([0.5, 0.0]))], 3, 0.01, rng, 0.005)
    wide = Region([Shape(kind="disc", radius=0.05)], np.array([0.5, 0.0]))
    pts = arrange_in_regions([wide], 50, 0.01, rng, 0.005)
    assert pts.shape == (50, 3) and pts[:, 2].min() == 0.005 and pts[:, 2].max() < 0.005 + MAX_LAYERS * 0.0105
