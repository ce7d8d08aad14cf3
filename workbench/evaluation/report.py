"""``workbench report``: the paper's tables and ablation figures from ``workbench eval`` results.

:func:`report` reads the ``summary.json`` of each result directory and writes ``report.md``:

* **Table I** (success rate) and **Table II** (state error, m) in the paper's layout: one row per
  method (the result's ``label``, else its policy and checkpoint id), one column per task
  (collect / split / redistribute); when the rows ran different push budgets, each row name
  carries its own (``, ≤ 10 pushes``). Each cell is ``value [lo, hi] (n)``: the success rate with
  its Wilson interval, or the mean state error with its bootstrap interval, over ``n`` trials.
  Results that belong to a sweep are left out of these two tables.
* per **numeric sweep** (``sweep.name`` = ``views``, ``particles``, ``mp_steps``, ...): two tables
  over the swept values and ``<sweep>.png`` — success rate and state error against the value, one
  line per task (per task and method when a sweep holds several methods), with interval bars.
* when the methods of a task ran different seeds (50 MPC trials, 20 per baseline): Tables I/II
  again on the seeds all of them ran (a paired comparison);
* **why trials failed** (how far outside the target their particles ended) and **pushes to success**
  (the trials solved within 5, 10, ... pushes), from each result's ``trials.jsonl``;
* the **generalisation** table (zero-shot): one row per particle shape (the ``shape`` sweep) and
  per particle count (the ``particles`` sweep), ``shape × count``.

A main-table result that ran a sweep's recipe except for the swept setting (same policy, and the
same checkpoint except in the ``mp_steps`` sweep) is that sweep's missing point: the 4-view MPC row
completes a views sweep over 1 and 2 views, the 50-cube row a particles sweep over 25 and 100. The
report says which points it took from where.
"""

from __future__ import annotations

import json
import math
import re
import statistics
import textwrap
from dataclasses import dataclass
from pathlib import Path

from workbench.data.atomic import atomic_path, write_text_atomic
from workbench.errors import DataError

TASKS = ("collect", "split", "redistribute")
TASK_TITLES = {"collect": "Collection", "split": "Splitting", "redistribute": "Redistributing"}
SWEEP_TITLES = {
    "views": ("Number of views", "number of views"),
    "particles": ("Generalisation to different numbers of particles", "number of particles"),
    "mp_steps": ("Message passing in dynamics", "message-passing steps"),
    "max_pushes": ("Push budget per episode", "pushes per episode (at most)"),
}
GENERALISATION = "shape"
SHAPES = ("cube", "sphere", "capsule")  # sweep values 0, 1, 2 of recipes/generalisation-*.toml
# where a summary states the value each sweep varies: (section of the summary, key)
SWEEP_SETTINGS = {
    "views": ("setting", "num_views"),
    "particles": ("setting", "num_particles"),
    "mp_steps": ("model_config", "message_passing_steps"),
    "shape": ("setting", "particle_shape"),
    "max_pushes": ("setting", "max_pushes"),
}
REQUIRED = ("task", "policy", "n")


# ---------------------------------------------------------------------------- loading


