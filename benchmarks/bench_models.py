"""Several checkpoints on the same held-out episodes: open-loop Chamfer error per horizon.

    python benchmarks/bench_models.py [--data data/model-128ep/gs]
        [--checkpoints workbench/assets/default-model.safetensors results/models/model-128ep.safetensors]
        [--horizons 1 3 5] [--unseen]

Every checkpoint names the episodes it trained on (``data.train_episodes`` in its metadata). This
scores each checkpoint on the episodes of ``--data`` that *none* of them trained on, so models
trained on different amounts of data are compared on the same unseen pushes (``workbench
compare`` does one episode with a recording; this is the table over many). Episode names are
compared (a model trained on several directories counts only its episodes of ``--data``), so the
D_GS directories should come from collections with the same ``collect.seed``
(episode ``e`` of seed ``s`` is the same simulation in every collection; the fits may differ).
Prints, per checkpoint, the mean position Chamfer to the observed Gaussians and to the particle
centres at each horizon, next to the no-motion baseline, and the ratio to the first checkpoint.
Where the fits have ``particle_quats.npy``, also the *carried* error: the mean distance of every
predicted Gaussian to where its own particle took it (no matching, so a cube-sized move that a
Chamfer metric can absorb still counts).

The default D_GS directory is made by ``recipes/model-128ep.toml`` (collect + splat, ~40 min on two
cores); without it the benchmark says so and exits.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from workbench.dynamics.dataset import GSDataset
from workbench.dynamics.loss import position_chamfer_batched
from workbench.dynamics.train import load_checkpoint, read_checkpoint_meta, evaluate
from workbench.planning.episode import DEFAULT_CHECKPOINT


def collect_seed(gs_dir: Path):
    """The ``collect.seed`` of the D_RGBD collection a D_GS directory was fitted from (None if unknown)."""
    try:
        src = json.loads((gs_dir / "manifest.json").read_text()).get("source")
        return json.loads((Path(src) / "manifest.json").read_text()).get("seed") if src else None
    except (OSError, ValueError):
        return None


def trained_names(meta: dict, data: Path) -> list[str]:
    """The episode names of ``data`` a checkpoint trained on. A model trained on several D_GS
    directories names its episodes ``DIR/episode_x``: those count by their bare name where DIR is
    ``data`` or was collected with the same seed (the same simulations), others not at all."""
    out = []
    root, seed = data.resolve(), collect_seed(data)
    for e in meta.get("data", {}).get("train_episodes", []):
        d, sep, name = e.rpartition("/")
        if not sep:
            out.append(e)
        elif Path(d).resolve() == root or (seed is not None and collect_seed(Path(d)) == seed):
            out.append(name)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=Path("data/model-128ep/gs"))
    ap.add_argument("--checkpoints", nargs="+", type=Path,
                    default=[DEFAULT_CHECKPOINT, Path("results/models/model-128ep.safetensors")])
    ap.add_argument("--horizons", nargs="+", type=int, default=[1, 3, 5])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--unseen", action="store_true",
                    help="every episode of --data is unseen (a collection with another collect.seed, whose "
                         "episode names repeat the training collection's): skip the name check")
    ap.add_argument("--episodes", nargs="+", default=None,
                    help="score exactly these episodes of --data (e.g. a checkpoint's validation episodes); "
                         "skips the name check")
    args = ap.parse_args()
    if not (args.data / "manifest.json").exists():
        print(f"bench_models: no D_GS directory at {args.data} (make it with: workbench collect --recipe "
              "recipes/model-128ep.toml && workbench splat data/model-128ep/rgbd --recipe recipes/model-128ep.toml); "
              "skipped")
        return
    torch.set_num_threads(args.threads)
    ds = GSDataset(args.data)
    metas = [read_checkpoint_meta(c) for c in args.checkpoints]
    trained = set().union(*(trained_names(m, args.data) for m in metas))
    if args.episodes:
        unknown = sorted(set(args.episodes) - set(ds.episode_names))
        if unknown:
            sys.exit(f"bench_models: {args.data} has no episode {unknown[0]}")
        episodes = sorted(set(args.episodes))
    else:
        episodes = [e for e in sorted(ds.episode_names) if args.unseen or e not in trained]
    if not episodes:
        sys.exit(f"bench_models: every episode of {args.data} was trained on by one of the checkpoints")
    print(f"{len(episodes)} of {len(ds.episode_names)} episodes of {args.data} unseen by all "
          f"{len(args.checkpoints)} checkpoints")
    rows = []
    for c, meta in zip(args.checkpoints, metas):
        model, _ = load_checkpoint(c)
        rot = float(meta.get("train_config", {}).get("rot_weight", 0.01))
        rows.append((c, len(meta.get("data", {}).get("train_episodes", [])), evaluate(model, ds, episodes, args.horizons, rot)))
    first = rows[0][2]
    for c, n_train, m in rows:
        cells = []
        for h in sorted(set(args.horizons)):
            key = f"val/chamfer_h{h}"
            if key not in m:
                continue
            carried = m.get(f"val/carried_h{h}")
            per_gaussian = f"; carried {carried * 1e3:.1f} mm" if carried is not None else ""
            cells.append(f"h{h} {m[key] * 1e3:.1f} mm (x{m[key] / first[key]:.2f}; particles "
                         f"{m.get(f'val/particles_h{h}', float('nan')) * 1e3:.1f} mm{per_gaussian})")
        print(f"{c} ({n_train} training episodes): " + ", ".join(cells))
    base = ", ".join(f"h{h} {first[f'val/baseline_h{h}'] * 1e3:.1f} mm" for h in sorted(set(args.horizons))
                     if f"val/baseline_h{h}" in first)
    carried_base = ", ".join(f"h{h} {first[f'val/carried_baseline_h{h}'] * 1e3:.1f} mm"
                             for h in sorted(set(args.horizons)) if f"val/carried_baseline_h{h}" in first)
    print(f"no-motion baseline: {base}" + (f" (carried {carried_base})" if carried_base else ""))
    # the particle metric's floor: an observed fit itself against the particle centres of its frame
    floor = []
    for name in episodes:
        ep = ds.episode(name)
        if ep.particles is None:
            continue
        for t in range(1, ep.num_pushes + 1):
            g, p = ep.frames[t].means, ep.particles[t].to(ep.frames[t].means.dtype)
            floor.append(float(position_chamfer_batched(g, None, p, None, 1)[0]))
    if floor:
        print(f"observed fits against their particle centres (the floor of the particle metric): "
              f"{sum(floor) / len(floor) * 1e3:.1f} mm over {len(floor)} frames")


if __name__ == "__main__":
    main()
