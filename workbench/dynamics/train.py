"""Training of the Gaussian dynamics model on D_GS, validation metrics and checkpoints.

Run directory ``out_dir``::

    config.json                        resolved [model] and [train] sections, data provenance, code version
    metrics.json                       {"final": {...}, "history": [{...} per epoch]}
    checkpoints/last.safetensors       weights; safetensors metadata "workbench" = JSON (see below)
    checkpoints/last.train.pt          optimizer state, epoch, step (torch.save; loads with weights_only)
    checkpoints/best.safetensors       weights of the best epoch (lowest val/chamfer_h1, else train loss)

The checkpoint metadata JSON holds ``format``, the resolved ``model_config``, ``train_config``,
``epoch``, ``step``, the epoch's ``metrics``, ``data`` (D_GS path, manifest hash, split) and
``code`` (package version, hash of the dynamics sources, git commit when readable). Every file is
written to a temporary name and renamed into place. Each epoch writes ``best`` (when it improved),
then the training state (holding this epoch's optimizer state and the one before), then ``last``,
then ``metrics.json``: a stop anywhere in between resumes from the weights in ``last`` with their own
optimizer state, and an epoch missing from ``metrics.json`` is restored from ``last``'s metadata.

Validation (each epoch, on held-out episodes): open-loop rollouts from every start t of every
validation episode for up to max(eval_horizons) steps; for each horizon h (samples with t + h <= T):

* ``val/chamfer_h{h}``            position Chamfer of predicted vs observed Gaussian means at t + h
* ``val/baseline_h{h}``           the same for the no-motion baseline Z_{t+h} := Z_t
* ``val/particles_h{h}``          Chamfer of predicted Gaussian means vs ground-truth particles
* ``val/particles_baseline_h{h}`` the same for Z_t's means
* ``val/carried_h{h}``             mean distance of every predicted Gaussian to its own particle-carried
  target (``dataset.carried_targets``; episodes with particle_quats.npy only)
* ``val/carried_baseline_h{h}``    the same for Z_t itself (no motion)
* ``val/loss``                    the Gaussian Chamfer loss with rotations at h = 1

The best checkpoint is the epoch with the lowest ``val/chamfer_h1`` (``train.target = "fit"``),
``val/carried_h1`` (``"particles"``) or their sum (``"both"``).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import importlib.metadata
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from tqdm import tqdm

from workbench.config import from_dict, validate
from workbench.data.atomic import atomic_path, check_writable_dir, remove_stale_temporaries, write_json_atomic
from workbench.dynamics.config import ModelConfig, TrainConfig
from workbench.dynamics.dataset import GSDataset, as_dirs, carried_targets, collate, samples
from workbench.dynamics.loss import (carried_loss_per_scene, gaussian_chamfer, gaussian_chamfer_per_scene,
                                     position_chamfer_batched)
from workbench.dynamics.model import GaussianDynamics
from workbench.errors import ConfigError, DataError
from workbench.perception.gaussians import Gaussians

CHECKPOINT_FORMAT = 1
META_KEY = "workbench"
_SOURCES = ("config.py", "graph.py", "model.py")

MetricsCallback = Callable[[int, dict], None]


# ---------------------------------------------------------------------------- provenance


def _git_commit(start: Path) -> str | None:
    """The checked-out commit, read from the .git files (no git process); None when unknown."""
    try:
        for d in [start, *start.parents]:
            git = d / ".git"
            if git.is_file():  # worktree or submodule: "gitdir: <path>"
                text = git.read_text().strip()
                if not text.startswith("gitdir:"):
                    return None
                git = (d / text.split(":", 1)[1].strip()).resolve()
            if not git.is_dir():
                continue
            head = (git / "HEAD").read_text().strip()
            if not head.startswith("ref:"):
                return head or None
            ref = head.split(":", 1)[1].strip()
            common = git
            if (git / "commondir").is_file():
                common = (git / (git / "commondir").read_text().strip()).resolve()
            for base in (git, common):
                if (base / ref).is_file():
                    return (base / ref).read_text().strip() or None
                packed = base / "packed-refs"
                if packed.is_file():
                    for line in packed.read_text().splitlines():
                        if line.endswith(" " + ref):
                            return line.split()[0]
            return None
    except OSError:
        return None
    return None


def code_version() -> dict:
    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for name in _SOURCES:
        h.update(name.encode())
        h.update((here / name).read_bytes())
    try:
        pkg = importlib.metadata.version("gs-mpc-workbench")
    except importlib.metadata.PackageNotFoundError:
        pkg = None
    return {"package_version": pkg, "dynamics_source_sha256": h.hexdigest(), "git_commit": _git_commit(here)}


# ---------------------------------------------------------------------------- atomic io


def _atomic_write_json(path: Path, obj) -> None:
    write_json_atomic(path, obj, sort_keys=True)


def _atomic_torch_save(path: Path, obj) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


# ---------------------------------------------------------------------------- checkpoints


def save_checkpoint(path: str | Path, model: GaussianDynamics, meta: dict) -> None:
    """Atomically write the weights with ``meta`` (plus format and model config) as metadata."""
    from safetensors.torch import save_file

    path = Path(path)
    meta = dict(meta, format=CHECKPOINT_FORMAT, model_config=dataclasses.asdict(model.cfg))
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={META_KEY: json.dumps(meta, sort_keys=True)})


def read_checkpoint_meta(path: str | Path) -> dict:
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: checkpoint not found")
    try:
        with safe_open(str(path), framework="pt") as f:
            md = f.metadata() or {}
    except Exception as e:  # safetensors raises its own error types
        raise DataError(f"{path}: not a safetensors checkpoint ({e})") from None
    if META_KEY not in md:
        raise DataError(f"{path}: not a workbench dynamics checkpoint (no '{META_KEY}' metadata)")
    try:
        meta = json.loads(md[META_KEY])
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: corrupt checkpoint metadata ({e})") from None
    return meta


def _config_diff(a: ModelConfig, b: ModelConfig) -> str:
    da, db = dataclasses.asdict(a), dataclasses.asdict(b)
    return ", ".join(f"{k}: {da[k]!r} in checkpoint vs {db[k]!r}" for k in da if da[k] != db[k])


def _resolve_checkpoint_path(path: str | Path) -> Path:
    path = Path(path)
    if path.is_dir():
        for cand in (path / "checkpoints" / "last.safetensors", path / "last.safetensors"):
            if cand.is_file():
                return cand
        raise DataError(f"{path}: no checkpoint (looked for checkpoints/last.safetensors)")
    return path


def load_checkpoint(path: str | Path, expected: ModelConfig | None = None,
                    device: str | torch.device = "cpu") -> tuple[GaussianDynamics, dict]:
    """Load a model from a checkpoint file (or a run directory: its ``checkpoints/last``).

    Returns ``(model, meta)`` with the model in eval mode. Raises DataError when the file is not a
    compatible checkpoint: another format, a model config this code cannot build (unknown or
    invalid fields), weights that do not match that config, or a config different from
    ``expected`` when one is given.
    """
    from safetensors.torch import load_file

    path = _resolve_checkpoint_path(path)
    meta = read_checkpoint_meta(path)
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise DataError(f"{path}: checkpoint format {meta.get('format')!r}, this code reads {CHECKPOINT_FORMAT}")
    raw = meta.get("model_config")
    if not isinstance(raw, dict):
        raise DataError(f"{path}: checkpoint has no model_config")
    try:
        cfg = from_dict(ModelConfig, raw, "model")
    except ConfigError as e:
        raise DataError(f"{path}: incompatible model config in checkpoint: {e}") from None
    if expected is not None and cfg != expected:
        raise DataError(f"{path}: checkpoint model config differs from the requested one "
                        f"({_config_diff(cfg, expected)})")
    model = GaussianDynamics(cfg)
    state = load_file(str(path))
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        first = str(e).strip().splitlines()
        raise DataError(f"{path}: weights do not match the model config "
                        f"({first[1].strip() if len(first) > 1 else first[0]})") from None
    model.to(device).eval()
    return model, meta


# ---------------------------------------------------------------------------- evaluation


@torch.no_grad()
def evaluate(model: GaussianDynamics, ds: GSDataset, episodes: list[str], horizons: list[int],
             rot_weight: float, batch_size: int = 64, device: str | torch.device = "cpu",
             carry_dist: float = TrainConfig.carry_dist) -> dict:
    """Validation metrics (see the module docstring) averaged over all valid samples."""
    if not episodes:
        return {}
    was_training = model.training
    model.eval()
    hs = sorted(set(horizons))
    h_max = hs[-1]
    starts = samples(ds, episodes, 1)  # every t with t + 1 <= T
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}

    def add(key: str, values: torch.Tensor, mask: torch.Tensor) -> None:
        if bool(mask.any()):
            sums[key] = sums.get(key, 0.0) + float(values[mask].sum())
            counts[key] = counts.get(key, 0) + int(mask.sum())

    for i in range(0, len(starts), batch_size):
        items = starts[i:i + batch_size]
        eps = [ds.episode(name) for name, _ in items]
        remaining = torch.tensor([ep.num_pushes - t for ep, (_, t) in zip(eps, items)])
        steps = min(h_max, int(remaining.max()))
        z0 = Gaussians.collate([ep.frames[t] for ep, (_, t) in zip(eps, items)])
        pushes = []
        for ep, (_, t) in zip(eps, items):
            p = ep.pushes[t:t + steps]
            if p.shape[0] < steps:  # past the episode end: repeat the last push (masked out below)
                p = torch.cat([p, p[-1:].expand(steps - p.shape[0], 4)])
            pushes.append(p)
        preds = model.rollout(z0.to(device), torch.stack(pushes).to(device))
        b = len(items)
        for h in hs:
            if h > steps:
                break
            valid = remaining >= h
            obs = Gaussians.collate([ep.frames[min(t + h, ep.num_pushes)] for ep, (_, t) in zip(eps, items)]).to(device)
            pred = preds[h - 1]
            add(f"val/chamfer_h{h}", position_chamfer_batched(pred.means, pred.batch, obs.means, obs.batch, b).cpu(),
                valid)
            add(f"val/baseline_h{h}",
                position_chamfer_batched(z0.means, z0.batch, obs.means.cpu(), obs.batch.cpu(), b), valid)
            if h == 1:
                add("val/loss", gaussian_chamfer_per_scene(pred, obs, rot_weight).cpu(), valid)
            has_p = torch.tensor([ep.particles is not None for ep in eps])
            if bool((valid & has_p).any()):
                sel = [k for k in range(b) if bool(valid[k]) and bool(has_p[k])]
                parts = [eps[k].particles[items[k][1] + h] for k in sel]
                pb = torch.cat(parts)
                pbatch = torch.repeat_interleave(torch.arange(len(sel)), torch.tensor([len(p) for p in parts]))
                sub_pred = Gaussians.collate([pred.scene(k).to("cpu") for k in sel])
                sub_z0 = Gaussians.collate([z0.scene(k) for k in sel])
                ones = torch.ones(len(sel), dtype=torch.bool)
                add(f"val/particles_h{h}",
                    position_chamfer_batched(sub_pred.means, sub_pred.batch, pb, pbatch, len(sel)), ones)
                add(f"val/particles_baseline_h{h}",
                    position_chamfer_batched(sub_z0.means, sub_z0.batch, pb, pbatch, len(sel)), ones)
                sel_q = [k for k in sel if eps[k].particle_quats is not None]
                if sel_q:
                    per, still = [], []
                    for k in sel_q:
                        ep, t = eps[k], items[k][1]
                        c = carried_targets(ep.frames[t], ep.particles[t], ep.particle_quats[t], ep.particles[t + h],
                                            ep.particle_quats[t + h], carry_dist)
                        p_k = pred.scene(k).to("cpu")
                        per.append(carried_loss_per_scene(p_k, c.means, c.quats, c.valid, 0.0))
                        still.append(carried_loss_per_scene(ep.frames[t], c.means, c.quats, c.valid, 0.0))
                    all_q = torch.ones(len(sel_q), dtype=torch.bool)
                    add(f"val/carried_h{h}", torch.cat(per), all_q)
                    add(f"val/carried_baseline_h{h}", torch.cat(still), all_q)
    model.train(was_training)
    return {k: sums[k] / counts[k] for k in sorted(sums)}


# ---------------------------------------------------------------------------- training


def _without_previous(state: dict) -> dict:
    """A training state as the next epoch's state keeps it (one epoch back, not a chain)."""
    return {k: v for k, v in state.items() if k != "previous"}


