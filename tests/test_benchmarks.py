"""Every benchmark script imports, documents its use and answers --help (cheap: nothing is run).

The benchmarks are not part of the test suite (they take minutes to hours), so without this a
renamed import or a broken argument definition would only show when someone runs `make bench`.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

BENCH_DIR = Path(__file__).resolve().parents[1] / "benchmarks"
SCRIPTS = sorted(BENCH_DIR.glob("bench_*.py"))


def _load(path: Path):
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