def _read_summary(d: Path) -> dict:
    p = d / "summary.json"
    try:
        s = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise DataError(f"{p}: malformed JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(s, dict) or any(k not in s for k in REQUIRED):
        raise DataError(f"{p}: not a `workbench eval` summary (needs {', '.join(REQUIRED)})")
    sweep = s.get("sweep")
    if sweep is not None and (not isinstance(sweep, dict) or not sweep.get("name")
                              or not isinstance(sweep.get("value"), (int, float))):
        raise DataError(f"{p}: 'sweep' must be {{\"name\": str, \"value\": number}}, got {sweep!r}")
    s["_dir"] = str(d)
    _refresh_setting_hashes(s, d)
    return s


def _refresh_setting_hashes(s: dict, d: Path) -> None:
    """Recompute the summary's ``plan_sha`` / ``splat_sha`` from the result's ``config.toml`` with
    today's signature: a summary written before a field existed hashed a recipe without it, one
    written after hashed it at its default, and the two must still pair as the same experiment.
    Summaries without a readable config keep what they recorded."""
    from workbench.evaluation.eval import setting_hashes

    if not isinstance(s.get("setting"), dict) or "splat_sha" not in s["setting"]:
        return
    try:
        recipe = _result_recipe(d)
    except DataError:  # missing or unreadable: read_result_recipe says so, never anything else
        return
    s["setting"].update(setting_hashes(recipe))


def load_results(paths) -> list[dict]:
    """Summaries of the given result directories. A path may also be a ``summary.json`` file or a
    folder whose sub-directories are result directories (e.g. ``results/``). Report folders (a
    ``report.md`` and no results) are skipped, so ``results/*`` may include the last report."""
    dirs: list[Path] = []
    for p in map(Path, paths):
        if p.is_file() and p.name == "summary.json":
            dirs.append(p.parent)
        elif (p / "summary.json").is_file():
            dirs.append(p)
        elif p.is_dir():
            sub = sorted(c for c in p.iterdir() if (c / "summary.json").is_file())
            if not sub and (p / "report.md").is_file():
                continue  # a folder `workbench report` wrote (e.g. caught by results/*): not an input
            if not sub:
                raise DataError(f"{p}: no summary.json here or one level down (not a `workbench eval` result)")
            dirs.extend(sub)
        elif p.exists():
            raise DataError(f"{p}: a file, not a `workbench eval` result directory or its summary.json")
        else:
            raise DataError(f"not found: {p}")
    if not dirs:
        raise DataError("no result directories given")
    seen, out = set(), []
    for d in dirs:
        key = d.resolve()
        if key not in seen:
            seen.add(key)
            out.append(_read_summary(d))
    return out


# ---------------------------------------------------------------------------- sweep reference points


def _swept_value(s: dict, name: str):
    sec, key = SWEEP_SETTINGS[name]
    return (s.get(sec) or {}).get(key)


def _same_but(a: dict, b: dict, name: str) -> bool:
    """Whether results a and b ran the same experiment except for the value sweep ``name`` varies."""
    sec_swept, key_swept = SWEEP_SETTINGS[name]
    if a.get("policy") != b.get("policy") or a["task"] != b["task"]:
        return False
    if (a.get("policy_seed") or 0) != (b.get("policy_seed") or 0):  # another draw of the samples
        return False
    if name != "mp_steps" and a.get("checkpoint") != b.get("checkpoint"):
        return False
    for sec in ("setting", "model_config"):
        da, db = a.get(sec) or {}, b.get(sec) or {}
        # keys only one side records (older summaries lack the config hashes) are not compared
        for k in set(da) & set(db):
            if not (sec == sec_swept and k == key_swept) and da[k] != db[k]:
                return False
    return True


STAT_KEYS = ("n", "trials", "complete", "errors", "successes", "success_rate", "success_ci", "state_error_mean",
             "state_error_ci", "state_error_median", "fraction_in_target_mean", "steps_mean", "time_per_trial_s",
             "plan_s_median", "state_error_readings_mean", "state_error_gaussians_mean",
             "state_error_fit_mean", "seeds")


def _result_recipe(d: Path):
    """The resolved recipe of result directory ``d`` (its ``config.toml``; DataError where unreadable)."""
    from workbench.evaluation.eval import read_result_recipe

    return read_result_recipe(d)


def restrict_to_seeds(s: dict, seeds: set[int]) -> dict | None:
    """The statistics of result ``s`` over only the trials of ``seeds``, recomputed from its
    ``trials.jsonl`` and ``config.toml``; None if those files or some of the seeds are missing."""
    from workbench.evaluation.eval import TRIALS_FILE, read_trials, summarize

    d = Path(s["_dir"])
    if not (d / TRIALS_FILE).is_file() or not (d / "config.toml").is_file():
        return None
    records, _ = read_trials(d / TRIALS_FILE)
    sub = sorted((r for r in records if r["seed"] in seeds), key=lambda r: r["seed"])
    if {r["seed"] for r in sub} != set(seeds):
        return None
    new = summarize(sub, _result_recipe(d), s.get("checkpoint"), len(sub))
    return {**s, **{k: new[k] for k in STAT_KEYS if k in new}, "restricted_from": s.get("n")}


def paired_results(main: list[dict]) -> list[dict] | None:
    """The main results restricted, per task, to the seeds every result of that task ran; None
    when they all ran the same seeds already (nothing to pair) or a restriction is impossible."""
    by_task: dict[str, list[dict]] = {}
    for s in main:
        by_task.setdefault(s["task"], []).append(s)
    out, changed = [], False
    for t, rs in by_task.items():
        seed_sets = [{int(x) for x in (s.get("seeds") or [])} for s in rs]
        if len(rs) < 2 or not all(seed_sets):
            out += rs
            continue
        common = set.intersection(*seed_sets)
        if not common:
            out += rs
            continue
        for s, ss in zip(rs, seed_sets):
            if ss == common:
                out.append(s)
                continue
            r = restrict_to_seeds(s, common)
            if r is None:
                return None
            out.append(r)
            changed = True
    return out if changed else None


def infer_sweep_points(main: list[dict], sweeps: dict[str, list[dict]]) -> dict[str, list[dict]]:
    """Main-table results that are a missing point of a sweep: e.g. the 4-view MPC row of the views
    sweep, which ran 1 and 2 views with otherwise the same recipe and checkpoint. Returns, per
    sweep, copies of those results with ``sweep`` filled in and ``inferred`` set. Where the main
    result ran more seeds than the sweep's points (50 vs 20), its statistics are recomputed on the
    sweep's seeds, so that every point of a sweep is measured on the same seeds."""
    out: dict[str, list[dict]] = {}
    for name, members in sweeps.items():
        if name not in SWEEP_SETTINGS:
            continue
        for m in main:
            v = _swept_value(m, name)
            if v is None:
                continue
            peers = [r for r in members if _same_but(m, r, name)]
            if not peers or any(_swept_value(r, name) == v for r in members if r["task"] == m["task"]):
                continue
            member_seeds = {int(x) for r in peers for x in (r.get("seeds") or [])}
            if member_seeds and m.get("seeds") and member_seeds < {int(x) for x in m["seeds"]}:
                m = restrict_to_seeds(m, member_seeds) or m
            if name == GENERALISATION:
                if v not in SHAPES:
                    continue
                value = float(SHAPES.index(v))
            elif isinstance(v, (int, float)):
                value = float(v)
            else:
                continue
            # a point of the sweep's own curve (row): it takes the method label its peers carry
            labels = {_method_label_field(r) for r in peers}
            point = {**m, "sweep": {"name": name, "value": value},
                     "label": labels.pop() if len(labels) == 1 else m.get("label", "")}
            point["inferred"] = True
            out.setdefault(name, []).append(point)
    return out


# ---------------------------------------------------------------------------- why trials failed

NEAR_MISS_MM = (2.0, 5.0, 10.0)
PUSH_MARKS = (5, 10, 15, 20, 30)


def _trials(s: dict) -> list[dict]:
    """The finished trials (no ``error`` record) of result ``s``, from its ``trials.jsonl``; [] without one."""
    from workbench.evaluation.eval import TRIALS_FILE, read_trials

    path = Path(s["_dir"]) / TRIALS_FILE
    return [t for t in read_trials(path)[0] if "error" not in t] if path.is_file() else []


def pushes_to_success(s: dict, marks=PUSH_MARKS) -> dict | None:
    """How many pushes result ``s``'s solved trials took: the trials solved within k pushes for each k
    of ``marks`` up to the row's push budget, and for the budget itself (cumulative), and the median
    over the solved ones. None where no trial records ``steps`` or none succeeded."""
    trials = [t for t in _trials(s) if "steps" in t]
    solved = sorted(int(t["steps"]) for t in trials if t["success"])
    if not solved:
        return None
    budget = int(_budget(s) or max(int(t["steps"]) for t in trials))
    ks = sorted({int(k) for k in marks if k < budget} | {budget})
    return {"n": len(trials), "solved": len(solved), "budget": budget,
            "within": {k: sum(1 for x in solved if x <= k) for k in ks}, "median": float(statistics.median(solved))}


def _pushes_section(main: list[dict]) -> list[str]:
    name = main_row_key(main)
    budgets = {int(_budget(s)) for s in main if _budget(s) is not None}
    marks = sorted(set(PUSH_MARKS) | budgets)
    stats = [(s, pushes_to_success(s, marks)) for s in main]
    stats = [(s, p) for s, p in stats if p is not None]
    if not stats:
        return []
    marks = [k for k in marks if k <= max(p["budget"] for _, p in stats)]
    rows = [[name(s), TASK_TITLES.get(s["task"], s["task"]), str(p["n"]),
             *[str(p["within"][k]) if k in p["within"] else "–" for k in marks], _num(p["median"])]
            for s, p in stats]
    return ["## Pushes to success", "",
            "Trials solved within k pushes (cumulative; – past the row's push budget) and the median number "
            "of pushes of the solved ones. Only results with a solved trial.", "",
            _table(["Method", "Task", "n", *[f"≤ {k}" for k in marks], "median pushes (solved)"], rows), ""]


# the paper's Table II (state error, m), the reference of the readings section
PAPER_STATE_ERROR = {"collect": 0.0027, "split": 0.0041, "redistribute": 0.0081}


# the point sets a state error can be read on: summary key -> what it names in the report
READINGS_ON = {"state_error_readings_mean": "cube centres",
               "state_error_gaussians_mean": "Gaussians, cold fit",
               "state_error_fit_mean": "Gaussians, planner's fit"}


def _readings_section(main: list[dict]) -> list[str]:
    """The mean state error of each row under every reading of the Chamfer distance
    (``sim.tasks.CHAMFER_READINGS``), on the cube centres and on the fits' Gaussians
    (:data:`READINGS_ON`); only rows whose trials record them (since 2026-12-25)."""
    from workbench.sim.tasks import CHAMFER_READINGS, chamfer_reading_unit

    name = main_row_key(main)
    cols = list(CHAMFER_READINGS)

    def cell(v, k):
        unit, scale = chamfer_reading_unit(k)
        return "–" if v is None else f"{v * scale:.{1 if unit == 'mm²' else 2}f}"

    rows = [[name(s), TASK_TITLES.get(s["task"], s["task"]), str(s["n"]), on,
             *[cell(s[key].get(k), k) for k in cols]]
            for s in main for key, on in READINGS_ON.items() if s.get(key)]
    if not rows:
        return []
    units = [f"{k} ({chamfer_reading_unit(k)[0]})" for k in cols]
    paper = ", ".join(f"{TASK_TITLES.get(t, t)} {v * 1e3:.1f} mm" for t, v in PAPER_STATE_ERROR.items())
    return ["## State error under each reading of the Chamfer distance", "",
            "The mean state error of the final states under the readings of \"Chamfer distance\" in use: "
            + "; ".join(f"*{k}*: {what}" for k, (_, what) in CHAMFER_READINGS.items())
            + ". Read on the *cube centres* (final against target; Table II is *summed* on them) and on the "
            "Gaussian means against those of the target observation's fit: of a *cold fit* of the last frame "
            "(fitted as the target was) and of the *planner's fit* (warm-started push after push). "
            f"The paper's Table II: {paper} (its formula is not given). "
            "Only results whose trials record the readings.", "",
            _table(["Method", "Task", "n", "on", *units], rows), ""]


def failure_stats(s: dict) -> dict | None:
    """How the failed trials of result ``s`` ended, from the ``outside`` lists in its ``trials.jsonl``
    (episodes record, per particle left outside the target, its distance to the region and to the
    nearest Gaussian of the last fit). None where no trial records it (results made before it existed)."""
    trials = [t for t in _trials(s) if "outside" in t]
    if not trials:
        return None
    path = Path(s["_dir"])
    failed = [t for t in trials if not t["success"]]
    far = [max((o["distance"] for o in t["outside"]), default=0.0) * 1000 for t in failed]
    floor = _split_floor(path) if s.get("task") == "split" else None
    short = sum(1 for t in failed if floor is not None and min(t.get("region_fractions") or [1.0]) < floor - 1e-9)
    parts = [o for t in failed for o in t["outside"]]
    return {
        "n": len(trials),
        "failed": len(failed),
        "split_only": sum(1 for t in failed if not t["outside"]),  # all inside, but a region holds too few
        "region_short": short,  # a region holds too few (split), whether or not material is left outside
        "within": {mm: sum(1 for x in far if 0 < x <= mm) for mm in NEAR_MISS_MM},
        "outside_median": float(statistics.median([len(t["outside"]) for t in failed])) if failed else 0.0,
        "particles": len(parts),
        "unseen": sum(1 for o in parts if o["nearest_gaussian"] > 0.01),
        # in a ring's hole rather than beyond the target (None: trials made before episodes recorded it)
        "in_hole": sum(1 for o in parts if o["in_hole"]) if parts and all("in_hole" in o for o in parts) else None,
    }


def _split_floor(d: Path) -> float | None:
    """``task.split_min_fraction`` of the result directory ``d`` (None without a readable config)."""
    try:
        return _result_recipe(d).task.split_min_fraction
    except DataError:
        return None


def _failure_section(main: list[dict]) -> list[str]:
    rows = []
    name = main_row_key(main)
    for s in main:
        f = failure_stats(s)
        if f is None:
            continue
        rows.append([name(s), TASK_TITLES.get(s["task"], s["task"]), f"{f['failed']} / {f['n']}",
                     *[str(f["within"][mm]) for mm in NEAR_MISS_MM], str(f["region_short"]), str(f["split_only"]),
                     _num(f["outside_median"]),
                     f"{f['unseen']} / {f['particles']}",
                     "–" if f["in_hole"] is None else f"{f['in_hole']} / {f['particles']}"])
    if not rows:
        return []
    head = ["Method", "Task", "failed", *[f"all out ≤ {_num(mm)} mm" for mm in NEAR_MISS_MM],
            "a region short", "all in, uneven split", "median left out", "left out and unseen", "left out in a hole"]
    return ["## Why trials failed", "",
            "Failed trials by the distance of their farthest particle outside the target region(s) (cumulative "
            "columns); *a region short*: a split region holds fewer than task.split_min_fraction of the particles "
            "(with or without particles left outside); *uneven split* trials have every particle inside but a region "
            "with too few; *unseen* "
            "particles had no Gaussian of the last fit within 1 cm; *in a hole*: inside a ring's hole rather than "
            "beyond the target (– where the episodes predate that record). Only results whose episodes record the "
            "particles left outside.", "", _table(head, rows), ""]


# ---------------------------------------------------------------------------- formatting


def method_label(s: dict) -> str:
    ck = s.get("checkpoint")
    name = str(s["label"]) if s.get("label") else f"{s['policy']} ({ck})" if ck else str(s["policy"])
    # another draw of the same policy's samples is another row, not the same method twice (a label
    # may say so itself)
    return f"{name}, policy seed {s['policy_seed']}" if s.get("policy_seed") and "policy seed" not in name else name


def _budget(s: dict):
    return (s.get("setting") or {}).get("max_pushes")


POLICY_ORDER = ("oracle", "mpc", "sweep", "heuristic", "random")


def _main_order(s: dict):
    """Row order of Tables I/II: unlabelled rows (the methods as the recipes define them) before
    labelled variants; within each, the larger push budget first, then MPC, heuristic, random --
    so the rows one compares (same budget, same seeds) stand together."""
    b = _budget(s)
    pol = s.get("policy")
    return (bool(s.get("label")), -(float(b) if b is not None else 0.0),
            POLICY_ORDER.index(pol) if pol in POLICY_ORDER else len(POLICY_ORDER), method_label(s), s["_dir"])


def main_row_key(results: list[dict]):
    """Row names of Tables I/II (and of the tables built from the same results): the method label,
    plus the push budget (``, ≤ 10 pushes``) when the results do not all share one budget -- the
    same method at two budgets is two rows, not one row and a clash."""
    budgets = {_budget(s) for s in results if _budget(s) is not None}
    if len(budgets) < 2:
        return method_label

    def key(s: dict) -> str:
        b = _budget(s)
        if b is None:
            return method_label(s)
        return f"{method_label(s)}, ≤ {_num(float(b))} push{'es' if float(b) != 1 else ''}"

    return key


def sweep_method_label(s: dict) -> str:
    """The method of a sweep point: in the ``mp_steps`` sweep the checkpoint *is* the swept value,
    so it does not make a method of its own."""
    if s.get("sweep", {}).get("name") == "mp_steps" and not s.get("label"):
        return str(s["policy"])
    return method_label(s)


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else f"{v:g}"


def success_cell(s: dict | None) -> str:
    if not s or not s.get("n") or s.get("success_rate") is None:
        return "–" if not s else f"– ({s.get('n', 0)})"
    lo, hi = s.get("success_ci") or (math.nan, math.nan)
    return f"{s['success_rate']:.2f} [{lo:.2f}, {hi:.2f}] ({s['n']})"


def error_cell(s: dict | None) -> str:
    if not s or not s.get("n") or s.get("state_error_mean") is None:
        return "–" if not s else f"– ({s.get('n', 0)})"
    lo, hi = s.get("state_error_ci") or (math.nan, math.nan)
    return f"{s['state_error_mean']:.4f} [{lo:.4f}, {hi:.4f}] ({s['n']})"


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(["---"] * len(header)) + " |"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _grid(results: list[dict], row_key) -> tuple[list[str], dict]:
    """Rows (in order of first appearance) x tasks -> summary; a repeated (row, task) gets its own
    row named after the result directory instead of overwriting."""
    rows: list[str] = []
    cells: dict[tuple[str, str], dict] = {}
    for s in results:
        r = row_key(s)
        if (r, s["task"]) in cells:
            r = f"{r} [{Path(s['_dir']).name}]"
        if r not in rows:
            rows.append(r)
        cells[(r, s["task"])] = s
    return rows, cells


def fraction_cell(s: dict | None) -> str:
    if not s or not s.get("n") or s.get("fraction_in_target_mean") is None:
        return "–" if not s else f"– ({s.get('n', 0)})"
    return f"{s['fraction_in_target_mean']:.2f} ({s['n']})"


def _task_table_of(rows, cells, first_col: str, cell) -> str:
    return _table([first_col] + [TASK_TITLES[t] for t in TASKS], [[r] + [cell(cells.get((r, t))) for t in TASKS]
                                                                   for r in rows])


def _inferred_note(rs: list[dict], name: str) -> list[str]:
    inf = [s for s in rs if s.get("inferred")]
    if not inf:
        return []
    items = ", ".join(f"{_num(float(s['sweep']['value'])) if name != GENERALISATION else _shape_of(s)} "
                      f"({s['task']}) = `{s['_dir']}`"
                      + (f" (the {s['n']} of its {s['restricted_from']} seeds that the sweep ran)"
                         if s.get("restricted_from") else "") for s in inf)
    return [f"Taken from main-table runs with the same recipe but the swept setting: {items}.", ""]


def _task_tables(rows, cells, first_col: str) -> tuple[str, str]:
    return _task_table_of(rows, cells, first_col, success_cell), _task_table_of(rows, cells, first_col, error_cell)


# ---------------------------------------------------------------------------- plots


def _safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "_", name) or "sweep"


