"""The recipe: one typed, validated configuration for every stage.

A recipe is a :class:`Recipe` whose sections belong to the pipeline stages (``[sim]``,
``[cameras]``, ``[task]``, ``[collect]``, ``[splat]``, ``[model]``, ``[train]``, ``[plan]``,
``[episode]``, ``[eval]``, ``[record]``). Every field has a default, so a recipe file only holds
what it changes. :func:`load_recipe` reads a TOML file, applies the CLI's named options and
``--set section.field=value`` overrides and validates; :func:`save_resolved` stores the resolved
config beside every output.

A resolved config carries ``schema = SCHEMA_VERSION``. When a new field's default would change
what an older output did (the leak term, on by default since schema 2), reading a config of an
older schema first fills that field with the value the output ran with (:data:`MIGRATIONS`; the
end-game finisher, on by default since schema 5, on split too since schema 6, at up to 8 strays and
three copies per candidate on a ring since schema 7, with the task's region as its goal on a ring
since schema 8), so
``eval --resume``, the report and the benchmarks re-read old result directories as they ran. A
file without ``schema`` is a hand-written recipe and gets the current defaults.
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
from workbench.data.atomic import write_text_atomic
from workbench.dynamics.config import ModelConfig, RolloutConfig, TrainConfig
from workbench.errors import ConfigError
from workbench.evaluation.config import EvalConfig
from workbench.perception.config import SplatConfig
from workbench.planning.config import EpisodeConfig, PlanConfig
from workbench.recording.config import RecordConfig
from workbench.sim.config import CameraConfig, CollectConfig, SimConfig, TaskConfig

RECIPES_DIR = Path(__file__).resolve().parent.parent / "recipes"

SCHEMA_VERSION = 8
"""Layout version of the resolved configs that :func:`save_resolved` writes. Bump it whenever a new
field's default is not what older outputs did, and add the step to :data:`MIGRATIONS`."""


def _v1_to_v2(data: dict) -> None:
    # schema 2 added the planner's leak term, on by default; every output before it ran without it
    data.setdefault("plan", {}).setdefault("leak_weight", 0.0)


def _v2_to_v3(data: dict) -> None:
    # schema 3 optimises the planner's K candidates as 2 batches (float rounding differs from one batch);
    # every output before it ran them as one. Its retry rounds ran on every target unless the config says
    # otherwise (retry_max_regions came with the rounds' default of 2, unstamped, on 2026-12-16)
    plan = data.setdefault("plan", {})
    plan.setdefault("candidate_groups", 1)
    plan.setdefault("retry_max_regions", 0)


def _v3_to_v4(data: dict) -> None:
    # schema 4 turns the hole term and the nudge samples on by default, the nudges only for targets with a
    # hole (a ring); every output before it ran without the hole term, and its nudges (if any) on every target
    plan = data.setdefault("plan", {})
    plan.setdefault("hole_weight", 0.0)
    plan.setdefault("init_nudge", 0.0)
    plan.setdefault("init_nudge_where", "always")


def _v4_to_v5(data: dict) -> None:
    # schema 5 turns the end-game finisher on by default (3 stray cubes, the cheap twin, one-region targets
    # only); every output before it ran without it, and a finisher it had on ran with the full twin, three
    # copies per candidate unless the config says otherwise, on every target
    plan = data.setdefault("plan", {})
    for k, v in (("finish_stray", 0), ("finish_samples", 3), ("finish_lift", 0.0), ("finish_iterations", 0),
                 ("finish_max_regions", 0)):
        plan.setdefault(k, v)


def _v5_to_v6(data: dict) -> None:
    # schema 6 runs the finisher on every target (split too), with split's shares in its score and its
    # transfer pushes; every output before it ran on one-region targets only (unless the config says
    # otherwise) and without the transfers, and a finisher it ran on split scored without shares unless set
    plan = data.setdefault("plan", {})
    for k, v in (("finish_max_regions", 1), ("finish_share_weight", 0.0), ("finish_transfers", False)):
        plan.setdefault(k, v)


def _v6_to_v7(data: dict) -> None:
    # schema 7 runs the finisher on a target with a hole (the ring) at up to 8 strays and with three jittered
    # copies of the estimate per candidate; every output before it ran finish_stray and finish_samples there
    # unless the config says otherwise
    plan = data.setdefault("plan", {})
    for k in ("finish_stray_hole", "finish_samples_hole"):
        plan.setdefault(k, 0)


def _v7_to_v8(data: dict) -> None:
    # schema 8 gives the finisher the task's target region as its goal on a target with a hole (the ring);
    # every output before it counted and scored against the fitted target's support there unless the config
    # says otherwise (finish_goal_region, everywhere)
    data.setdefault("plan", {}).setdefault("finish_goal_region_hole", False)


MIGRATIONS = {1: _v1_to_v2, 2: _v2_to_v3, 3: _v3_to_v4, 4: _v4_to_v5, 5: _v5_to_v6, 6: _v6_to_v7, 7: _v7_to_v8}
"""``MIGRATIONS[v]`` turns a resolved config of schema v into one of schema v + 1 (in place)."""


def upgrade(data: dict, source: str = "recipe") -> dict:
    """Pop ``schema`` from a recipe dict and apply the migrations from it to :data:`SCHEMA_VERSION`."""
    v = data.pop("schema", None)
    if v is None:
        return data
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ConfigError(f"{source}: schema must be a positive integer, got {v!r}")
    if v > SCHEMA_VERSION:
        raise ConfigError(f"{source}: written by a newer workbench (schema {v}; this one reads up to "
                          f"{SCHEMA_VERSION}); update the workbench")
    for step in range(v, SCHEMA_VERSION):
        MIGRATIONS[step](data)
    return data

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
        if p.is_dir():
            raise ConfigError(f"recipe {p} is a directory, not a TOML file")
        if not p.is_file():
            raise ConfigError(f"recipe not found: {p}")
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except UnicodeDecodeError:
            raise ConfigError(f"recipe {p} is not a text (UTF-8) file") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"malformed TOML in {p}: {e}") from None
        upgrade(data, str(p))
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
    """The resolved recipe as TOML, stamped with ``schema = SCHEMA_VERSION``."""
    return tomli_w.dumps({"schema": SCHEMA_VERSION, **recipe_to_dict(recipe)})


def recipe_from_toml_text(text: str, source: str = "recipe"):
    return from_dict(Recipe, upgrade(tomllib.loads(text), source))


def save_resolved(recipe, directory: str | Path, name: str = "config.toml") -> Path:
    """Write the resolved recipe beside an output (atomically)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    p = d / name
    write_text_atomic(p, recipe_to_toml(recipe))
    return p


def recipe_json(recipe) -> str:
    return json.dumps(recipe_to_dict(recipe), sort_keys=True)
