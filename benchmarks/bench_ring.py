"""Why the ring fails: where its cubes end up, whether its end states can be finished, and what the model says.

    python benchmarks/bench_ring.py results/main/mpc-redistribute [--seeds 1000014 1000008 ...]
        [--finish-steps 6] [--rank] [--checkpoint CKPT]

For every failed *ring* trial of a `workbench eval` result directory (or the given seeds), the
logged pushes are replayed in the simulator (bit-identical to the log: bench_endgame's replay), and
it prints

* **trace** -- after every push, the cubes in the hole (inside the inner radius) and beyond the band;
* **finish** -- a scripted finisher that reads the true state: each step, for every cube outside the
  band, six short radial pushes (out of the hole, or in from beyond; the blade put down 1.2 or 2 cm
  behind the cube, centred on it or 3 cm to either side, long enough to leave the cube 7 mm inside
  the edge it crosses) are each tried in the simulator and the best true outcome
  (:func:`workbench.sim.tasks.oracle_score`) is kept, up to ``--finish-steps`` steps. It knows the
  ring's geometry, so it is an existence proof that the end state can be finished with this pusher,
  not a policy;
* with ``--pushes`` (instead of the finisher): where the hole's cubes come from. Every logged push
  of the trials, by whether the blade is put down over the hole and by how close its front comes to
  the ring's centre at the end of the push (the blade's nearest point, minus the inner radius:
  < 0 = it stops short of the hole), with the cubes it carried into / out of the hole and beyond
  the band. ``--all`` takes every ring trial, solved or not. With ``--predict`` too, the episode's
  chain of fits is repeated and every push is also predicted by the model (``--checkpoint``) from
  the fit it was planned on: the Gaussian mass (opacity-weighted count, scaled to 50 cubes) the model
  puts into the hole against what the next fit shows, and how often the planner's logged predicted
  and observed costs fell for the pushes that filled the hole -- whether the model misses those
  cubes, or the cost accepts them;
* with ``--rank``, at the end state: how the planner ranks the finisher's first-step candidates. The
  model's predicted cost (without the landing penalty), the planner's own cost on a fit of each
  candidate's true outcome, and the true score; Spearman rank correlations between them, and how many
  candidates the landing penalty saturates. This says whether the cost or the model is what cannot
  see the finishing pushes. Also the planner's cost of the fit of now *carried* by each candidate's
  true particle motion (``dataset.carried_targets``): what a perfect model of ``train.target =
  "particles"`` would predict, free of the fresh fit's noise.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_endgame import replay  # noqa: E402

from workbench.dynamics.dataset import carried_targets  # noqa: E402
from workbench.dynamics.train import load_checkpoint  # noqa: E402
from workbench.perception.fitting import fit_frame, warm_start  # noqa: E402
from workbench.perception.gaussians import Gaussians  # noqa: E402
from workbench.planning.episode import DEFAULT_CHECKPOINT, clip_push, oracle_select  # noqa: E402
from workbench.planning.mpc import GradientMPC  # noqa: E402
from workbench.recipe import load_recipe  # noqa: E402
from workbench.sim.scene import Scene  # noqa: E402
from workbench.sim.tasks import make_task, oracle_score, task_metrics  # noqa: E402


def ring_of(task):
    (shape,) = task.regions[0].shapes
    return task.regions[0].anchor + np.asarray(shape.center), shape.inner_radius, shape.radius


def counts(pos, centre, r_in, r_out) -> tuple[int, int]:
    rr = np.linalg.norm(pos[:, :2] - centre, axis=1)
    return int((rr < r_in).sum()), int((rr > r_out).sum())


def finisher_candidates(pos, centre, r_in, r_out, sim) -> np.ndarray:
    rr = np.linalg.norm(pos[:, :2] - centre, axis=1)
    cands = []
    for i in np.flatnonzero((rr < r_in) | (rr > r_out)):
        e = (pos[i, :2] - centre) / max(rr[i], 1e-9)
        side = np.array([-e[1], e[0]])
        sgn, goal = (1.0, r_in + 0.007) if rr[i] < r_in else (-1.0, r_out - 0.007)
        for off in (0.0, 0.03, -0.03):
            for back in (0.012, 0.02):
                s = pos[i, :2] - sgn * back * e + off * side
                # the blade's face and half a cube lie ~9 mm ahead of its centre line
                length = max(abs(goal - rr[i]) + back - 0.009, sim.min_push_length)
                cands.append(clip_push(np.concatenate([s, s + sgn * length * e]), sim))
    return np.asarray(cands).reshape(-1, 4)


def blade_depth(point, direction, centre, r_in, length) -> float:
    """How far the blade (a segment of ``length`` through ``point``, perpendicular to ``direction``)
    reaches into the hole: inner radius minus the segment's distance to the centre (> 0: over it)."""
    d = np.asarray(direction, dtype=np.float64)
    n = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-12)
    w = np.clip((centre - point) @ n, -length / 2, length / 2)
    return float(r_in - np.linalg.norm(point + w * n - centre))


