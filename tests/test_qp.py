"""The proxsuite back-end: analytic solutions, status mapping, the retry, the iteration limit, reuse."""

from __future__ import annotations

import numpy as np
import pytest

from hybrid_felan.errors import ConfigError
from hybrid_felan.qp import QP_STATUSES, DenseQP, QPError, QPResult, QPSettings, solve_qp

C_TARGET = np.array([1.0, 2.0, 3.0])


def _projection_problem():
    """min ½‖x − c‖² s.t. Σx = 3, x1 − x0 ≤ 0.5, x2 ≤ 1.5 (box); all three active at the optimum.

    KKT by hand: x = (0.5, 1, 1.5), y = 0.75 (equality), z = 0.25 (inequality), z_box = (0, 0, 0.75).
    """
    return dict(H=np.eye(3), g=-C_TARGET, A=np.ones((1, 3)), b=np.array([3.0]), C=np.array([[-1.0, 1.0, 0.0]]),
                u=np.array([0.5]), l_box=np.full(3, -np.inf), u_box=np.array([np.inf, np.inf, 1.5]))


def test_equality_inequality_and_box_constraints_analytic():
    res = solve_qp(**_projection_problem())
    assert isinstance(res, QPResult) and res.status == "solved" and res.converged and not res.retried
    np.testing.assert_allclose(res.x, [0.5, 1.0, 1.5], atol=1e-8)
    np.testing.assert_allclose(res.y, [0.75], atol=1e-8)
    np.testing.assert_allclose(res.z, [0.25, 0.0, 0.0, 0.75], atol=1e-8)  # inequality rows, then the box
    assert res.iterations > 0 and res.primal_residual <= 1e-8 and res.dual_residual <= 1e-8 and res.solve_time > 0


def test_lower_bound_active_gives_a_negative_multiplier():
    # min ½x² s.t. 1 ≤ x ≤ 2: x = 1 with multiplier −1 (lower side)
    res = solve_qp(np.eye(1), None, C=np.eye(1), l=[1.0], u=[2.0])
    np.testing.assert_allclose(res.x, [1.0], atol=1e-9)
    np.testing.assert_allclose(res.z, [-1.0], atol=1e-8)


def test_infeasible_problem_is_retried_once_and_reported():
    # x0 ≤ 0.2 and x0 ≥ 0.5
    res = solve_qp(np.eye(2), -np.ones(2), C=np.array([[1.0, 0.0], [-1.0, 0.0]]), u=[0.2, -0.5])
    assert res.status == "primal_infeasible" and res.infeasible and not res.converged and res.retried
    no_retry = solve_qp(np.eye(2), -np.ones(2), C=np.array([[1.0, 0.0], [-1.0, 0.0]]), u=[0.2, -0.5],
                        settings=QPSettings(retry_infeasible=False))
    assert no_retry.status == "primal_infeasible" and not no_retry.retried
    assert res.iterations > no_retry.iterations  # both attempts counted


def test_iteration_limit_is_not_converged():
    limited = QPSettings(max_iter=1, max_iter_in=1, initial_guess="none")
    res = solve_qp(**_projection_problem(), settings=limited)
    assert res.status == "max_iter_reached" and not res.converged and not res.retried
    assert res.status in QP_STATUSES


def test_reused_solver_warm_starts_to_the_cold_answers():
    qp = DenseQP(3, 1, 1, box=True)
    problem = _projection_problem()
    warm_iterations = cold_iterations = 0
    for k, shift in enumerate((0.0, 0.3, -0.2, 0.5)):
        p = dict(problem, g=-(C_TARGET + shift))
        warm = qp.solve(**p)
        cold = solve_qp(**p)
        assert warm.converged and cold.converged
        # converged means residuals within eps_abs; the proximal method leaves x within ~1e-7 of the optimum
        np.testing.assert_allclose(warm.x, cold.x, atol=1e-6)
        np.testing.assert_allclose(warm.y, 0.75 + shift, atol=1e-6)  # the shift along (1,1,1) moves only y
        if k:
            warm_iterations, cold_iterations = warm_iterations + warm.iterations, cold_iterations + cold.iterations
    assert warm_iterations < cold_iterations


@pytest.mark.parametrize("kwargs, message", [
    (dict(H=np.eye(2)), r"H must have shape \(3, 3\)"),
    (dict(H=np.eye(3), A=np.ones((1, 3)), b=[1.0], l_box=np.zeros(3)), "box=False"),
    (dict(H=np.eye(3), A=np.ones((1, 3)), b=[1.0], C=np.ones((1, 3))), "n_in=0"),
    (dict(H=np.eye(3)), "give A and b"),
    (dict(H=np.full((3, 3), np.nan), A=np.ones((1, 3)), b=[1.0]), "H has non-finite"),
])
def test_malformed_problems_raise_naming_the_array(kwargs, message):
    with pytest.raises(QPError, match=message):
        DenseQP(3, 1, 0).solve(**kwargs)


def test_bounds_of_the_wrong_length_are_refused():
    with pytest.raises(QPError, match=r"u must have shape \(2,\)"):
        DenseQP(3, 0, 2).solve(np.eye(3), C=np.ones((2, 3)), u=[1.0, 2.0, 3.0])
    res = DenseQP(3, 0, 2).solve(np.eye(3), -np.ones(3), C=np.eye(3)[:2], u=0.5)  # a scalar bounds every row
    np.testing.assert_allclose(res.x, [0.5, 0.5, 1.0], atol=1e-8)


def test_settings_round_trip_and_validation():
    s = QPSettings(eps_abs=1e-7, max_iter=50)
    assert QPSettings.from_dict(s.to_dict()) == s
    with pytest.raises(ConfigError, match="unknown keys"):
        QPSettings.from_dict({"max_iterations": 3})
    with pytest.raises(ConfigError, match="max_iter_in"):
        QPSettings(max_iter_in=0)
    with pytest.raises(ConfigError, match="initial_guess"):
        QPSettings(initial_guess="warm")


def test_identification_stopped_at_its_iteration_limit_is_not_certified(rng):
    """Calibration's solver carries the QP's convergence into its certificate."""
    from hybrid_felan.calibration.solver import Block, ConsistentLeastSquares, SolverSettings
    from hybrid_felan.conventions import parameters_from_mass_com_inertia

    centre = parameters_from_mass_com_inertia(1.0, np.zeros(3), 0.01 * np.eye(3))
    a = rng.standard_normal((60, 10))
    b = a @ (centre + 0.01 * rng.standard_normal(10))
    block = Block("body", np.arange(10), (), centre)
    args = (a.T @ a, a.T @ b, float(b @ b), centre, [block])
    _, cert = ConsistentLeastSquares(*args).solve()
    assert cert.converged and cert.certified and cert.to_dict()["certified"]
    _, cert = ConsistentLeastSquares(*args, settings=SolverSettings(max_iter=1, max_iter_in=1)).solve()
    assert not cert.converged and not cert.certified and "max_iter_reached" in cert.status
