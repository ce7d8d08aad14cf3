"""On-disk format of D_RGBD = {(O_t, u_t, O_t+1)} (written by ``workbench collect``).

::

    DIR/
      manifest.json          {"format": "gs-mpc-rgbd", "version": 1, "episodes": [...complete ids...],
                              "num_views", "width", "height", "steps", "seed", ...}
      config.toml            the resolved recipe
      cameras.json           [{"name", "K" (3x3), "world_from_camera" (4x4, OpenCV), "width", "height"}]
      background.npz         rgb (V,H,W,3) uint8, depth (V,H,W) float32: the empty workspace
      episode_00000/
        episode.json         {"episode", "seed", "steps", "pushes" [[x0,y0,x1,y1]...], "push_results" [...],
                              "physics_ok", "issues", "wall_s"}
        frames.npz           rgb (T+1,V,H,W,3) uint8; depth (T+1,V,H,W) float32 metres (0 = no hit);
                             mask (T+1,V,H,W) int16 particle index or -1 (evaluation only);
                             particle_pos (T+1,P,3) float64; particle_quat (T+1,P,4) wxyz;
                             pushes (T,4) float64

An episode directory is written under a temporary name and renamed when complete, so a directory
named ``episode_XXXXX`` is always whole; the manifest lists the complete episodes and is itself
replaced atomically.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from workbench.data.atomic import write_json_atomic  # noqa: F401 - re-exported for the stages
from workbench.errors import DataError
from workbench.geometry import PinholeCamera

FORMAT = "gs-mpc-rgbd"
VERSION = 1


def episode_name(i: int) -> str:
    return f"episode_{i:05d}"


def read_json(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise DataError(f"missing file: {path}") from None
    except json.JSONDecodeError as e:
        raise DataError(f"malformed JSON in {path}: {e}") from None


@dataclass
class RGBDEpisode:
    index: int
    meta: dict
    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    particle_pos: np.ndarray
    particle_quat: np.ndarray
    pushes: np.ndarray

    @property
    def steps(self) -> int:
        return len(self.pushes)


EPISODE_KEYS = ("rgb", "depth", "mask", "particle_pos", "particle_quat", "pushes")  # the arrays of frames.npz


def _npz_problem(e: Exception) -> str:
    """What np.load's exception says, in one line (a file that is no archive at all makes numpy
    talk about pickles, which this loader never allows)."""
    msg = str(e).splitlines()[0] if str(e) else ""
    if isinstance(e, ValueError) and "pickle" in msg:
        return "not an .npz archive"
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


def _damaged(d: Path, problem: str) -> DataError:
    """The one error of a frames.npz that cannot be read whole (check and load say the same)."""
    return DataError(f"{d}: damaged frames.npz ({problem})")


class RGBDDataset:
    """Read access to a collected D_RGBD directory."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"dataset directory not found: {self.root}")
        self.manifest = read_json(self.root / "manifest.json")
        if self.manifest.get("format") != FORMAT:
            raise DataError(f"{self.root} is not a D_RGBD dataset (format {self.manifest.get('format')!r})")
        self.cameras = [PinholeCamera.from_dict(d) for d in read_json(self.root / "cameras.json")]
        eps = self.manifest.get("episodes")
        if not isinstance(eps, list) or not all(isinstance(e, str) for e in eps):
            raise DataError(f"{self.root / 'manifest.json'}: 'episodes' must be a list of episode directory names")
        self.episodes: list[str] = list(eps)

    def __len__(self) -> int:
        return len(self.episodes)

    def background(self) -> tuple[np.ndarray, np.ndarray]:
        p = self.root / "background.npz"
        try:
            with np.load(p) as z:
                return z["rgb"], z["depth"]
        except Exception as e:  # noqa: BLE001  (missing, cut short, not a zip: numpy raises several types)
            raise DataError(f"{p}: missing or damaged ({type(e).__name__})") from None

    def episode_meta(self, name: str) -> dict:
        return read_json(self.root / name / "episode.json")

    def check(self, name: str) -> None:
        """Raise the one-line :class:`DataError` that :meth:`load` would for a missing or cut-short
        episode, reading only its episode.json and the archive's index (cheap: a job checks every
        episode before it starts, so that it does not fail in the middle)."""
        import zipfile

        d = self.root / name
        self.episode_meta(name)
        try:
            with zipfile.ZipFile(d / "frames.npz") as z:
                names = set(z.namelist())
        except Exception as e:  # noqa: BLE001  (missing, cut short, not a zip)
            raise _damaged(d, _npz_problem(e)) from None
        missing = [k for k in EPISODE_KEYS if f"{k}.npy" not in names]
        if missing:
            raise _damaged(d, f"no {', '.join(missing)}")

    def load(self, name: str) -> RGBDEpisode:
        d = self.root / name
        meta = read_json(d / "episode.json")
        try:
            with np.load(d / "frames.npz") as z:
                arrays = {k: z[k] for k in EPISODE_KEYS}
        except Exception as e:  # noqa: BLE001  (missing, cut short (BadZipFile), a key missing, ...)
            raise _damaged(d, _npz_problem(e)) from None
        return RGBDEpisode(int(meta["episode"]), meta, **arrays)


def write_episode(root: Path, index: int, meta: dict, arrays: dict[str, np.ndarray]) -> Path:
    """Write one episode atomically (temp dir, then rename)."""
    final = root / episode_name(index)
    tmp = root / f".{episode_name(index)}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    np.savez_compressed(tmp / "frames.npz", **arrays)
    write_json_atomic(tmp / "episode.json", meta)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


def complete_episodes(root: Path) -> list[int]:
    """Indices of the episode directories that are complete on disk."""
    out = []
    for d in sorted(root.glob("episode_*")):
        if (d / "episode.json").is_file() and (d / "frames.npz").is_file():
            try:
                out.append(int(d.name.split("_")[1]))
            except ValueError:
                continue
    return out


def clean_partials(root: Path) -> None:
    for d in root.glob(".episode_*.partial-*"):
        shutil.rmtree(d, ignore_errors=True)