PUSH_BINS = (-np.inf, -0.03, -0.02, -0.01, 0.0, 0.01, 0.02, np.inf)


def push_table(rows: list[dict]) -> str:
    """Per (blade put down over the hole?, end depth bin): pushes, cubes into / out of the hole and
    beyond the band."""
    out = ["put down | front at the end, vs the hole's edge | pushes | hole +in -out | beyond +in -out"]
    for over in (False, True):
        for lo, hi in zip(PUSH_BINS[:-1], PUSH_BINS[1:]):
            sel = [r for r in rows if r["over"] == over and lo <= r["depth"] < hi]
            if not sel:
                continue
            span = (f"< {hi * 100:+.0f} cm" if lo == -np.inf else f">= {lo * 100:+.0f} cm" if hi == np.inf
                    else f"{lo * 100:+.0f} to {hi * 100:+.0f} cm")
            tot = lambda k, sign: sum(max(sign * r[k], 0) for r in sel)  # noqa: E731
            out.append(f"{'over the hole' if over else 'clear of it':>13} | {span:>16} | {len(sel):6d} | "
                       f"+{tot('dh', 1):3d} -{tot('dh', -1):3d} | +{tot('db', 1):3d} -{tot('db', -1):3d}")
    return "\n".join(out)


def push_rows(trial: dict, task, trace: list[tuple[int, int]], length: float) -> list[dict]:
    """One row per logged push: put down over the hole, end depth, change of the hole / beyond counts."""
    centre, r_in, r_out = ring_of(task)
    prev = counts(task.init_positions, centre, r_in, r_out)
    rows = []
    for e, now in zip(trial["log"], trace):
        u = np.asarray(e["push"], dtype=np.float64)
        d = u[2:] - u[:2]
        rows.append({"over": blade_depth(u[:2], d, centre, r_in, length) > 0,
                     "depth": blade_depth(u[2:], d, centre, r_in, length),
                     "dh": now[0] - prev[0], "db": now[1] - prev[1]})
        prev = now
    return rows


def hole_predictions(recipe, trial: dict, model):
    """Replay ``trial`` with the episode's chain of fits (cold on frame 0, then warm-started), as
    :func:`replay` does; per push: the change of the true hole count, of the hole's mass in the
    model's prediction and in the next fit (both from the fit it was planned on), and the logged
    costs. Returns (rows, the hole / beyond counts after every push, the task)."""
    sim = recipe.sim
    with Scene(sim, recipe.cameras) as scene:
        task = make_task(scene, recipe.task, trial["seed"])
        centre, r_in, r_out = ring_of(task)
        pl = GradientMPC.for_sim(model, recipe.plan.for_regions(1), sim)
        bg = scene.render_background()

        def fit(obs, frame, prev):
            return fit_frame(obs.rgb, obs.depth, scene.cameras, recipe.splat, sim.workspace,
                             background=(bg.rgb, bg.depth), init=warm_start(recipe.splat, frame, prev))[0]

        def hole_mass(z) -> float:
            xy = z.means.detach()[:, :2].double().numpy()
            o = z.opacities.detach().double().numpy().reshape(-1)
            inside = np.linalg.norm(xy - centre, axis=1) < r_in
            return float((o * inside).sum() / max(o.sum(), 1e-9) * sim.num_particles)

        z = fit(scene.render(), 0, None)
        h0 = counts(scene.particle_states()[0], centre, r_in, r_out)[0]
        rows, trace = [], []
        for i, e in enumerate(trial["log"]):
            u = np.asarray(e["push"], dtype=np.float64)
            with torch.no_grad():
                zp = pl.step(z.repeat(1), torch.tensor(u[None], dtype=z.means.dtype))
            scene.push(u)
            z1 = fit(scene.render(), i + 1, z)
            trace.append(counts(scene.particle_states()[0], centre, r_in, r_out))
            h1 = trace[-1][0]
            rows.append({"true": h1 - h0, "pred": hole_mass(zp) - hole_mass(z), "seen": hole_mass(z1) - hole_mass(z),
                         "cost_before": e["cost_before"], "predicted": e["predicted_cost"], "after": e["cost_after"]})
            z, h0 = z1, h1
    return rows, trace, task


