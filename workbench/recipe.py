"""The recipe: one typed, validated configuration for every stage.

A recipe is a :class:`Recipe` whose sections belong to the pipeline stages (``[sim]``,
``[cameras]``, ``[task]``, ``[collect]``, ``[splat]``, ``[model]``, ``[train]``, ``[plan]``,
``[episode]``, ``[eval]``, ``[record]``). Every field has a default, so a recipe file only holds
what it changes. :func:`load_recipe` reads a TOML file, applies the CLI's named options and
``--set section.field=value`` overrides and validates; :func:`save_resolved` stores the resolved
config beside every output.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from workbench.config import from_dict
from workbench.dynamics.config import ModelConfig, RolloutConfig, TrainConfig
from workbench.errors import ConfigError
from workbench.evaluation.config import EvalConfig
from workbench.perception.config import SplatConfig
from workbench.planning.config import EpisodeConfig, PlanConfig
from workbench.recording.config import RecordConfig
from workbench.sim.config import CameraConfig, CollectConfig, SimConfig, TaskConfig

RECIPES_DIR = Path(__file__).resolve().parent.parent / "recipes"

@dataclass
class Recipe:
    """The whole resolved configuration. Sections map 1:1 to TOML tables."""

    sim: SimConfig = field(default_factory=SimConfig)
    cameras: CameraConfig = field(default_factory=CameraConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    splat: SplatConfig = field(default_factory=SplatConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    plan: PlanConfig = field(default_factory=PlanConfig)
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    record: RecordConfig = field(default_factory=RecordConfig)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``section.field=value`` -> (["section", "field"], value). Values are TOML literals; a bare
    word that is not valid TOML is taken as a string (``--set task.name=split``)."""
    if "=" not in text:
        raise ConfigError(f"--set expects section.field=value, got {text!r}")
    key, raw = text.split("=", 1)
    keys = [k.strip() for k in key.strip().split(".")]
    if len(keys) < 2 or not all(keys):
        raise ConfigError(f"--set expects section.field=value, got {text!r}")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return keys, value


def _set_nested(d: dict, keys: list[str], value: Any) -> None:
    for k in keys[:-1]:
        nxt = d.setdefault(k, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"--set {'.'.join(keys)}: '{k}' is not a section")
        d = nxt
    d[keys[-1]] = value


def load_recipe(path: str | Path | None = None, overrides: list[str] | None = None,
                updates: dict | None = None):
    """Read a recipe TOML (or only defaults when ``path`` is None), apply ``updates`` (a nested
    dict from named CLI options) and then ``overrides`` (``--set`` strings), validate, return it."""
    data: dict = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"recipe not found: {p}")
        try:
            data = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"malformed TOML in {p}: {e}") from None
    for section, fields_ in (updates or {}).items():
        for k, v in fields_.items():
            if v is not None:
                _set_nested(data, [section, k], v)
    for o in overrides or []:
        keys, value = parse_override(o)
        _set_nested(data, keys, value)
    return from_dict(Recipe, data)


def recipe_to_dict(recipe) -> dict:
    def conv(v):
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v) if getattr(v, f.name) is not None}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        return v

    return conv(recipe)


def recipe_to_toml(recipe) -> str:
    return tomli_w.dumps(recipe_to_dict(recipe))


def recipe_from_toml_text(text: str):
    return from_dict(Recipe, tomllib.loads(text))


def save_resolved(recipe, directory: str | Path, name: str = "config.toml") -> Path:
    """Write the resolved recipe beside an output (atomically)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    p = d / name
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(recipe_to_toml(recipe))
    tmp.replace(p)
    return p


def recipe_json(recipe) -> str:
    return json.dumps(recipe_to_dict(recipe), sort_keys=True)