def _state_path(ckpt: Path) -> Path:
    return ckpt.with_name(ckpt.name.replace(".safetensors", ".train.pt"))


def _check_resume(meta: dict, model_cfg: ModelConfig, data: dict, path: Path) -> None:
    try:
        stored = from_dict(ModelConfig, meta.get("model_config", {}), "model")
    except ConfigError as e:
        raise DataError(f"{path}: cannot resume, incompatible model config in checkpoint: {e}") from None
    if stored != model_cfg:
        raise DataError(f"{path}: cannot resume with a different [model] config ({_config_diff(stored, model_cfg)})")
    old = meta.get("data", {})
    if old.get("manifest_sha256") != data["manifest_sha256"]:
        raise DataError(f"{path}: cannot resume, the D_GS manifest changed since this checkpoint was written")
    if old.get("val_episodes") != data["val_episodes"]:
        base = lambda names: sorted(n.rsplit("/", 1)[-1] for n in names or [])  # noqa: E731
        if base(old.get("val_episodes")) == base(data["val_episodes"]):  # the same split, other directory names
            was = sorted({n.rsplit("/", 1)[0] for n in old["val_episodes"] if "/" in n})
            raise DataError(f"{path}: cannot resume, the D_GS directories are spelled otherwise than when this run "
                            f"began ({', '.join(was) or 'one directory'}): give them as then")
        raise DataError(f"{path}: cannot resume, the train/validation split differs (val_fraction or seed changed)")


