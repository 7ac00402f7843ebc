"""Smoke test: the calibration benchmark's --quick run meets the issue's targets on simulated data."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run_quick(script: str, output: Path, *args: str) -> dict:
    """Run a benchmark's --quick in a subprocess (one BLAS thread, as the script sets: in-process the
    multi-threaded BLAS of the test runner made it ~3x slower on the shared machine)."""
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "benchmarks" / script), "--quick", "--output", str(output), *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(output.read_text())


def test_calibration_sim_quick(tmp_path):
    out = _run_quick("calibration_sim.py", tmp_path / "calibration_sim_quick.json")
    lmi = out["panda_payload"]["methods"]["lmi"]
    assert lmi["mass_error_percent"] <= 0.5 and lmi["com_error_mm"] <= 3.0 and lmi["consistent"]
    arm = out["b1_z1_arm"]["methods"]["lmi"]
    assert arm["base_rel_error_norm"] <= 0.01 and arm["validation_rmse_over_noise_max"] <= 1.2 and arm["consistent"]
    assert not arm["arm_mass_identified"] and arm["total_mass_identified"]
    assert arm["base_error_z_max"] < 5.0  # errors consistent with the noise: the estimate is efficient


def test_calibration_panda_real_quick(tmp_path):
    import pytest

    sys.path.insert(0, str(ROOT))
    from tests.conftest import shared_data_dir

    data = shared_data_dir()
    if data is None or not (data / "panda_gaz2019").is_dir():
        pytest.skip("shared data folder panda_gaz2019 absent")
    out = _run_quick("calibration_panda_real.py", tmp_path / "calibration_panda_real_quick.json",
                     "--folder", str(data / "panda_gaz2019"))
    r = out["results"]
    # the identified model explains the test part better than CAD and CAD + friction, and is consistent
    assert r["identified (lmi)"]["nmse_mean"] < r["cad+friction"]["nmse_mean"] < r["cad"]["nmse_mean"]
    assert r["identified (lmi)"]["consistent"]
    assert {"panda_joint1", "panda_joint2"} <= set(out["cad_consistency"]["inconsistent_bodies"])
