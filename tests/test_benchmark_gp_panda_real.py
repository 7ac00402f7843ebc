"""``tools/benchmarks/gp_panda_real.py``: the quick run end to end on the real Panda, against an independent CAD
score of the same split, and the committed full results."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "tools" / "benchmarks"
SCRIPT = BENCHMARKS / "gp_panda_real.py"
FOLDER = Path(__file__).resolve().parents[2] / "shared" / "data" / "panda_gaz2019"
ENV = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
MODELS = ("training mean", "cad", "cad+friction", "identified (lmi)", "gip (friction)",
          "gip residual on cad (friction)", "rbf-gp", "dnn", "delan", "hybrid")

pytestmark = pytest.mark.skipif(not FOLDER.is_dir(), reason=f"real Panda data {FOLDER} not available")


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("gp_real") / "gp_panda_real.json"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--output", str(out), "--folder", str(FOLDER)],
                          capture_output=True, text=True, timeout=180, cwd=BENCHMARKS.parent, env=ENV)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(out.read_text()), out


def test_quick_run_scores_every_model_on_one_split(quick):
    result, out = quick
    assert result["quick"] is True and {"machine", "config", "commit"} <= set(result)
    assert result["commit"] is None or len(result["commit"]) == 40
    rows = result["results"]
    assert tuple(rows) == MODELS
    for name, r in rows.items():
        assert len(r["nmse_per_joint"]) == 7 and np.isclose(r["nmse_mean"], np.mean(r["nmse_per_joint"])), name
        assert r["fit_s"] >= 0, name
    # the GPs train on every 5th training sample of the same split, the networks on all of it
    n = result["train_samples"]
    assert rows["gip (friction)"]["train_samples"] == len(range(0, n, 5)) and rows["delan"]["train_samples"] == n
    table = out.with_suffix(".md").read_text()
    assert all(f"| {name} |" in table for name in MODELS)


def test_quick_run_checks_each_gp_posterior_against_its_errors(quick):
    """The posterior check of every GP row: correlations and coverages in range, nothing flagged at a factor beyond
    every test std (then the row's own nMSE), and the CAD row where everything is flagged."""
    rows = quick[0]["results"]
    gps = ("gip (friction)", "gip residual on cad (friction)", "rbf-gp")
    # the comparisons below are not empty: some joint of some GP has nothing flagged at k = 50
    assert any(0.0 in rows[name]["posterior_check"]["flagged"]["50"]["fraction"] for name in gps)
    for name in gps:
        c = rows[name]["posterior_check"]
        assert all(-1 <= x <= 1 for x in c["corr_abs_error_std"]) and all(0 <= x <= 1 for x in c["within_2_std"])
        assert min(c["median_train_std_nm"]) > 0
        for k, f in c["flagged"].items():
            done = [x for x, fr in zip(f["nmse_per_joint_cad_where_flagged"], f["fraction"]) if fr == 0.0]
            mine = [x for x, fr in zip(rows[name]["nmse_per_joint"], f["fraction"]) if fr == 0.0]
            np.testing.assert_allclose(done, mine, rtol=1e-9)  # nothing flagged: the GP's own score
            full = [x for x, fr in zip(f["nmse_per_joint_cad_where_flagged"], f["fraction"]) if fr == 1.0]
            cad = [x for x, fr in zip(rows["cad"]["nmse_per_joint"], f["fraction"]) if fr == 1.0]
            np.testing.assert_allclose(full, cad, rtol=1e-9)  # all flagged: the CAD score


def test_cad_row_matches_an_independent_score_of_the_same_split(quick):
    """The split and the metric recomputed here from the loader and Pinocchio: every 20th sample (quick), the
    first 60 % of the samples (one trajectory) for training, the rest for the test."""
    from hybrid_felan.data.loaders import load_panda_gaz2019
    from hybrid_felan.robots import RobotModel

    result, _ = quick
    data = load_panda_gaz2019(FOLDER)
    q, v, a, tau = (x[::20] for x in (data.q, data.v, data.a, data.tau))
    assert np.unique(data.trajectory).size == 1
    first = int(round(0.6 * len(q)))
    assert (first, len(q) - first) == (result["train_samples"], result["test_samples"])
    pred = RobotModel.from_name("panda").rnea(q[first:], v[first:], a[first:])
    e = np.mean((pred - tau[first:]) ** 2, 0) / np.var(tau[first:], 0)
    np.testing.assert_allclose(result["results"]["cad"]["nmse_per_joint"], e, rtol=1e-10)


def test_quick_run_friction_and_identification_beat_cad(quick):
    """Measured (quick): CAD 0.315, CAD + friction 0.103, identified 0.0135, hybrid 0.016, training mean 1.03."""
    rows = {k: v["nmse_mean"] for k, v in quick[0]["results"].items()}
    assert rows["cad+friction"] < 0.5 * rows["cad"]
    assert rows["identified (lmi)"] < 0.5 * rows["cad+friction"]
    assert rows["hybrid"] < 0.5 * rows["cad+friction"]
    assert rows["cad"] < 0.5 * rows["training mean"]


def test_full_results_are_committed():
    committed = BENCHMARKS / "results" / "gp_panda_real.json"
    assert committed.is_file(), "the full run's results are not committed"
    result = json.loads(committed.read_text())
    assert result["quick"] is False and tuple(result["results"]) == MODELS
    assert result["config"]["step"] == 5 and result["config"]["train_fraction"] == 0.6
    rows = {k: v["nmse_mean"] for k, v in result["results"].items()}
    # measured (full run): GIP with the friction kernel 0.173 against the training mean's 1.03
    assert rows["gip (friction)"] < 0.5 * rows["training mean"]
    assert (BENCHMARKS / "results" / "gp_panda_real.md").is_file()


def test_a_models_subset_replaces_its_rows_and_keeps_the_others_with_their_commit(tmp_path):
    from hybrid_felan.tools.benchmarks.gp_panda_real import kept_rows, markdown

    old = {"quick": False, "commit": "a" * 40, "train_samples": 10, "test_samples": 5,
           "results": {name: {"nmse_per_joint": [1.0] * 7, "nmse_mean": 1.0, "fit_s": 1.0, "train_samples": 10}
                       for name in MODELS}}
    path = tmp_path / "gp_panda_real.json"
    path.write_text(json.dumps(old))
    new = {"rbf-gp": {"nmse_per_joint": [0.5] * 7, "nmse_mean": 0.5, "fit_s": 2.0, "train_samples": 2,
                      "commit": "b" * 40, "gp_search": [{"converged": True}] * 7, "converged_joints": 7}}
    rows = kept_rows(path, new, 10, 5)
    assert tuple(rows) == MODELS and rows["rbf-gp"] == new["rbf-gp"]
    assert rows["cad"]["commit"] == "a" * 40 and rows["cad"]["nmse_mean"] == 1.0
    table = markdown({"quick": False, "commit": "b" * 40, "train_samples": 10, "test_samples": 5, "results": rows,
                      "config": {"step": 5, "train_fraction": 0.6, "gp_train_step": 5, "gp_iterations": 50}})
    assert "joints converged rbf-gp 7 / 7" in table and f"hybrid at `{'a' * 40}`" in table
    # another split (or a quick file) is not merged: the subset's rows alone
    assert kept_rows(path, new, 11, 5) == new
    assert json.loads(path.read_text()) == old  # the file is only read
