"""Smoke tests of the learning benchmarks (``--quick``): they run, agree with themselves, write their JSON."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "tools" / "benchmarks"


def load(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_delan_training_step_quick(tmp_path):
    out = tmp_path / "dts.json"
    assert load("delan_training_step").main(["--quick", "--output", str(out)]) == 0
    result = json.loads(out.read_text())
    assert [r["dof"] for r in result["rows"]] == [7, 24]
    for row in result["rows"]:
        # the JVP formulations compute the same Lagrangian terms as the full ∂H/∂q tensor (float64)
        for formulation, gaps in row["agreement_float64"].items():
            assert max(gaps.values()) < 1e-10, (formulation, gaps)
        assert all(t > 0 for t in row["median_s"].values())
    assert result["machine"]["cpu_count"] >= 1


def test_delan_character_quick(tmp_path, shared_data):
    out = tmp_path / "dc.json"
    assert load("delan_character").main(["--quick", "--data", str(shared_data / "delan_character"),
                                         "--output", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["test_characters"] == ["e", "q", "v"]
    assert result["train_samples"] + result["test_samples"] == 2913
    assert math.isfinite(result["test_torque_mse"]) and result["epochs_run"] == 20
    assert set(result["test_decomposition"]) == {"inertial", "coriolis", "gravity", "friction"}


def test_table1_quick(tmp_path):
    pytest.importorskip("mujoco")
    out = tmp_path / "t1.json"
    assert load("table1").main(["--quick", "--data-dir", str(tmp_path / "data"), "--output", str(out)]) == 0
    result = json.loads(out.read_text())
    assert not result["partial"]
    # joint torques and base wrench identify the total mass, not the split between trunk and chains
    for robot in ("b1", "b1_z1"):
        ident = result["identifiability"][robot]
        assert ident["total"] < 1e-8 and ident["base"] > 0.1
    cad = result["rows"]["CAD model (reference)"]["per_robot"]
    assert cad["b1"]["chain_mass"]["total"] > 0 and "FeLaN b1" in result["rows"]
    assert (out.with_suffix(".md")).read_text().startswith("# Table I")
