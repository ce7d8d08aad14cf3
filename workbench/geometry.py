"""Shared geometry: pinhole cameras (OpenCV convention), rigid transforms, quaternions.

Conventions used everywhere in the workbench:

* World frame: the table top is the plane z = 0, z points up, metres.
* Camera frame (OpenCV): x right, y down, z forward (optical axis).
* ``world_from_camera`` is the 4x4 pose of the camera in the world; ``camera_from_world``
  is its inverse (the "view matrix").
* Intrinsics ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``; a camera-frame point (x, y, z)
  projects to continuous pixel coordinates ``u = fx x / z + cx``, ``v = fy y / z + cy``.
  Pixel (row i, column j) covers ``[j, j+1) x [i, i+1)``; its centre is ``(j + 0.5, i + 0.5)``.
* Quaternions are unit ``(w, x, y, z)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PinholeCamera:
    """A calibrated camera: intrinsics, pose and image size."""

    name: str
    K: np.ndarray  # (3, 3) float64
    world_from_camera: np.ndarray  # (4, 4) float64
    width: int
    height: int

    @property
    def camera_from_world(self) -> np.ndarray:
        return invert_pose(self.world_from_camera)

    @property
    def position(self) -> np.ndarray:
        return self.world_from_camera[:3, 3].copy()

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) world points. Returns ((N, 2) pixel coords (u, v), (N,) depth z)."""
        pc = transform_points(self.camera_from_world, points_world)
        z = pc[:, 2]
        uv = (self.K[:2, :2] @ (pc[:, :2] / z[:, None]).T).T + self.K[:2, 2]
        return uv, z

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) camera-frame directions with z = 1 through every pixel centre."""
        j, i = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        x = (j - self.K[0, 2]) / self.K[0, 0]
        y = (i - self.K[1, 2]) / self.K[1, 1]
        return np.stack([x, y, np.ones_like(x)], axis=-1)

    def backproject(self, depth: np.ndarray) -> np.ndarray:
        """Lift a metric z-depth image (H, W) to world points (H, W, 3). Invalid depth gives NaN."""
        d = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan)
        pc = self.pixel_rays() * d[..., None]
        return transform_points(self.world_from_camera, pc.reshape(-1, 3)).reshape(pc.shape)

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "K": self.K.tolist(),
            "world_from_camera": self.world_from_camera.tolist(),
            "width": self.width,
            "height": self.height,
        }

    @staticmethod
    def from_dict(d: dict) -> "PinholeCamera":
        return PinholeCamera(
            name=str(d["name"]),
            K=np.asarray(d["K"], dtype=np.float64),
            world_from_camera=np.asarray(d["world_from_camera"], dtype=np.float64),
            width=int(d["width"]),
            height=int(d["height"]),
        )


def intrinsics_from_fov(width: int, height: int, fov_y_deg: float) -> np.ndarray:
    """Square-pixel intrinsics for a vertical field of view, principal point at the image centre."""
    fy = 0.5 * height / np.tan(np.deg2rad(fov_y_deg) / 2.0)
    return np.array([[fy, 0.0, width / 2.0], [0.0, fy, height / 2.0], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """OpenCV-convention world_from_camera for a camera at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight down: pick any horizontal x
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def quat_wxyz_to_matrix_np(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) to (..., 3, 3) rotation matrices."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q)
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)
