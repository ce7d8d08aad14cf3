"""Several draws of one policy (evaluation rows that differ only in ``episode.policy_seed``) pooled
into one success rate, within a push budget, with an interval that resamples seeds.

    python benchmarks/bench_pooled.py results/main/mpc-finish-near-redistribute \\
        results/main/mpc-default-policyseed1-redistribute results/main/mpc-default-policyseed2-redistribute
    python benchmarks/bench_pooled.py --budget 20 results/main/mpc-default-policyseed*-push30-redistribute

A trial counts as solved within ``--budget`` pushes when it succeeded after at most that many
pushes (an episode stops at success, so a row run with 30 pushes is also a 20-push draw: its first
20 pushes are those of a 20-push run). Each seed's draws share its task (pile, target), so the
interval is a percentile bootstrap of the mean over the seeds of each seed's solved share
(:func:`workbench.evaluation.stats.bootstrap_mean_interval`), not a binomial interval over all the
trials. Prints the pooled rate, every row's own count and the counts per target region (pattern),
or one JSON object with ``--json``. Only the seeds every row ran are pooled (``--seeds`` names them).

``--hole-rows H1 H2 ...`` (one per row, in order) replaces each row's trials on targets with a hole
(``target_hole``: redistribute's ring) by the same seeds' trials of the matching hole row, a draw of
the same policy seed that ran the rings with other ring-only settings (``plan.finish_stray_hole``,
``finish_samples_hole``; lines and corners plan the same under them): the pooled rate of a policy that
differs from the rows only on the ring, where rows of different push budgets cannot be composed into
one row (``scripts/compose_by_target.py`` does that where they can).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_paired import parse_seeds, read_row  # noqa: E402

from workbench.evaluation.stats import bootstrap_mean_interval  # noqa: E402


def solved_within(trial: dict, budget: int | None) -> bool:
    """Whether ``trial`` succeeded within ``budget`` pushes (None = the row's own budget)."""
    return bool(trial["success"]) and (budget is None or int(trial["steps"]) <= budget)


def pool(rows: list[dict[int, dict]], seeds: list[int], budget: int | None = None) -> dict:
    """Rows (seed -> trial) pooled on ``seeds`` (non-empty, run by every row) within ``budget`` pushes."""
    if not rows or not seeds:
        raise ValueError("nothing to pool: no rows or no seeds")
    solved = np.array([[solved_within(r[s], budget) for s in seeds] for r in rows])  # rows x seeds
    per_pattern: dict[str, list[int]] = {}
    for i, s in enumerate(seeds):
        name = "+".join(rows[0][s].get("regions") or ["?"])
        c = per_pattern.setdefault(name, [0, 0])
        c[0] += int(solved[:, i].sum())
        c[1] += len(rows)
    return {
        "rows": len(rows), "seeds": len(seeds), "budget": budget,
        "solved": int(solved.sum()), "trials": int(solved.size), "rate": float(solved.mean()),
        "rate_ci": bootstrap_mean_interval(solved.mean(axis=0)),
        "per_row": [int(x) for x in solved.sum(axis=1)],
        "per_pattern": {k: {"solved": v[0], "trials": v[1]} for k, v in sorted(per_pattern.items())},
    }


def with_hole_trials(row: dict[int, dict], hole_row: dict[int, dict], where: str = "") -> dict[int, dict]:
    """``row`` with its trials on targets with a hole replaced by ``hole_row``'s of the same seeds (each
    a trial with a hole, of the same policy seed); SystemExit naming ``where`` if one is missing."""
    out = dict(row)
    for seed, t in row.items():
        if not t.get("target_hole"):
            continue
        h = hole_row.get(seed)
        if h is None or not h.get("target_hole"):
            raise SystemExit(f"{where}: seed {seed} has a hole in the row but no trial with one in its hole row")
        if h.get("policy_seed", 0) != t.get("policy_seed", 0):
            raise SystemExit(f"{where}: seed {seed} ran policy seed {h.get('policy_seed', 0)} in the hole row, "
                             f"{t.get('policy_seed', 0)} in the row")
        out[seed] = h
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rows", type=Path, nargs="+", help="result directories (`workbench eval --out`), draws of one policy")
    ap.add_argument("--budget", type=int, default=None, help="count trials solved within this many pushes "
                    "(default: each row's own budget)")
    ap.add_argument("--seeds", default="", help="only these seeds, e.g. 1000000-1000099 (default: those every row ran)")
    ap.add_argument("--json", action="store_true", help="print the result as one JSON object")
    ap.add_argument("--hole-rows", type=Path, nargs="+", default=[], help="one per row: its trials on targets "
                    "with a hole replace the row's (the same seeds and policy seed)")
    args = ap.parse_args()
    if args.budget is not None and args.budget < 1:
        raise SystemExit(f"--budget must be at least 1, got {args.budget}")
    if args.hole_rows and len(args.hole_rows) != len(args.rows):
        raise SystemExit(f"--hole-rows needs one row per row: {len(args.hole_rows)} for {len(args.rows)}")
    rows = [read_row(d) for d in args.rows]
    rows = [with_hole_trials(r, read_row(h), str(h)) for r, h in zip(rows, args.hole_rows)] or rows
    shared = sorted(set.intersection(*(set(r) for r in rows)))
    if args.seeds:
        wanted = parse_seeds(args.seeds)
        missing = [s for s in wanted if s not in shared]
        if missing:
            raise SystemExit(f"seeds not run by every row: {missing[:10]}{' ...' if len(missing) > 10 else ''}")
        shared = wanted
    if not shared:
        raise SystemExit("the rows share no seeds")
    r = pool(rows, shared, args.budget)
    if args.json:
        print(json.dumps(r))
        return
    within = "its own budget" if args.budget is None else f"{args.budget} pushes"
    print(f"{r['rows']} rows x {r['seeds']} seeds ({shared[0]}..{shared[-1]}), solved within {within}:")
    for i, (d, k) in enumerate(zip(args.rows, r["per_row"])):
        print(f"  {d}" + (f" (its rings: {args.hole_rows[i]})" if args.hole_rows else "") + f": {k}/{r['seeds']}")
    lo, hi = r["rate_ci"]
    print(f"  pooled {r['solved']}/{r['trials']} = {r['rate']:.3f} [{lo:.3f}, {hi:.3f}] (bootstrap over seeds)")
    print("  per pattern: " + ", ".join(f"{k} {v['solved']}/{v['trials']}" for k, v in r["per_pattern"].items()))


if __name__ == "__main__":
    main()
