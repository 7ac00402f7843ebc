"""``tools/benchmarks/out_of_class.py``: the quick run end to end, its bad input, and the committed full results."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "tools" / "benchmarks"
SCRIPT = BENCHMARKS / "out_of_class.py"
ENV = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")


def _run(*args, cwd):
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=240,
                          cwd=cwd, env=ENV)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("ooc") / "out_of_class.json"
    proc = _run("--quick", "--output", str(out), cwd=BENCHMARKS.parent)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(out.read_text()), out


def test_quick_run_records_config_commit_and_a_table(quick):
    result, out = quick
    assert result["quick"] is True and "machine" in result and result["config"]["training"]["epochs"] == 2
    assert result["commit"] is None or len(result["commit"]) == 40
    rows = {r["truth"]: r for r in result["rows"]}
    assert list(rows) == ["in class", "spring + cable"]
    table = out.with_suffix(".md").read_text()
    assert all(f"| {name} |" in table for name in rows)


def test_quick_spring_truth_hybrid_beats_both_baselines_and_keeps_the_potential(quick):
    """The spring + cable truth is outside the rigid-body class: even two epochs on 480 samples, the hybrid's
    potential head takes it (measured: hybrid 3.8e-3, residual-off 0.48, identification 0.18 mean test nMSE)."""
    row = {r["truth"]: r for r in quick[0]["rows"]}["spring + cable"]
    m = row["models"]
    assert "potential" in m["hybrid"]["kept_terms"], m["hybrid"]["selection"]
    assert m["hybrid"]["nmse_mean"] < 0.1 * min(m["residual-off"]["nmse_mean"], m["identification"]["nmse_mean"])
    assert row["target_met"] and row["masses_within_factor"]
    # the residual-off model (rigid bodies + friction) cannot represent the spring: far from the noise floor
    assert m["residual-off"]["nmse_mean"] > 0.05


def test_quick_in_class_truth_hybrid_matches_its_rigid_part(quick):
    """Inside the class the learned terms have nothing to add. Two epochs on 480 samples (one 120-sample trajectory
    to select on) leave the hybrid 1.25x its residual-off model (measured 8.3e-4 vs 6.6e-4), required below 1.5x
    here; the 10 % target is checked on the full run's committed results."""
    row = {r["truth"]: r for r in quick[0]["rows"]}["in class"]
    m = row["models"]
    assert row["ratio_to_residual_off"] < 1.5, row["ratio_to_residual_off"]
    # the per-joint figures average to the reported mean, and every one is a finite nMSE
    for entry in m.values():
        e = np.asarray(entry["nmse_per_joint"])
        assert e.shape == (7,) and np.isfinite(e).all() and entry["nmse_mean"] == pytest.approx(e.mean(), rel=1e-12)
    assert m["hybrid"]["nmse_mean"] < 1e-2 and m["identification"]["nmse_mean"] < 1e-2


def test_the_metric_against_an_independent_computation():
    """``nmse_per_joint`` on an analytic case: a prediction off by a constant c on a joint of variance s² scores
    c²/s² there."""
    from hybrid_felan.models.metrics import nmse_per_joint

    t = np.linspace(0, 2 * np.pi, 10_001)[:-1]
    tau = np.stack([3.0 * np.sin(t), 0.5 * np.cos(2 * t)], 1)  # variances 4.5 and 0.125
    e = nmse_per_joint(tau, tau + np.array([0.3, 0.05]))
    np.testing.assert_allclose(e, [0.09 / 4.5, 0.0025 / 0.125], rtol=1e-9)


def test_unknown_truth_is_refused_and_writes_nothing(tmp_path):
    out = tmp_path / "r.json"
    proc = _run("--truths", "in class", "warp drive", "--output", str(out), cwd=tmp_path)
    assert proc.returncode == 2
    assert "unknown truths ['warp drive']" in proc.stderr and "spring + cable" in proc.stderr
    assert not out.exists() and not out.with_suffix(".md").exists()


def test_committed_full_results():
    """The full run: the hybrid meets the issue's targets on the in-class, spring + cable, Stribeck and ripple truths,
    its body masses within 2x of the truth's everywhere. The 5 ms sensor delay is the recorded miss: no model here
    has a term for it and its torque error is of the noise floor's size (all three models at 8.7e-4 to 9.1e-4)."""
    path = BENCHMARKS / "results" / "out_of_class.json"
    assert path.is_file(), "the full run's results are not committed"
    result = json.loads(path.read_text())
    assert result["quick"] is False and result["commit"]
    rows = {r["truth"]: r for r in result["rows"]}
    assert set(rows) == {"in class", "spring + cable", "Stribeck + position friction", "torque ripple",
                         "sensor delay 5 ms", "all combined"}
    assert (BENCHMARKS / "results" / "out_of_class.md").is_file()
    for name in ("in class", "spring + cable", "Stribeck + position friction", "torque ripple"):
        r = rows[name]
        assert r["target_met"], (name, r["ratio_to_identification"], r["ratio_to_residual_off"])
    assert rows["in class"]["ratio_to_residual_off"] <= 1.1
    assert rows["spring + cable"]["ratio_to_identification"] <= 0.5
    assert rows["torque ripple"]["ratio_to_residual_off"] <= 0.5
    for name, row in rows.items():
        assert row["models"]["hybrid"]["max_mass_factor"] <= 2.0, (name, row["models"]["hybrid"]["mass_ratio_to_truth"])
        # nobody beats the test torques' own noise
        assert min(m["nmse_mean"] for m in row["models"].values()) > 0.5 * row["noise_floor_nmse"], name
