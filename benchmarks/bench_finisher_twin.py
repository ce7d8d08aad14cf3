"""How cheap can the finisher's physics twin be? Cheaper simulations of the same candidates, against the full one.

    python benchmarks/bench_finisher_twin.py results/main/mpc-redistribute [--trials 6]
        [--twin lift_height=0.025 --twin lift_height=0.025,settle_max_s=0.5 ...]

The finisher (:class:`workbench.planning.finisher.PhysicsFinisher`) spends its time simulating
pushes: per candidate the blade comes down from ``sim.lift_height`` (6 cm), pushes, lifts, and the
scene settles, at ``physics_hz`` with ``solver_iterations``. Its twin need not match the task's
simulator in what does not change the outcome. For the end states of failed ring trials (replayed
from the logged pushes, fitted once, objects estimated as the finisher does) this simulates the same
candidates (the finishing pushes and the episode's last push) on the full twin and on each
``--twin`` variant (comma-separated ``[sim]`` overrides), interleaved state by state, and prints per
variant: wall time per candidate and its ratio to the full twin's (measured in this run), how often
it picks the same push, the full twin's score of the push it picks minus the best full-twin score
(the regret, mm of mean support distance), and the rank correlation of the scores.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_endgame import cold_fit_end_state  # noqa: E402

from workbench.planning.finisher import PhysicsFinisher  # noqa: E402
from workbench.recipe import load_recipe  # noqa: E402

DEFAULT_TWINS = ("lift_height=0.025", "lift_height=0.025,settle_max_s=0.5",
                 "lift_height=0.025,solver_iterations=20", "lift_height=0.025,physics_hz=120")


def parse_twin(sim, spec: str):
    kw = {}
    for kv in spec.split(","):
        k, _, v = kv.partition("=")
        k = k.strip()
        if not hasattr(sim, k):
            raise SystemExit(f"--twin {spec}: [sim] has no field {k!r}")
        kw[k] = type(getattr(sim, k))(v)
    return dataclasses.replace(sim, **kw)


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) < 3:
        return float("nan")
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results", type=Path, nargs="?", default=Path("results/main/mpc-redistribute"))
    ap.add_argument("--trials", type=int, default=6, help="this many failed ring trials (the first ones)")
    ap.add_argument("--twin", action="append", default=[], help="a cheaper twin: [sim] overrides, e.g. lift_height=0.025")
    args = ap.parse_args()
    trials = [json.loads(x) for x in (args.results / "trials.jsonl").read_text().splitlines() if x.strip()]
    picked = [t for t in trials if t.get("regions") == ["ring"] and not t["success"] and "error" not in t][: args.trials]
    r = load_recipe(args.results / "config.toml")
    r.plan.finish_samples = 1
    specs = ["full"] + (args.twin or list(DEFAULT_TWINS))
    sims = [r.sim] + [parse_twin(r.sim, s) for s in specs[1:]]
    per = {s: {"time": [], "same": 0, "regret": [], "rho": [], "n": 0} for s in specs}
    for t in picked:
        z, zt, _, _ = cold_fit_end_state(r, t)
        last = np.asarray(t["log"][-1]["push"], dtype=np.float64)[None]
        scores = {}
        for s, sim in zip(specs, sims):
            with PhysicsFinisher(sim, r.cameras, r.plan) as fin:
                objs = fin.objects(z)
                t0 = time.perf_counter()
                ch = fin.choose(objs, zt, extra=last)
                dt = time.perf_counter() - t0
            n = len(ch["candidates"])
            scores[s] = np.asarray(ch["scores"])
            per[s]["time"].append(dt / max(n, 1))
            per[s]["n"] += n
        full = scores["full"]
        for s in specs:
            k = int(np.argmin(scores[s]))
            per[s]["same"] += int(k == int(np.argmin(full)))
            per[s]["regret"].append(1000 * (full[k] - full.min()))
            per[s]["rho"].append(spearman(full, scores[s]))
        print(f"seed {t['seed']}: {len(full)} pushes; " + "; ".join(
            f"{s}: {per[s]['time'][-1]:.2f} s/push, pick {int(np.argmin(scores[s]))}" for s in specs), flush=True)
    t_full = np.mean(per["full"]["time"])
    print(f"\n{len(picked)} end states, {per['full']['n']} pushes each twin (finish_samples = 1)")
    print(f"{'twin':45s} {'s/push':>7s} {'ratio':>6s} {'same pick':>9s} {'regret mm':>9s} {'rank rho':>8s}")
    for s in specs:
        p = per[s]
        print(f"{s:45s} {np.mean(p['time']):7.3f} {np.mean(p['time']) / t_full:6.2f} {p['same']:>5d}/{len(picked):<3d} "
              f"{np.mean(p['regret']):9.3f} {np.nanmean(p['rho']):8.2f}")


if __name__ == "__main__":
    main()
