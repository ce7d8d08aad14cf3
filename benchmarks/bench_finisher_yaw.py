"""Can the finisher estimate the cubes' yaws from a fit? Estimated against true yaws on failed ring end states.

    python benchmarks/bench_finisher_yaw.py results/main/mpc-redistribute [--trials 3]

For the first ``--trials`` failed ring trials of the result directory: the logged pushes are replayed
(bench_endgame's replay), the end state is fitted cold (as the episode fits frame 0), the objects and
their yaws are estimated (:func:`workbench.planning.finisher.estimate_objects` with ``yaws=True``) and
each estimate is compared, modulo 90 deg, with the true yaw of the nearest cube -- next to random yaws
(what the finisher uses without ``plan.finish_yaw``), with the count of tilted cubes (leaning on
others), whose yaw is not a rotation about the vertical.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_endgame import cold_fit_end_state  # noqa: E402

from workbench.planning.finisher import estimate_objects  # noqa: E402
from workbench.recipe import load_recipe  # noqa: E402


def yaw_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Degrees between yaws modulo 90 deg (a cube's symmetry)."""
    return np.degrees(np.abs(np.mod(a - b + np.pi / 4, np.pi / 2) - np.pi / 4))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results", type=Path, nargs="?", default=Path("results/main/mpc-redistribute"))
    ap.add_argument("--trials", type=int, default=3)
    args = ap.parse_args()
    r = load_recipe(args.results / "config.toml")
    trials = [json.loads(x) for x in (args.results / "trials.jsonl").read_text().splitlines() if x.strip()]
    picked = [t for t in trials if t.get("regions") == ["ring"] and not t["success"] and "error" not in t][: args.trials]
    rng = np.random.default_rng(0)
    est_all, rnd_all = [], []
    for t in picked:
        z, _, pos, quat = cold_fit_end_state(r, t, target=False)
        est, yaw = estimate_objects(z, len(pos), r.sim.particle_size, yaws=True)
        w, x, y, zq = quat.T
        true_yaw = np.arctan2(2 * (w * zq + x * y), 1 - 2 * (y * y + zq * zq))
        j = np.linalg.norm(est[:, None, :2] - pos[None, :, :2], axis=-1).argmin(1)
        err = yaw_error(yaw, true_yaw[j])
        rnd = yaw_error(rng.uniform(0, np.pi / 2, len(j)), true_yaw[j])
        tilted = int(((np.abs(x) + np.abs(y))[j] > 0.05).sum())
        print(f"seed {t['seed']}: {len(z.means)} Gaussians for {len(pos)} cubes; yaw error median {np.median(err):.1f} deg, "
              f"90th percentile {np.percentile(err, 90):.1f} (random yaws: {np.median(rnd):.1f}); {tilted} estimates "
              f"nearest a tilted cube", flush=True)
        est_all += err.tolist()
        rnd_all += rnd.tolist()
    print(f"all {len(est_all)} estimates: yaw error median {np.median(est_all):.1f} deg, 75th percentile "
          f"{np.percentile(est_all, 75):.1f}, 90th {np.percentile(est_all, 90):.1f}; random yaws median {np.median(rnd_all):.1f}")


if __name__ == "__main__":
    main()
