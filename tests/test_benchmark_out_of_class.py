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
    assert all(f"| panda | {name} | as recorded |" in table for name in rows)
    # neither truth has a sensor delay: the estimate from the training data finds none, so no "delay estimated" row
    for row in rows.values():
        assert row["robot"] == "panda" and row["data"] == "as recorded" and row["true_delay_s"] == 0.0
        assert row["estimated_delay_s"] < result["config"]["delay_estimate"]["min_delay"], row["delay_estimate"]
        # the hybrid's own delay term estimates none either, and says so
        hybrid = row["models"]["hybrid"]
        assert hybrid["sensor_delay_s"] == 0.0 and not hybrid["selection"]["terms"]["sensor_delay"]["kept"]
        assert "sensor_delay" not in hybrid["kept_terms"]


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


@pytest.mark.parametrize("args, message", [
    (("--truths", "in class", "warp drive"), "unknown truths ['warp drive']; truths: in class, spring + cable"),
    (("--workers", "0"), "--workers must be >= 1, got 0"),
    (("--robots", "go2"), "argument --robots: invalid choice: 'go2'"),
])
def test_bad_arguments_are_refused_and_write_nothing(tmp_path, args, message):
    out = tmp_path / "r.json"
    proc = _run(*args, "--output", str(out), cwd=tmp_path)
    assert proc.returncode == 2
    assert message in proc.stderr, proc.stderr
    assert not out.exists() and not out.with_suffix(".md").exists()


def _committed():
    path = BENCHMARKS / "results" / "out_of_class.json"
    assert path.is_file(), "the full run's results are not committed"
    result = json.loads(path.read_text())
    assert result["quick"] is False and result["commit"]
    return result, {(r["robot"], r["truth"], r["data"]): r for r in result["rows"]}


def test_committed_full_results_panda():
    """The Panda as recorded: the hybrid (its own sensor-delay term on) meets the issue's targets on every truth,
    the 5 ms sensor delay included (before the delay term: hybrid / identification 0.969), its body masses within
    2x of the truth's everywhere."""
    result, rows = _committed()
    panda = {truth for robot, truth, data in rows if robot == "panda" and data == "as recorded"}
    assert panda == {"in class", "spring + cable", "Stribeck + position friction", "torque ripple",
                     "sensor delay 5 ms", "all combined"}
    for name in panda:
        r = rows["panda", name, "as recorded"]
        assert r["target_met"], (name, r["ratio_to_identification"], r["ratio_to_residual_off"])
    assert rows["panda", "in class", "as recorded"]["ratio_to_residual_off"] <= 1.1
    delay = rows["panda", "sensor delay 5 ms", "as recorded"]
    assert max(delay["ratio_to_identification"], delay["ratio_to_residual_off"]) <= 0.5
    for key, row in rows.items():
        if key[0] == "panda":
            hybrid = row["models"]["hybrid"]
            assert hybrid["max_mass_factor"] <= 2.0, (key, hybrid["mass_ratio_to_truth"])
        # nobody beats the test torques' own noise
        assert min(m["nmse_mean"] for m in row["models"].values()) > 0.5 * row["noise_floor_nmse"], key


def test_committed_hybrid_delay_term():
    """The hybrid's own delay term: on the Panda's 5 ms truths (as recorded) kept with the estimate within 0.6 ms
    (measured 4.967 and 5.006 ms; holdout nMSE of the rigid probes 2.94e-4 -> 2.61e-4 and 6.43e-3 -> 4.11e-3); on
    every truth without a delay and on the already corrected data not kept (0 used). On b1_z1 all combined the
    holdout refuses the 5.03 ms estimate (probe nMSE 0.107 without, 0.158 with). The Taylor shift against the
    interpolated advance on the test data: CAD-torque nMSE 6.2e-5 (Panda), 3.0e-5 (b1_z1); the acceleration, not
    shifted, carries the error."""
    result, rows = _committed()
    for key, row in rows.items():
        hybrid = row["models"]["hybrid"]
        kept = hybrid["selection"]["terms"]["sensor_delay"]["kept"]
        assert kept == ("sensor_delay" in hybrid["kept_terms"]) == (hybrid["sensor_delay_s"] > 0), key
        if key == ("b1_z1", "all combined", "as recorded"):
            record = hybrid["selection"]["terms"]["sensor_delay"]
            assert not kept and record["rule"] == "validation", record
            assert record["validation_nmse_with"] > record["validation_nmse_without"], record
            assert abs(record["estimate_s"] - row["true_delay_s"]) < 6e-4, record
        elif row["true_delay_s"] > 0 and key[2] == "as recorded":
            assert kept and abs(hybrid["sensor_delay_s"] - row["true_delay_s"]) < 6e-4, (key, hybrid["selection"])
            e = row["taylor_shift_error"]
            assert e["q_rms_over_shift_rms"] < 1e-3 and e["v_rms_over_shift_rms"] < 0.05, e
            assert e["cad_torque_nmse"] < 1e-4, e
        else:
            assert hybrid["sensor_delay_s"] < 1e-3, (key, hybrid["selection"]["terms"]["sensor_delay"])
        if row["true_delay_s"] == 0:
            assert not kept, key


