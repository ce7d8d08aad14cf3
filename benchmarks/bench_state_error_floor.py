"""How small can the state error be? The Chamfer floor of a *perfect* manipulation.

The target of every task is one particular arrangement of the 50 particles inside the region(s)
(``make_task``). Another equally valid arrangement -- every particle inside, evenly spread -- is
still a few mm per particle away from it, so even a policy with success rate 1 has a state error
well above 0. This script measures that floor: per task it draws regions with the task's own sampler
(``task_regions``, default recipe; placement seeds of its own -- the floor depends on the regions'
size and shape, not on where they are), two arrangements of the same regions with the packing code
of ``make_task`` and reports the Chamfer distance (the ``state_error`` metric) between them
(unsettled centres; settling moves them by a few mm at most). It also reports how many of the 50
particles the packing stacks on others (centre above 1.5 particle sizes: the random sequential
placement, each centre at least 0.75 sizes inside the region, fills the first layer before the
region is full) and the floor in the table plane alone (the Chamfer distance of the centres' x, y).

The paper does not define its Chamfer distance beyond its name, so ``--readings`` also prints the
floor under the other readings in common use (``workbench.sim.tasks.CHAMFER_READINGS``, which every
episode summary and eval row also reports): the two directions averaged instead of summed; one
direction only (target -> state); mean *squared* nearest-neighbour distances summed (m^2, the
default reduction of PyTorch3D's ``chamfer_distance``); and the root of the averaged squares (m).
The workbench's metric stays the summed one; this only says which reading could put the paper's
2.7 / 4.1 / 8.1 mm above a perfect manipulation's floor.

``--gaussians`` reads the floor on the observed particles instead: each of the two arrangements is
settled in the simulator, rendered by the task's cameras and fitted (``fit_frame``, the episode's
recipe), and the readings are taken between the two fits' Gaussian means -- what an episode
summary reports as ``state_error_gaussians``. ``--num-points M`` sets the fit's Gaussian count
(``splat.num_points``, default that of the recipe) to see how the floor falls with a denser set.

``--fit-noise P`` measures what the fits alone add to that reading: per draw a task (``make_task``),
P pushes of the heuristic policy with warm-started fits as an episode makes them, then a cold fit
of the last frame; the readings between the two fits of the *same* frame.

Run: python benchmarks/bench_state_error_floor.py [trials] [seed_offset] [--readings]
     [--gaussians [--num-points M]] [--fit-noise P]
"""

import argparse

import numpy as np

from workbench.evaluation.report import PAPER_STATE_ERROR as PAPER  # the paper's Table II, m, per task
from workbench.recipe import load_recipe
from workbench.sim.tasks import (CHAMFER_READINGS, TASKS, arrange_in_regions, chamfer_np, chamfer_reading_unit,
                                 chamfer_readings, task_regions)


def run(trials: int, seed_offset: int, readings: bool = False) -> None:
    print(f"state error between two valid target arrangements, {trials} region draws")
    for task in TASKS:
        r = load_recipe(overrides=[f"task.name={task}"])
        sim = r.sim
        size = sim.particle_size
        z0 = 0.5 * size
        errs, errs_xy, stacked, reads = [], [], [], []
        for i in range(trials):
            regions = _regions(r, i, seed_offset)  # a pile centre as make_task draws it, then the regions
            a = arrange_in_regions(regions, sim.num_particles, size, np.random.default_rng([i, 2]), z0)
            b = arrange_in_regions(regions, sim.num_particles, size, np.random.default_rng([i, 3]), z0)
            errs.append(chamfer_np(a, b))
            reads.append(chamfer_readings(a, b))
            errs_xy.append(chamfer_np(a[:, :2], b[:, :2]))
            stacked += [int((x[:, 2] > z0 + size).sum()) for x in (a, b)]
        e, exy, st = np.array(errs), np.array(errs_xy), np.array(stacked)
        print(f"  {task:13s} mean {e.mean() * 1000:.1f} mm  (min {e.min() * 1000:.1f}, max {e.max() * 1000:.1f});"
              f"  in the table plane {exy.mean() * 1000:.1f} mm;  stacked particles per arrangement: median "
              f"{np.median(st):.0f} (min {st.min()}, max {st.max()})")
        if readings:
            for name, (_, what) in CHAMFER_READINGS.items():
                v = np.array([x[name] for x in reads])
                unit, scale = chamfer_reading_unit(name)
                print(f"    {name:9s} {v.mean() * scale:8.2f} {unit:5s} ({what})")
            print(f"    paper     {PAPER[task] * 1e3:8.2f} mm    ({PAPER[task]} in Table II; as m² "
                  f"{PAPER[task] * 1e6:.0f} mm²)")


def _regions(r, i: int, seed_offset: int):
    """The regions of draw ``i`` as ``run`` draws them (a pile centre first, for the "avoid the pile" rule)."""
    sim = r.sim
    rng = np.random.default_rng([seed_offset + i, 7919])
    x0, x1, y0, y1 = sim.workspace
    m = r.task.start_margin
    centre = np.array([rng.uniform(x0 + m, x1 - m), rng.uniform(y0 + m, y1 - m)])
    return task_regions(r.task, sim, np.random.default_rng([seed_offset + i, 1]), avoid_xy=centre)


