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
    iters_cold: int = spec(100, ge=0, help="cold-fit Adam iterations (PSNR plateaus: +0.2 dB from 100 to 150)")
    iters_warm: int = spec(40, ge=0, help="warm-start iterations (init = Z_{t-1})")
    ssim_weight: float = spec(0.2, ge=0.0, le=1.0, help="beta in L1 + beta (1 - SSIM)")
    depth_weight: float = spec(1.0, ge=0.0)
    min_opacity: float = spec(0.05, ge=0.0, le=1.0, help="drop Gaussians less opaque than this")
    threads: int = spec(0, ge=0, le=64, help="torch intra-op threads during a fit; 0 = the CPUs this process may "
                        "keep busy (all of them in `workbench episode`, cpus // workers in the workers of `workbench "
                        "eval` and `workbench splat`). A fit's result does not depend on it (bit for bit: same pushes "
                        "and costs in a 5-push split episode with 1 and 2 threads). A warm fit alone took a median "
                        "2.66 s on 2 threads against 3.13 s on 1 (6 alternating repeats); in the split demo the "
                        "per-push medians were 3.72 against 3.91 s, within that slow machine's noise")
    # ---- point cloud (lift, crop, table removal, outliers)
    region_margin: float = spec(0.04, ge=0.0, help="reconstruct material this far (m) beyond the push workspace: "
                                "the cameras see it, and material pushed out of the workspace must stay in Z_t")
    table_height: float = spec(0.002, ge=0.0, help="points below this height (m) are the table and are removed")
    max_height: float = spec(0.1, gt=0.0, help="points above this height (m) are cropped away")
    outlier_neighbors: int = spec(16, ge=2, help="open3d statistical outlier removal: neighbours")
    outlier_std: float = spec(2.0, gt=0.0, help="open3d statistical outlier removal: std ratio")
    # ---- initialisation
    init_opacity: float = spec(0.7, gt=0.0, lt=1.0)
    init_scale_factor: float = spec(0.3, gt=0.0, help="isotropic std = this x mean distance to 3 nearest samples")
    max_scale: float = spec(0.02, gt=0.0, help="upper bound on every std (m) during the fit")
    min_scale: float = spec(1e-5, gt=0.0, help="lower bound on every std (m) during the fit. Warm re-fits flatten the "
                            "Gaussians onto the cube faces (geometric-mean std 1.5 -> 0.44 mm over 24 re-fits of one frame); "
                            "0.0008 keeps it at 1.7 mm, but the planner's density cost drifts nearly as much "
                            "(benchmarks/bench_warm_drift.py --set splat.min_scale=...)")
    # ---- optimiser (Adam; per-step sizes for a ~0.3 m scene and a ~100-iteration schedule)
    lr_means: float = spec(6e-4, ge=0.0, help="metres per step")
    lr_scales: float = spec(0.05, ge=0.0, help="on log-std")
    lr_quats: float = spec(0.01, ge=0.0)
    lr_opacities: float = spec(0.05, ge=0.0, help="on opacity logits")
    lr_colors: float = spec(0.03, ge=0.0)
    lr_final_ratio: float = spec(0.3, gt=0.0, le=1.0, help="learning rates decay exponentially to this fraction")
    crop_margin: int = spec(16, ge=-1, help="losses on a per-view box around the material, this many pixels "
                            "wider (covers footprints, motion and the SSIM window); -1 = whole images")
    depth_unit: float = spec(0.01, gt=0.0, help="depth residuals are divided by this (m) before the L1")
    # ---- result Z_t
    min_height: float = spec(0.001, help="drop Gaussians whose centre is below this height (m)")
    carve_tolerance: float = spec(0.002, ge=0.0, help="drop Gaussians whose centre lies this far (m) in front of "
                                  "the observed surface in some view (free space); 0 = off")
    fill_distance: float = spec(0.007, ge=0.0, help="observed points this far (m) from every kept centre get a new "
                                "Gaussian per cluster; 0 = off")
    fill_distance_unfitted: float = spec(0.004, ge=0.0, help="the same for points the outlier filter removed "
                                         "(no Gaussian was seeded near them)")
    fill_min_points: int = spec(3, ge=1, help="a cluster of uncovered points needs this many to get a Gaussian")
    fill_depth: float = spec(0.003, ge=0.0, help="a gap-filling centre sits this far (m) behind its surface point")
    fill_scale: float = spec(0.003, gt=0.0, help="std (m) of a gap-filling Gaussian")
    # ---- warm start
    cold_every: int = spec(0, ge=0, help="fit frame t of an episode cold (no warm start) when t is a multiple of "
                           "this; 0 = only frame 0. Warm fits drift: 24 re-fits of one unchanged frame raised its cost against "
                           "a redistribute target from 59.8 to 67.5 (benchmarks/bench_warm_drift.py)")
    drop_distance: float = spec(0.008, gt=0.0, help="warm start: drop Gaussians with no observed point this close (m)")
    reseed_max: int = spec(30, ge=0, help="warm start: new Gaussians on uncovered material, this many or, if more, "
                                          "as many as bring the count back to num_points (0 = no re-seeding)")
    reseed_distance: float = spec(0.004, gt=0.0, help="a point this far (m) from every centre is uncovered")
    reseed_min_points: int = spec(5, ge=1, help="re-seed only when at least this many points are uncovered")
    warm_count_cap: float = spec(
        1.0, ge=0.0, help="warm start: when kept + re-seeded Gaussians exceed this x M, farthest-point-sample them "
                          "down to it. The render saturates where Gaussians pile up, but the density field adds "
                          "them up: uncapped, re-fitting one static frame 12 times grows 289 -> 380 Gaussians and "
                          "the density cost against its own cold fit 0 -> 2.4. 0 = off")

    def check(self) -> str | None:
        if self.min_scale >= self.max_scale:
            return f"min_scale ({self.min_scale:g} m) must be below max_scale ({self.max_scale:g} m)"
        return None


# where a fit is written and how many workers and threads run it: none of them changes a fit
SPLAT_RUN_FIELDS = ("out", "workers", "resume", "threads")


def fit_settings(splat: dict) -> dict:
    """The fields of a [splat] section (as a dict) that change what a fit gives."""
    return {k: v for k, v in splat.items() if k not in SPLAT_RUN_FIELDS}
