"""``tools/benchmarks/gp_dof_study.py``: the quick run end to end (structure, scores against an independent CAD
computation, what the learned models must reach), the findings computation on a synthetic table, a bad flag."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "benchmarks" / "gp_dof_study.py"
ENV = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("gp_dof") / "study.json"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--output", str(out)], capture_output=True,
                          text=True, timeout=240, env=ENV, cwd=SCRIPT.parent)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(out.read_text()), out


def test_quick_run_records_config_cases_summary_findings_and_its_table(quick):
    from hybrid_felan.tools.benchmarks.gp_dof_study import MODELS

    result, out = quick
    cfg = result["config"]
    assert result["quick"] is True and (result["commit"] is None or len(result["commit"]) == 40)
    assert cfg["runs"] == 1 and cfg["dofs"] == [3] and cfg["test_trajectories"] == 2 and cfg["dt_is_full_period"]
    assert cfg["dt_s"] == pytest.approx(2 * np.pi / (0.02 * 500), rel=1e-12)  # 0.628 s, one fundamental period
    assert cfg["quick_budgets"] == {"gp_iterations": 15, "epochs": 40} and cfg["excitation_defaults"]["noise_std"] == 0.01
    (case,) = result["cases"]
    assert (case["dof"], case["run"]) == (3, 0) and list(case["models"]) == list(MODELS)
    for name, m in case["models"].items():
        e = np.asarray(m["nmse_per_joint"])
        assert e.shape == (3,) and np.isfinite(e).all(), name
        assert m["nmse_mean"] == pytest.approx(e.mean(), rel=1e-12)
        assert set(m["decomposition_mse"]) == {"inertial", "coriolis", "gravity"}
        assert all(np.isfinite(v) and v >= 0 for v in m["decomposition_mse"].values()), name
        assert result["summary"]["3"][name]["nmse_mean"]["median"] == m["nmse_mean"]
    assert [f["holds"] for f in result["findings"]][2:5] == [None, None, None]  # no 6 DOF, one DOF: not run
    table = out.with_suffix(".md").read_text()
    assert "| claim | holds? | figures |" in table and "| GP residual on CAD |" in table
    # joint 1 of the 3-DOF Panda carries no gravity: its test torque std (4.8e-3 N·m measured) is below the
    # 0.01 N·m training noise, which the table must say (it explains every learned model's nMSE there)
    assert case["test_tau_std"][0] < 0.01 < min(case["test_tau_std"][1:]) and "(DOF, joint) (3, 1) in" in table
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_quick_cad_row_matches_an_independent_rnea_on_the_same_protocol(quick):
    """The CAD row re-computed outside the script: the 3-DOF Panda built from the URDF's joints, the seed-0 true
    robot and test set, Pinocchio's rnea and nMSE by hand."""
    from hybrid_felan.robots import RobotModel
    from hybrid_felan.sim.excitation import ExcitationConfig, simulate_excitation
    from hybrid_felan.sim.true_robot import make_true_robot

    result, _ = quick
    locked = ["panda_finger_joint1", "panda_finger_joint2"] + [f"panda_joint{j}" for j in range(4, 8)]
    panda3 = RobotModel.from_name("panda", locked_joints=locked)
    assert panda3.nv == 3
    test = simulate_excitation(make_true_robot(panda3, seed=0), ExcitationConfig(
        dt=result["config"]["dt_s"], noise_std=0.0, n_trajectories=2, seed=10_000))
    err = panda3.rnea(test.q, test.v, test.a) - test.tau
    expected = np.mean(err ** 2, axis=0) / np.var(test.tau, axis=0)
    np.testing.assert_allclose(result["cases"][0]["models"]["cad"]["nmse_per_joint"], expected, rtol=1e-9)


