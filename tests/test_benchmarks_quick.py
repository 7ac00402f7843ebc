"""Smoke test: every benchmark script runs its ``--quick`` version and writes valid JSON.

Each benchmark must accept ``--quick`` and ``--output PATH`` (the quick run writes to a temporary file so
that the committed full results in ``tools/benchmarks/results/`` stay untouched). Add new scripts to ``SCRIPTS``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "tools" / "benchmarks"

SCRIPTS = [
    "batched_dynamics",
    "contact_estimation",
]


@pytest.mark.parametrize("name", SCRIPTS)
def test_benchmark_quick(name, tmp_path):
    script = BENCHMARKS / f"{name}.py"
    assert script.is_file(), f"{script} is listed in SCRIPTS but does not exist"
    out = tmp_path / f"{name}.json"
    proc = subprocess.run([sys.executable, str(script), "--quick", "--output", str(out)], capture_output=True,
                          text=True, timeout=300, cwd=BENCHMARKS.parent)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    result = json.loads(out.read_text())
    assert result["quick"] is True and "machine" in result and "config" in result
    assert proc.stdout.strip(), "a benchmark prints its table"
    committed = BENCHMARKS / "results" / f"{name}.json"
    assert committed.is_file(), f"the full run's results {committed} are not committed"
    assert json.loads(committed.read_text())["quick"] is False


def test_batched_dynamics_figures(tmp_path):
    """The quick run's rows are complete and every path computed the same numbers."""
    out = tmp_path / "b.json"
    subprocess.run([sys.executable, str(BENCHMARKS / "batched_dynamics.py"), "--quick", "--output", str(out)],
                   check=True, capture_output=True, timeout=120)
    rows = json.loads(out.read_text())["rows"]
    assert [r["quantity"] for r in rows] == ["rnea", "crba", "regressor", "aba"]
    for r in rows:
        assert r["max_abs_difference"] == 0.0
        assert r["bare_samples_per_s"] > 0 and r["batched_samples_per_s"] > 0
