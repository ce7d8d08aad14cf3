"""``workbench splat``: turn D_RGBD into D_GS = {(Z_t, u_t, Z_t+1)} by fitting every frame.

Frame 0 of an episode is fitted cold (lift RGB-D, FPS, optimise); frame t+1 is warm-started from
Z_t (tracking), which converges in far fewer iterations. On-disk format::

    GS_DIR/
      manifest.json        {"format": "gs-mpc-gs", "version": 1, "episodes": [...], "source": RGBD_DIR, ...}
      config.toml          the resolved recipe
      cameras.json         copied from the source dataset
      episode_00000/
        episode.json       {"episode", "pushes" (T,4), "num_frames": T+1, "metrics": [per frame]}
        z_000.safetensors  Z_0 (Gaussians.save) ... z_T.safetensors
        particles.npy      (T+1, P, 3) ground-truth particle centres (metrics; ``train.target = "particles"``)
        particle_quats.npy (T+1, P, 4) their orientations, unit quaternions (w, x, y, z)

Per-frame metrics: ``psnr`` (list, dB per view), ``psnr_mean``, ``depth_l1`` (m, on pixels with
valid depth), ``num_gaussians`` (kept), ``iters``, ``seconds``, ``warm`` (bool), ``loss`` (the
fitting loss every few iterations). Episodes are written under a temporary name and renamed when
complete; ``--resume`` skips complete ones.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np

from workbench.data import rgbd
from workbench.data.parallel import run_jobs
from workbench.errors import DataError
from workbench.perception.config import fit_settings
from workbench.recipe import recipe_from_toml_text, recipe_to_dict, recipe_to_toml, save_resolved
from workbench.threads import available_cpus, set_cpu_share

FORMAT = "gs-mpc-gs"


def splat_episode(recipe_toml: str, src: str, name: str, threads: int | None = None) -> dict:
    """Fit every frame of one episode and write it atomically. Runs in a worker process."""
    import torch

    from workbench.perception.fitting import fit_frame, warm_start

    if threads:  # a worker beside others: its share of the CPUs (the fits' threads = 0 take it)
        torch.set_num_threads(threads)
        set_cpu_share(threads)
    recipe = recipe_from_toml_text(recipe_toml)
    cfg = recipe.splat
    ds = rgbd.RGBDDataset(src)
    ep = ds.load(name)
    bg = ds.background()
    out = Path(cfg.out)
    tmp = out / f".{name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    prev = None
    frame_metrics = []
    torch.manual_seed(0)
    for t in range(ep.steps + 1):
        losses: list[float] = []

        def on_iter(i, d, losses=losses):
            if i % 5 == 0:
                losses.append(float(d.get("loss", np.nan)))

        init = warm_start(cfg, t, prev)
        z, m = fit_frame(ep.rgb[t], ep.depth[t], ds.cameras, cfg, recipe.sim.workspace, background=bg, init=init,
                         on_iter=on_iter)
        m = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in m.items()}
        m["warm"] = init is not None
        m["loss"] = losses
        frame_metrics.append(m)
        z.save(tmp / f"z_{t:03d}.safetensors", metadata={"episode": name, "frame": str(t)})
        prev = z
    np.save(tmp / "particles.npy", ep.particle_pos.astype(np.float32))
    np.save(tmp / "particle_quats.npy", ep.particle_quat.astype(np.float32))
    meta = {"episode": ep.index, "name": name, "pushes": ep.pushes.tolist(), "num_frames": ep.steps + 1,
            "metrics": frame_metrics}
    rgbd.write_json_atomic(tmp / "episode.json", meta)
    final = out / name
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return meta


def _remove_partials(out: Path) -> None:
    """Remove the hidden directories of episodes whose fit did not finish (a crash or an interrupt)."""
    for d in out.glob(".episode_*.partial-*"):
        shutil.rmtree(d, ignore_errors=True)


def _complete(out: Path) -> set[str]:
    return {d.name for d in out.glob("episode_*") if (d / "episode.json").is_file()}


def write_manifest(out: Path, src: Path, names: list[str], signature: dict | None = None) -> None:
    done = sorted(n for n in _complete(out) if n in names)
    m = {"format": FORMAT, "version": 1, "episodes": done, "source": str(src)}
    if signature is not None:
        m["signature"] = signature
    rgbd.write_json_atomic(out / "manifest.json", m)


def splat_signature(recipe, ds) -> dict:
    """What the fitted episodes depend on: the [splat] fields that change a fit and the source
    collection's own signature (its recipe), so a resume never mixes two kinds of fit or data."""
    return {"splat": fit_settings(recipe_to_dict(recipe)["splat"]), "source": ds.manifest.get("signature")}


