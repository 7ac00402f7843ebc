"""Smoke test of ``tools/benchmarks/hybrid_parameters.py --quick`` (and that its full results are committed)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "tools" / "benchmarks"


def test_hybrid_parameters_benchmark_quick(tmp_path):
    out = tmp_path / "hybrid_parameters.json"
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, str(BENCHMARKS / "hybrid_parameters.py"), "--quick", "--output", str(out)],
                          capture_output=True, text=True, timeout=180, cwd=BENCHMARKS.parent, env=env)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    result = json.loads(out.read_text())
    assert result["quick"] is True and "machine" in result and "config" in result
    rows = {r["model"]: r for r in result["rows"]}
    assert set(rows) == {"CAD", "parameter hybrid", "parameter hybrid, total mass given", "parameter hybrid, Adam only",
                         "modular FeLaN"}
    # even the two-epoch run: the warm-started parameter hybrid is far below CAD and below Adam alone, the
    # warm start lowered the loss at every step, the known total mass is kept
    hybrid = rows["parameter hybrid"]
    assert hybrid["test_nmse_pct"] < 0.05 * rows["CAD"]["test_nmse_pct"]
    assert hybrid["test_nmse_pct"] < rows["parameter hybrid, Adam only"]["test_nmse_pct"]
    losses = hybrid["warm_start_losses"]
    assert all(b < a for a, b in zip(losses[:-1], losses[1:])) and losses[-1] < 0.1 * losses[0]
    assert abs(rows["parameter hybrid, total mass given"]["total_mass_error_pct"]) < 1e-6
    committed = BENCHMARKS / "results" / "hybrid_parameters.json"
    assert committed.is_file(), "the full run's results are not committed"
    assert json.loads(committed.read_text())["quick"] is False
