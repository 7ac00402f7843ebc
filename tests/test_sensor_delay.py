"""``hybrid_felan.data.delay``: the sensor delay estimated from data and a rigid-body model, and the advanced states.

The truth is the excitation simulator's own sensor delay (``JointEffects(delay=...)``: the states of ``t − delay``
recorded against the torques of ``t``, analytic), and its undelayed states (extras ``q_true``, ``v_true``,
``a_true``).
"""

from __future__ import annotations

import numpy as np
import pytest

from hybrid_felan.data.delay import DELAY_METADATA_KEY, advance_states, estimate_sensor_delay
from hybrid_felan.errors import DatasetError
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.excitation import ExcitationConfig, simulate_excitation
from hybrid_felan.sim.joint_effects import JointEffects
from hybrid_felan.sim.true_robot import make_true_robot

PERIOD = 20.0  # s: each trajectory spans one fundamental period, 200 samples 0.1 s apart


def _data(robot, delay=0.0, *, n_samples=200, n_trajectories=3, noise=0.01, seed=0, **effects):
    eff = JointEffects(delay=delay, **effects) if (delay or effects) else None
    true = make_true_robot(robot, seed=1, armature=0.01, coulomb=0.3, viscous=0.05, effects=eff)
    return simulate_excitation(true, ExcitationConfig(
        n_samples=n_samples, dt=PERIOD / n_samples, n_sinusoids=8, omega_f=2 * np.pi / PERIOD, limit_scale=0.9,
        coefficient_bound="per_draw", noise_std=noise, seed=seed, n_trajectories=n_trajectories))


@pytest.fixture(scope="module")
def panda():
    return RobotModel.from_name("panda")


@pytest.fixture(scope="module")
def delayed(panda):
    return _data(panda, 0.005)


def test_advance_states_recovers_the_undelayed_states(delayed):
    """Advancing by the true delay gives the true states of ``t`` (cubic Hermite on 0.1 s samples of a multisine
    whose fastest harmonic has a 2.5 s period; measured max errors 1.1e-7 rad, 2.5e-7 rad/s, 4.1e-5 rad/s²
    against |q| up to 3.0 rad, |v| up to 2.0 rad/s, |a| up to 2.7 rad/s²; the recorded q are 9.8e-3 rad off)."""
    out = advance_states(delayed, 0.005)
    keep = np.ones(len(delayed), dtype=bool)
    for k in delayed.trajectories:  # the last sample of each trajectory has no t + 5 ms inside it
        keep[np.flatnonzero(delayed.trajectory == k)[-1]] = False
    assert len(out) == keep.sum() == len(delayed) - 3
    np.testing.assert_array_equal(out.t, delayed.t[keep])
    np.testing.assert_array_equal(out.tau, delayed.tau[keep])
    np.testing.assert_allclose(out.q, delayed.extras["q_true"][keep], atol=2e-7)
    np.testing.assert_allclose(out.v, delayed.extras["v_true"][keep], atol=2e-6)
    np.testing.assert_allclose(out.a, delayed.extras["a_true"][keep], atol=1e-4)
    # the uncorrected states are much further off: the correction is not a no-op
    assert np.abs(delayed.q - delayed.extras["q_true"]).max() > 3e-3
    assert out.metadata[DELAY_METADATA_KEY] == 0.005
    assert advance_states(out, 0.002).metadata[DELAY_METADATA_KEY] == pytest.approx(0.007, abs=1e-15)


def test_estimate_recovers_a_simulated_delay(panda, delayed):
    """5 ms simulated, 0.01 N·m noise: estimated 5.017 ms (grid 0..20 ms by 1 ms, refined); within 0.2 ms."""
    est = estimate_sensor_delay(delayed, panda, max_delay=0.02)
    assert est.delay == pytest.approx(0.005, abs=2e-4), est.delay
    assert not est.at_bound and est.grid.shape == est.residuals.shape == (21,)
    assert int(np.argmin(est.residuals)) == 5
    assert est.rows.tolist() == list(range(7))


