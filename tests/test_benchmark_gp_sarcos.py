"""``tools/benchmarks/gp_sarcos.py``: the quick run end to end on SARCOS, its bad input, and the committed results.

Needs ``../shared/data/sarcos`` (not part of the project): skipped where the folder is absent.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tools" / "benchmarks" / "gp_sarcos.py"
DATA = ROOT.parent / "shared" / "data" / "sarcos"
RESULTS = ROOT / "tools" / "benchmarks" / "results" / "gp_sarcos.json"
ENV = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")

needs_data = pytest.mark.skipif(not (DATA / "sarcos_inv_test.mat").is_file(),
                                reason=f"the SARCOS data set is not at {DATA} (not part of the project)")


def _run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=240,
                          cwd=ROOT, env=ENV)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("sarcos") / "gp_sarcos.json"
    proc = _run("--quick", "--data", str(DATA), "--output", str(out))
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(out.read_text()), out


@needs_data
def test_quick_run_records_config_commit_and_a_table(quick):
    result, out = quick
    assert result["quick"] is True and "machine" in result and result["scale"] is None
    assert result["commit"] is None or len(result["commit"]) == 40
    assert result["config"]["split"] == "split_by_time(0.6)" and "Var(tau_j)" in result["config"]["metric"]
    s = result["sarcos"]
    # 4449 samples: 2669 / 1780 by time, every 10th of each
    assert (s["train_samples"], s["test_samples"]) == (267, 178)
    assert list(s["models"]) == ["mean", "gip", "rbf_gp", "dnn"]
    assert s["models"]["gip"]["approximation"] == "exact" and s["models"]["gip"]["support_points"] == 267
    table = out.with_suffix(".md").read_text()
    assert "| gip |" in table and "| rbf_gp |" in table and "| dnn |" in table


@needs_data
def test_quick_gps_beat_the_mean_by_a_margin(quick):
    """Robot-free GIP (with friction kernel) and RBF-GP on 267 samples of the real arm, tested on the later 40 % of
    the trajectory. Measured: GIP 0.48, RBF-GP 0.34, DNN 0.38, the training mean 1.07 (mean test nMSE)."""
    m = quick[0]["sarcos"]["models"]
    floor = m["mean"]["nmse_mean"]
    assert floor > 0.95, floor  # the test torques are not the training mean: nMSE of a constant is >= 1 - rounding
    assert m["gip"]["nmse_mean"] < 0.6 * floor and m["rbf_gp"]["nmse_mean"] < 0.6 * floor, m
    assert m["dnn"]["nmse_mean"] < floor, m["dnn"]
    # every joint of the GPs better than a constant on at least 6 of 7 joints (GIP measured: 6, joint 5 at 1.07)
    for name in ("gip", "rbf_gp"):
        assert sum(e < 1.0 for e in m[name]["nmse_per_joint"]) >= 6, (name, m[name]["nmse_per_joint"])


def test_bad_data_file_exits_2_with_the_file_named_and_leaves_it_intact(tmp_path):
    bad = tmp_path / "sarcos_inv_test.mat"
    bad.write_bytes(b"not a MATLAB file at all" * 10)
    before = bad.read_bytes()
    out = tmp_path / "out.json"
    proc = _run("--quick", "--data", str(tmp_path), "--output", str(out))
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert proc.stderr.startswith("gp_sarcos: error: ") and str(bad) in proc.stderr, proc.stderr
    assert bad.read_bytes() == before and not out.exists()
    unknown = _run("--quick", "--data", str(tmp_path), "--output", str(out), "--models", "gip", "gpr")
    assert unknown.returncode == 2 and "gp_sarcos: error: unknown model(s) gpr; rows: mean, gip" in unknown.stderr
    assert bad.read_bytes() == before and not out.exists()
    missing = _run("--quick", "--data", str(tmp_path / "absent"), "--output", str(out))
    assert missing.returncode == 2 and "gp_sarcos: error: " in missing.stderr and "absent" in missing.stderr


@pytest.mark.skipif(not RESULTS.is_file(), reason="no committed full results")
def test_committed_full_results():
    """The committed full run: the SGPR GIP and the exact RBF-GP with 50-iteration searches, each search's record, the
    SGPR RBF-GP beside it, the Panda scale study."""
    r = json.loads(RESULTS.read_text())
    assert r["quick"] is False and r["sarcos"]["train_samples"] == 2669 and r["sarcos"]["test_samples"] == 1780
    assert r["config"]["gp_iterations"] == {"gip": 50, "rbf_gp": 50}
    m = r["sarcos"]["models"]
    assert m["gip"]["approximation"] == "inducing" and m["gip"]["support_points"] == 500
    assert m["rbf_gp"]["approximation"] == "exact" and m["rbf_gp_sgpr_500"]["support_points"] == 500
    for name in ("gip", "rbf_gp", "rbf_gp_sgpr_500"):
        assert len(m[name]["gp_search"]) == 7 and 0 <= m[name]["converged_joints"] <= 7
    for name in ("gip", "rbf_gp", "rbf_gp_sgpr_500", "dnn"):
        assert m[name]["nmse_mean"] < m["mean"]["nmse_mean"], (name, m[name]["nmse_mean"])
    scale = r["scale"]["models"]
    assert scale["exact"]["train_samples"] == 1500 and scale["sgpr_500_at_20000"]["train_samples"] == 20000
    assert len(r["scale_commit"]) == 40
    # the approximation's cost at the exact limit with the hyperparameters fixed: every row on the same 5000 samples
    post = r["posterior_scale"]
    assert post["config"]["n"] == 5000 and list(post["models"]) == ["exact", "sgpr_250", "sgpr_500", "sgpr_1000"]
    assert all(row["train_samples"] == 5000 for row in post["models"].values())
    assert post["models"]["exact"]["mean_gap_to_exact"] == 0.0 and post["models"]["exact"]["nmse_ratio_to_exact"] == 1
    assert all(row["mean_gap_to_exact"] > 0 for name, row in post["models"].items() if name != "exact")
    assert len(post["search"]["gp_search"]) == 7 and 0 < post["search"]["nmse_mean"] < 1