def plot_sweep(name: str, results: list[dict], path: Path) -> Path:
    """Success rate and state error against the swept value: one line per task (and method)."""
    from matplotlib.figure import Figure  # Agg canvas; no pyplot state, no display needed

    methods = sorted({sweep_method_label(s) for s in results})
    lines: dict[str, list[dict]] = {}
    for s in results:
        if not s.get("n"):
            continue
        key = TASK_TITLES.get(s["task"], s["task"]) + (f" – {sweep_method_label(s)}" if len(methods) > 1 else "")
        lines.setdefault(key, []).append(s)
    xlabel = SWEEP_TITLES.get(name, (name, name))[1]
    # the legend below both panels, long method labels wrapped: inside a panel it covered the points
    legend = [textwrap.fill(k, 110) for k in lines]
    legend_h = 0.1 + 0.16 * sum(t.count("\n") + 1 for t in legend) if lines else 0.0
    fig = Figure(figsize=(9.0, 3.6 + legend_h))
    ax_s, ax_e = fig.subplots(1, 2)
    xs_all = sorted({float(s["sweep"]["value"]) for s in results})
    span = (xs_all[-1] - xs_all[0]) if len(xs_all) > 1 else 1.0
    for j, (key, pts) in enumerate(lines.items()):
        pts = sorted(pts, key=lambda s: float(s["sweep"]["value"]))
        dodge = (j - (len(lines) - 1) / 2) * 0.015 * span  # keep coinciding lines and bars apart
        x = [float(s["sweep"]["value"]) + dodge for s in pts]
        y = [s["success_rate"] for s in pts]
        lo = [max(0.0, v - s["success_ci"][0]) for v, s in zip(y, pts)]
        hi = [max(0.0, s["success_ci"][1] - v) for v, s in zip(y, pts)]
        ax_s.errorbar(x, y, yerr=[lo, hi], marker="o", capsize=3, label=key)
        e = [s["state_error_mean"] for s in pts]
        elo = [max(0.0, v - s["state_error_ci"][0]) for v, s in zip(e, pts)]
        ehi = [max(0.0, s["state_error_ci"][1] - v) for v, s in zip(e, pts)]
        ax_e.errorbar(x, e, yerr=[elo, ehi], marker="o", capsize=3, label=key)
    ax_s.set_ylim(-0.03, 1.03)
    ax_s.set_ylabel("success rate")
    ax_e.set_ylabel("state error (m)")
    ax_e.set_ylim(bottom=0.0)
    for ax in (ax_s, ax_e):
        ax.set_xlabel(xlabel)
        ax.set_xticks(xs_all)
        ax.set_xticklabels([_num(v) for v in xs_all])
        ax.grid(alpha=0.3)
    if lines:
        fig.legend(ax_s.get_legend_handles_labels()[0], legend, loc="lower center", fontsize=8, frameon=False)
    conf = results[0].get("confidence", 0.95)
    fig.suptitle(f"{SWEEP_TITLES.get(name, (name,))[0]} (bars: {conf:.0%} intervals)", fontsize=10)
    fig.tight_layout(rect=(0.0, legend_h / (3.6 + legend_h), 1.0, 1.0))
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        fig.savefig(f, dpi=120, format="png")
    return path


