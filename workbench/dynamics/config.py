"""Recipe sections ``[model]`` and ``[train]``: the GNN dynamics f(Z_t, u_t) and its training."""

from __future__ import annotations

from dataclasses import dataclass

from workbench.config import spec


@dataclass
class ModelConfig:
    radius: float = spec(0.02, gt=0.0, help="omega: radius-graph threshold (m)")
    max_neighbors: int = spec(16, ge=1)
    hidden: int = spec(64, ge=4)
    message_passing_steps: int = spec(3, ge=0, help="Gamma")


@dataclass
class TrainConfig:
    out: str = spec("runs/default", help="run directory")
    resume: bool = False
    epochs: int = spec(20, ge=1)
    batch_size: int = spec(16, ge=1)
    lr: float = spec(1e-3, gt=0.0)
    rot_weight: float = spec(0.01, ge=0.0, help="lambda in the Gaussian Chamfer loss")
    val_fraction: float = spec(0.2, ge=0.0, lt=1.0)
    seed: int = spec(0, ge=0)
