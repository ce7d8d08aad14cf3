"""Random-push data collection: D_RGBD = {(O_t, u_t, O_t+1)}.

Episode ``e`` of a collection with base seed ``s`` is fully determined by ``(s, e)`` and the
recipe: a fresh simulator, a random pile, ``steps`` random pushes of which ``touch_fraction`` are
aimed through the pile (start a few cm before a random particle, random direction). Results are
therefore identical whatever the number of workers or interruptions. See
:mod:`workbench.data.rgbd` for the on-disk format.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from workbench.data import rgbd
from workbench.data.atomic import atomic_path
from workbench.data.parallel import run_jobs
from workbench.errors import DataError
from workbench.recipe import recipe_from_toml_text, recipe_to_dict, recipe_to_toml, save_resolved
from workbench.sim.config import CollectConfig, SimConfig


def sample_push(rng: np.random.Generator, positions: np.ndarray, sim: SimConfig, touch_fraction: float,
                approach: tuple[float, float], length: tuple[float, float], landing_fraction: float = 0.0
                ) -> np.ndarray:
    """A random push, mostly through the material, always inside the workspace and length limits. With
    probability ``landing_fraction`` the pusher may be put down on material."""
    may_land = landing_fraction > 0 and rng.uniform() < landing_fraction
    x0, x1, y0, y1 = sim.workspace
    lo = np.array([x0, y0])
    hi = np.array([x1, y1])
    max_len = min(length[1], sim.max_push_length)
    min_len = max(length[0], sim.min_push_length)
    for _ in range(200):
        theta = rng.uniform(0, 2 * math.pi)
        d = np.array([math.cos(theta), math.sin(theta)])
        L = rng.uniform(min_len, max_len)
        if len(positions) and rng.uniform() < touch_fraction:
            p = positions[rng.integers(len(positions)), :2]
            start = p - rng.uniform(*approach) * d
        else:
            start = rng.uniform(lo, hi)
        if np.any(start < lo) or np.any(start > hi):
            continue
        if not may_land and footprint_hits(start, d, positions, sim):
            continue  # a person would not put the pusher down on top of the material
        # shorten the push so that it ends inside the workspace
        with np.errstate(divide="ignore", invalid="ignore"):
            t_hi = np.where(d > 0, (hi - start) / d, np.where(d < 0, (lo - start) / d, np.inf))
        L = min(L, float(t_hi.min()))
        if L < min_len:
            continue
        end = np.clip(start + L * d, lo, hi)
        return np.concatenate([start, end])
    c = (lo + hi) / 2
    return np.concatenate([c - [min_len / 2, 0], c + [min_len / 2, 0]])


def collector_push(rng: np.random.Generator, positions: np.ndarray, sim: SimConfig,
                   cfg: CollectConfig | None = None) -> np.ndarray:
    """A push drawn the way ``workbench collect`` draws them, with the push distribution of ``cfg``
    (a ``[collect]`` table; default: its defaults, i.e. the shipped model's data). Benchmarks use it
    to spread a pile "like the collector" before measuring something on it."""
    c = cfg if cfg is not None else CollectConfig()
    return sample_push(rng, positions, sim, c.touch_fraction, c.approach_distance, c.push_length,
                       c.landing_fraction)


def footprint_hits(start: np.ndarray, d: np.ndarray, positions: np.ndarray, sim: SimConfig) -> bool:
    """Whether the pusher, put down at ``start`` facing ``d``, would land on a particle."""
    if len(positions) == 0:
        return False
    rel = positions[:, :2] - start
    along = rel @ d
    across = rel @ np.array([-d[1], d[0]])
    r = sim.particle_size * (0.75 if sim.particle_shape != "capsule" else 0.5 * sim.particle_aspect + 0.25)
    return bool(np.any((np.abs(along) < sim.pusher_thickness / 2 + r) & (np.abs(across) < sim.pusher_length / 2 + r)))


def collect_episode(recipe_toml: str, index: int) -> dict:
    """Simulate and write one episode; returns its metadata. Runs in a worker process."""
    from workbench.sim.scene import Scene

    recipe = recipe_from_toml_text(recipe_toml)
    cfg = recipe.collect
    root = Path(cfg.out)
    rng = np.random.default_rng([cfg.seed, index])
    wall0 = time.perf_counter()
    with Scene(recipe.sim, recipe.cameras) as scene:
        scene.random_pile(rng)
        frames = {k: [] for k in ("rgb", "depth", "mask", "particle_pos", "particle_quat")}
        render_s = 0.0

        def capture() -> None:
            nonlocal render_s
            t = time.perf_counter()
            obs = scene.render(rng)
            render_s += time.perf_counter() - t
            pos, quat = scene.particle_states()
            for k, v in (("rgb", obs.rgb), ("depth", obs.depth), ("mask", obs.mask), ("particle_pos", pos),
                         ("particle_quat", quat)):
                frames[k].append(v)

        capture()
        pushes, results, issues = [], [], []
        for t in range(cfg.steps):
            u = collector_push(rng, frames["particle_pos"][-1], recipe.sim, cfg)
            res = scene.push(u)
            pushes.append(u)
            issues += [f"step {t}: {m}" for m in res.issues]
            results.append({"sim_s": res.sim_seconds, "wall_s": res.wall_seconds, "yaw": res.pusher_yaw,
                            "issues": res.issues, "pusher_path": np.round(res.pusher_path, 4).tolist()})
            capture()
    arrays = {k: np.stack(v) for k, v in frames.items()}
    arrays["pushes"] = np.asarray(pushes, dtype=np.float64).reshape(-1, 4)
    meta = {
        "episode": index,
        "seed": [cfg.seed, index],
        "steps": cfg.steps,
        "pushes": arrays["pushes"].tolist(),
        "push_results": results,
        "physics_ok": not issues,
        "issues": issues,
        "wall_s": time.perf_counter() - wall0,
        "render_s": render_s,
        "num_renders": (cfg.steps + 1) * recipe.cameras.num_views,
    }
    rgbd.write_episode(root, index, meta, arrays)
    return meta


def _data_signature(recipe) -> dict:
    d = recipe_to_dict(recipe)
    c = dict(d["collect"])
    for k in ("out", "episodes", "workers", "resume"):
        c.pop(k, None)
    return {"sim": d["sim"], "cameras": d["cameras"], "collect": c}


def prepare_output(recipe) -> tuple[Path, list[int]]:
    """Create/validate the output directory; return it and the episode indices still to do."""
    cfg = recipe.collect
    root = Path(cfg.out)
    manifest_path = root / "manifest.json"
    if root.exists() and any(root.iterdir()):
        if not cfg.resume:
            raise DataError(f"output directory {root} is not empty; pass --resume to continue it or pick another --out")
        if manifest_path.exists():
            old = rgbd.read_json(manifest_path)
            if old.get("signature") != _data_signature(recipe):
                raise DataError(f"{root} was collected with a different recipe; cannot --resume it with this one")
    root.mkdir(parents=True, exist_ok=True)
    rgbd.clean_partials(root)
    done = set(rgbd.complete_episodes(root))
    todo = [i for i in range(cfg.episodes) if i not in done]
    return root, todo


def write_manifest(root: Path, recipe, extra: dict | None = None) -> dict:
    cfg = recipe.collect
    done = rgbd.complete_episodes(root)
    m = {
        "format": rgbd.FORMAT,
        "version": rgbd.VERSION,
        "episodes": [rgbd.episode_name(i) for i in done],
        "num_views": recipe.cameras.num_views,
        "width": recipe.cameras.width,
        "height": recipe.cameras.height,
        "steps": cfg.steps,
        "seed": cfg.seed,
        "num_particles": recipe.sim.num_particles,
        "signature": _data_signature(recipe),
    }
    if extra:
        m.update(extra)
    rgbd.write_json_atomic(root / "manifest.json", m)
    return m


def write_static_files(root: Path, recipe) -> None:
    """cameras.json, background.npz and config.toml (deterministic; rewritten on resume)."""
    from workbench.sim.scene import Scene

    with Scene(recipe.sim, recipe.cameras) as scene:
        bg = scene.render_background()
        cams = [c.to_dict() for c in scene.cameras]
    rgbd.write_json_atomic(root / "cameras.json", cams)
    with atomic_path(root / "background.npz") as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, rgb=bg.rgb, depth=bg.depth)
    save_resolved(recipe, root)


def collect(recipe, recorder=None, progress: bool = True) -> dict:
    """Run (or resume) a collection. Returns a summary with measured speeds."""
    from tqdm import tqdm

    root, todo = prepare_output(recipe)
    write_static_files(root, recipe)
    write_manifest(root, recipe)
    cfg = recipe.collect
    text = recipe_to_toml(recipe)
    metas: list[dict] = []
    bar = tqdm(total=cfg.episodes, initial=cfg.episodes - len(todo), desc="collect", unit="ep", disable=not progress)
    wall0 = time.perf_counter()
    def done(meta: dict) -> None:
        metas.append(meta)
        write_manifest(root, recipe)
        bar.update(1)
        _postfix(bar, metas)

    try:
        run_jobs(collect_episode, [(text, i) for i in todo], cfg.workers, done)
    finally:
        bar.close()
        write_manifest(root, recipe)
    wall = time.perf_counter() - wall0
    summary = summarize(metas, wall)
    if recorder is not None and recorder.enabled:
        record_dataset(root, recipe, recorder)
    return summary


def _postfix(bar, metas: list[dict]) -> None:
    s = summarize(metas, 0.0)
    bar.set_postfix(wall_per_push=f"{s['wall_s_per_push']:.2f}s", issues=s["episodes_with_issues"])


def summarize(metas: list[dict], wall: float) -> dict:
    pushes = [r for m in metas for r in m["push_results"]]
    n = max(len(pushes), 1)
    renders = sum(m["num_renders"] for m in metas)
    return {
        "episodes_written": len(metas),
        "pushes": len(pushes),
        "sim_s_per_push": sum(r["sim_s"] for r in pushes) / n,
        "wall_s_per_push": sum(r["wall_s"] for r in pushes) / n,
        "render_ms_per_view": 1000 * sum(m["render_s"] for m in metas) / max(renders, 1),
        "episodes_with_issues": sum(not m["physics_ok"] for m in metas),
        "wall_s": wall,
    }


def record_dataset(root: Path, recipe, recorder) -> None:
    """Log a collected dataset: cameras (static), per frame images, particles, pusher and pushes."""
    from workbench.recording.layout import PUSHER
    from workbench.sim.cameras import Observation, workspace_center

    ds = rgbd.RGBDDataset(root)
    sim = recipe.sim
    recorder.log_workspace(sim.workspace, workspace_center(sim), sim.table_half_extent, sim.table_color)
    recorder.log_cameras(ds.cameras)
    frame = 0
    for name in ds.episodes:
        ep = ds.load(name)
        sim_t = 0.0
        for t in range(ep.steps + 1):
            recorder.set_time(episode=ep.index, push=t, frame=frame, sim_time=sim_t)
            obs = Observation(ep.rgb[t], ep.depth[t], ep.mask[t])
            recorder.log_observation(obs, ds.cameras, frame_index=t)
            recorder.log_particles(ep.particle_pos[t], ep.particle_quat[t], sim.particle_size,
                                   colors=np.tile(np.asarray(sim.particle_color), (len(ep.particle_pos[t]), 1)))
            if t < ep.steps:
                recorder.log_push(ep.pushes[t], label=f"u{t}")
                res = ep.meta["push_results"][t]
                path = np.asarray(res["pusher_path"]).reshape(-1, 3)
                dt = res["sim_s"] / max(len(path), 1)
                for k, c in enumerate(path[:: max(1, len(path) // 20)]):
                    recorder.set_time(sim_time=sim_t + k * dt * max(1, len(path) // 20))
                    recorder.log_pusher(c, res["yaw"], sim.pusher_length, sim.pusher_thickness, sim.pusher_height)
                sim_t += res["sim_s"]
                recorder.set_time(sim_time=sim_t)
                recorder.clear(PUSHER)
            frame += 1