# ---------------------------------------------------------------------------- report


def _sweep_text(s: dict) -> str:
    """``name=value`` of a result's sweep point; the shape sweep names its shape (``shape=sphere``)."""
    sw = s.get("sweep")
    if not sw:
        return "–"
    shape = (s.get("setting") or {}).get("particle_shape") if sw["name"] == GENERALISATION else None
    return f"{sw['name']}={shape or _num(float(sw['value']))}"


def _shape_of(s: dict) -> str | None:
    """The particle shape a result ran (its setting; older shape rows name it in their label)."""
    shape = (s.get("setting") or {}).get("particle_shape")
    if shape:
        return str(shape)
    if s.get("sweep", {}).get("name") == GENERALISATION:
        if s.get("label") in SHAPES:
            return str(s["label"])
        v = int(float(s["sweep"]["value"]))
        return SHAPES[v] if 0 <= v < len(SHAPES) else None
    return None


def _method_label_field(s: dict) -> str:
    """A result's label as the name of a method: '' where it only names the row's particle shape
    (the shape rows of ``recipes/generalisation-*.toml`` label themselves so)."""
    label = str(s.get("label") or "")
    return "" if label in SHAPES else label


def _generalisation_method(s: dict) -> str:
    """The method of a generalisation row (:func:`_method_label_field`, else policy and checkpoint)."""
    return sweep_method_label({**s, "label": _method_label_field(s)})


