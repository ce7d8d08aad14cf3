"""Golden checks of the committed results: the figures the README and docs/results.md quote must be
the ones the committed trials give, and the committed report must be what `workbench report` makes
of them today. A change to the evaluation code, the statistics or a row that moves a quoted number
fails here instead of leaving stale text behind."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAIN = ROOT / "results" / "main"
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_paired import read_row  # noqa: E402
from bench_pooled import pool, with_hole_trials  # noqa: E402

pytestmark = pytest.mark.skipif(not (MAIN / "report" / "report.md").is_file(),
                                reason="no committed results/main in this checkout")

# The six draws of the schema 5-6 default on redistribute (episode.policy_seed 0-5; the last three run
# with 30 pushes and counted within 20) and the four at 30 pushes (policy seed 2's 20-push row extended).
REDISTRIBUTE = ["mpc-finish-near-redistribute", "mpc-default-policyseed1-redistribute",
                "mpc-default-policyseed2-redistribute", "mpc-default-policyseed3-push30-redistribute",
                "mpc-default-policyseed4-push30-redistribute", "mpc-default-policyseed5-push30-redistribute"]
PUSH30 = ["mpc-default-policyseed2-push30-redistribute"] + [d for d in REDISTRIBUTE if "push30" in d]
# The schema-7 default (the ring's finisher at <= 8 strays, three copies): its own row for policy seed 0,
# and for policy seeds 1-5 the rows above with their rings from the ring draws of the same policy seed
DEFAULT7 = ["mpc-default7-redistribute"] + REDISTRIBUTE[1:]
RINGS7 = [MAIN / "mpc-default7-redistribute"] + [ROOT / "results" / "partial" / f"mpc-finish-samples3-ring-p{p}"
                                                 for p in range(1, 6)]
# The schema-8 default (the region as the ring's goal): the schema-7 draws' lines and corners (policy
# seeds 0-5) with the region goal's ring draws of the same policy seeds; the first four alone were
# quoted before the last two ran
DEFAULT8 = DEFAULT7
RINGS8 = [ROOT / "results" / "partial" / f"goalregion-ring-p{p}" for p in range(6)]


def _pooled(names: list[str], budget: int | None, hole_rows: list[Path] | None = None) -> dict:
    rows = [read_row(MAIN / n) for n in names]
    if hole_rows:
        rows = [with_hole_trials(r, read_row(h), str(h)) for r, h in zip(rows, hole_rows)]
    seeds = sorted(set.intersection(*(set(r) for r in rows)))
    return pool(rows, seeds, budget)


def test_committed_report_is_what_the_committed_trials_give(tmp_path, monkeypatch):
    from workbench.evaluation.report import report

    monkeypatch.chdir(ROOT)  # the report names its rows by the paths it was given
    rows = sorted(p.relative_to(ROOT) for p in MAIN.iterdir() if p.is_dir() and p.name != "report")
    r = report(rows, tmp_path)
    assert r.path.read_text() == (MAIN / "report" / "report.md").read_text(), (
        "results/main/report is stale: run `workbench report results/main/* --out results/main/report`")


def test_pooled_redistribute_figures_quoted_in_the_docs_reproduce():
    readme = (ROOT / "README.md").read_text()
    results = (ROOT / "docs" / "results.md").read_text()
    flat = re.sub(r"\s+", " ", results)
    six = _pooled(REDISTRIBUTE, 20)  # the schema 5-6 default
    assert (six["rows"], six["seeds"]) == (6, 100)
    lo, hi = six["rate_ci"]
    # README: "426/600 = 0.710 [0.635, 0.783]"; docs/results.md: "**426/600 = 0.710** [0.635,\n0.783]"
    assert f"{six['solved']}/{six['trials']} = {six['rate']:.3f} [{lo:.3f}, {hi:.3f}]" in readme
    assert f"**{six['solved']}/{six['trials']} = {six['rate']:.3f}** [{lo:.3f}, {hi:.3f}]" in flat
    pat = {k: f"{v['solved']}/{v['trials']}" for k, v in six["per_pattern"].items()}
    assert f"lines {pat['line']}, corners {pat['corner']}, the ring **{pat['ring']}**" in flat
    new = _pooled(DEFAULT7, 20, RINGS7)  # the schema-7 default: only the rings differ
    assert (new["rows"], new["seeds"]) == (6, 100)
    lo, hi = new["rate_ci"]
    flat_readme = re.sub(r"\s+", " ", readme)
    assert f"{new['solved']}/{new['trials']} = **{new['rate']:.3f}** [{lo:.3f}, {hi:.3f}]" in flat_readme
    assert f"**{new['solved']}/{new['trials']} = {new['rate']:.3f}** [{lo:.3f}, {hi:.3f}]" in flat
    rings = (f"the ring {new['per_pattern']['ring']['solved']}/{new['per_pattern']['ring']['trials']} against "
             f"{six['per_pattern']['ring']['solved']}/{six['per_pattern']['ring']['trials']}")
    assert rings in flat_readme and rings in flat

    region = _pooled(DEFAULT8, 20, RINGS8)  # the schema-8 default: only the rings differ again
    same = _pooled(DEFAULT8, 20, RINGS7)
    assert (region["rows"], region["seeds"]) == (6, 100)
    lo, hi = region["rate_ci"]
    quoted = f"**{region['solved']}/{region['trials']} = {region['rate']:.3f}** [{lo:.3f}, {hi:.3f}]"
    assert quoted in flat_readme and quoted in flat
    assert f"{same['solved']}/{same['trials']} = {same['rate']:.3f}" in flat_readme
    assert f"the ring {region['per_pattern']['ring']['solved']}/{region['per_pattern']['ring']['trials']}" in flat
    first4 = _pooled(DEFAULT8[:4], 20, RINGS8[:4])  # quoted as the first four draws
    assert f"{first4['solved']}/{first4['trials']} = {first4['rate']:.3f}" in flat_readme
    composed = read_row(MAIN / "mpc-default8-redistribute")  # its first draw is the composed row
    assert region["per_row"][0] == sum(bool(t["success"]) for t in composed.values()) == 85

    four = _pooled(PUSH30, None)
    lo, hi = four["rate_ci"]
    assert f"**{four['rate']:.3f}** [{lo:.3f}, {hi:.3f}] ({four['trials']})" in readme
    assert (f"**{four['solved']}/{four['trials']} = {four['rate']:.3f}** [{lo:.3f}, {hi:.3f}], "
            f"the ring {four['per_pattern']['ring']['solved']}/{four['per_pattern']['ring']['trials']}") in flat


def test_every_quoted_main_row_cell_is_in_the_report():
    """The README's first results row (the default, seeds 0-99) holds the report's cells."""
    readme = (ROOT / "README.md").read_text()
    report = (MAIN / "report" / "report.md").read_text()
    line = next(ln for ln in readme.splitlines() if ln.startswith("| **GS-MPC** (the default), success"))
    cells = re.findall(r"\*\*(0\.\d+)\*\* \[(0\.\d+), (0\.\d+|1\.00)\]", line)
    assert len(cells) == 3, line
    table1 = report.split("## Table I:")[1].split("\n## ")[0]
    rows = [[c.strip() for c in ln.split("|")[2:5]] for ln in table1.splitlines() if ln.startswith("| ")]
    for task, (col, (rate, lo, hi)) in zip(("collect", "split", "redistribute"), enumerate(cells)):
        # the report rounds the interval to two decimals; the cell must be in the task's own column
        two = f"{float(rate):.2f} [{float(lo):.2f}, {float(hi):.2f}] (100)"
        assert two in {r[col] for r in rows if len(r) == 3}, \
            f"README {task} cell {rate} [{lo}, {hi}] is not in Table I of results/main/report/report.md"
