"""Recipe section ``[splat]``: fitting Gaussians to multi-view RGB-D frames (h(O_t))."""

from __future__ import annotations

from dataclasses import dataclass

from workbench.config import spec


@dataclass
class SplatConfig:
    out: str = spec("data/gs", help="output directory of D_GS")
    workers: int = spec(1, ge=1, le=64)
    resume: bool = False
    num_points: int = spec(300, ge=1, help="M: farthest-point-sampled initial Gaussians")
    iters_cold: int = spec(150, ge=0)
    iters_warm: int = spec(40, ge=0)
    ssim_weight: float = spec(0.2, ge=0.0, le=1.0, help="beta in L1 + beta (1 - SSIM)")
    depth_weight: float = spec(1.0, ge=0.0)
    min_opacity: float = spec(0.05, ge=0.0, le=1.0, help="drop Gaussians less opaque than this")
