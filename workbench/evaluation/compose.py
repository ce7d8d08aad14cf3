"""An evaluation row of a recipe composed from rows that ran each kind of target as that recipe does.

Some planner fields act only on a fitted target whose support has a hole (redistribute's ring):
``plan.finish_stray_hole``, ``finish_full_twin_hole``, ``finish_samples_hole`` and
``finish_goal_region_hole`` (:data:`~workbench.planning.config.HOLE_FIELDS`) go through
:meth:`~workbench.planning.config.PlanConfig.for_target`, and every trial record says which kind of
target it planned on (``target_hole``). A recipe that changes only those fields plans every target
without a hole exactly as a row that ran without them, so its row needs only its hole trials run:
:func:`compose_by_target` takes the trials without a hole from one finished row and those with one
from another, after checking that each source ran its kind of target with the recipe's effective
settings (the same signature as ``workbench eval --resume`` compares, with the hole fields applied).

The composed row's ``config.toml`` is the recipe; its ``summary.json`` says where every trial came
from (``composed_from``); ``workbench report`` and ``eval --resume`` read it like any other row.
The check is on settings, not on code: the sources may have been made by different commits of the
workbench, as any two rows of ``results/`` may (say so where the row is quoted).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from workbench.data.atomic import write_text_atomic
from workbench.errors import DataError
from workbench.evaluation.eval import (SUMMARY_FILE, TRIALS_FILE, _first_difference, _json_default, _signature,
                                      summarize, trial_seeds)
from workbench.evaluation.extend import _load_row, previous_summary_field
from workbench.planning.config import HOLE_FIELDS
from workbench.recipe import save_resolved

def effective_signature(recipe, has_hole: bool) -> dict:
    """What a trial on a target with (``has_hole``) or without a hole depends on: the eval signature
    of ``recipe`` with its hole fields applied to [plan] (``for_target``) and then cleared, so that
    two recipes that plan that kind of target alike compare equal."""
    plan = recipe.plan.for_target(has_hole)
    plan = dataclasses.replace(plan, **HOLE_FIELDS)
    return _signature(dataclasses.replace(recipe, plan=plan))


def compose_by_target(recipe, no_hole_dir, hole_dir, out_dir) -> dict:
    """Write the row of ``recipe`` (its seeds and checkpoint) into ``out_dir``: its trials on targets
    without a hole from the finished row ``no_hole_dir``, those with one from ``hole_dir``; return its
    summary. Raises :class:`DataError` when a source ran its kind of target with other effective
    settings, another checkpoint or policy, when a seed of the recipe is missing from the source of its
    kind, or when ``out_dir`` holds another evaluation."""
    out_dir = Path(out_dir)
    srcs = {False: Path(no_hole_dir), True: Path(hole_dir)}
    loaded = {k: _load_row(d) for k, d in srcs.items()}
    for has_hole, (src_recipe, _, _) in loaded.items():
        a, b = effective_signature(src_recipe, has_hole), effective_signature(recipe, has_hole)
        if a != b:
            kind = "with" if has_hole else "without"
            raise DataError(f"{srcs[has_hole]} ran targets {kind} a hole otherwise than this recipe "
                            f"({_first_difference(a, b)}); not composed")
    prev = out_dir / SUMMARY_FILE
    if prev.is_file():  # only a row composed from the same sources is rewritten
        was = previous_summary_field(out_dir, "composed_from")
        same = isinstance(was, dict) and all(
            Path(str(was.get(k, ""))).resolve() == srcs[h].resolve() for k, h in (("no_hole", False), ("hole", True)))
        if not same:
            raise DataError(f"{out_dir} already holds another evaluation; pick another --out")
    # each source's finished trials by seed (the key: whether the source is the one for targets with a hole)
    by_source = {k: {r["seed"]: r for r in recs if "error" not in r and "target_hole" in r}
                 for k, (_, _, recs) in loaded.items()}
    seeds = trial_seeds(recipe.eval.seed_offset, recipe.eval.trials, recipe.eval.seeds)
    out, missing, ckpts = [], [], set()
    for i, seed in enumerate(seeds):
        # the kind of a seed's target is the same in both sources (the target depends on the seed only)
        kinds = {bool(rows[seed]["target_hole"]) for rows in by_source.values() if seed in rows}
        if len(kinds) > 1:
            raise DataError(f"seed {seed}: its target has a hole in one source and not in the other; not composed")
        rec = by_source[kinds.pop()].get(seed) if kinds else None  # from the source of its kind
        if rec is None:
            missing.append(seed)
            continue
        ckpts.add(rec.get("checkpoint"))
        out.append(dict(rec, trial=i))
    if missing:
        raise DataError(f"{len(missing)} of the {len(seeds)} seeds have no finished trial of their kind in "
                        f"{srcs[False]} (no hole) or {srcs[True]} (hole) (seeds {missing[:5]}"
                        f"{' ...' if len(missing) > 5 else ''}); not composed")
    if len(ckpts) != 1:
        raise DataError(f"the sources ran different checkpoints ({sorted(map(str, ckpts))}); not composed")
    policies = {r.get("policy", recipe.episode.policy) for r in out}
    if policies != {recipe.episode.policy}:
        raise DataError(f"the sources ran policy {sorted(policies)}, not {recipe.episode.policy!r}; not composed")
    recipe = dataclasses.replace(recipe, eval=dataclasses.replace(recipe.eval, out=str(out_dir)))
    out_dir.mkdir(parents=True, exist_ok=True)
    save_resolved(recipe, out_dir)
    write_text_atomic(out_dir / TRIALS_FILE, "".join(json.dumps(r, default=_json_default) + "\n" for r in out))
    counts = {k: sum(bool(r["target_hole"]) == k for r in out) for k in (False, True)}
    s = summarize(out, recipe, ckpts.pop(), len(seeds),
                  extra={"out": str(out_dir), "composed_from": {
                      "no_hole": str(srcs[False]), "no_hole_trials": counts[False],
                      "hole": str(srcs[True]), "hole_trials": counts[True]}})
    write_text_atomic(prev, json.dumps(s, indent=2, default=_json_default) + "\n")
    return s