def prediction_table(rows: list[dict]) -> str:
    out = []
    for name, sel in (("into the hole", [r for r in rows if r["true"] > 0]),
                      ("out of the hole", [r for r in rows if r["true"] < 0]),
                      ("no change", [r for r in rows if r["true"] == 0])):
        if sel:
            out.append(f"{name}: {len(sel)} pushes, cubes {sum(r['true'] for r in sel):+d}; Gaussian mass predicted "
                       f"{sum(r['pred'] for r in sel):+.0f}, next fit {sum(r['seen'] for r in sel):+.0f}; predicted "
                       f"cost below the cost before on {sum(r['predicted'] < r['cost_before'] for r in sel)}, "
                       f"observed on {sum(r['after'] < r['cost_before'] for r in sel)}")
    a = np.array([r["pred"] for r in rows])
    b = np.array([r["seen"] for r in rows])
    if len(rows) > 2 and a.std() > 0 and b.std() > 0:
        out.append(f"all {len(rows)} pushes: correlation of the predicted and the next fit's change of the hole's "
                   f"mass {np.corrcoef(a, b)[0, 1]:+.2f}")
    return "\n".join(out)


def spearman(a, b) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def rank_report(recipe, model, scene, task, cands) -> str:
    """The finisher's candidates at the current state: model prediction vs planner cost of the fitted
    true outcome vs the true score. Leaves the scene as it found it."""
    sim = recipe.sim
    bg = scene.render_background()
    fit = lambda o, init=None: fit_frame(o.rgb, o.depth, scene.cameras, recipe.splat, sim.workspace,  # noqa: E731
                                         background=(bg.rgb, bg.depth), init=init)[0]
    zt, z = fit(task.target_obs), fit(scene.render())
    pl = GradientMPC.for_sim(model, recipe.plan.for_regions(1), sim)
    u = torch.tensor(cands, dtype=torch.float32)[:, None]
    with torch.no_grad():
        d_t = pl.density(zt)[0]
        now = float(pl.cost(z, d_t)[0])
        land = pl.landing(z.repeat(len(u)), u[:, 0]).numpy()
        pred = pl.score(z.repeat(len(u)), u, d_t, now).numpy() - pl.cfg.landing_weight * now * land
    base, t0 = scene.save_state(), scene.sim_time
    pos0, quat0 = (torch.as_tensor(a, dtype=z.dtype) for a in scene.particle_states())
    seen, carried, true = [], [], []
    for c in cands:
        scene.restore_state(base, t0)
        res = scene.push(c)
        z_seen = fit(scene.render(), init=z)  # the fit needs autograd; the cost does not
        pos1, quat1 = scene.particle_states()
        with torch.no_grad():
            seen.append(float(pl.cost(z_seen, d_t)[0]))
            # a perfect particle-carried model: the fit of now moved by the particles' true motion
            moved = carried_targets(z, pos0, quat0, torch.as_tensor(pos1, dtype=z.dtype),
                                    torch.as_tensor(quat1, dtype=z.dtype), recipe.train.carry_dist)
            z_moved = Gaussians(moved.means, moved.quats, z.scales, z.opacities, z.colors)
            carried.append(float(pl.cost(z_moved, d_t)[0]))
        true.append(oracle_score(pos1, task, recipe.task, res.issues))
    scene.restore_state(base, t0)
    scene.drop_state(base)
    seen, carried, true = np.asarray(seen), np.asarray(carried), np.asarray(true)
    return (f"rank: {len(cands)} candidates, cost now {now:.2f}; better than not pushing: predicted "
            f"{int((pred < now).sum())}, observed {int((seen < now).sum())}; landing penalty saturated "
            f"{int((land > 0.99).sum())}; {int(sum(t >= 1 for t in true))} raise a physics issue; Spearman "
            f"(predicted, true) {spearman(pred, true):+.2f}, (observed cost, true) {spearman(seen, true):+.2f}, "
            f"(predicted, observed cost) {spearman(pred, seen):+.2f}, (carried cost, true) "
            f"{spearman(carried, true):+.2f}, (predicted, carried cost) {spearman(pred, carried):+.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results", type=Path, nargs="?", default=Path("results/main/mpc-redistribute"),
                    help="a redistribute result directory of workbench eval (default: the main row)")
    ap.add_argument("--seeds", type=int, nargs="*", default=None, help="these trials (default: every failed ring)")
    ap.add_argument("--finish-steps", type=int, default=6)
    ap.add_argument("--rank", action="store_true", help="also rank the finisher's first candidates by the model")
    ap.add_argument("--checkpoint", default=None, help="the model for --rank (default: the shipped one)")
    ap.add_argument("--pushes", action="store_true", help="only the table of where the hole's cubes come from")
    ap.add_argument("--all", action="store_true", help="every ring trial, solved or not (default: the failed ones)")
    ap.add_argument("--predict", action="store_true", help="with --pushes: also the model's prediction of the "
                    "hole's mass for every push, from the episode's own fits (slow: re-fits every frame)")
    args = ap.parse_args()
    trials = [json.loads(x) for x in (args.results / "trials.jsonl").read_text().splitlines() if x.strip()]
    if args.seeds:
        picked = [t for t in trials if t["seed"] in set(args.seeds)]
    else:
        picked = [t for t in trials if t.get("regions") == ["ring"] and (args.all or not t["success"])
                  and "error" not in t]
    if args.pushes:
        model = None
        if args.predict:
            model, _ = load_checkpoint(Path(args.checkpoint) if args.checkpoint else DEFAULT_CHECKPOINT)
            model.eval()
        rows, pred = [], []
        for t in picked:
            r = load_recipe(args.results / "config.toml")
            r.task.seed = t["seed"]
            if model is not None:  # one replay, with the episode's fits, gives the trace too
                p, trace, task = hole_predictions(r, t, model)
                pred += p
            else:
                trace = []
                scene, task = replay(r, t, lambda sc, tk: trace.append(counts(sc.particle_states()[0], *ring_of(tk))))
                scene.close()
            rows += push_rows(t, task, trace, r.sim.pusher_length)
            print(f"seed {t['seed']} ({'solved' if t['success'] else 'failed'}): hole / beyond "
                  f"{'/'.join(map(str, counts(task.init_positions, *ring_of(task))))} at the start, then "
                  + " ".join(f"{h}/{b}" for h, b in trace), flush=True)
            if model is not None:
                print("  hole cubes (true change / predicted / next fit) "
                      + " ".join(f"{x['true']:+d}/{x['pred']:+.0f}/{x['seen']:+.0f}" for x in p), flush=True)
        print(f"{len(picked)} ring trials, {len(rows)} pushes:\n{push_table(rows)}")
        if pred:
            print(prediction_table(pred))
        return
    model = None
    if args.rank:
        model, _ = load_checkpoint(Path(args.checkpoint) if args.checkpoint else DEFAULT_CHECKPOINT)
        model.eval()
    finished = 0
    for t in picked:
        r = load_recipe(args.results / "config.toml")
        r.task.seed = t["seed"]
        trace = []
        scene, task = replay(r, t, lambda sc, tk: trace.append(counts(sc.particle_states()[0], *ring_of(tk))))
        try:
            centre, r_in, r_out = ring_of(task)
            pos = scene.particle_states()[0]
            m = task_metrics(pos, task, r.task)
            same = abs(m["state_error"] - t["state_error"]) < 1e-9
            print(f"seed {t['seed']}: replay {'matches the log' if same else 'DIFFERS from the log'}; end: in target "
                  f"{m['fraction_in_target']:.2f}; hole / beyond after each push: "
                  + " ".join(f"{h}/{b}" for h, b in trace), flush=True)
            if args.rank:
                cands = finisher_candidates(pos, centre, r_in, r_out, r.sim)
                print("  " + (rank_report(r, model, scene, task, cands) if len(cands)
                              else "rank: no cube outside the band, nothing to rank"), flush=True)
            steps = []
            for _ in range(args.finish_steps):
                if m["success"]:
                    break
                cands = finisher_candidates(pos, centre, r_in, r_out, r.sim)
                if not len(cands):
                    break
                oracle_select(scene, cands, task, r.task)
                pos = scene.particle_states()[0]
                m = task_metrics(pos, task, r.task)
                steps.append(f"{m['fraction_in_target']:.2f} ({'/'.join(map(str, counts(pos, centre, r_in, r_out)))})")
            finished += m["success"]
            print(f"  finisher: {'SUCCESS' if m['success'] else 'not finished'} after {len(steps)} push(es): "
                  f"{' -> '.join(steps)}", flush=True)
        finally:
            scene.close()
    print(f"{finished}/{len(picked)} ring end states finished by the scripted finisher "
          f"(up to {args.finish_steps} pushes)")


if __name__ == "__main__":
    main()
