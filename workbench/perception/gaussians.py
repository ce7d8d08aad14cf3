"""The Gaussian state type Z shared by perception, dynamics and planning.

A :class:`Gaussians` holds N 3D Gaussians (all tensors on one device and dtype):

* ``means``     (N, 3) world positions g, metres
* ``quats``     (N, 4) unit quaternions r, (w, x, y, z)
* ``scales``    (N, 3) standard deviations along the rotated axes s, metres (not log)
* ``opacities`` (N,)   opacity sigma in (0, 1]
* ``colors``    (N, 3) RGB in [0, 1]

A batch of scenes with different N is a :class:`Gaussians` whose ``batch`` vector (N,) gives the
scene index of each Gaussian (PyTorch-Geometric style concatenation); ``num_scenes`` says how
many scenes there are. A single scene has ``batch = None``.

Files are safetensors (no pickle): see :meth:`Gaussians.save` / :meth:`Gaussians.load`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import torch

FIELDS = ("means", "quats", "scales", "opacities", "colors")


@dataclass
class Gaussians:
    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    colors: torch.Tensor
    batch: torch.Tensor | None = None
    num_scenes: int = 1

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        shapes = {"means": (n, 3), "quats": (n, 4), "scales": (n, 3), "opacities": (n,), "colors": (n, 3)}
        for name, shape in shapes.items():
            t = getattr(self, name)
            if tuple(t.shape) != shape:
                raise ValueError(f"Gaussians.{name} has shape {tuple(t.shape)}, expected {shape}")
        if self.num_scenes < 1:
            raise ValueError(f"Gaussians.num_scenes is {self.num_scenes}, expected at least 1")
        if self.batch is None:
            if self.num_scenes != 1:
                raise ValueError(f"Gaussians of {self.num_scenes} scenes need a batch vector")
            return
        if tuple(self.batch.shape) != (n,):
            raise ValueError(f"Gaussians.batch has shape {tuple(self.batch.shape)}, expected ({n},)")
        if self.batch.dtype.is_floating_point or self.batch.dtype == torch.bool:
            raise ValueError(f"Gaussians.batch must hold integer scene indices, not {self.batch.dtype}")
        # the range check reads the values: on CPU only (on an accelerator it would synchronise every construction)
        if n and self.batch.device.type == "cpu":
            lo, hi = (int(v) for v in torch.aminmax(self.batch))
            if lo < 0 or hi >= self.num_scenes:
                raise ValueError(f"Gaussians.batch holds scene indices {lo}..{hi}, outside 0..{self.num_scenes - 1}")

    # ------------------------------------------------------------------ basics
    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    def tensors(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in FIELDS}

    def replace(self, **kw) -> "Gaussians":
        return replace(self, **kw)

    def to(self, device=None, dtype=None) -> "Gaussians":
        kw = {k: v.to(device=device, dtype=dtype) for k, v in self.tensors().items()}
        b = self.batch.to(device) if self.batch is not None else None
        return Gaussians(**kw, batch=b, num_scenes=self.num_scenes)

    def detach(self) -> "Gaussians":
        return Gaussians(**{k: v.detach() for k, v in self.tensors().items()}, batch=self.batch, num_scenes=self.num_scenes)

    def clone(self) -> "Gaussians":
        b = self.batch.clone() if self.batch is not None else None
        return Gaussians(**{k: v.clone() for k, v in self.tensors().items()}, batch=b, num_scenes=self.num_scenes)

    def index(self, idx: torch.Tensor) -> "Gaussians":
        """Select a subset (bool mask or index tensor) of Gaussians; keeps the batch vector."""
        b = self.batch[idx] if self.batch is not None else None
        return Gaussians(**{k: v[idx] for k, v in self.tensors().items()}, batch=b, num_scenes=self.num_scenes)

    @staticmethod
    def empty(device="cpu", dtype=torch.float32) -> "Gaussians":
        z = lambda *s: torch.zeros(*s, device=device, dtype=dtype)  # noqa: E731
        q = z(0, 4)
        return Gaussians(z(0, 3), q, z(0, 3), z(0), z(0, 3))

    def is_finite(self) -> bool:
        return all(bool(torch.isfinite(v).all()) for v in self.tensors().values())

    # ------------------------------------------------------------------ batching
    @staticmethod
    def collate(scenes: list["Gaussians"]) -> "Gaussians":
        """Concatenate single scenes into one batched Gaussians with a batch vector."""
        if not scenes:
            raise ValueError("collate needs at least one scene")
        cat = {k: torch.cat([getattr(s, k) for s in scenes]) for k in FIELDS}
        batch = torch.cat(
            [torch.full((len(s),), i, dtype=torch.long, device=s.device) for i, s in enumerate(scenes)]
        )
        return Gaussians(**cat, batch=batch, num_scenes=len(scenes))

    def repeat(self, k: int) -> "Gaussians":
        """K copies of a single scene as one batch (the planner's K candidates)."""
        if self.batch is not None:
            raise ValueError("repeat expects a single (unbatched) scene")
        n = len(self)
        cat = {key: v.repeat(k, *([1] * (v.dim() - 1))) for key, v in self.tensors().items()}
        batch = torch.arange(k, device=self.device).repeat_interleave(n)
        return Gaussians(**cat, batch=batch, num_scenes=k)

    def scene(self, i: int) -> "Gaussians":
        if self.batch is None:
            if i != 0:
                raise IndexError(i)
            return self
        g = self.index(self.batch == i)
        return Gaussians(**g.tensors())

    def split(self) -> list["Gaussians"]:
        return [self.scene(i) for i in range(self.num_scenes)]

    def batch_vector(self) -> torch.Tensor:
        if self.batch is None:
            return torch.zeros(len(self), dtype=torch.long, device=self.device)
        return self.batch

    # ------------------------------------------------------------------ geometry
    def rotation_matrices(self) -> torch.Tensor:
        return quat_to_matrix(self.quats)

    def covariances(self) -> torch.Tensor:
        """(N, 3, 3) world covariances R diag(s^2) R^T."""
        R = self.rotation_matrices()
        return R @ torch.diag_embed(self.scales**2) @ R.transpose(-1, -2)

    # ------------------------------------------------------------------ io
    def save(self, path: str | Path, metadata: dict[str, str] | None = None) -> None:
        """Atomic safetensors write of a single scene (float32)."""
        from safetensors.torch import save_file

        if self.batch is not None:
            raise ValueError("save a single scene; split the batch first")
        from workbench.data.atomic import atomic_path

        with atomic_path(path) as tmp:
            save_file({k: v.detach().to("cpu", torch.float32).contiguous() for k, v in self.tensors().items()},
                      str(tmp), metadata=metadata)

    @staticmethod
    def load(path: str | Path, device="cpu") -> "Gaussians":
        from safetensors.torch import load_file

        d = load_file(str(path), device=str(device))
        missing = [k for k in FIELDS if k not in d]
        if missing:
            raise ValueError(f"{path}: not a Gaussians file (missing {', '.join(missing)})")
        return Gaussians(**{k: d[k] for k in FIELDS})


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternions (w, x, y, z), normalised here, to (..., 3, 3) rotation matrices."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b of (..., 4) quaternions (w, x, y, z)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )

