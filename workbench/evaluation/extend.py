"""``workbench extend``: an evaluation row at a larger push budget, from a finished row and re-runs of
its failures only.

A trial stops at success or at ``episode.max_pushes``, and nothing the policies do depends on the
budget, so a trial solved within the base row's budget is solved the same way with a larger one.
Only the failures need running again. On the machine (and code) that made the base row an episode
replays push for push, so each re-run must repeat its base trial's pushes exactly before going on;
:func:`compose_extended` checks that and refuses to compose otherwise (another CPU rounds the fits
differently, the episodes diverge, and the composed row would mix two samples of the policy).

Layout: ``OUT/reruns/`` is an ordinary, resumable ``workbench eval`` result (the failures' seeds at
the new budget); ``OUT/`` holds the extended row: ``trials.jsonl`` (the base's records with the
re-runs in place of its failures), ``config.toml`` (the base's recipe with the new budget) and
``summary.json`` (``extended_from`` and ``reruns`` say how it was made). Where the base row was
recorded, the re-runs are recorded into ``OUT/reruns/recordings/``. ``workbench eval --resume``
and ``workbench report`` read it like any other row.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from workbench.data.atomic import write_text_atomic
from workbench.errors import DataError
from workbench.evaluation.eval import (SUMMARY_FILE, TRIALS_FILE, _json_default, evaluate, read_result_recipe,
                                      read_trials, summarize, trial_seeds)
from workbench.recipe import save_resolved

RERUNS = "reruns"


def _load_row(d: Path):
    """(recipe, summary, records) of a ``workbench eval`` result directory (finished or not)."""
    d = Path(d)
    cfg, summ = d / "config.toml", d / SUMMARY_FILE
    if not cfg.is_file() or not summ.is_file() or not (d / TRIALS_FILE).is_file():
        raise DataError(f"{d}: not a `workbench eval` result (needs config.toml, {SUMMARY_FILE} and {TRIALS_FILE})")
    recipe = read_result_recipe(d)
    try:
        summary = json.loads(summ.read_text())
    except Exception as e:  # noqa: BLE001  (malformed JSON)
        raise DataError(f"{summ}: unreadable ({type(e).__name__})") from None
    records, _ = read_trials(d / TRIALS_FILE)
    return recipe, summary, records


def previous_summary_field(out_dir: Path, key: str):
    """``key`` of the summary a previous run left in ``out_dir``, or None where it has none or the
    summary is unreadable (callers refuse to overwrite a row they did not make)."""
    try:
        return json.loads((Path(out_dir) / SUMMARY_FILE).read_text()).get(key)
    except (OSError, ValueError, AttributeError):
        return None


def _span(records: list[dict]) -> str:
    seeds = sorted(r["seed"] for r in records)
    return f"{seeds[0]}..{seeds[-1]}" if seeds else "none"


def failures_to_extend(records: list[dict]) -> list[int]:
    """The seeds of the trials that ran and were not solved (errored trials stay as they are)."""
    return [r["seed"] for r in records if "error" not in r and not r["success"]]


def first_divergence(base: dict, rerun: dict) -> int | None:
    """The first push (0-based) where ``rerun`` does not repeat ``base``'s pushes, or None where it
    repeats every one of them (and ran at least as many)."""
    a = [s["push"] for s in base.get("log", [])]
    b = [s["push"] for s in rerun.get("log", [])]
    for i, p in enumerate(a):
        if i >= len(b) or b[i] != p:
            return i
    return None


def compose_extended(base_dir, reruns_dir, out_dir) -> dict:
    """Write the extended row into ``out_dir`` from the base row and the re-runs of its failures
    (a ``workbench eval`` result at a larger ``episode.max_pushes``, otherwise the base's recipe);
    return its summary. Raises :class:`DataError` when a failure was not re-run, when the recipes
    differ in anything but the budget, or when a re-run does not repeat its base trial push for push."""
    rerun_recipe, _, reruns = _load_row(Path(reruns_dir))
    return _compose(Path(base_dir), *_load_row(Path(base_dir)), rerun_recipe, reruns, Path(reruns_dir), Path(out_dir))


def _compose(base_dir: Path, base, summary: dict, records: list[dict], rerun_recipe, reruns: list[dict],
             reruns_dir: Path, out_dir: Path) -> dict:
    budget, new_budget = base.episode.max_pushes, rerun_recipe.episode.max_pushes
    if new_budget <= budget:
        raise DataError(f"{reruns_dir} ran {new_budget} pushes at most, not more than {base_dir}'s {budget}")
    same = dataclasses.replace(rerun_recipe, episode=dataclasses.replace(rerun_recipe.episode, max_pushes=budget),
                               eval=base.eval)
    if same != base:
        raise DataError(f"{reruns_dir} was run with another recipe than {base_dir} (beyond episode.max_pushes)")
    prev = out_dir / SUMMARY_FILE
    if prev.is_file():
        was = previous_summary_field(out_dir, "extended_from")
        if was is None or Path(str(was)).resolve() != base_dir.resolve():
            raise DataError(f"{out_dir} already holds another evaluation; pick another --out")
    by_seed = {r["seed"]: r for r in reruns if "error" not in r}
    todo = failures_to_extend(records)
    missing = [s for s in todo if s not in by_seed]
    if missing:
        raise DataError(f"{len(missing)} of the {len(todo)} failures of {base_dir} have no re-run in {reruns_dir} "
                        f"(seeds {missing[:5]}{' ...' if len(missing) > 5 else ''})")
    base_by_seed = {r["seed"]: r for r in records}
    diverged = [(s, first_divergence(base_by_seed[s], by_seed[s])) for s in todo]
    diverged = [(s, i) for s, i in diverged if i is not None]
    if diverged:
        s, i = diverged[0]
        raise DataError(f"{len(diverged)} of {len(todo)} re-runs in {reruns_dir} do not repeat their trial of "
                        f"{base_dir} (seed {s} differs at push {i}): this machine or code plans differently, so the "
                        f"extended row would mix two samples; not composed")
    todo_set = set(todo)
    out = [dict(by_seed[r["seed"]], trial=r.get("trial")) if r["seed"] in todo_set else r for r in records]
    # in the order of the base's seeds, as `workbench eval` summarises (trials.jsonl is in finishing order)
    order = {sd: i for i, sd in enumerate(trial_seeds(base.eval.seed_offset, len(out), base.eval.seeds))}
    out.sort(key=lambda r: order.get(r["seed"], len(order)))
    recipe = dataclasses.replace(base, episode=dataclasses.replace(base.episode, max_pushes=new_budget),
                                 eval=dataclasses.replace(base.eval, out=str(out_dir)))
    out_dir.mkdir(parents=True, exist_ok=True)
    save_resolved(recipe, out_dir)
    write_text_atomic(out_dir / TRIALS_FILE, "".join(json.dumps(r, default=_json_default) + "\n" for r in out))
    extra = {k: summary[k] for k in ("wall_s_this_run", "workers", "model_config") if k in summary}
    s = summarize(out, recipe, summary.get("checkpoint"), int(summary.get("trials", len(out))),
                  extra={"out": str(out_dir), **extra, "extended_from": str(base_dir), "reruns": len(todo)})
    write_text_atomic(prev, json.dumps(s, indent=2, default=_json_default) + "\n")
    return s


def extend(base_dir, max_pushes: int, out_dir, workers: int | None = None, progress: bool = True) -> dict:
    """Re-run the failures of the finished row ``base_dir`` with ``max_pushes`` pushes at most into
    ``out_dir/reruns`` (resumable: a second call runs only what is missing) and compose the extended
    row in ``out_dir`` (:func:`compose_extended`); return its summary."""
    base_dir, out_dir = Path(base_dir), Path(out_dir)
    base, summary, records = _load_row(base_dir)
    if not summary.get("complete"):
        raise DataError(f"{base_dir} is not a complete evaluation (finish it with `workbench eval --resume` first)")
    expected = trial_seeds(base.eval.seed_offset, base.eval.trials, base.eval.seeds)
    if sorted(r["seed"] for r in records) != sorted(expected):
        raise DataError(f"{base_dir}: {TRIALS_FILE} holds {len(records)} trial(s) (seeds {_span(records)}), its "
                        f"summary says complete with {len(expected)}; `workbench eval --resume` on it redoes the rest")
    if max_pushes <= base.episode.max_pushes:
        raise DataError(f"--max-pushes {max_pushes} must exceed {base_dir}'s episode.max_pushes "
                        f"({base.episode.max_pushes})")
    if out_dir.resolve() == base_dir.resolve():
        raise DataError("--out must be another directory than the base row")
    todo = failures_to_extend(records)
    reruns = out_dir / RERUNS
    recipe = dataclasses.replace(base, episode=dataclasses.replace(base.episode, max_pushes=int(max_pushes)))
    if not todo:  # every trial solved: the extended row is the base row at the new budget
        return _compose(base_dir, base, summary, records, recipe, [], reruns, out_dir)
    recipe = dataclasses.replace(recipe, eval=dataclasses.replace(base.eval, seeds=tuple(todo), out=str(reruns)))
    # a recorded base row: the re-runs' recordings beside them, not over the base's (trial numbers differ)
    rec_dir = str(reruns / "recordings") if base.eval.record_dir else ""
    evaluate(recipe, recipe.episode.checkpoint or None, recipe.episode.policy, reruns, None,
             workers if workers is not None else base.eval.workers, True, rec_dir, progress=progress)
    rerun_recipe, _, rerun_records = _load_row(reruns)
    return _compose(base_dir, base, summary, records, rerun_recipe, rerun_records, reruns, out_dir)
