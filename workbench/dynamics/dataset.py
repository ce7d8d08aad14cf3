"""Reader for the Gaussian-splatting dataset D_GS and the training/validation samples drawn from it.

Layout on disk::

    GS_DIR/manifest.json                 {"episodes": ["episode_00000", ...], ...}
    GS_DIR/episode_XXXXX/episode.json    {"pushes": [[x0, y0, x1, y1], ...] (T), "num_frames": T + 1, ...}
    GS_DIR/episode_XXXXX/z_000.safetensors ... z_T.safetensors   (Gaussians.save)
    GS_DIR/episode_XXXXX/particles.npy   (T + 1, P, 3) ground-truth particle centres
    GS_DIR/episode_XXXXX/particle_quats.npy  (T + 1, P, 4) their orientations (w, x, y, z); optional

The particles serve metrics and, with ``train.target = "particles"`` or ``"both"``, the carried targets of
:func:`carried_targets`: every Gaussian of Z_t moved rigidly with the particle it lies on.

Several D_GS directories can be read as one dataset (``GSDataset([dir_a, dir_b])``, e.g. random
pushes and short pushes next to material): their episodes are then named by their directory
(``dir_a/episode_00000``), and :meth:`GSDataset.split` holds out the same fraction of each.

Every problem with the files raises :class:`~workbench.errors.DataError` naming the file.
Frame files may be named ``z_000`` or ``z_0000`` etc.; any zero padding is accepted.
"""

from __future__ import annotations

import hashlib
import json
import random
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from workbench.errors import DataError
from workbench.perception.gaussians import Gaussians


@dataclass
class Episode:
    name: str
    frames: list[Gaussians]          # T + 1 states Z_0 .. Z_T
    pushes: torch.Tensor             # (T, 4)
    particles: torch.Tensor | None   # (T + 1, P, 3) or None when particles.npy is absent
    particle_quats: torch.Tensor | None = None  # (T + 1, P, 4) wxyz or None when absent

    @property
    def num_pushes(self) -> int:
        return self.pushes.shape[0]


def _read_json(path: Path) -> dict:
    try:
        with open(path) as f:
            data = json.load(f)
    except FileNotFoundError:
        raise DataError(f"{path}: missing") from None
    except (OSError, json.JSONDecodeError) as e:
        raise DataError(f"{path}: unreadable JSON ({e})") from None
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected a JSON object")
    return data


def _frame_path(ep_dir: Path, t: int) -> Path:
    for width in (3, 4, 5, 2, 1):
        p = ep_dir / f"z_{t:0{width}d}.safetensors"
        if p.exists():
            return p
    raise DataError(f"{ep_dir}: missing frame z_{t:03d}.safetensors")


def as_dirs(gs_dir: str | Path | Sequence[str | Path]) -> list[Path]:
    """One D_GS directory or several, as a list of paths."""
    return [Path(gs_dir)] if isinstance(gs_dir, (str, Path)) else [Path(d) for d in gs_dir]


def _read_manifest(root: Path) -> tuple[Path, dict, list[str]]:
    if not root.is_dir():
        raise DataError(f"{root}: D_GS directory not found")
    path = root / "manifest.json"
    manifest = _read_json(path)
    fmt = manifest.get("format")
    if fmt is not None and fmt != "gs-mpc-gs":
        hint = "; fit it with `workbench splat` first" if fmt == "gs-mpc-rgbd" else ""
        raise DataError(f"{root} is not a D_GS dataset (format {fmt!r}{hint})")
    eps = manifest.get("episodes")
    if not isinstance(eps, list) or not all(isinstance(e, str) for e in eps):
        raise DataError(f"{path}: 'episodes' must be a list of episode directory names")
    if not eps:
        raise DataError(f"{path}: no episodes")
    if len(set(eps)) != len(eps):
        raise DataError(f"{path}: duplicate episode names")
    return path, manifest, list(eps)


