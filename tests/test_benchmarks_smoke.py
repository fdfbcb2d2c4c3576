"""The benchmark of one learning update runs (its timings are not checked: they belong in
BENCHMARKS.md), and its fast and reference paths agree."""

from __future__ import annotations

import importlib.util
from pathlib import Path

BENCH = Path(__file__).resolve().parent.parent / "benchmarks" / "update.py"


def test_update_benchmark_runs_and_its_paths_agree():
    spec = importlib.util.spec_from_file_location("bench_update", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rows = mod.measure([1000], 1, dense_max_mb=100.0)
    assert {r["case"] for r in rows} == {
        "eq. (2)",
        "eq. (10), 2 terms",
        "adds a term",
        "dense eq. (2)",
    }
    assert max(r["diff"] for r in rows if r["case"] != "dense eq. (2)") < 1e-12
    dense = next(r for r in rows if r["case"] == "dense eq. (2)")
    assert dense["diff"] < 1e-9  # the lifted matrices give the same update
    assert "| 1,000 |" in mod.table(rows)