def test_quick_learned_models_beat_the_cad_model_where_the_perturbation_shows(quick):
    """Even at the quick budgets (15 marginal-likelihood iterations, 40 epochs) on 500 samples of 3 DOF, measured:
    the hybrid 2.2e-3 mean test nMSE against CAD's 6.2e-2 (28x); GIP's gravity MSE 6.8e-5 (N·m)² against CAD's 1.03
    (the bodies' perturbation), the GP residual's 9.0e-6; GIP on joints 2 and 3 2.0e-6 and 5.8e-4 against CAD's
    0.044 and 0.12. (Joint 1 carries no gravity: its small torque variance makes every GP's nMSE there large,
    0.36 for GIP, so the mean over joints is not the property checked for GIP.)"""
    m = quick[0]["cases"][0]["models"]
    assert m["hybrid"]["nmse_mean"] < 0.1 * m["cad"]["nmse_mean"]
    cad_gravity = m["cad"]["decomposition_mse"]["gravity"]
    assert cad_gravity > 0.1  # the true robot differs from CAD
    for name in ("gip", "gip_prior"):
        assert m[name]["decomposition_mse"]["gravity"] < 1e-2 * cad_gravity, name
    gip, cad = np.asarray(m["gip"]["nmse_per_joint"]), np.asarray(m["cad"]["nmse_per_joint"])
    assert np.all(gip[1:] < 0.1 * cad[1:]), (gip, cad)


def _synthetic_cases(values: dict) -> list[dict]:
    """Cases of :func:`run_case`'s shape from ``{dof: {model: [nMSE per run]}}`` (decomposition MSE = nMSE / 10)."""
    cases = []
    for k, by_model in values.items():
        for r in range(len(next(iter(by_model.values())))):
            cases.append({"dof": k, "run": r, "models": {
                n: {"nmse_mean": v[r], "fit_s": 1.0,
                    "decomposition_mse": {t: v[r] / 10 for t in ("inertial", "coriolis", "gravity")}}
                for n, v in by_model.items()}})
    return cases


def test_findings_report_a_failing_claim_as_failing_on_a_synthetic_table():
    from hybrid_felan.tools.benchmarks.gp_dof_study import findings, summarise

    values = {
        # GIP beats RBF-GP at 3 and 6 DOF but not at 4 (medians 0.2 vs 0.1); DeLaN grows, GIP does not
        3: {"gip": [0.01, 0.02, 0.03], "rbf_gp": [0.1, 0.2, 0.3], "delan": [0.01, 0.01, 0.01],
            "dnn": [0.5, 0.5, 0.5], "gip_prior": [0.001, 0.002, 0.003]},
        4: {"gip": [0.1, 0.2, 0.3], "rbf_gp": [0.05, 0.1, 0.15], "delan": [0.1, 0.1, 0.1],
            "dnn": [0.5, 0.5, 0.5], "gip_prior": [0.3, 0.4, 0.5]},
        6: {"gip": [0.01, 0.02, 0.03], "rbf_gp": [0.1, 0.2, 0.3], "delan": [1.0, 1.0, 1.0],
            "dnn": [0.5, 0.5, 0.5], "gip_prior": [0.001, 0.001, 0.001]},
    }
    summary = summarise(_synthetic_cases(values))
    assert summary["4"]["rbf_gp"]["nmse_mean"] == pytest.approx({"median": 0.1, "q1": 0.075, "q3": 0.125,
                                                                "min": 0.05, "max": 0.15, "n": 3, "failed": 0}, rel=1e-12)
    got = {f["claim"]: (f["holds"], f["figures"]) for f in findings(summary)}
    assert got["GIP < RBF-GP at every DOF"] == (False, "3 DOF: 0.02 vs 0.2; 4 DOF: 0.2 vs 0.1; 6 DOF: 0.02 vs 0.2")
    assert got["DeLaN < DNN at every DOF"][0] is False  # 1.0 vs 0.5 at 6 DOF
    assert got["GIP < DeLaN at 6 DOF"] == (True, "0.02 vs 1")
    # slopes of log10 median over DOF 3, 4, 6: GIP (-1.699, -0.699, -1.699) -> -0.071; DeLaN (-2, -1, 0) -> +0.643
    holds, figures = got["GIP's nMSE grows slower with DOF than DeLaN's"]
    assert holds is True and figures == "slope of log10 median nMSE per DOF: -0.071 vs +0.643"
    assert got["GIP decomposition errors < DeLaN's (6 DOF, every term)"][0] is True
    assert got["GP residual on the prior < plain GIP at every DOF"][0] is False  # 0.4 vs 0.2 at 4 DOF
    # without a 6-DOF row and with one DOF, the 6-DOF claims and the growth are "not run", not passed
    only3 = {f["claim"]: f["holds"] for f in findings(summarise(_synthetic_cases({3: values[3]})))}
    assert [only3[c] for c in ("GIP < DeLaN at 6 DOF", "GIP's nMSE grows slower with DOF than DeLaN's",
                               "GIP decomposition errors < DeLaN's (6 DOF, every term)")] == [None, None, None]
    assert only3["GIP < RBF-GP at every DOF"] is True


