"""The end-game finisher on the end states of failed trials: does simulating on the perceived state finish them?

    python benchmarks/bench_finisher.py results/main/mpc-redistribute --seeds 1000002 1000006 ...
        [--pushes 6] [--set finish_samples=1 ...] [--true-state]

For each trial (default: every failed ring trial of the result directory), the logged pushes are
replayed with the episode's chain of fits (bench_endgame's replay: the end state and the fit the
planner saw there), the target is fitted, and then only the finisher acts
(:class:`workbench.planning.finisher.PhysicsFinisher`, the recipe's ``[plan]`` finish fields, with
``finish_stray`` lifted so it always engages): estimate the objects from the fit, simulate the
finishing candidates on them, execute the best, re-fit (warm), up to ``--pushes`` pushes or success.

Per trial it prints how well the objects were estimated (nearest-centre distances both ways, in the
plane; upper-layer counts), how many cubes are truly outside the region, outside the fitted support
(true positions) and estimated outside it, then the fraction in target after each push. With
``--true-state`` the finisher is handed the true positions and orientations instead of the estimate
(a control: what is left is the fitted support and the candidates).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_endgame import replay  # noqa: E402

from workbench.config import from_dict  # noqa: E402
from workbench.perception.fitting import fit_frame, warm_start  # noqa: E402
from workbench.planning.config import PlanConfig  # noqa: E402
from workbench.planning.finisher import PhysicsFinisher  # noqa: E402
from workbench.recipe import load_recipe  # noqa: E402
from workbench.sim.tasks import task_metrics  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results", type=Path, nargs="?", default=Path("results/main/mpc-redistribute"))
    ap.add_argument("--seeds", type=int, nargs="*", default=None, help="these trials (default: every failed ring)")
    ap.add_argument("--pushes", type=int, default=6, help="finisher pushes per end state")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a [plan] finish field, e.g. finish_samples=1")
    ap.add_argument("--true-state", action="store_true", help="hand the finisher the true poses (a control)")
    args = ap.parse_args()
    trials = [json.loads(x) for x in (args.results / "trials.jsonl").read_text().splitlines() if x.strip()]
    if args.seeds:
        picked = [t for t in trials if t["seed"] in set(args.seeds)]
    else:
        picked = [t for t in trials if t.get("regions") == ["ring"] and not t["success"] and "error" not in t]
    r = load_recipe(args.results / "config.toml")
    plan = {k: getattr(r.plan, k) for k in vars(r.plan)}
    for kv in args.sets:
        k, _, v = kv.partition("=")
        if not k.startswith("finish_") or k not in plan:
            raise SystemExit(f"--set {kv}: not a [plan] finish_ field")
        plan[k] = type(plan[k])(v)
    plan["finish_stray"] = r.sim.num_particles
    r.plan = from_dict(PlanConfig, plan)
    print("finish fields: " + ", ".join(f"{k} = {v}" for k, v in plan.items() if k.startswith("finish_")), flush=True)
    solved, ends = 0, []
    for t in picked:
        r.task.seed = t["seed"]
        scene, task, z = replay(r, t, fits=True)
        try:
            bg = scene.render_background()
            fit = lambda o, init=None: fit_frame(o.rgb, o.depth, scene.cameras, r.splat, r.sim.workspace,  # noqa: E731
                                                 background=(bg.rgb, bg.depth), init=init)[0]
            zt = fit(task.target_obs)
            with PhysicsFinisher(r.sim, r.cameras, r.plan) as fin:
                pos, quat = scene.particle_states()
                objs, n_est = fin.stray(z, zt)
                d = np.linalg.norm(objs[:, None, :2] - pos[None, :, :2], axis=-1)
                sd_true = fin.support(zt).signed_distance(pos[:, :2])
                m = task_metrics(pos, task, r.task)
                print(f"seed {t['seed']}: estimate -> true median {np.median(d.min(1)) * 1000:.1f} mm, p90 "
                      f"{np.percentile(d.min(1), 90) * 1000:.1f}; true -> estimate median {np.median(d.min(0)) * 1000:.1f}, "
                      f"p90 {np.percentile(d.min(0), 90) * 1000:.1f}; upper layer {int((objs[:, 2] > 0.01).sum())} "
                      f"(true {int((pos[:, 2] > 0.01).sum())}); outside the region {int((~task.contains(pos[:, :2])).sum())}, "
                      f"outside the fitted support {int((sd_true > 0).sum())} (estimated {n_est})", flush=True)
                steps = []
                for k in range(args.pushes):
                    if m["success"]:
                        break
                    t0 = time.perf_counter()
                    objs, n_est = fin.stray(z, zt)
                    q = None
                    if args.true_state:
                        objs, q = scene.particle_states()
                        n_est = int((fin.support(zt).signed_distance(objs[:, :2]) > r.plan.finish_margin).sum())
                    ch = fin.choose(objs, zt, quats=q)
                    if ch["push"] is None:
                        steps.append("(nothing outside the support)")
                        break
                    scene.push(ch["push"])
                    z = fit(scene.render(), init=warm_start(r.splat, len(t["log"]) + k + 1, z))
                    pos = scene.particle_states()[0]
                    m = task_metrics(pos, task, r.task)
                    steps.append(f"{m['fraction_in_target']:.2f} ({n_est} out, {len(ch['candidates'])} pushes, "
                                 f"{time.perf_counter() - t0:.0f} s)")
                solved += m["success"]
                ends.append(m["fraction_in_target"])
                print(f"  {'SOLVED' if m['success'] else 'not solved'}: " + " -> ".join(steps), flush=True)
        finally:
            scene.close()
    print(f"{solved}/{len(picked)} end states finished within {args.pushes} pushes; mean fraction in target at the "
          f"end {np.mean(ends) if ends else float('nan'):.3f}")


if __name__ == "__main__":
    main()