def _fit(scene, r, bg, obs, init=None):
    """Z of one observation as an episode fits it (the recipe's splat settings, the scene's background;
    cold unless ``init`` is a warm start)."""
    from workbench.perception.fitting import fit_frame

    return fit_frame(obs.rgb, obs.depth, scene.cameras, r.splat, r.sim.workspace,
                     background=(bg.rgb, bg.depth), init=init)[0]


def run_gaussians(trials: int, seed_offset: int, num_points: int | None = None) -> None:
    """The floor on the fits' Gaussians: two valid arrangements, settled, rendered and fitted."""
    from workbench.sim.scene import Scene

    print(f"state error between the fits of two valid target arrangements, {trials} region draws")
    for task in TASKS:
        over = [f"task.name={task}"] + ([f"splat.num_points={num_points}"] if num_points else [])
        r = load_recipe(overrides=over)
        sim = r.sim
        on_g, on_c, counts = [], [], []
        with Scene(sim, r.cameras) as scene:
            bg = scene.render_background()
            scene.random_pile(np.random.default_rng([seed_offset, 5]))  # the particles (and their colours)
            identity = np.tile([1.0, 0.0, 0.0, 0.0], (sim.num_particles, 1))
            for i in range(trials):
                regions = _regions(r, i, seed_offset)
                means, centres = [], []
                for k in (2, 3):
                    x = arrange_in_regions(regions, sim.num_particles, sim.particle_size,
                                           np.random.default_rng([i, k]), scene.particle_rest_height)
                    scene.set_particle_states(x, identity)
                    scene.settle(max_seconds=1.0)
                    centres.append(scene.particle_states()[0])
                    means.append(_fit(scene, r, bg, scene.render()).means.detach().numpy())
                on_g.append(chamfer_readings(*means))
                on_c.append(chamfer_readings(*centres))
                counts += [len(m) for m in means]
        if min(counts) == 0:
            raise SystemExit(f"{task}: a fit kept no Gaussian")
        print(f"  {task:13s} {r.splat.num_points} initial Gaussians, {np.mean(counts):.0f} kept per fit on average")
        for name, (_, what) in CHAMFER_READINGS.items():
            unit, scale = chamfer_reading_unit(name)
            g = np.mean([x[name] for x in on_g]) * scale
            c = np.mean([x[name] for x in on_c]) * scale
            print(f"    {name:9s} Gaussians {g:8.2f} {unit:5s} cube centres (settled) {c:8.2f} {unit:5s} ({what})")
        print(f"    paper     {PAPER[task] * 1e3:8.2f} mm")


def run_fit_noise(trials: int, seed_offset: int, pushes: int) -> None:
    """The readings between a warm-started fit (after ``pushes`` heuristic pushes) and a cold fit of one frame."""
    from workbench.perception.fitting import warm_start
    from workbench.planning.episode import clip_push
    from workbench.planning.heuristics import FarthestToTargetPolicy
    from workbench.sim.scene import Scene
    from workbench.sim.tasks import make_task

    print(f"a warm-started fit after {pushes} pushes against a cold fit of the same frame, {trials} tasks")
    for task in TASKS:
        r = load_recipe(overrides=[f"task.name={task}"])
        sim = r.sim
        reads = []
        policy = FarthestToTargetPolicy()
        with Scene(sim, r.cameras) as scene:
            bg = scene.render_background()
            for i in range(trials):
                t = make_task(scene, r.task, seed_offset + i)
                centres = np.array([x.center() for x in t.regions])
                rng = np.random.default_rng([seed_offset + i, 11])
                obs = scene.render()
                z = _fit(scene, r, bg, obs)
                for step in range(pushes):
                    u = policy.act(z.means.detach().numpy(), t.contains, centres, sim.workspace,
                                   sim.max_push_length, rng)
                    scene.push(clip_push(np.asarray(u, dtype=np.float64), sim))  # as the episode does
                    obs = scene.render()
                    z = _fit(scene, r, bg, obs, warm_start(r.splat, step + 1, z))
                cold = _fit(scene, r, bg, obs)
                reads.append(chamfer_readings(cold.means.detach().numpy(), z.means.detach().numpy()))
        print(f"  {task:13s} " + "  ".join(
            f"{k} {np.mean([x[k] for x in reads]) * chamfer_reading_unit(k)[1]:.2f} {chamfer_reading_unit(k)[0]}"
            for k in CHAMFER_READINGS))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("trials", type=int, nargs="?", default=20, help="region draws per task (default 20)")
    ap.add_argument("seed_offset", type=int, nargs="?", default=1000000, help="first placement seed (default 1000000)")
    ap.add_argument("--readings", action="store_true", help="also the floor under other readings of the Chamfer distance")
    ap.add_argument("--gaussians", action="store_true",
                    help="the floor on the Gaussians of fits of the two arrangements (slower: two fits per draw)")
    ap.add_argument("--num-points", type=int, default=None, help="with --gaussians: splat.num_points of the fits")
    ap.add_argument("--fit-noise", type=int, default=0, metavar="P",
                    help="the readings between a warm fit after P heuristic pushes and a cold fit of the same frame")
    a = ap.parse_args()
    if a.fit_noise:
        run_fit_noise(a.trials, a.seed_offset, a.fit_noise)
    elif a.gaussians:
        run_gaussians(a.trials, a.seed_offset, a.num_points)
    else:
        run(a.trials, a.seed_offset, a.readings)


if __name__ == "__main__":
    main()