def _generalisation_section(sweeps: dict[str, list[dict]]) -> list[str]:
    """One table over particle shapes and counts: the shape sweep and the particles sweep together,
    one row per shape, count and (where the rows ran more than one) method."""
    order = lambda s: (_generalisation_method(s), float(s["sweep"]["value"]))  # noqa: E731
    rs = sorted(sweeps.get(GENERALISATION, []), key=order)
    rs += sorted(sweeps.get("particles", []), key=order)
    multi = len({_generalisation_method(s) for s in rs}) > 1

    def key(s):
        st = s.get("setting") or {}
        shape = _shape_of(s) or f"shape {_num(float(s['sweep']['value']))}"
        n = st.get("num_particles")
        k = f"{shape} × {n}" if n else str(shape)
        return f"{k} · {_generalisation_method(s)}" if multi else k

    seen, uniq = set(), []
    for s in rs:  # the training setting may appear in both sweeps
        k = (key(s), s["task"])
        if k not in seen:
            seen.add(k)
            uniq.append(s)
    rows, cells = _grid(uniq, key)
    succ, err = _task_tables(rows, cells, "Particles")
    return ["## Zero-shot generalisation to other particle shapes and counts", "",
            "Rows are `shape × number of particles`; the model is evaluated as trained, without fine-tuning.", "",
            *_inferred_note([s for s in uniq if s["sweep"]["name"] == GENERALISATION], GENERALISATION),
            "Success rate:", "", succ, "", "State error (m):", "", err, "",
            "Fraction in target:", "", _task_table_of(rows, cells, "Particles", fraction_cell), ""]