def splat(src: str | Path, recipe, recorder=None, progress: bool = True) -> dict:
    """Run (or resume) the conversion of a D_RGBD directory; returns aggregate metrics."""
    from tqdm import tqdm

    src = Path(src)
    ds = rgbd.RGBDDataset(src)
    cfg = recipe.splat
    out = Path(cfg.out)
    if out.exists() and any(out.iterdir()) and not cfg.resume:
        raise DataError(f"output directory {out} is not empty; pass --resume to continue it or pick another --out")
    sig = splat_signature(recipe, ds)
    if (out / "manifest.json").is_file():
        old = rgbd.read_json(out / "manifest.json").get("signature")
        if old is not None and old != sig:
            what = "source data" if old.get("source") != sig["source"] else "[splat] recipe"
            raise DataError(f"{out} was fitted from other {what}; cannot --resume it with this one")
    fitted = _complete(out)
    todo = [n for n in ds.episodes if n not in fitted]
    for n in todo:  # a damaged source episode is refused before anything is written
        ds.check(n)
    out.mkdir(parents=True, exist_ok=True)
    _remove_partials(out)
    shutil.copyfile(src / "cameras.json", out / "cameras.json")
    save_resolved(recipe, out)
    frames = {n: ds.episode_meta(n)["steps"] + 1 for n in ds.episodes}  # each episode.json read once here
    frames_total = sum(frames.values())
    frames_done = sum(frames[n] for n in ds.episodes if n in fitted)
    text = recipe_to_toml(recipe)
    metas = []
    bar = tqdm(total=frames_total, initial=frames_done, desc="splat", unit="frame", disable=not progress)
    wall0 = time.perf_counter()
    def done(meta: dict) -> None:
        metas.append(meta)
        bar.update(meta["num_frames"])
        _postfix(bar, metas)
        write_manifest(out, src, ds.episodes, sig)

    threads = 0 if cfg.workers <= 1 else max(1, available_cpus() // cfg.workers)
    try:
        run_jobs(splat_episode, [(text, str(src), n, threads) for n in todo], cfg.workers, done)
    except BaseException:  # interrupted or failed: the workers are stopped, their unfinished episodes go
        _remove_partials(out)
        raise
    finally:
        bar.close()
        write_manifest(out, src, ds.episodes, sig)
    summary = summarize(metas)
    summary["wall_s"] = time.perf_counter() - wall0
    if recorder is not None and recorder.enabled:
        record_gs(out, src, recipe, recorder)
    return summary


def _postfix(bar, metas) -> None:
    s = summarize(metas)
    bar.set_postfix(psnr=f"{s['psnr_mean']:.1f}", kept=f"{s['num_gaussians_mean']:.0f}",
                    cold_s=f"{s['cold_s_mean']:.2f}", warm_s=f"{s['warm_s_mean']:.2f}")


def summarize(metas: list[dict]) -> dict:
    fr = [m for meta in metas for m in meta["metrics"]]
    cold = [m["seconds"] for m in fr if not m["warm"]]
    warm = [m["seconds"] for m in fr if m["warm"]]
    mean = lambda xs: float(np.mean(xs)) if xs else float("nan")  # noqa: E731
    return {
        "episodes": len(metas),
        "frames": len(fr),
        "psnr_mean": mean([m["psnr_mean"] for m in fr]),
        "psnr_min": float(np.min([m["psnr_mean"] for m in fr])) if fr else float("nan"),
        "depth_l1_mean": mean([m["depth_l1"] for m in fr]),
        "num_gaussians_mean": mean([m["num_gaussians"] for m in fr]),
        "cold_s_mean": mean(cold),
        "warm_s_mean": mean(warm),
    }


def record_gs(out: Path, src: Path, recipe, recorder, max_episodes: int = 4) -> None:
    """Log fitted splats beside the observations: ellipsoids, renders per view, fitting losses."""
    import torch

    from workbench.perception.gaussians import Gaussians
    from workbench.perception.rasterizer import cameras_to_tensors, render
    from workbench.sim.cameras import Observation, workspace_center

    ds = rgbd.RGBDDataset(src)
    sim = recipe.sim
    bg_rgb, bg_depth = ds.background()
    viewmats, Ks = cameras_to_tensors(ds.cameras, "cpu", torch.float32)
    bgr = torch.from_numpy(bg_rgb).float() / 255.0
    bgd = torch.from_numpy(bg_depth).float()
    recorder.log_workspace(sim.workspace, workspace_center(sim), sim.table_half_extent, sim.table_color)
    frame = 0
    names = [n for n in rgbd.read_json(out / "manifest.json")["episodes"]][:max_episodes]
    for name in names:
        ep = ds.load(name)
        meta = rgbd.read_json(out / name / "episode.json")
        for t in range(meta["num_frames"]):
            z = Gaussians.load(out / name / f"z_{t:03d}.safetensors")
            recorder.set_time(episode=ep.index, push=t, frame=frame)
            recorder.log_observation(Observation(ep.rgb[t], ep.depth[t], ep.mask[t]), ds.cameras, frame_index=t)
            recorder.log_splats(z)
            recorder.log_particles(ep.particle_pos[t], ep.particle_quat[t], sim.particle_size)
            if t < ep.steps:
                recorder.log_push(ep.pushes[t])
            with torch.no_grad():
                r = render(z, viewmats, Ks, ds.cameras[0].width, ds.cameras[0].height, bgr, bgd)
            for v, cam in enumerate(ds.cameras):
                recorder.log_render(cam, r.rgb[v].numpy(), ep.rgb[t][v])
            m = meta["metrics"][t]
            recorder.log_scalars("fit", {"psnr": m["psnr_mean"], "depth_l1_mm": 1000 * m["depth_l1"],
                                         "num_gaussians": m["num_gaussians"], "seconds": m["seconds"]})
            for k, loss in enumerate(m.get("loss", [])):
                recorder.set_time(iter=5 * k)
                recorder.log_scalar("fit/loss", loss)
            recorder.reset_time()
            frame += 1
