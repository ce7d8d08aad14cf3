"""Recipe sections ``[model]`` and ``[train]``: the GNN dynamics f(Z_t, u_t) and its training."""

from __future__ import annotations

from dataclasses import dataclass

from workbench.config import SEED_MAX, spec


@dataclass
class ModelConfig:
    radius: float = spec(0.02, gt=0.0, help="omega: radius-graph threshold (m)")
    max_neighbors: int = spec(16, ge=1, help="nearest neighbours kept per Gaussian in the radius graph")
    hidden: int = spec(64, ge=4, help="width of node latents and MLPs")
    message_passing_steps: int = spec(3, ge=0, help="Gamma")
    message_hidden: int = spec(32, ge=1, help="width of the per-edge messages (kept narrow for speed)")
    layer_norm: bool = spec(True, help="LayerNorm after the encoder and every message-passing step")
    # Input / output normalisation.
    pos_scale: float = spec(0.05, gt=0.0, help="positions and push offsets are divided by this (m)")
    delta_scale: float = spec(0.02, gt=0.0,
                              help="network translation output unit (m): 2 cm, so pushes of up to ~10 cm "
                                   "are outputs of a few units (0.02 learnt faster than 0.01 in tests)")
    rot_scale: float = spec(0.1, gt=0.0, help="network rotation output unit (rad)")
    # Push geometry and its locality kernel.
    pusher_width: float = spec(0.10, gt=0.0, help="length of the pusher's long side, across the motion (m)")
    gate_margin: float = spec(0.03, ge=0.0,
                              help="push gate is 1 within this distance of the swept rectangle (m)")
    gate_width: float = spec(0.05, gt=0.0,
                             help="push gate falls smoothly to exactly 0 over this further distance (m)")


@dataclass
class TrainConfig:
    out: str = spec("runs/default", help="run directory")
    resume: bool = False
    epochs: int = spec(20, ge=1)
    batch_size: int = spec(16, ge=1)
    lr: float = spec(1e-3, gt=0.0)
    rot_weight: float = spec(0.01, ge=0.0, help="lambda in the Gaussian Chamfer loss")
    target: str = spec("fit", choices=["fit", "particles", "both"],
                       help="what f is trained to predict: 'fit' = the paper's Chamfer loss to the next fitted "
                            "Z_t+1; 'particles' = simulation only, every Gaussian of Z_t carried rigidly by the "
                            "particle it lies on (a per-Gaussian loss, no matching, no fit noise in the target); "
                            "'both' = the sum of the two losses")
    carry_dist: float = spec(0.012, gt=0.0,
                             help="with target = 'particles' or 'both': Gaussians farther than this from "
                                  "every particle centre are left out of the carried loss (m)")
    extra_data: list[str] = spec(
        default_factory=list, help="more D_GS directories whose episodes join those of the command's D_GS "
                                   "directory (e.g. a collection of short pushes next to material); "
                                   "val_fraction is held out of each")
    val_fraction: float = spec(0.2, ge=0.0, lt=1.0)
    seed: int = spec(0, ge=0, le=SEED_MAX)
    rollout_steps: int = spec(1, ge=1, help="open-loop steps per training sample (multi-step loss)")
    grad_clip: float = spec(1.0, ge=0.0, help="gradient-norm clip; 0 disables")
    eval_horizons: list[int] = spec(default_factory=lambda: [1, 3, 5], ge=1,
                                    help="validation rollout horizons (steps)")
    eval_batch_size: int = spec(64, ge=1, help="scenes per batch during validation")
    log_every: int = spec(10, ge=1, help="training steps between on_metrics calls")
    device: str = spec("cpu", help="torch device for training, e.g. 'cpu' or 'cuda'")
    progress: bool = spec(True, help="show a tqdm progress bar")

    def check(self) -> str | None:
        if not self.eval_horizons:
            return "eval_horizons must not be empty"
        return None



@dataclass
class RolloutConfig:
    """``workbench rollout`` / ``compare``: which D_GS episode to roll out open-loop."""

    data: str = spec("", help="a D_GS directory")
    episode: int = spec(0, ge=0, help="the episode: i = episode_{i:05d} (as `workbench splat` names them), or the "
                                      "i-th in the manifest where they are not numbered (the planner's transitions)")
    steps: int = spec(0, ge=0, help="pushes to roll out (0 = the whole episode)")
