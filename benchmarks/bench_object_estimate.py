"""How exact is the finisher's object estimate, and does camera resolution change it? Failed ring end states.

    python benchmarks/bench_object_estimate.py results/main/mpc-default-policyseed2-redistribute \\
        --trials 8 --sizes 128 256

For the first ``--trials`` failed ring trials of the result directory, at every camera size of
``--sizes`` (square images; the row's recipe otherwise): the logged pushes are replayed
(bench_endgame's ``cold_fit_end_state``), the end state and the target are fitted cold, the objects are estimated
as the finisher does (:meth:`workbench.planning.finisher.PhysicsFinisher.stray`), and the estimate
is compared with the true cubes: the distance from each true cube to the nearest estimated centre
in the table plane, and the finisher's count of stray cubes (outside the fitted target's support)
against the true count outside the region (the trial's logged fraction in target: the replay repeats
the logged end state). Prints one line per size; the time is the mean of a
replay and two fits.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_endgame import cold_fit_end_state  # noqa: E402

from workbench.evaluation.eval import TRIALS_FILE, read_trials  # noqa: E402
from workbench.planning.finisher import PhysicsFinisher  # noqa: E402
from workbench.recipe import load_recipe  # noqa: E402


def nearest_distances(true_xy: np.ndarray, est_xy: np.ndarray) -> np.ndarray:
    """(n,) distance from each true point to the nearest estimated one (both (., 2))."""
    d = np.linalg.norm(true_xy[:, None, :] - est_xy[None, :, :], axis=-1)
    return d.min(axis=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results", type=Path, nargs="?", default=Path("results/main/mpc-default-policyseed2-redistribute"))
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256], help="camera width = height, pixels")
    args = ap.parse_args()
    if args.trials < 1 or any(s < 16 for s in args.sizes):
        raise SystemExit("--trials must be >= 1 and every --sizes value >= 16")
    if not (args.results / TRIALS_FILE).is_file():
        raise SystemExit(f"not a result directory (no {TRIALS_FILE}): {args.results}")
    base = load_recipe(args.results / "config.toml")
    trials = read_trials(args.results / TRIALS_FILE)[0]
    picked = [t for t in trials if t.get("regions") == ["ring"] and not t["success"] and "error" not in t][: args.trials]
    if not picked:
        raise SystemExit(f"no failed ring trial in {args.results}")
    print(f"{len(picked)} failed ring end states of {args.results}: seeds {[t['seed'] for t in picked]}", flush=True)
    for size in args.sizes:
        r = dataclasses.replace(base, cameras=dataclasses.replace(base.cameras, width=size, height=size))
        finisher = PhysicsFinisher(r.sim, r.cameras, r.plan)  # builds no twin: only its estimate is used
        dist, counts, secs = [], [], []
        for t in picked:
            t0 = time.perf_counter()
            z, zt, pos, _ = cold_fit_end_state(r, t)
            secs.append(time.perf_counter() - t0)
            objs, est_out = finisher.stray(z, zt)
            dist.append(nearest_distances(pos[:, :2], objs[:, :2]))
            counts.append((round(len(pos) * (1.0 - t["fraction_in_target"])), est_out))
        finisher.close()
        mm = np.concatenate(dist) * 1e3
        c = np.array(counts)
        print(f"{size}x{size}: true cube -> nearest estimate median {np.median(mm):.2f} mm, 90th percentile "
              f"{np.percentile(mm, 90):.2f}, worst {mm.max():.1f}; stray cubes (true, estimated) {c.tolist()}, "
              f"mean |error| {np.abs(c[:, 0] - c[:, 1]).mean():.2f}; {np.mean(secs):.1f} s per end state", flush=True)


if __name__ == "__main__":
    main()
