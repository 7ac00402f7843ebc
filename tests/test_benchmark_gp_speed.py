"""``tools/benchmarks/gp_speed.py``: the quick run end to end (timings, ratios, the exported GIP against the torch
GIP on the timed samples) and the committed full results."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "tools" / "benchmarks"
SCRIPT = BENCHMARKS / "gp_speed.py"
ENV = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
PATHS = ("gip export", "delan export", "gip torch predict", "delan torch predict")
RATIOS = ("gip_export_over_delan_export", "gip_torch_over_delan_torch", "gip_torch_over_gip_export",
          "delan_torch_over_delan_export", "gip_export_over_delan_export_best", "gip_export_over_delan_export_cpu")


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("gp_speed") / "gp_speed.json"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--output", str(out)],
                          capture_output=True, text=True, timeout=180, cwd=BENCHMARKS.parent, env=ENV)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(out.read_text()), out


def test_quick_run_times_every_path_and_reports_the_ratios(quick):
    result, out = quick
    assert result["quick"] is True and {"machine", "config", "commit", "targets", "fit"} <= set(result)
    assert tuple(result["prediction"]) == PATHS
    med = {k: v["median_us"] for k, v in result["prediction"].items()}
    assert all(v > 0 for v in med.values())
    assert set(RATIOS) <= set(result["ratios"])
    assert np.isclose(result["ratios"]["gip_export_over_delan_export"], med["gip export"] / med["delan export"])
    # a NumPy export skips torch's dispatch and autograd: measured 84x (GIP) and 210x (DeLaN) faster than predict
    assert result["ratios"]["gip_torch_over_gip_export"] > 3 and result["ratios"]["delan_torch_over_delan_export"] > 3
    assert result["fit"]["wall_s"] > 0 and len(result["fit"]["mll_per_sample"]) == 7
    assert result["config"]["n_training_samples_in_gip_export"] == result["config"]["n_samples"] == 100
    # the profile is there exactly when the GIP export was the slower one
    assert bool(result["profile"]) == (result["ratios"]["gip_export_over_delan_export"] > 1.0)
    assert "GIP export / DeLaN export" in out.with_suffix(".md").read_text()


def test_exported_gip_equals_the_torch_gip_on_the_timed_samples(quick):
    """Measured: 6.1e-11 N·m on torques up to 7.5 N·m (relative 8e-12)."""
    result, _ = quick
    assert result["gip_export_vs_torch_max_abs_nm"] <= 1e-10 * max(1.0, result["torque_max_abs_nm"])
    assert result["delan_export_vs_torch_max_abs_nm"] <= 1e-10 * max(1.0, result["torque_max_abs_nm"])


def test_full_results_are_committed():
    committed = BENCHMARKS / "results" / "gp_speed.json"
    assert committed.is_file(), "the full run's results are not committed"
    result = json.loads(committed.read_text())
    assert result["quick"] is False and result["config"]["n_samples"] == 500
    assert result["gip_export_vs_torch_max_abs_nm"] <= 1e-10 * max(1.0, result["torque_max_abs_nm"])
    assert (BENCHMARKS / "results" / "gp_speed.md").is_file()