def test_committed_markdown_targets_column_is_computed():
    """The Markdown's target column says "met" exactly where the JSON's nMSE target and mass check hold."""
    result, rows = _committed()
    table = (BENCHMARKS / "results" / "out_of_class.md").read_text().splitlines()
    for (robot, truth, data), row in rows.items():
        line = [x for x in table if x.startswith(f"| {robot} | {truth} | {data} |")]
        assert len(line) == 1, (robot, truth, data)
        cells = [c.strip() for c in line[0].strip("|").split("|")]
        assert cells[13] == ("met" if row["target_met"] and row["masses_within_factor"] else "missed"), cells


def test_committed_delay_estimates_and_corrected_rows():
    """The sensor delay estimated from each truth's training data: within 0.6 ms of the 5 ms truths (measured 4.967
    and 5.006 ms on the Panda, 5.027 ms on b1_z1 all combined), 0 elsewhere (no corrected row). On the Panda's delay
    truth both baselines gain from the corrected data (residual-off 9.10e-4 -> 3.97e-4, identification 8.97e-4 ->
    3.32e-4); the hybrid's own delay term gets most of that on the recorded data (3.89e-4, corrected 3.40e-4, 8.69e-4
    before the term). The corrected truth is in class, where the hybrid is 0.86x its residual-off model."""
    result, rows = _committed()
    for key, row in rows.items():
        if row["true_delay_s"] > 0:
            assert abs(row["estimated_delay_s"] - row["true_delay_s"]) < 6e-4, (key, row["estimated_delay_s"])
            assert (key[0], key[1], "delay estimated") in rows, key
        else:
            assert row["estimated_delay_s"] < result["config"]["delay_estimate"]["min_delay"], key
            assert key[2] == "as recorded"
    recorded, corrected = rows["panda", "sensor delay 5 ms", "as recorded"], rows["panda", "sensor delay 5 ms",
                                                                                  "delay estimated"]
    for model in ("residual-off", "identification"):
        assert corrected["models"][model]["nmse_mean"] < 0.6 * recorded["models"][model]["nmse_mean"], model
    # the hybrid's own delay term does on the recorded data what the corrected data do for every model
    hybrid_recorded, hybrid_corrected = (r["models"]["hybrid"]["nmse_mean"] for r in (recorded, corrected))
    assert hybrid_recorded < 1.5 * hybrid_corrected, (hybrid_recorded, hybrid_corrected)
    assert corrected["ratio_to_residual_off"] <= 1.1  # the in-class target, met once the delay is undone
    assert set(corrected["hybrid_vs_recorded_baselines"]) == {"identification", "residual-off"}


def test_committed_b1_z1_rows():
    """The floating base (the fixture's wrench recorded: every row of the target known) runs all four truths and
    all three models; every model's per-joint figures cover the 18 actuated joints. Measured: the hybrid meets the
    targets on all four (spring + cable 0.0144 vs residual-off 1.49 / identification 0.333; Stribeck 0.052 vs
    0.283 / 0.110, the tightest at 0.47x), masses within 1.11x; in class it is 0.04x its residual-off model but
    25x the identification (9.5e-3 vs 3.8e-4): ten Levenberg-Marquardt Jacobians leave its rigid part short."""
    result, rows = _committed()
    b1 = {truth for robot, truth, data in rows if robot == "b1_z1" and data == "as recorded"}
    assert b1 == {"in class", "spring + cable", "Stribeck + position friction", "all combined"}
    for key, row in rows.items():
        if key[0] != "b1_z1":
            continue
        for model in row["models"].values():
            e = np.asarray(model["nmse_per_joint"])
            assert e.shape == (18,) and np.isfinite(e).all()
        assert len(row["train_coverage"]) == 18
        assert row["target_met"] and row["masses_within_factor"], (key, row["ratio_to_identification"],
                                                                   row["ratio_to_residual_off"])
    # the spring truth lies outside every baseline's class
    spring = rows["b1_z1", "spring + cable", "as recorded"]["models"]
    assert spring["hybrid"]["nmse_mean"] < 0.1 * min(spring["residual-off"]["nmse_mean"],
                                                     spring["identification"]["nmse_mean"])
    assert result["wall_time_s"] < 45 * 60  # 945 s on a quiet machine; 1835 s shared with two other benchmarks


def test_rows_in_class_are_the_rigid_truths_and_the_delay_removed():
    """A delay-only truth whose states were advanced by the estimated delay is in class; any other effect is not."""
    from hybrid_felan.tools.benchmarks.out_of_class import DELAY, SPRING, row_in_class

    assert row_in_class(None, "as recorded") and row_in_class(dict(DELAY), "delay estimated")
    assert not row_in_class(dict(DELAY), "as recorded")
    assert not row_in_class(dict(SPRING, **DELAY, seed=6), "delay estimated")
    result, rows = _committed()
    assert result["all_targets_met"], [k for k, r in rows.items() if not (r["target_met"] and r["masses_within_factor"])]
    assert rows["panda", "sensor delay 5 ms", "delay estimated"]["target"].startswith("hybrid <= 1.1x residual-off")
