"""Smoke test of ``tools/benchmarks/inference.py --quick`` (and that its full results are committed)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "tools" / "benchmarks"
FAMILIES = ("delan", "felan", "modular_felan", "hybrid")


def test_inference_benchmark_quick(tmp_path):
    out = tmp_path / "inference.json"
    proc = subprocess.run([sys.executable, str(BENCHMARKS / "inference.py"), "--quick", "--output", str(out)],
                          capture_output=True, text=True, timeout=120, cwd=BENCHMARKS.parent)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "DeLaN 7 DOF" in proc.stdout and "reference DeLaN" in proc.stdout
    result = json.loads(out.read_text())
    assert result["quick"] is True and {"machine", "config", "commit", "targets"} <= set(result)
    paths = [r["path"] for r in result["rows"]]
    # the torch hybrid module belongs to another part of the code: the benchmark records when it cannot build it
    with_torch = [f for f in FAMILIES
                  if f != "hybrid" or not result["config"]["hybrid"]["torch_path"].startswith("unavailable")]
    for fam in FAMILIES:
        assert any(p.startswith(f"{fam} evaluator") for p in paths), fam
    for fam in with_torch:
        assert any(p.startswith(f"{fam} torch") for p in paths), fam
    assert "pinocchio rnea (b1_z1)" in paths and "pinocchio rnea (panda)" in paths
    assert [r["median_us"] for r in result["rows"] if r["path"].startswith("reference DeLaN")] == [960.0]
    assert all(r["median_us"] > 0 for r in result["rows"])
    assert set(result["max_relative_difference_vs_torch"]) == set(with_torch)
    assert max(result["max_relative_difference_vs_torch"].values()) < 1e-12
    committed = BENCHMARKS / "results" / "inference.json"
    assert committed.is_file(), "the full run's results are not committed"
    assert json.loads(committed.read_text())["quick"] is False
