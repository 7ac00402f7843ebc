"""Loaders of the reference data sets, checked against their own ground truth, Pinocchio and the analytic
commanded trajectory. They skip when ../shared/data is absent."""

from __future__ import annotations

import numpy as np
import pytest

from hybrid_felan.data import (
    PANDA_GAZ2019_DELAY, delan_test_trajectories, fit_panda_gaz2019_delay, load_delan_character,
    load_panda_gaz2019, load_sarcos, panda_gaz2019_reference,
)
from hybrid_felan.errors import DatasetError


def test_delan_character(shared_data):
    data = load_delan_character(shared_data / "delan_character" / "character_data.npz")
    assert data.robot == "delan_2dof" and data.q.shape == (2913, 2) and len(data.trajectories) == 20
    ex = data.extras
    # tau = m + c + g (the set's own decomposition) and m = H(q) q̈
    np.testing.assert_allclose(data.tau, ex["inertial"] + ex["coriolis"] + ex["gravity"], atol=1e-12)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", ex["mass_matrix"], data.a), ex["inertial"], atol=1e-12)
    assert ex["mass_matrix"].shape == (2913, 2, 2)
    np.testing.assert_allclose(ex["mass_matrix"], np.swapaxes(ex["mass_matrix"], 1, 2))
    assert np.linalg.eigvalsh(ex["mass_matrix"]).min() > 0
    test = delan_test_trajectories(data)
    assert [data.metadata["labels"][i] for i in test] == ["e", "q", "v"]
    train, held_out = data.split_by_trajectory(test)
    assert set(held_out.trajectories) == set(test) and len(train) + len(held_out) == len(data)
    with pytest.raises(DatasetError, match="unknown character"):
        delan_test_trajectories(data, ("!",))
    # same file through the folder
    assert load_delan_character(shared_data / "delan_character").equals(data)


def test_sarcos(shared_data):
    data = load_sarcos(shared_data / "sarcos" / "sarcos_inv_test.mat")
    assert data.robot == "sarcos" and data.q.shape == (4449, 7) and data.tau.shape == (4449, 7)
    np.testing.assert_allclose(np.diff(data.t), 0.01)
    assert "no time stamps" in data.metadata["time_axis"]
    from scipy.io import loadmat

    raw = loadmat(str(shared_data / "sarcos" / "sarcos_inv_test.mat"))["sarcos_inv_test"]
    np.testing.assert_array_equal(np.hstack([data.q, data.v, data.a, data.tau]), raw)


@pytest.fixture(scope="module")
def panda(shared_data):
    return load_panda_gaz2019(shared_data / "panda_gaz2019")


def test_panda_reference_matches_measured_positions(shared_data):
    """The analytic commanded Fourier trajectory reproduces the logged positions.

    Measured on the published log: delay 17.45 ms, position RMS error 2.5e-4..3.9e-4 rad per joint, max
    3.6e-3..6.7e-3 rad (the tracking error of the real robot).
    """
    folder = shared_data / "panda_gaz2019"
    t = np.loadtxt(folder / "exciting_traj_time.txt")
    q = np.loadtxt(folder / "exciting_traj_positions.txt").reshape(-1, 7)
    delay = fit_panda_gaz2019_delay(folder)
    assert abs(delay - PANDA_GAZ2019_DELAY) < 1e-3
    ref, _, _ = panda_gaz2019_reference(folder, t, delay=delay)
    rms = np.sqrt(np.mean((ref - q) ** 2, axis=0))
    assert np.all(rms < 5e-4), rms
    assert np.abs(ref - q).max() < 1e-2
    # without the delay it is clearly worse: the delay is real
    assert np.all(np.sqrt(np.mean((panda_gaz2019_reference(folder, t)[0] - q) ** 2, axis=0)) > 5 * rms)