def test_a_failed_fit_is_counted_and_left_out_not_scored():
    """A fit that raised (recorded as None, as the RBF-GP whose hyperparameters diverged at 3 DOF, run 2) is
    counted in ``failed``, the spread is over the other runs, and a model with no score leaves its claims 'not run'."""
    from hybrid_felan.tools.benchmarks.gp_dof_study import findings, markdown, summarise

    cases = _synthetic_cases({3: {"gip": [0.01, 0.02, 0.04], "rbf_gp": [0.1, 0.3, 0.2], "gip_prior": [1.0] * 3}})
    cases[1]["models"]["rbf_gp"] = {"nmse_mean": None, "fit_s": 2.0, "error": "not positive definite",
                                    "decomposition_mse": dict.fromkeys(("inertial", "coriolis", "gravity"))}
    for c in cases:
        c["models"]["gip_prior"] = cases[1]["models"]["rbf_gp"]
    summary = summarise(cases)
    assert summary["3"]["rbf_gp"]["nmse_mean"] == pytest.approx(
        {"median": 0.15, "q1": 0.125, "q3": 0.175, "min": 0.1, "max": 0.2, "n": 2, "failed": 1})
    assert summary["3"]["gip_prior"]["nmse_mean"]["median"] is None
    got = {f["claim"]: (f["holds"], f["figures"]) for f in findings(summary)}
    assert got["GIP < RBF-GP at every DOF"] == (True, "3 DOF: 0.02 vs 0.15")
    assert got["GP residual on the prior < plain GIP at every DOF"] == (None, "gip_prior or gip not run (or no fit)")
    result = {"config": {"runs": 3, "test_trajectories": 1, "workers": 1, "dt_s": 0.6, "excitation_defaults": {},
                         "dt_is_full_period": True, "decomposition_dof": 6}, "summary": summary, "cases": cases,
              "findings": findings(summary), "quick": False, "commit": None, "wall_time_s": 1.0}
    table = markdown(result)
    assert "| RBF-GP | 0.15 [0.125, 0.175] (0.1, 0.2), 1 failed |" in table
    assert "| GP residual on CAD | all 3 fits failed |" in table


def test_bad_flag_exits_2_with_the_message_and_writes_nothing(tmp_path, capsys):
    from hybrid_felan.tools.benchmarks.gp_dof_study import main

    out = tmp_path / "study.json"
    with pytest.raises(SystemExit) as exc:
        main(["--runs", "0", "--output", str(out)])
    assert exc.value.code == 2
    assert "--runs, --test-trajectories and --workers must be >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["--dt", "-0.1", "--output", str(out)])
    assert exc.value.code == 2 and "--dt must be finite and > 0 (s), got -0.1" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_the_committed_study_has_ten_runs_per_dof_and_what_they_measured():
    """The issue asks for at least 10 Monte-Carlo runs in the committed benchmark; every model scored in every run,
    each GP's searches recorded, the table and the box plot beside the JSON."""
    results = SCRIPT.parent / "results" / "gp_dof_study.json"
    r = json.loads(results.read_text())
    assert r["quick"] is False and r["config"]["runs"] >= 10 and r["config"]["dofs"] == [3, 4, 5, 6, 7]
    assert r["config"]["delan_training"]["epochs"] == 5000 and r["config"]["delan_training"]["dtype"] == "float32"
    for k, rows in r["summary"].items():
        for name, row in rows.items():
            assert row["nmse_mean"]["n"] == r["config"]["runs"] and row["nmse_mean"]["failed"] == 0, (k, name)
        for name in ("gip", "rbf_gp", "gip_prior"):
            assert rows[name]["gp_search"]["joints"] == int(k) * r["config"]["runs"], (k, name)
    # measured: DeLaN below CAD at 4-7 DOF (median 0.072-0.131 against 0.13-0.25); at 3 DOF joint 1 is noise
    for k in ("4", "5", "6", "7"):
        assert r["summary"][k]["delan"]["nmse_mean"]["median"] < r["summary"][k]["cad"]["nmse_mean"]["median"], k
    assert results.with_suffix(".md").is_file() and results.with_suffix(".png").stat().st_size > 10_000