@dataclass(frozen=True)
class ReportOutput:
    """What :func:`report` wrote: ``report.md``, how many result directories it read, its plots."""

    path: Path
    results: int
    plots: list[Path]


def report(result_dirs: list[Path], out_dir: Path) -> ReportOutput:
    """Write ``out_dir/report.md`` (and one ``<sweep>.png`` per numeric sweep)."""
    results = load_results(result_dirs)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise DataError(f"report output {out_dir} is a file, not a directory")
    out_dir.mkdir(parents=True, exist_ok=True)
    main = sorted((s for s in results if not s.get("sweep")), key=_main_order)
    sweeps: dict[str, list[dict]] = {}
    for s in results:
        if s.get("sweep"):
            sweeps.setdefault(str(s["sweep"]["name"]), []).append(s)
    for name, pts in infer_sweep_points(main, sweeps).items():
        sweeps[name] = sweeps[name] + pts
    conf = results[0].get("confidence", 0.95)
    md = [
        "# Evaluation report",
        "",
        f"{len(results)} result directories. Each cell is `value [lo, hi] (n)`: the success rate with its "
        f"{conf:.0%} Wilson interval, or the mean state error (symmetric Chamfer distance between final and "
        f"target particle centres, in metres) with a seeded {conf:.0%} percentile-bootstrap interval, over n trials.",
        "",
    ]
    md += ["## Table I: manipulation success rate in simulation (max = 1.0)", ""]
    if main:
        rows, cells = _grid(main, main_row_key(main))
        succ, err = _task_tables(rows, cells, "Method")
        md += [succ, "", "## Table II: state error in simulation (m)", "", err, "",
               "Mean fraction of the particles inside the target region(s) at the end:", "",
               _task_table_of(rows, cells, "Method", fraction_cell), ""]
        paired = paired_results(main)
        if paired is not None:
            rows, cells = _grid(paired, main_row_key(paired))
            succ, err = _task_tables(rows, cells, "Method")
            md += ["## Tables I and II on the seeds every method ran (paired comparison)", "",
                   "Where the methods of a task ran different numbers of trials, each row restricted to the seeds "
                   "that all rows of that task share (statistics recomputed from `trials.jsonl`).", "",
                   "Success rate:", "", succ, "", "State error (m):", "", err, "",
                   "Fraction in target:", "", _task_table_of(rows, cells, "Method", fraction_cell), ""]
    else:
        md += ["(no results outside ablation sweeps)", "", "## Table II: state error in simulation (m)", "",
               "(no results outside ablation sweeps)", ""]

    md += _failure_section(main)
    md += _pushes_section(main)
    md += _readings_section(main)

    images = []
    for name, rs in sweeps.items():
        if name == GENERALISATION:
            continue
        title, xlabel = SWEEP_TITLES.get(name, (f"Ablation: {name}", name))
        rs = sorted(rs, key=lambda s: (sweep_method_label(s), float(s["sweep"]["value"])))
        multi = len({sweep_method_label(s) for s in rs}) > 1

        def key(s, multi=multi):
            v = _num(float(s["sweep"]["value"]))
            return f"{v} · {sweep_method_label(s)}" if multi else v

        rows, cells = _grid(rs, key)
        succ, err = _task_tables(rows, cells, xlabel)
        png = plot_sweep(name, rs, out_dir / f"{_safe_name(name)}.png")
        images.append(png)
        md += [f"## {title} (sweep `{name}`)", "", f"![{name}]({png.name})", "", *_inferred_note(rs, name),
               "Success rate:", "", succ, "", "State error (m):", "", err, "",
               "Fraction in target:", "", _task_table_of(rows, cells, xlabel, fraction_cell), ""]
    if GENERALISATION in sweeps or "particles" in sweeps:
        md += _generalisation_section(sweeps)

    md += ["## Sources", "", _table(
        ["result", "task", "method", "checkpoint", "n", "pushes (at most)", "sweep", "s / trial", "median plan s"],
        [[f"`{s['_dir']}`", s["task"], method_label(s), str(s.get("checkpoint") or "–"), str(s["n"]),
          _num(float(_budget(s))) if _budget(s) is not None else "–", _sweep_text(s),
          f"{s['time_per_trial_s']:.1f}" if s.get("time_per_trial_s") is not None else "–",
          f"{s['plan_s_median']:.3f}" if s.get("plan_s_median") is not None else "–"]
         for s in results]), ""]
    path = out_dir / "report.md"
    write_text_atomic(path, "\n".join(md))
    return ReportOutput(path, len(results), images)
