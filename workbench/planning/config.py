"""Recipe sections ``[plan]`` and ``[episode]``: gradient MPC and closed-loop episodes."""

from __future__ import annotations

from dataclasses import dataclass

from workbench.config import spec


@dataclass
class PlanConfig:
    num_samples: int = spec(8, ge=1, help="K")
    num_iters: int = spec(20, ge=0, help="N gradient steps")
    horizon: int = spec(1, ge=1, help="T")
    lr: float = spec(0.01, gt=0.0)


@dataclass
class EpisodeConfig:
    max_pushes: int = spec(10, ge=1)
    checkpoint: str = spec("", help="'' = the checkpoint shipped with the package")
    summary: str = spec("", help="write the summary JSON here")
