"""The inertial-parameter conventions, pinned against Pinocchio."""

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan import conventions as cv


def test_parameter_order_matches_pinocchio(rng):
    for _ in range(20):
        inertia = pin.Inertia.Random()
        pi = inertia.toDynamicParameters()
        mass, com, inertia_c = cv.mass_com_inertia_from_parameters(pi)
        assert np.isclose(mass, inertia.mass)
        np.testing.assert_allclose(com, inertia.lever, atol=1e-12)
        np.testing.assert_allclose(inertia_c, inertia.inertia, atol=1e-12)
        np.testing.assert_allclose(cv.parameters_from_mass_com_inertia(mass, com, inertia_c), pi, atol=1e-12)
        # Iyy before Ixz: the rotational inertia about the body origin
        origin = inertia.matrix()[3:, 3:]
        np.testing.assert_allclose(cv.rotational_inertia_matrix(pi), origin, atol=1e-12)


def test_pseudo_inertia_matches_pinocchio_and_inverts():
    for _ in range(20):
        inertia = pin.Inertia.Random()
        pi = inertia.toDynamicParameters()
        pseudo = cv.pseudo_inertia(pi)
        np.testing.assert_allclose(pseudo, pin.PseudoInertia.FromInertia(inertia).toMatrix(), atol=1e-12)
        np.testing.assert_allclose(cv.pseudo_inertia_to_parameters(pseudo), pi, atol=1e-12)


def test_consistency_check_analytic_cases():
    # a solid box of 2 kg, sides 0.1 0.2 0.3 m, centred at the origin: consistent
    a, b, c = 0.1, 0.2, 0.3
    inertia = 2.0 / 12 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
    assert cv.is_physically_consistent(cv.parameters_from_mass_com_inertia(2.0, np.zeros(3), inertia))
    # violates the triangle inequality: Izz > Ixx + Iyy
    bad = cv.parameters_from_mass_com_inertia(2.0, np.zeros(3), np.diag([0.01, 0.01, 0.05]))
    assert not cv.is_physically_consistent(bad)
    # negative mass
    assert not cv.is_physically_consistent(np.r_[-1.0, np.zeros(3), 1.0, 0, 1.0, 0, 0, 1.0])


def test_gravity_matches_pinocchio_default():
    np.testing.assert_array_equal(pin.Model().gravity.linear, cv.GRAVITY)


def _consistent_parameters(rng, n):
    """(n, 10) strictly consistent parameters: Pinocchio's log-Cholesky map of random θ."""
    thetas = 0.5 * rng.standard_normal((n, 10))
    return thetas, np.array([pin.LogCholeskyParameters(t).toDynamicParameters() for t in thetas])


def test_log_cholesky_round_trip_matches_pinocchio(rng):
    thetas, pis = _consistent_parameters(rng, 12)
    np.testing.assert_allclose(cv.parameters_from_log_cholesky(thetas), pis, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cv.log_cholesky_from_parameters(pis), thetas, rtol=0, atol=1e-10)
    for theta, pi in zip(thetas, pis):  # single samples too, and the pseudo-inertia against Pinocchio's
        np.testing.assert_allclose(cv.log_cholesky_from_parameters(pi), theta, rtol=0, atol=1e-10)
        lc = pin.LogCholeskyParameters(theta)
        np.testing.assert_allclose(cv.pseudo_inertia(pi), lc.toPseudoInertia().toMatrix(), atol=1e-12)


def test_log_cholesky_jacobian_matches_finite_differences(rng):
    theta = 0.5 * rng.standard_normal(10)
    jac = cv.log_cholesky_jacobian(theta)
    step = 1e-6
    numeric = np.column_stack([
        (cv.parameters_from_log_cholesky(theta + step * e) - cv.parameters_from_log_cholesky(theta - step * e))
        / (2 * step) for e in np.eye(10)])
    np.testing.assert_allclose(jac, numeric, rtol=1e-6, atol=1e-8)


def test_log_cholesky_refuses_an_inconsistent_body():
    bad = cv.parameters_from_mass_com_inertia(2.0, np.zeros(3), np.diag([0.01, 0.01, 0.05]))
    with pytest.raises(ValueError, match="not positive definite"):
        cv.log_cholesky_from_parameters(bad)


def test_pseudo_inertia_torch_twin_matches_numpy(rng):
    torch = pytest.importorskip("torch")
    from hybrid_felan.models.hybrid import parameters_from_pseudo_inertia

    _, pis = _consistent_parameters(rng, 8)
    pseudo = cv.pseudo_inertia(pis)
    twin = parameters_from_pseudo_inertia(torch.as_tensor(pseudo)).numpy()
    np.testing.assert_allclose(twin, cv.pseudo_inertia_to_parameters(pseudo), rtol=0, atol=1e-13)
    np.testing.assert_allclose(twin, pis, rtol=0, atol=1e-12)


def test_inv_softplus_inverts_softplus():
    x = np.array([1e-6, 1e-3, 0.3, 1.0, 20.0, 800.0])
    y = cv.inv_softplus(x)
    np.testing.assert_allclose(np.logaddexp(0.0, y), x, rtol=1e-12)  # softplus(y) = log(1 + e^y)
    assert isinstance(cv.inv_softplus(0.3), float) and np.isclose(cv.inv_softplus(0.3), np.log(np.expm1(0.3)))
    assert cv.inv_softplus(800.0) == 800.0  # no overflow where log(expm1(x)) would give inf
    with pytest.raises(ValueError, match="x > 0"):
        cv.inv_softplus(0.0)


def test_friction_law_analytic_and_torch_twin(rng):
    torch = pytest.importorskip("torch")
    from hybrid_felan.models.lagrangian import friction_torch

    coulomb, viscous = np.array([0.3, 0.0, 1.2]), np.array([0.05, 0.2, 0.0])
    v = rng.standard_normal((40, 3))
    # analytic: far from zero the Coulomb part is ±f_c; at zero the law is zero
    np.testing.assert_allclose(cv.friction_torque(np.array([[5.0, -5.0, 5.0]]), coulomb, viscous),
                               [[0.3 + 0.25, -1.0, 1.2]], atol=1e-12)
    np.testing.assert_array_equal(cv.friction_torque(np.zeros(3), coulomb, viscous), np.zeros(3))
    np.testing.assert_allclose(cv.friction_torque(np.array([cv.COULOMB_VELOCITY_SCALE] * 3), coulomb, 0 * viscous),
                               np.tanh(1.0) * coulomb, atol=1e-15)
    twin = friction_torch(torch.as_tensor(v), torch.as_tensor(coulomb), torch.as_tensor(viscous)).numpy()
    np.testing.assert_allclose(twin, cv.friction_torque(v, coulomb, viscous), rtol=0, atol=1e-15)
