"""Smoke test of ``tools/benchmarks/hybrid_evaluator.py --quick`` (and that its full results are committed)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "tools" / "benchmarks"


def test_hybrid_evaluator_benchmark_quick(tmp_path):
    out = tmp_path / "hybrid_evaluator.json"
    proc = subprocess.run([sys.executable, str(BENCHMARKS / "hybrid_evaluator.py"), "--quick", "--output", str(out)],
                          capture_output=True, text=True, timeout=120, cwd=BENCHMARKS.parent)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "evaluator / Pinocchio" in proc.stdout
    result = json.loads(out.read_text())
    assert result["quick"] is True and "machine" in result and "config" in result
    assert [r["path"] for r in result["rows"]] == ["pinocchio", "evaluator", "evaluator_residual"]
    assert all(r["median_us"] > 0 for r in result["rows"])
    if not result["config"]["torch_check"].startswith("unavailable"):  # the torch module is another part's
        assert result["max_abs_difference_vs_torch"]["H"] < 1e-10
        assert result["max_abs_difference_vs_torch"]["nle"] < 1e-10
    committed = BENCHMARKS / "results" / "hybrid_evaluator.json"
    assert committed.is_file(), "the full run's results are not committed"
    assert json.loads(committed.read_text())["quick"] is False
