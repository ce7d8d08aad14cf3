"""Two evaluation rows compared seed by seed: how many seeds each solved alone, and whether that
is more than chance.

    python benchmarks/bench_paired.py results/main/mpc-split results/partial/mpc-policyseed1-split
    python benchmarks/bench_paired.py A B --seeds 1000000-1000032
    python benchmarks/bench_paired.py A_run_with_30_pushes B --budget 20

On the seeds both result directories ran (or the ``--seeds`` given), prints each row's successes,
the 2 x 2 table (both / only A / only B / neither), the exact McNemar p-value of the discordant
seeds (:func:`workbench.evaluation.stats.mcnemar_exact`), Fisher's exact p-value of the two rates
as if unpaired (:func:`workbench.evaluation.stats.fisher_exact`), the mean state errors and the
paired difference B - A with a bootstrap interval, both rows' pooled success rate with an interval
that resamples seeds (the rate of one policy when A and B are two draws of it), and the seeds each
row solved alone.

Two rows of the same recipe that differ only in ``episode.policy_seed`` (the MPC's samples) measure
how much of a trial's outcome is the draw: the share of seeds that flip is what a single trial per
seed cannot tell apart from a change of method, machine or code.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from workbench.errors import WorkbenchError
from workbench.evaluation.eval import TRIALS_FILE, read_trials
from workbench.evaluation.stats import bootstrap_mean_interval, fisher_exact, mcnemar_exact


def read_row(d: Path) -> dict[int, dict]:
    """Seed -> trial record of result directory ``d``, read as `workbench eval --resume` reads it
    (a cut last line dropped); trials that raised an error are left out."""
    path = d / TRIALS_FILE
    if not path.is_file():
        raise SystemExit(f"{d}: no {TRIALS_FILE} (not a `workbench eval` result directory)")
    try:
        records, _ = read_trials(path)
    except WorkbenchError as e:
        raise SystemExit(str(e)) from None
    return {int(t["seed"]): t for t in records if "error" not in t}


def parse_seeds(text: str) -> list[int]:
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            lo, hi = (int(x) for x in part.split("-"))
            seeds.extend(range(lo, hi + 1))
        elif part:
            seeds.append(int(part))
    return seeds


def at_budget(trial: dict, budget: int | None) -> dict:
    """``trial`` as a run with at most ``budget`` pushes would have ended (None: as it ended). An
    episode stops at success, so its first ``budget`` pushes are those of the shorter run: a trial
    that went on past ``budget`` failed there, with the state error and fraction in target its
    per-push log holds after push ``budget``."""
    if budget is None or int(trial["steps"]) <= budget:
        return trial
    entry = next((e for e in trial.get("log", []) if int(e["step"]) == budget - 1), None)  # steps count from 0
    if entry is None:
        raise SystemExit(f"seed {trial['seed']}: no per-push log entry for push {budget}")
    return dict(trial, success=False, steps=budget, state_error=entry["state_error"],
                fraction_in_target=entry["fraction_in_target"])


def compare(a: dict[int, dict], b: dict[int, dict], seeds: list[int], budget: int | None = None) -> dict:
    """The paired comparison of rows ``a`` and ``b`` (seed -> trial) on ``seeds`` (at least one),
    each trial read at ``budget`` pushes (:func:`at_budget`; None = as it ran)."""
    if not seeds:
        raise ValueError("no seeds to compare")
    a = {s: at_budget(a[s], budget) for s in seeds}
    b = {s: at_budget(b[s], budget) for s in seeds}
    sa = np.array([bool(a[s]["success"]) for s in seeds])
    sb = np.array([bool(b[s]["success"]) for s in seeds])
    ea = np.array([a[s]["state_error"] for s in seeds], dtype=np.float64)
    eb = np.array([b[s]["state_error"] for s in seeds], dtype=np.float64)
    only_a = [s for s, x, y in zip(seeds, sa, sb) if x and not y]
    only_b = [s for s, x, y in zip(seeds, sa, sb) if y and not x]
    n = len(seeds)
    return {
        "n": n, "a": int(sa.sum()), "b": int(sb.sum()), "both": int((sa & sb).sum()),
        "neither": int((~sa & ~sb).sum()), "only_a": only_a, "only_b": only_b,
        "flip_share": (len(only_a) + len(only_b)) / n,
        "mcnemar_p": mcnemar_exact(len(only_a), len(only_b)),
        "fisher_p": fisher_exact(int(sa.sum()), n, int(sb.sum()), n),
        "state_error_a": float(ea.mean()),
        "state_error_b": float(eb.mean()),
        "state_error_diff": float((eb - ea).mean()),
        "state_error_diff_ci": bootstrap_mean_interval(eb - ea),
        # both rows as one sample of 2n trials: when they are two draws of one policy, the rate of
        # that policy, with an interval that resamples seeds (a seed's two trials share its task)
        "pooled_rate": float((sa.mean() + sb.mean()) / 2),
        "pooled_rate_ci": bootstrap_mean_interval((sa.astype(float) + sb) / 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path, help="result directory A (`workbench eval --out`)")
    ap.add_argument("b", type=Path, help="result directory B")
    ap.add_argument("--seeds", default="", help="only these seeds, e.g. 1000000-1000032,1000050 (default: all shared)")
    ap.add_argument("--budget", type=int, default=None, help="read both rows at this many pushes (a row run "
                    "with 30 pushes as a 20-push draw; default: as they ran)")
    ap.add_argument("--json", action="store_true", help="print the comparison as one JSON object")
    args = ap.parse_args()
    a, b = read_row(args.a), read_row(args.b)
    shared = sorted(set(a) & set(b))
    if args.seeds:
        wanted = parse_seeds(args.seeds)
        missing = [s for s in wanted if s not in a or s not in b]
        if missing:
            raise SystemExit(f"seeds not run by both rows: {missing[:10]}{' ...' if len(missing) > 10 else ''}")
        shared = sorted(set(wanted))
    if not shared:
        raise SystemExit(f"{args.a} and {args.b} share no seeds")
    r = compare(a, b, shared, args.budget)
    if args.json:
        print(json.dumps(r))
        return
    n = r["n"]
    within = f", read at {args.budget} pushes" if args.budget is not None else ""
    print(f"{n} seeds shared ({shared[0]}..{shared[-1]}){within}")
    print(f"  A {args.a}: {r['a']}/{n} solved, state error {1000 * r['state_error_a']:.1f} mm")
    print(f"  B {args.b}: {r['b']}/{n} solved, state error {1000 * r['state_error_b']:.1f} mm")
    print(f"  both {r['both']}, only A {len(r['only_a'])}, only B {len(r['only_b'])}, neither {r['neither']}"
          f"  -> {100 * r['flip_share']:.0f} % of the seeds differ")
    print(f"  McNemar exact p = {r['mcnemar_p']:.3f} (paired); Fisher exact p = {r['fisher_p']:.3f} (as if unpaired)")
    lo, hi = r["state_error_diff_ci"]
    print(f"  state error B - A: {1000 * r['state_error_diff']:+.2f} mm [{1000 * lo:+.2f}, {1000 * hi:+.2f}]")
    lo, hi = r["pooled_rate_ci"]
    print(f"  pooled (if A and B are two draws of one policy): {r['a'] + r['b']}/{2 * n} = {r['pooled_rate']:.3f}"
          f" [{lo:.3f}, {hi:.3f}] (bootstrap over seeds)")
    print(f"  only A: {r['only_a']}")
    print(f"  only B: {r['only_b']}")


if __name__ == "__main__":
    main()