def train(gs_dir: str | Path | Sequence[str | Path], out_dir: str | Path, model_cfg: ModelConfig,
          train_cfg: TrainConfig, on_metrics: MetricsCallback | None = None, resume: bool = False) -> dict:
    """Train f on D_GS in ``gs_dir`` (one directory or several, read as one dataset; the
    directories of ``train_cfg.extra_data`` are added after them), writing the run to ``out_dir`` (``train_cfg.out`` is not used
    here; the caller resolves it). ``resume`` (or ``train_cfg.resume``) continues from
    ``out_dir/checkpoints/last``; without it an existing checkpoint there is an error.
    ``on_metrics(step, metrics)`` receives training losses every ``log_every`` steps and the
    validation metrics after every epoch. Returns the final epoch's metrics."""
    validate(model_cfg, "model")
    validate(train_cfg, "train")
    resume = resume or train_cfg.resume
    out = Path(out_dir)
    check_writable_dir(out, "train output")  # before training, not at its first checkpoint
    ckpt_dir = out / "checkpoints"
    last_path = ckpt_dir / "last.safetensors"
    device = torch.device(train_cfg.device)

    ds = GSDataset([*as_dirs(gs_dir), *train_cfg.extra_data])
    train_eps, val_eps = ds.split(train_cfg.val_fraction, train_cfg.seed)
    train_items = samples(ds, train_eps, train_cfg.rollout_steps)
    if not train_items:
        raise DataError(f"{ds.root}: no training samples of {train_cfg.rollout_steps} steps "
                        f"({len(train_eps)} training episodes)")
    data = dict(ds.provenance(), train_episodes=train_eps, val_episodes=val_eps)
    code = code_version()

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(train_cfg.seed)
        model = GaussianDynamics(model_cfg)
    model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=train_cfg.lr)
    start_epoch, step, history, best = 0, 0, [], math.inf
    prev_state = None

    if last_path.exists():
        if not resume:
            raise DataError(f"{out}: already holds a checkpoint; resume it or choose another output directory")
        meta = read_checkpoint_meta(last_path)
        _check_resume(meta, model_cfg, data, last_path)
        loaded, _ = load_checkpoint(last_path, expected=model_cfg, device=device)
        model.load_state_dict(loaded.state_dict())
        sp = _state_path(last_path)
        if not sp.exists():
            raise DataError(f"{sp}: training state missing, cannot resume")
        try:
            state = torch.load(sp, map_location=device, weights_only=True)
        except Exception as e:  # noqa: BLE001  (a truncated or foreign file)
            raise DataError(f"{sp}: unreadable training state ({type(e).__name__}), cannot resume") from None
        if state.get("epoch") != meta.get("epoch") and (state.get("previous") or {}).get("epoch") == meta.get("epoch"):
            state = state["previous"]  # stopped between the state and the weights of the next epoch
        if state.get("epoch") != meta.get("epoch"):
            raise DataError(f"{sp}: training state is from epoch {state.get('epoch')}, "
                            f"weights from epoch {meta.get('epoch')}")
        opt.load_state_dict(state["optimizer"])
        prev_state = _without_previous(state)
        start_epoch, step = int(meta["epoch"]), int(meta["step"])
        best = float(state.get("best", math.inf))
        mp = out / "metrics.json"
        if mp.exists():
            history = [h for h in json.loads(mp.read_text()).get("history", []) if h.get("epoch", 0) <= start_epoch]
        if isinstance(meta.get("metrics"), dict) and meta["metrics"].get("epoch") == start_epoch and \
                (not history or history[-1].get("epoch", 0) < start_epoch):
            history.append(meta["metrics"])  # stopped before metrics.json got the weights' epoch
            _atomic_write_json(mp, {"final": history[-1], "history": history})
    for g in opt.param_groups:
        g["lr"] = train_cfg.lr
    for d in (out, ckpt_dir):
        remove_stale_temporaries(d)
    if on_metrics is not None:  # a resumed run's recording holds the epochs before it too
        for h in history:
            on_metrics(int(h.get("step", 0)), h)

    _atomic_write_json(out / "config.json", {
        "model": dataclasses.asdict(model_cfg), "train": dataclasses.asdict(train_cfg), "data": data, "code": code,
    })

    def emit(metrics: dict) -> None:
        if on_metrics is not None:
            on_metrics(step, metrics)

    final = dict(history[-1]) if history else {}
    r = train_cfg.rollout_steps
    carry = train_cfg.carry_dist if train_cfg.target in ("particles", "both") else None
    score_keys = {"fit": ["val/chamfer_h1"], "particles": ["val/carried_h1"],
                  "both": ["val/chamfer_h1", "val/carried_h1"]}[train_cfg.target]
    for epoch in range(start_epoch, train_cfg.epochs):
        model.train()
        gen = torch.Generator().manual_seed((train_cfg.seed * 1_000_003 + epoch) % 2**63)  # any seed field value
        order = torch.randperm(len(train_items), generator=gen).tolist()
        n_batches = math.ceil(len(order) / train_cfg.batch_size)
        bar = tqdm(range(n_batches), desc=f"epoch {epoch + 1}/{train_cfg.epochs}", disable=not train_cfg.progress,
                   leave=False)
        loss_sum, loss_n = 0.0, 0
        for bi in bar:
            items = [train_items[k] for k in order[bi * train_cfg.batch_size:(bi + 1) * train_cfg.batch_size]]
            batch = collate(ds, items, r, carry).to(device)
            preds = model.rollout(batch.z0, batch.pushes)
            loss = 0.0
            if train_cfg.target in ("fit", "both"):
                loss = sum(gaussian_chamfer(p, t, train_cfg.rot_weight) for p, t in zip(preds, batch.targets)) / r
            if carry is not None:
                loss = loss + sum(carried_loss_per_scene(p, c.means, c.quats, c.valid, train_cfg.rot_weight).mean()
                                  for p, c in zip(preds, batch.carried)) / r
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if train_cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), train_cfg.grad_clip)
            opt.step()
            step += 1
            lv = float(loss.detach())
            if not math.isfinite(lv):
                raise DataError(f"training diverged at step {step} (loss {lv}); lower [train] lr")
            loss_sum += lv * len(items)
            loss_n += len(items)
            bar.set_postfix(loss=f"{lv:.5f}")
            if step % train_cfg.log_every == 0:
                emit({"train/loss": lv, "train/epoch": epoch + 1})
        bar.close()

        val = evaluate(model, ds, val_eps, train_cfg.eval_horizons, train_cfg.rot_weight,
                       train_cfg.eval_batch_size, device, train_cfg.carry_dist)
        metrics = {"epoch": epoch + 1, "step": step, "train/epoch_loss": loss_sum / max(1, loss_n), **val}
        emit(metrics)
        if train_cfg.progress:
            keys = ("train/", "val/chamfer", "val/carried", "val/baseline")
            shown = ", ".join(f"{k}={v:.5f}" for k, v in metrics.items() if k.startswith(keys))
            tqdm.write(f"epoch {epoch + 1}: {shown}")
        history.append(metrics)
        final = metrics
        score = (sum(metrics[k] for k in score_keys) if all(k in metrics for k in score_keys)
                 else metrics["train/epoch_loss"])
        meta = {"epoch": epoch + 1, "step": step, "metrics": metrics, "data": data, "code": code,
                "train_config": dataclasses.asdict(train_cfg)}
        improved = score < best
        best = min(best, score)
        if improved:  # before the state that counts it as the best, so a resume never lacks it
            save_checkpoint(ckpt_dir / "best.safetensors", model, meta)
        # the state of this epoch and of the one before: a stop between this write and the weights'
        # leaves the weights of the epoch before, and a resume takes that epoch's state
        state = {"epoch": epoch + 1, "step": step, "best": best, "optimizer": copy.deepcopy(opt.state_dict()),
                 "previous": prev_state}
        _atomic_torch_save(_state_path(last_path), state)
        save_checkpoint(last_path, model, meta)
        prev_state = _without_previous(state)
        _atomic_write_json(out / "metrics.json", {"final": final, "history": history})

    if not final:  # resumed a finished run without stored metrics
        final = {"epoch": start_epoch, "step": step,
                 **evaluate(model, ds, val_eps, train_cfg.eval_horizons, train_cfg.rot_weight,
                            train_cfg.eval_batch_size, device, train_cfg.carry_dist)}
        _atomic_write_json(out / "metrics.json", {"final": final, "history": history})
    return final
