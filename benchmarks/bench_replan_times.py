"""Where the replanning time of evaluation rows goes: per push kind, from their ``trials.jsonl``.

    python benchmarks/bench_replan_times.py results/main/mpc-default-policyseed2-redistribute [more dirs]
    python benchmarks/bench_replan_times.py results/partial/mpc-policyseed2-split --seeds 1000040-1000099

Nothing is re-run: every trial record holds each push's planning time (``plan_s``), how many planner
rounds it took (``plan_rounds``: the retry rounds add one when no candidate is predicted to beat not
pushing) and whether the end-game finisher simulated candidates (``finish.engaged``). Per directory it
prints the median replanning per push with its interquartile range and 90th percentile, the same
for one-round pushes where the finisher did not engage, one-round pushes where it engaged, and
pushes of 2 or more rounds (engaged or not), the median warm-start fit and push simulation per push, and the mean time per trial. The
medians are of every push of every trial (a long episode weighs more than a short one), as the
README reports them. Timings only compare within one machine and one load (``--workers``); ``--seeds``
keeps the trials of those task seeds (e.g. the part of a resumed row that one session made).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from bench_paired import parse_seeds, read_row


def push_kinds(trials: list[dict]) -> dict[str, list[float]]:
    """Planning time of every MPC push, by kind (every push is in "all")."""
    kinds: dict[str, list[float]] = {"all": [], "one round, finisher idle": [], "one round, finisher engaged": [],
                                     "2+ planner rounds": []}
    for t in trials:
        for step in t.get("log", []):
            s = step.get("plan_s")
            if s is None:
                continue
            kinds["all"].append(s)
            rounds = step.get("plan_rounds", 1)
            engaged = bool((step.get("finish") or {}).get("engaged", False))
            if rounds > 1:
                kinds["2+ planner rounds"].append(s)
            else:
                kinds["one round, finisher engaged" if engaged else "one round, finisher idle"].append(s)
    return kinds


def describe(xs: list[float]) -> str:
    if not xs:
        return "–"
    q1, med, q3, p90 = np.percentile(xs, [25, 50, 75, 90])
    return f"{len(xs):5d} pushes, median {med:.2f} s (IQR {q1:.2f}-{q3:.2f}, p90 {p90:.2f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+", type=Path)
    ap.add_argument("--seeds", default="", help="only these task seeds, e.g. 1000040-1000099,1000003")
    args = ap.parse_args()
    keep = set(parse_seeds(args.seeds)) if args.seeds else None
    for d in args.dirs:
        trials = [t for seed, t in sorted(read_row(d).items()) if keep is None or seed in keep]  # errors left out
        if not trials:
            print(f"{d}: no trials")
            continue
        ok = sum(bool(t["success"]) for t in trials)
        print(f"{d}: {len(trials)} trials, {ok} solved, "
              f"{np.mean([t['steps'] for t in trials]):.1f} pushes per trial, "
              f"{np.mean([t['wall_s'] for t in trials]):.1f} s per trial")
        for kind, xs in push_kinds(trials).items():
            print(f"  {kind:30s} {describe(xs)}")
        splat = [s for t in trials for s in t.get("splat_s", [])[1:]]  # [0] is the cold fit of frame 0
        sim = [s for t in trials for s in t.get("sim_s", [])]
        if splat and sim:
            print(f"  median warm-start fit {np.median(splat):.2f} s, push simulation {np.median(sim):.2f} s per push")


if __name__ == "__main__":
    main()