def test_estimate_is_zero_on_undelayed_data(panda):
    """No delay: the least residual at the grid's first point, 0 (measured residuals 1.7e-4 at 0 rising to 1.1e-3
    at 10 ms)."""
    est = estimate_sensor_delay(_data(panda, seed=3), panda, max_delay=0.01, step=0.002)
    assert est.delay == 0.0 and est.at_bound
    assert np.all(np.diff(est.residuals) > 0)


def test_head_basis_removes_the_bias_of_out_of_class_torques(panda):
    """A spring + cable + ripple truth with a 5 ms delay: the rigid-body regressor alone absorbs part of the
    unmodelled torques into the delay (measured 9.6 ms), the hybrid heads' basis (6 harmonics) does not
    (measured 5.05 ms)."""
    data = _data(panda, 0.005, spring=(0.0, 15.0, 0.0, 8.0, 0.0, 0.0, 0.0),
                 spring_rest=(0.0, 0.3, 0.0, -1.5, 0.0, 0.0, 0.0), cable=1.0, ripple=0.3, ripple_periods=6, seed=6)
    rigid = estimate_sensor_delay(data, panda, max_delay=0.012, step=0.002)
    heads = estimate_sensor_delay(data, panda, max_delay=0.012, step=0.002, harmonics=6)
    assert heads.delay == pytest.approx(0.005, abs=3e-4), heads.delay
    assert abs(rigid.delay - 0.005) > 1e-3, rigid.delay


def test_floating_base_fixture_data_on_b1_z1():
    """b1_z1 with its base held by the excitation's fixture (the wrench in contact_forces: every row known); the
    quaternion stays unit. 4 ms simulated: estimated within 0.1 ms (measured 4.003 ms)."""
    robot = RobotModel.from_name("b1_z1")
    data = _data(robot, 0.004, n_trajectories=2)
    est = estimate_sensor_delay(data, robot, max_delay=0.012, step=0.003)
    assert est.delay == pytest.approx(0.004, abs=1e-4), est.delay
    assert est.rows.size == robot.nv
    out = advance_states(data, 0.004)
    out.check_robot(robot)
    # extras are selected with the kept samples; measured 6.7e-8 rad, 1.5e-7 rad/s
    np.testing.assert_allclose(out.q, out.extras["q_true"], atol=1e-6)
    np.testing.assert_allclose(out.v, out.extras["v_true"], atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(out.q[:, 3:7], axis=1), 1.0, atol=1e-12)


@pytest.mark.parametrize("kwargs, match", [
    ({"max_delay": 0.0}, "max_delay must be > 0"),
    ({"max_delay": float("nan")}, "max_delay must be a finite number"),
    ({"max_delay": "5ms"}, "max_delay must be a finite number"),
    ({"step": 0.05}, r"step must be in \(0, max_delay"),
    ({"step": -0.001}, r"step must be in \(0, max_delay"),
    ({"harmonics": 1.5}, "harmonics must be an integer >= 0"),
    ({"harmonics": -1}, "harmonics must be an integer >= 0"),
])
def test_estimate_refuses_bad_settings(panda, delayed, kwargs, match):
    with pytest.raises(DatasetError, match=match):
        estimate_sensor_delay(delayed, panda, **kwargs)


def test_estimate_refuses_data_of_another_robot_and_too_short_data(panda, delayed):
    with pytest.raises(DatasetError, match="data set is of robot 'panda', not 'z1'"):
        estimate_sensor_delay(delayed, RobotModel.from_name("z1"))
    short = _data(panda, n_samples=3, n_trajectories=2)  # 2 samples per trajectory stay inside: 28 equations
    with pytest.raises(DatasetError, match="too few"):
        estimate_sensor_delay(short, panda, max_delay=0.02)


@pytest.mark.parametrize("delay, match", [(float("inf"), "delay must be a finite number"),
                                          (None, "delay must be a finite number"),
                                          (100.0, "leaves no sample")])
def test_advance_refuses_bad_delays(delayed, delay, match):
    with pytest.raises(DatasetError, match=match):
        advance_states(delayed, delay)


def test_advance_refuses_more_coordinates_than_velocities(delayed):
    with pytest.raises(DatasetError, match="one position coordinate per joint velocity.*nq=7, nv=7"):
        advance_states(delayed, 0.005, floating_base=True)
