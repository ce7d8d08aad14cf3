"""Recipe section ``[eval]``: evaluation trials."""

from __future__ import annotations

from dataclasses import dataclass

from workbench.config import spec


@dataclass
class EvalConfig:
    out: str = spec("results/default")
    trials: int = spec(20, ge=1)
    workers: int = spec(1, ge=1, le=64)
    resume: bool = False
    seed_offset: int = spec(1_000_000, ge=0, help="trial i uses seed seed_offset + i (disjoint from training)")
