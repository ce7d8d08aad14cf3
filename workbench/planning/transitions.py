"""The planner's own transitions as training data: an episode's fits, pushes and particle states as D_GS.

Every model the workbench trains on ``workbench collect``'s random pushes sees the states the
planner reaches (a nearly built ring, a stray cube next to a band) and the pushes it chooses there
only by chance. With ``episode.transitions_dir`` set, :func:`~workbench.planning.episode.run_episode`
writes what it observed and did as one D_GS episode in that directory, in the layout that
``workbench splat`` writes and ``workbench train`` reads (:mod:`workbench.dynamics.dataset`)::

    DIR/manifest.json                       {"format": "gs-mpc-gs", "episodes": [...], "source": "episodes", ...}
    DIR/episode_<task>_s<seed>_p<policy seed>/episode.json    pushes (the executed, clipped u_t), num_frames
    DIR/episode_.../z_000.safetensors ...   Z_0 .. Z_T as the episode fitted them (warm-started)
    DIR/episode_.../particles.npy, particle_quats.npy         the true particle states after every push

Training on such directories next to the random-push data is one round of data aggregation
(DAgger-style): collect with the current model, retrain on the union, evaluate. Each episode is
written under a temporary name and renamed when complete; the manifest lists the complete episodes
in the directory, rewritten after each one (``workbench eval`` rewrites it once more at the end, as its
workers write side by side).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from workbench.data.atomic import write_json_atomic
from workbench.perception.splat import FORMAT


def transition_episode_name(task: str, seed: int, policy_seed: int) -> str:
    return f"episode_{task}_s{seed}_p{policy_seed}"


def complete_episodes(out: Path) -> list[str]:
    return sorted(d.name for d in Path(out).glob("episode_*") if (d / "episode.json").is_file())


def write_transitions_manifest(out: str | Path, **info) -> list[str]:
    """(Re)write ``out/manifest.json`` listing every complete episode in ``out``; returns their names."""
    out = Path(out)
    names = complete_episodes(out)
    if names:
        write_json_atomic(out / "manifest.json", {"format": FORMAT, "version": 1, "episodes": names,
                                                  "source": "episodes", **info})
    return names


def write_transitions(out: str | Path, name: str, frames: list, pushes: list, particle_pos: list,
                      particle_quat: list, meta: dict) -> Path | None:
    """Write one episode (``len(frames) == len(pushes) + 1``) atomically as ``out/name``; None without a push."""
    if not pushes:
        return None
    if len(frames) != len(pushes) + 1 or len(particle_pos) != len(frames) or len(particle_quat) != len(frames):
        raise ValueError(f"{len(frames)} frames, {len(pushes)} pushes, {len(particle_pos)} particle states: "
                         "expected frames = particle states = pushes + 1")
    out = Path(out)
    tmp = out / f".{name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for t, z in enumerate(frames):
        z.save(tmp / f"z_{t:03d}.safetensors", metadata={"episode": name, "frame": str(t)})
    np.save(tmp / "particles.npy", np.asarray(particle_pos, dtype=np.float32))
    np.save(tmp / "particle_quats.npy", np.asarray(particle_quat, dtype=np.float32))
    write_json_atomic(tmp / "episode.json", {"name": name, "pushes": [list(map(float, u)) for u in pushes],
                                             "num_frames": len(frames), **meta})
    final = out / name
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final