class GSDataset:
    """Lazy, caching reader of one D_GS directory, or of several read as one dataset.

    With one directory the episode names are the manifest's (``episode_00000``); with several they
    are prefixed by the directory as given (``data/a/gs/episode_00000``), so every name says where
    its files are."""

    def __init__(self, gs_dir: str | Path | Sequence[str | Path]):
        self.roots = as_dirs(gs_dir)
        if not self.roots:
            raise DataError("no D_GS directory given")
        resolved = [r.resolve() for r in self.roots]
        for i, r in enumerate(resolved):
            if r in resolved[:i]:
                raise DataError(f"{self.roots[i]}: D_GS directory given twice")
        self.root = self.roots[0]
        self._sources = []  # (root, manifest path, manifest, names in this dataset)
        self._dirs: dict[str, Path] = {}
        multi = len(self.roots) > 1
        for root in self.roots:
            path, manifest, eps = _read_manifest(root)
            names = [f"{root.as_posix()}/{e}" if multi else e for e in eps]
            self._dirs.update({n: root / e for n, e in zip(names, eps)})
            self._sources.append((root, path, manifest, names))
        self.episode_names: list[str] = [n for src in self._sources for n in src[3]]
        self._cache: dict[str, Episode] = {}

    def episode_dir(self, name: str) -> Path:
        """The directory of episode ``name``."""
        try:
            return self._dirs[name]
        except KeyError:
            raise DataError(f"{self.root}: no episode {name!r} in this D_GS data") from None

    def _manifest_hashes(self) -> list[str]:
        return [hashlib.sha256(path.read_bytes()).hexdigest() for _, path, _, _ in self._sources]

    @staticmethod
    def _combined(hashes: list[str]) -> str:
        return hashes[0] if len(hashes) == 1 else hashlib.sha256("\n".join(hashes).encode()).hexdigest()

    def manifest_sha256(self) -> str:
        """The manifest's SHA-256; for several directories, the SHA-256 of their manifests' hashes
        in order (so adding, removing or reordering a directory changes it)."""
        return self._combined(self._manifest_hashes())

    def provenance(self) -> dict:
        hashes = self._manifest_hashes()
        parts = [{
            "gs_dir": str(root.resolve()),
            "manifest_sha256": h,
            "num_episodes": len(names),
            "manifest": {k: v for k, v in manifest.items() if k != "episodes"},
        } for (root, _, manifest, names), h in zip(self._sources, hashes)]
        if len(parts) == 1:
            return parts[0]
        return {
            "gs_dirs": [p["gs_dir"] for p in parts],
            "manifest_sha256": self._combined(hashes),
            "num_episodes": len(self.episode_names),
            "sources": parts,
        }

    def split(self, val_fraction: float, seed: int) -> tuple[list[str], list[str]]:
        """Seeded train/validation split by episode, made in each directory on its own (the same
        fraction held out of each collection). With val_fraction > 0 and at least two episodes
        in a directory, at least one of its episodes is held out."""
        train: list[str] = []
        val: list[str] = []
        for *_, names in self._sources:
            names = sorted(names)
            random.Random(seed).shuffle(names)
            n_val = int(round(val_fraction * len(names)))
            if val_fraction > 0 and len(names) >= 2:
                n_val = min(max(n_val, 1), len(names) - 1)
            else:
                n_val = 0
            val += names[:n_val]
            train += names[n_val:]
        return sorted(train), sorted(val)

    def episode(self, name: str) -> Episode:
        if name in self._cache:
            return self._cache[name]
        ep_dir = self.episode_dir(name)
        if not ep_dir.is_dir():
            raise DataError(f"{ep_dir}: episode directory listed in the manifest is missing")
        meta = _read_json(ep_dir / "episode.json")
        pushes = meta.get("pushes")
        try:
            pushes_t = torch.tensor(pushes, dtype=torch.float32)
        except (TypeError, ValueError):
            raise DataError(f"{ep_dir / 'episode.json'}: 'pushes' must be a list of [x0, y0, x1, y1]") from None
        if pushes_t.dim() != 2 or pushes_t.shape[1] != 4 or pushes_t.shape[0] == 0:
            raise DataError(f"{ep_dir / 'episode.json'}: 'pushes' must be a non-empty list of [x0, y0, x1, y1]")
        if not bool(torch.isfinite(pushes_t).all()):
            raise DataError(f"{ep_dir / 'episode.json'}: non-finite push")
        t_len = pushes_t.shape[0]
        num_frames = meta.get("num_frames", t_len + 1)
        if num_frames != t_len + 1:
            raise DataError(f"{ep_dir / 'episode.json'}: num_frames = {num_frames} but {t_len} pushes "
                            f"(expected num_frames = pushes + 1)")
        frames = []
        for t in range(num_frames):
            p = _frame_path(ep_dir, t)
            try:
                z = Gaussians.load(p)
            except Exception as e:  # safetensors raises several types
                raise DataError(f"{p}: unreadable Gaussians ({e})") from None
            if len(z) == 0:
                raise DataError(f"{p}: no Gaussians")
            if not z.is_finite():
                raise DataError(f"{p}: non-finite values")
            frames.append(z)
        particles = None
        pp = ep_dir / "particles.npy"
        if pp.exists():
            try:
                arr = np.load(pp, allow_pickle=False)
            except (OSError, ValueError) as e:
                raise DataError(f"{pp}: unreadable ({e})") from None
            if arr.ndim != 3 or arr.shape[0] != num_frames or arr.shape[2] != 3:
                raise DataError(f"{pp}: shape {arr.shape}, expected ({num_frames}, P, 3)")
            particles = torch.from_numpy(np.ascontiguousarray(arr, dtype=np.float32))
        particle_quats = None
        pq = ep_dir / "particle_quats.npy"
        if pq.exists() and particles is not None:
            try:
                arr = np.load(pq, allow_pickle=False)
            except (OSError, ValueError) as e:
                raise DataError(f"{pq}: unreadable ({e})") from None
            if arr.shape != (*particles.shape[:2], 4):
                raise DataError(f"{pq}: shape {arr.shape}, expected {(*particles.shape[:2], 4)}")
            particle_quats = torch.from_numpy(np.ascontiguousarray(arr, dtype=np.float32))
        ep = Episode(name=name, frames=frames, pushes=pushes_t, particles=particles, particle_quats=particle_quats)
        self._cache[name] = ep
        return ep


