"""Calibrated RGB-D camera rig and PyBullet rendering in the OpenCV convention.

The rig places ``num_views`` cameras on a circle around the workspace centre, evenly spaced in
azimuth, each looking at the centre from ``elevation_deg`` above the table. Intrinsics and poses
are exact: the GL view/projection matrices handed to PyBullet are built from ``K`` and
``world_from_camera``, so a world point projects to the pixel where PyBullet draws it
(``tests/test_sim.py`` checks this) and the linearised depth is the metric z-depth along the
optical axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.geometry import PinholeCamera, intrinsics_from_fov, look_at
from workbench.sim.config import CameraConfig, SimConfig


def workspace_center(sim: SimConfig) -> np.ndarray:
    x0, x1, y0, y1 = sim.workspace
    return np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])


def make_rig(cfg: CameraConfig, sim: SimConfig) -> list[PinholeCamera]:
    """The calibrated cameras of a recipe (deterministic: no randomness in the rig)."""
    c = workspace_center(sim)
    K = intrinsics_from_fov(cfg.width, cfg.height, cfg.fov_y_deg)
    el = np.deg2rad(cfg.elevation_deg)
    cams = []
    for v in range(cfg.num_views):
        az = np.deg2rad(cfg.azimuth_offset_deg + 360.0 * v / cfg.num_views)
        eye = c + cfg.distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        # aim slightly below the centre so the whole workspace square stays in view
        pose = look_at(eye, c, up=np.array([0.0, 0.0, 1.0]))
        cams.append(PinholeCamera(f"cam{v}", K, pose, cfg.width, cfg.height))
    return cams


def gl_view_matrix(cam: PinholeCamera) -> list[float]:
    """Column-major GL view matrix (camera looks down -z, y up) for PyBullet."""
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    V = flip @ cam.camera_from_world
    return V.T.reshape(-1).tolist()


def gl_projection_matrix(cam: PinholeCamera, near: float, far: float) -> list[float]:
    """Column-major GL projection reproducing the OpenCV intrinsics (pixel centres at +0.5)."""
    W, H = cam.width, cam.height
    fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
    P = np.array(
        [
            [2 * fx / W, 0.0, 1.0 - 2 * cx / W, 0.0],
            [0.0, 2 * fy / H, 2 * cy / H - 1.0, 0.0],
            [0.0, 0.0, -(far + near) / (far - near), -2 * far * near / (far - near)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )
    return P.T.reshape(-1).tolist()


def linearize_depth(buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """OpenGL depth-buffer values in [0, 1] to metric z-depth."""
    return (far * near / (far - (far - near) * buffer)).astype(np.float32)


@dataclass
class Observation:
    """One multi-view capture O_t.

    rgb (V,H,W,3) uint8; depth (V,H,W) float32 metric z-depth (0 where nothing was hit);
    mask (V,H,W) int16 particle index or -1 — evaluation only, never a perception input.
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