def test_panda_reference_derivatives(shared_data):
    t = np.linspace(0.0, 21.0, 4201)
    h = 1e-5
    q_p, qd_p, _ = panda_gaz2019_reference(shared_data / "panda_gaz2019", t + h)
    q_m, qd_m, _ = panda_gaz2019_reference(shared_data / "panda_gaz2019", t - h)
    _, qd, qdd = panda_gaz2019_reference(shared_data / "panda_gaz2019", t)
    inside = (t > h) & (np.abs(t - 0.5) > h) & (np.abs(t - 20.5) > h) & (np.abs(t - 21.0) > h)
    np.testing.assert_allclose(((q_p - q_m) / (2 * h))[inside], qd[inside], atol=1e-6)
    np.testing.assert_allclose(((qd_p - qd_m) / (2 * h))[inside], qdd[inside], atol=1e-5)
    np.testing.assert_allclose(qd[[0, -1]], 0.0, atol=1e-12)  # starts and ends at rest
    # on the generator's own grid (gen_time.txt) it starts at gen_q0 and ends at rest
    q_gen, qd_gen, _ = panda_gaz2019_reference(shared_data / "panda_gaz2019")
    np.testing.assert_allclose(q_gen[0], np.loadtxt(shared_data / "panda_gaz2019" / "gen_q0.txt"), atol=1e-12)
    assert q_gen.shape == (20545, 7) and np.abs(qd_gen[-1]).max() < 1e-4


def test_panda_filtered_derivatives(shared_data, panda):
    """Filtered velocity and differentiated acceleration against the analytic reference's."""
    assert panda.robot == "panda" and panda.q.shape[1] == 7
    np.testing.assert_allclose(np.diff(panda.t), 1e-3, atol=1e-12)
    _, qd, qdd = panda_gaz2019_reference(shared_data / "panda_gaz2019", panda.t, delay=PANDA_GAZ2019_DELAY)
    body = (panda.t > 1.0) & (panda.t < 20.0)
    v_err = np.sqrt(np.mean((panda.v - qd)[body] ** 2, axis=0))
    a_err = np.sqrt(np.mean((panda.a - qdd)[body] ** 2, axis=0))
    assert np.all(v_err < 0.02 * qd.std(axis=0)), v_err
    assert np.all(a_err < 0.1 * qdd.std(axis=0)), a_err
    # filtering removes noise: the raw velocity is further from the reference than the filtered one
    raw_err = np.sqrt(np.mean((panda.extras["velocity_measured"] - qd)[body] ** 2, axis=0))
    assert np.all(v_err <= raw_err)


def test_panda_torques_against_cad_rnea(robots, panda):
    """Measured torques correlate with the CAD model's rigid-body torques, except friction-dominated joint 7.

    Measured: correlation 0.983, 0.999, 0.999, 0.992, 0.886, 0.939, 0.19 (joints 1..7).
    """
    robot = robots["panda"]
    panda.check_robot(robot)
    tau = robot.rnea(panda.q[::5], panda.v[::5], panda.a[::5])
    corr = np.array([np.corrcoef(tau[:, j], panda.tau[::5, j])[0, 1] for j in range(7)])
    assert np.all(corr[:4] > 0.97) and np.all(corr[4:6] > 0.85), corr
    assert corr[6] < 0.5  # joint 7 is friction-dominated (as the data README warns)


def test_loader_errors(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        load_delan_character(tmp_path / "missing.npz")
    with pytest.raises(DatasetError, match="not found"):
        load_sarcos(tmp_path)
    with pytest.raises(DatasetError, match="not found"):
        load_panda_gaz2019(tmp_path)
    (tmp_path / "exciting_traj_time.txt").write_text("0\n0.001\n")
    (tmp_path / "exciting_traj_positions.txt").write_text("1\n2\n3\n")
    for name in ("velocity", "torques"):
        (tmp_path / f"exciting_traj_{name}.txt").write_text("0\n" * 14)
    with pytest.raises(DatasetError, match="not a multiple of 7"):
        load_panda_gaz2019(tmp_path)