@dataclass
class Carried:
    """Z_t's Gaussians carried by their particles to a later frame, row for row with Z_t."""

    means: torch.Tensor   # (N, 3)
    quats: torch.Tensor   # (N, 4) wxyz
    valid: torch.Tensor   # (N,) bool: the Gaussian lies on a particle

    def to(self, device) -> "Carried":
        return Carried(self.means.to(device), self.quats.to(device), self.valid.to(device))


def _quat_conj(q: torch.Tensor) -> torch.Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def carried_targets(z: Gaussians, pos_t: torch.Tensor, quat_t: torch.Tensor, pos_k: torch.Tensor,
                    quat_k: torch.Tensor, max_dist: float) -> Carried:
    """Where the Gaussians of one scene ``z`` (observed at frame t) are at frame k if each moves
    rigidly with the particle whose centre is nearest to it: g' = c_k + R_k R_t^T (g - c_t) and
    r' = (q_k q_t^-1) r. Gaussians farther than ``max_dist`` from every particle centre (stray
    fits off the material) are marked invalid. Particle poses are (P, 3) and (P, 4) wxyz."""
    from workbench.perception.gaussians import quat_multiply, quat_to_matrix

    g = z.means
    d = torch.cdist(g, pos_t)
    dist, j = d.min(dim=1)
    q_rel = quat_multiply(quat_k[j], _quat_conj(quat_t[j]))
    q_rel = q_rel / q_rel.norm(dim=-1, keepdim=True)
    rot = quat_to_matrix(q_rel)
    means = pos_k[j] + (rot @ (g - pos_t[j])[..., None])[..., 0]
    quats = quat_multiply(q_rel, z.quats)
    quats = quats / quats.norm(dim=-1, keepdim=True)
    return Carried(means, quats, dist <= max_dist)


@dataclass
class Batch:
    """A batch of multi-step samples: start states, R pushes per scene and the R observed states
    (and, when asked for, Z_t carried by the particles to each of those R frames)."""

    z0: Gaussians                 # batched, B scenes
    pushes: torch.Tensor          # (B, R, 4)
    targets: list[Gaussians]      # R batched states Z_{t+1} .. Z_{t+R}
    carried: list[Carried] | None = None  # R entries, rows aligned with z0

    def to(self, device) -> "Batch":
        carried = None if self.carried is None else [c.to(device) for c in self.carried]
        return Batch(self.z0.to(device), self.pushes.to(device), [t.to(device) for t in self.targets], carried)


def samples(ds: GSDataset, episodes: list[str], steps: int) -> list[tuple[str, int]]:
    """All (episode, t) with t + steps <= T: the start points of ``steps``-step samples."""
    out = []
    for name in episodes:
        ep = ds.episode(name)
        out.extend((name, t) for t in range(ep.num_pushes - steps + 1))
    return out


def collate(ds: GSDataset, items: list[tuple[str, int]], steps: int, carry_dist: float | None = None) -> Batch:
    """The batch of ``items``; with ``carry_dist`` also the particle-carried targets (every
    episode must then have particles.npy and particle_quats.npy)."""
    eps = [ds.episode(name) for name, _ in items]
    z0 = Gaussians.collate([ep.frames[t] for ep, (_, t) in zip(eps, items)])
    pushes = torch.stack([ep.pushes[t:t + steps] for ep, (_, t) in zip(eps, items)])
    targets = [Gaussians.collate([ep.frames[t + k + 1] for ep, (_, t) in zip(eps, items)]) for k in range(steps)]
    carried = None
    if carry_dist is not None:
        for ep in eps:
            if ep.particles is None or ep.particle_quats is None:
                raise DataError(f"{ds.episode_dir(ep.name)}: particle-carried targets need particles.npy and "
                                f"particle_quats.npy (re-run `workbench splat` on the D_RGBD data)")
        carried = []
        for k in range(steps):
            parts = [carried_targets(ep.frames[t], ep.particles[t], ep.particle_quats[t], ep.particles[t + k + 1],
                                     ep.particle_quats[t + k + 1], carry_dist) for ep, (_, t) in zip(eps, items)]
            carried.append(Carried(torch.cat([c.means for c in parts]), torch.cat([c.quats for c in parts]),
                                   torch.cat([c.valid for c in parts])))
    return Batch(z0, pushes, targets, carried)
