"""Open-loop rollouts of dynamics checkpoints on D_GS episodes, and side-by-side comparison.

``rollout_episode`` starts from the observed Z_0 of an episode and applies the episode's recorded
pushes with the model only (no re-observation). Errors per step t (metres):

* ``chamfer_obs``  — position Chamfer between predicted Gaussians and the observed (fitted) Z_t;
* ``chamfer_gt``   — position Chamfer between predicted Gaussian centres and ground-truth particle
  centres (evaluation only);
* ``no_motion``    — the same Chamfer for the no-motion baseline Z_t := Z_0.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from workbench.dynamics.dataset import GSDataset
from workbench.dynamics.loss import position_chamfer
from workbench.errors import DataError
from workbench.perception.gaussians import Gaussians


@dataclass
class Rollout:
    name: str
    predicted: list[Gaussians]  # Z_hat_0 .. Z_hat_T (Z_hat_0 = observed Z_0)
    errors: list[dict]  # per step 1..T


def load_gs_episode(gs_dir: str | Path, episode: int | str):
    """``(name, frames, pushes, particles)`` of one D_GS episode, read and checked by :class:`GSDataset`.

    ``episode``: a name in the manifest, or a number ``i`` -- ``episode_{i:05d}`` where the episodes
    are numbered so (``workbench splat``), else the i-th in the manifest (the planner's transitions,
    ``episode_<task>_s<seed>_p<policy_seed>``)."""
    ds = GSDataset(gs_dir)
    names = ds.episode_names
    if isinstance(episode, int) or (isinstance(episode, str) and episode.isdigit()):
        i = int(episode)
        numbered = f"episode_{i:05d}"
        if numbered in names:
            name = numbered
        elif any(n.startswith("episode_") and n[8:].isdigit() for n in names) or not 0 <= i < len(names):
            raise DataError(f"episode {i} is not in {gs_dir} (has {len(names)}: {', '.join(names[:3])}"
                            f"{' ...' if len(names) > 3 else ''})")
        else:
            name = names[i]
    else:
        name = episode
    ep = ds.episode(name)
    if ep.particles is None:
        raise DataError(f"{ds.episode_dir(name)}: no particles.npy (the ground truth a rollout is scored on)")
    return name, ep.frames, ep.pushes, ep.particles.numpy()


def _chamfer(a: torch.Tensor, b: torch.Tensor) -> float:
    if len(a) == 0 or len(b) == 0:
        return float("nan")
    return float(position_chamfer(a, b))


@torch.no_grad()
def rollout_episode(model, name: str, zs: list[Gaussians], pushes: torch.Tensor, particles: np.ndarray,
                    steps: int | None = None) -> Rollout:
    steps = len(pushes) if steps is None else min(steps, len(pushes))
    z = zs[0]
    pred = [z]
    errors = []
    for t in range(steps):
        z = model(z, pushes[t : t + 1])
        pred.append(z)
        gt = torch.as_tensor(particles[t + 1], dtype=torch.float32)
        errors.append({
            "step": t + 1,
            "chamfer_obs": _chamfer(z.means, zs[t + 1].means),
            "chamfer_gt": _chamfer(z.means, gt),
            "no_motion": _chamfer(zs[0].means, zs[t + 1].means),
        })
    return Rollout(name, pred, errors)


TABLE_TITLE = "Position Chamfer (mm) of open-loop predictions vs observed Z_t (obs) and ground-truth particles (gt)"


def table_path(record: str | Path) -> Path:
    """Where rollout / compare write their error table beside the recording ``record``: ``<name>.md``.
    An existing file there that is not such a table is a :class:`DataError` (it is not overwritten)."""
    record = Path(record)
    md = record.with_suffix(".md")
    if md == record:
        raise DataError(f"--record {record}: the recording would be overwritten by its table ({md}); name it .rrd")
    if md.is_dir():
        raise DataError(f"{md} (the table beside --record {record}) is a directory; pick another --record")
    if md.is_file():
        try:
            ours = md.read_text(errors="replace").startswith(TABLE_TITLE)
        except OSError:
            ours = False
        if not ours:
            raise DataError(f"{md} (the table beside --record {record}) exists and is not a rollout table; "
                            "pick another --record")
    return md


def error_table(rollouts: dict[str, Rollout]) -> str:
    """Markdown table: rows = checkpoints, columns = errors at each step."""
    first = next(iter(rollouts.values()))
    steps = [e["step"] for e in first.errors]
    head = "| checkpoint | " + " | ".join(f"obs@{s}" for s in steps) + " | " + " | ".join(f"gt@{s}" for s in steps) + " |"
    sep = "|" + "---|" * (1 + 2 * len(steps))
    rows = [head, sep]
    base = "| no-motion | " + " | ".join(f"{e['no_motion'] * 1000:.2f}" for e in first.errors) + " | " + \
        " | ".join("" for _ in steps) + " |"
    for name, r in rollouts.items():
        rows.append(f"| {name} | " + " | ".join(f"{e['chamfer_obs'] * 1000:.2f}" for e in r.errors) + " | "
                    + " | ".join(f"{e['chamfer_gt'] * 1000:.2f}" for e in r.errors) + " |")
    rows.append(base)
    return TABLE_TITLE + "\n\n" + "\n".join(rows)


def record_rollouts(recorder, rollouts: dict[str, Rollout], zs: list[Gaussians], particles: np.ndarray,
                    pushes: torch.Tensor, particle_size: float, table: str) -> None:
    """One recording, each checkpoint under world/rollouts/<name>, beside observed Z and GT particles."""
    from workbench.recording.layout import ROLLOUTS, SPLATS

    palette = [(230, 90, 60), (60, 140, 230), (120, 200, 80), (200, 80, 200), (240, 200, 60)]
    T = len(next(iter(rollouts.values())).predicted)
    for t in range(T):
        recorder.set_time(push=t)
        recorder.log_splats(zs[t], path=SPLATS)
        quats = np.tile([1.0, 0, 0, 0], (particles.shape[1], 1))
        recorder.log_particles(particles[t], quats, particle_size, colors=np.full((particles.shape[1], 3), 0.6))
        if t < len(pushes):
            recorder.log_push(pushes[t].numpy())
        for k, (name, r) in enumerate(rollouts.items()):
            recorder.log_splats(r.predicted[t], path=f"{ROLLOUTS}/{name}", color_override=palette[k % len(palette)])
            if t >= 1:
                e = r.errors[t - 1]
                recorder.log_scalars(f"rollout/{name}", {"chamfer_obs_mm": 1000 * e["chamfer_obs"],
                                                         "chamfer_gt_mm": 1000 * e["chamfer_gt"]})
        if t >= 1:
            recorder.log_scalar("rollout/no_motion_mm", 1000 * next(iter(rollouts.values())).errors[t - 1]["no_motion"])
    recorder.log_text("tables", table, static=True)
