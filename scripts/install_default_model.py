"""Copy a trained checkpoint to workbench/assets/default-model.safetensors with its provenance.

Usage: python scripts/install_default_model.py [runs/default-model/checkpoints/best.safetensors]
Adds to the checkpoint metadata the recipe that produced it, the commands, and the hash of the
D_RGBD manifest, so `workbench episode` can report exactly which model it used.
"""

import hashlib
import sys
from pathlib import Path

from workbench.dynamics.train import load_checkpoint, read_checkpoint_meta, save_checkpoint
from workbench.planning.episode import DEFAULT_CHECKPOINT

RECIPE = Path("recipes/default-model.toml")
COMMANDS = [
    "workbench collect --recipe recipes/default-model.toml",
    "workbench splat data/default-model/rgbd --recipe recipes/default-model.toml --set splat.workers=2",
    "workbench train data/default-model/gs --recipe recipes/default-model.toml",
    "python scripts/install_default_model.py runs/default-model/checkpoints/best.safetensors",
]


def main(src: str = "runs/default-model/checkpoints/best.safetensors") -> None:
    model, meta = load_checkpoint(src)
    manifest = Path("data/default-model/rgbd/manifest.json")
    meta["provenance"] = {
        "recipe": str(RECIPE),
        "recipe_text": RECIPE.read_text(),
        "commands": COMMANDS,
        "rgbd_manifest_sha256": hashlib.sha256(manifest.read_bytes()).hexdigest() if manifest.is_file() else None,
    }
    save_checkpoint(DEFAULT_CHECKPOINT, model, meta)
    DEFAULT_CHECKPOINT.chmod(0o644)
    m = read_checkpoint_meta(DEFAULT_CHECKPOINT)
    print(f"installed {DEFAULT_CHECKPOINT} (epoch {m['epoch']}, val/chamfer_h1 {m['metrics'].get('val/chamfer_h1')})")


if __name__ == "__main__":
    main(*sys.argv[1:])
