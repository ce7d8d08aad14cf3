"""Every benchmark script imports, documents its use and answers --help (cheap: nothing is run).

The benchmarks are not part of the test suite (they take minutes to hours), so without this a
renamed import or a broken argument definition would only show when someone runs `make bench`.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH_DIR = Path(__file__).resolve().parents[1] / "benchmarks"
SCRIPTS = sorted(BENCH_DIR.glob("bench_*.py"))


def _load(path: Path):
    # as `python benchmarks/x.py` runs it: the script's folder first on sys.path, so a benchmark can
    # import another (without this a benchmark's import of a sibling passed only after one that sets the path)
    if str(BENCH_DIR) not in sys.path:
        sys.path.insert(0, str(BENCH_DIR))
    spec = importlib.util.spec_from_file_location(f"_bench_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_benchmarks_exist():
    assert len(SCRIPTS) >= 10


@pytest.mark.parametrize("path", SCRIPTS, ids=[p.stem for p in SCRIPTS])
def test_benchmark_imports_and_answers_help(path, monkeypatch, capsys):
    module = _load(path)
    assert module.__doc__ and f"benchmarks/{path.name}" in module.__doc__, "the docstring shows how to run it"
    assert callable(getattr(module, "main", None))
    monkeypatch.setattr(sys, "argv", [str(path), "--help"])
    with pytest.raises(SystemExit) as exc:
        module.main()
    assert exc.value.code == 0
    assert "usage:" in capsys.readouterr().out


def test_bench_landing_footprint_gap_is_the_true_rectangle_gap():
    """The ground truth of bench_landing: the gap between two rectangles (blade, cube footprint)."""
    import math

    import numpy as np

    m = _load(BENCH_DIR / "bench_landing.py")
    ex = np.array([1.0, 0.0])
    blade, cube = np.array([0.004, 0.05]), np.array([0.005, 0.005])
    # side by side along x: centres 12 mm apart, half widths 4 + 5 mm -> 3 mm clear
    assert math.isclose(m.rect_gap(np.zeros(2), ex, blade, np.array([0.012, 0.0]), ex, cube), 0.003, abs_tol=1e-12)
    # 7 mm apart: 2 mm overlap (negative gap); beyond the blade's end (y = 5 cm + 5 mm + 1 mm): 1 mm clear
    assert m.rect_gap(np.zeros(2), ex, blade, np.array([0.007, 0.0]), ex, cube) < 0
    assert math.isclose(m.rect_gap(np.zeros(2), ex, blade, np.array([0.0, 0.056]), ex, cube), 0.001, abs_tol=1e-12)
    # a cube turned 45 degrees reaches 5 * sqrt(2) mm: 12 mm away it is 12 - 4 - 7.07 = 0.93 mm clear
    r = np.array([math.cos(math.pi / 4), math.sin(math.pi / 4)])
    assert math.isclose(m.rect_gap(np.zeros(2), ex, blade, np.array([0.012, 0.0]), r, cube),
                        0.012 - 0.004 - 0.005 * math.sqrt(2), abs_tol=1e-9)
    # the yaw of a quaternion about z, and the smallest gap over a scene's cubes
    q = np.array([[math.cos(0.3), 0.0, 0.0, math.sin(0.3)]])
    assert math.isclose(float(m.yaw_of(q)[0]), 0.6, abs_tol=1e-9)
    sim = type("Sim", (), {"pusher_thickness": 0.008, "pusher_length": 0.1, "particle_size": 0.01})()
    pos = np.array([[0.5, 0.0, 0.005], [0.52, 0.0, 0.005]])
    u = np.array([0.488, 0.0, 0.53, 0.0])  # blade centred 12 mm behind the first cube, pushing +x
    assert math.isclose(m.blade_gap(u, pos, np.zeros(2), sim), 0.003, abs_tol=1e-9)


def test_bench_paired_counts_the_seeds_each_row_solved_alone(tmp_path, monkeypatch, capsys):
    import json

    m = _load(BENCH_DIR / "bench_paired.py")
    wins_a, wins_b = [True, True, False, False, True], [True, False, True, False, False]
    for name, wins in (("a", wins_a), ("b", wins_b)):
        d = tmp_path / name
        d.mkdir()
        rows = [{"seed": 10 + i, "success": w, "state_error": 0.01 + 0.001 * i + (0.002 if name == "b" else 0)}
                for i, w in enumerate(wins)]
        rows.append({"seed": 99, "error": "boom"})  # failed trials are not compared
        (d / "trials.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n{\"cut")  # a cut last line
    a, b = m.read_row(tmp_path / "a"), m.read_row(tmp_path / "b")
    assert sorted(a) == [10, 11, 12, 13, 14]
    r = m.compare(a, b, sorted(a))
    assert (r["a"], r["b"], r["both"], r["neither"]) == (3, 2, 1, 1)
    assert r["only_a"] == [11, 14] and r["only_b"] == [12] and r["flip_share"] == pytest.approx(0.6)
    assert r["mcnemar_p"] == pytest.approx(1.0) and r["state_error_diff"] == pytest.approx(0.002)
    assert r["pooled_rate"] == pytest.approx(0.5) and r["pooled_rate_ci"][0] <= 0.5 <= r["pooled_rate_ci"][1]
    assert m.parse_seeds("10-12,14") == [10, 11, 12, 14]
    with pytest.raises(ValueError):
        m.compare(a, b, [])
    monkeypatch.setattr(sys, "argv", ["bench_paired.py", str(tmp_path / "a"), str(tmp_path / "b"), "--seeds", "10-11,20"])
    with pytest.raises(SystemExit) as exc:
        m.main()
    assert "not run by both rows: [20]" in str(exc.value.code)
    monkeypatch.setattr(sys, "argv", ["bench_paired.py", str(tmp_path / "a"), str(tmp_path / "b")])
    m.main()
    assert "only A 2, only B 1" in capsys.readouterr().out
    # read at a budget: a trial solved after it failed there, with the state its log holds at that push
    late = {"seed": 7, "success": True, "steps": 25, "state_error": 0.01, "fraction_in_target": 1.0,
            "log": [{"step": k, "state_error": 0.021 + 0.001 * k, "fraction_in_target": 0.9} for k in range(25)]}
    early = {"seed": 7, "success": True, "steps": 12, "state_error": 0.011, "fraction_in_target": 1.0, "log": []}
    r = m.compare({7: late}, {7: early}, [7], budget=20)
    assert (r["a"], r["b"], r["only_b"]) == (0, 1, [7])
    assert r["state_error_a"] == pytest.approx(0.04) and r["state_error_b"] == pytest.approx(0.011)
    assert m.compare({7: late}, {7: early}, [7])["a"] == 1  # as it ran
    with pytest.raises(SystemExit, match="no per-push log entry for push 20"):
        m.compare({7: dict(late, log=[])}, {7: early}, [7], budget=20)


def test_bench_pooled_counts_within_the_budget_and_resamples_seeds(tmp_path, monkeypatch, capsys):
    m = _load(BENCH_DIR / "bench_pooled.py")
    # two draws of three seeds; seed 2 was solved at push 25 in draw b (within 30, not within 20)
    draws = {"a": [(True, 5, "ring"), (False, 20, "line"), (True, 12, "line")],
             "b": [(False, 30, "ring"), (True, 8, "line"), (True, 25, "line")]}
    for name, trials in draws.items():
        d = tmp_path / name
        d.mkdir()
        rows = [{"seed": i, "success": ok, "steps": k, "regions": [reg], "state_error": 0.01}
                for i, (ok, k, reg) in enumerate(trials)]
        (d / "trials.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    rows = [m.read_row(tmp_path / "a"), m.read_row(tmp_path / "b")]
    r = m.pool(rows, [0, 1, 2])
    assert (r["solved"], r["trials"], r["per_row"]) == (4, 6, [2, 2])
    r20 = m.pool(rows, [0, 1, 2], budget=20)
    assert (r20["solved"], r20["per_row"]) == (3, [2, 1]) and r20["rate"] == pytest.approx(0.5)
    assert r20["per_pattern"] == {"line": {"solved": 2, "trials": 4}, "ring": {"solved": 1, "trials": 2}}
    # seeds' solved shares 0.5 / 0.5 / 0.5 within 20: no spread, a degenerate interval at the rate
    assert r20["rate_ci"] == (0.5, 0.5)
    lo, hi = r["rate_ci"]  # shares 0.5 / 0.5 / 1.0
    assert 0.5 <= lo <= r["rate"] <= hi <= 1.0 and lo < hi
    with pytest.raises(ValueError):
        m.pool(rows, [])
    monkeypatch.setattr(sys, "argv", ["bench_pooled.py", "--budget", "20", str(tmp_path / "a"), str(tmp_path / "b")])
    m.main()
    assert "pooled 3/6 = 0.500" in capsys.readouterr().out
    monkeypatch.setattr(sys, "argv", ["bench_pooled.py", str(tmp_path / "a"), "--seeds", "0-3"])
    with pytest.raises(SystemExit) as exc:
        m.main()
    assert "not run by every row: [3]" in str(exc.value.code)
    # --hole-rows: each row's trials on a target with a hole (seed 0, the ring) from its hole row
    (tmp_path / "a" / "trials.jsonl").write_text("".join(json.dumps(dict(t, target_hole=t["regions"] == ["ring"])) + "\n"
                                                   for t in rows[0].values()))
    for name, ok in (("ha", False), ("hb", True)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "trials.jsonl").write_text(json.dumps(
            {"seed": 0, "success": ok, "steps": 9, "regions": ["ring"], "target_hole": True, "state_error": 0.01}) + "\n")
    b = {k: dict(t, target_hole=t["regions"] == ["ring"]) for k, t in rows[1].items()}
    mixed = [m.with_hole_trials(m.read_row(tmp_path / "a"), m.read_row(tmp_path / "ha")),
             m.with_hole_trials(b, m.read_row(tmp_path / "hb"))]
    assert m.pool(mixed, [0, 1, 2], budget=20)["per_pattern"]["ring"] == {"solved": 1, "trials": 2}  # a's lost, b's won
    assert mixed[0][1] == m.read_row(tmp_path / "a")[1] and mixed[0][0]["success"] is False  # lines as they were
    with pytest.raises(SystemExit, match="seed 0 has a hole in the row but no trial with one"):
        m.with_hole_trials(m.read_row(tmp_path / "a"), {})
    monkeypatch.setattr(sys, "argv", ["bench_pooled.py", "--budget", "20", str(tmp_path / "a"), "--hole-rows",
                                      str(tmp_path / "hb")])
    m.main()
    out = capsys.readouterr().out
    assert "pooled 2/3 = 0.667" in out and f"(its rings: {tmp_path / 'hb'})" in out
    monkeypatch.setattr(sys, "argv", ["bench_pooled.py", str(tmp_path / "a"), str(tmp_path / "b"), "--hole-rows",
                                      str(tmp_path / "hb")])
    with pytest.raises(SystemExit, match="one row per row: 1 for 2"):
        m.main()


def test_bench_ring_blade_depth_and_push_table():
    """bench_ring --pushes: how far the blade reaches into the hole, and the table it sums up."""
    ring = _load(BENCH_DIR / "bench_ring.py")
    c, r_in, L = np.zeros(2), 0.045, 0.10
    # a blade across the centre reaches r_in into the hole; one stopped 6 cm out along x is 1.5 cm short
    assert ring.blade_depth(np.zeros(2), [1.0, 0.0], c, r_in, L) == pytest.approx(0.045)
    assert ring.blade_depth(np.array([0.06, 0.0]), [1.0, 0.0], c, r_in, L) == pytest.approx(-0.015)
    # pushed along the blade's own line's normal, offset 8 cm sideways: its end (5 cm from its middle) is nearest
    assert ring.blade_depth(np.array([0.0, 0.08]), [0.0, 1.0], c, r_in, L) == pytest.approx(r_in - 0.08)
    assert ring.blade_depth(np.array([0.08, 0.0]), [0.0, 1.0], c, r_in, L) == pytest.approx(r_in - 0.03)
    rows = [{"over": False, "depth": -0.025, "dh": 3, "db": -4}, {"over": False, "depth": -0.021, "dh": -1, "db": 0},
            {"over": True, "depth": 0.005, "dh": -5, "db": 2}]
    table = ring.push_table(rows).splitlines()
    assert len(table) == 3
    assert "-3 to -2 cm" in table[1] and "|      2 |" in table[1] and "+  3 -  1" in table[1] and "+  0 -  4" in table[1]
    assert table[2].strip().startswith("over the hole") and "+  0 -  5" in table[2] and "+  2 -  0" in table[2]


def test_bench_replan_times_sorts_pushes_by_kind(tmp_path, capsys, monkeypatch):
    module = _load(BENCH_DIR / "bench_replan_times.py")
    log = [dict(plan_s=1.0, plan_rounds=1, finish=dict(engaged=False)),
           dict(plan_s=3.0, plan_rounds=1, finish=dict(engaged=True)),
           dict(plan_s=5.0, plan_rounds=3, finish=dict(engaged=True)),
           dict(plan_s=2.0, plan_rounds=1)]  # a policy without the finisher's record
    kinds = module.push_kinds([dict(log=log)])
    assert kinds == {"all": [1.0, 3.0, 5.0, 2.0], "one round, finisher idle": [1.0, 2.0],
                     "one round, finisher engaged": [3.0], "2+ planner rounds": [5.0]}
    trial = dict(seed=1000000, success=True, steps=4, wall_s=20.0, log=log, splat_s=[9.0, 1.0, 1.0, 1.0, 1.0],
                 sim_s=[2.0, 2.0, 2.0, 2.0])
    other = dict(trial, seed=1000001, success=False, log=[dict(plan_s=9.0, plan_rounds=1)])
    failed = dict(trial=2, seed=1000002, error="PushError: ...")  # a trial that raised: left out
    (tmp_path / "trials.jsonl").write_text("".join(json.dumps(t) + "\n" for t in (trial, other, failed)))
    monkeypatch.setattr(sys, "argv", ["bench_replan_times.py", str(tmp_path), "--seeds", "1000000"])
    module.main()
    out = capsys.readouterr().out
    assert "1 trials, 1 solved" in out and "median 2.50 s" in out and "fit 1.00 s, push simulation 2.00 s" in out
    monkeypatch.setattr(sys, "argv", ["bench_replan_times.py", str(tmp_path)])
    module.main()
    assert "2 trials, 1 solved" in capsys.readouterr().out
    monkeypatch.setattr(sys, "argv", ["bench_replan_times.py", str(tmp_path / "missing")])
    with pytest.raises(SystemExit, match="trials.jsonl"):
        module.main()


def test_bench_object_estimate_distances_and_bad_input(tmp_path, monkeypatch):
    module = _load(BENCH_DIR / "bench_object_estimate.py")
    true = np.array([[0.0, 0.0], [0.01, 0.0], [0.0, 0.03]])
    est = np.array([[0.001, 0.0], [0.0, 0.025]])
    # each true cube to its nearest estimate: 1 mm, 9 mm (to the first), 5 mm; estimates need not be as many
    assert module.nearest_distances(true, est) == pytest.approx([0.001, 0.009, 0.005])
    monkeypatch.setattr(sys, "argv", ["bench_object_estimate.py", str(tmp_path)])
    with pytest.raises(SystemExit, match="trials.jsonl"):
        module.main()
    monkeypatch.setattr(sys, "argv", ["bench_object_estimate.py", str(tmp_path), "--trials", "0"])
    with pytest.raises(SystemExit, match="--trials"):
        module.main()
