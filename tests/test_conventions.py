"""The inertial-parameter conventions, pinned against Pinocchio."""

import numpy as np
import pinocchio as pin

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
