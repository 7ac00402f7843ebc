"""The shared Lagrangian pieces against Pinocchio and finite differences."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch

from hybrid_felan.conventions import GRAVITY
from hybrid_felan.errors import ConfigError
from hybrid_felan.models.lagrangian import (
    MLP, base_bias_force, gravity_in_base, seeded_generator, skew, spatial_inertia, tril_from_vector,
)


def _fd_mass_matrix_terms(robot, q, v, eps=1e-6):
    """Ḣν and ½∂(νᵀHν)/∂q_joints of Pinocchio's CRBA by central differences."""
    nj = robot.nv - 6

    def H(qj):
        qq = q.copy()
        qq[7:] = qj
        return robot.mass_matrix(qq)

    qj, vj = q[7:], v[6:]
    Hdot = (H(qj + eps * vj) - H(qj - eps * vj)) / (2 * eps)
    dK = np.empty(nj)
    for i in range(nj):
        e = np.zeros(nj)
        e[i] = eps
        dK[i] = 0.5 * (v @ H(qj + e) @ v - v @ H(qj - e) @ v) / (2 * eps)
    return Hdot @ v, dK


@pytest.mark.parametrize("name", ["b1_z1", "anymal_kinova"])
def test_floating_base_equation_of_motion_matches_pinocchio(robots, rng, name):
    """C(q,ν)ν = Ḣν − ½∂(νᵀHν)/∂q + [V ×* (Hν)_B; 0]: the form the torch models implement."""
    robot = robots[name]
    q = robot.random_configurations(1, rng)[0]
    v = rng.standard_normal(robot.nv)
    Hv_dot, dK = _fd_mass_matrix_terms(robot, q, v)
    H = robot.mass_matrix(q)
    bias = base_bias_force(torch.as_tensor(v[:6]), torch.as_tensor((H @ v)[:6])).numpy()
    cor = Hv_dot.copy()
    cor[6:] -= dK
    cor[:6] += bias
    truth = robot.nonlinear_effects(q, v) - robot.gravity(q)
    np.testing.assert_allclose(cor, truth, atol=1e-6 * (1 + np.abs(truth).max()))


def test_gravity_in_base_and_spatial_inertia_match_pinocchio(robots, rng):
    robot = robots["b1_z1"]
    q = robot.random_configurations(5, rng)
    gb = gravity_in_base(torch.as_tensor(q[:, 3:7]), GRAVITY).numpy()
    for i in range(5):
        R = pin.Quaternion(q[i, 6], q[i, 3], q[i, 4], q[i, 5]).toRotationMatrix()
        np.testing.assert_allclose(gb[i], R.T @ GRAVITY, atol=1e-12)
    # the base block of Pinocchio's H is the composite spatial inertia of the chain sums (eq. 7-10)
    ci = robot.chain_inertia(q[0])
    m = sum(float(c.mass) for c in ci.values())
    h = sum(c.first_moment for c in ci.values())
    inertia = sum(c.rotational_inertia for c in ci.values())
    M = spatial_inertia(torch.tensor(m), torch.as_tensor(h), torch.as_tensor(inertia)).numpy()
    np.testing.assert_allclose(M, robot.mass_matrix(q[0])[:6, :6], atol=1e-12)
    x, y = rng.standard_normal(3), rng.standard_normal(3)
    np.testing.assert_allclose(skew(torch.as_tensor(x)).numpy() @ y, np.cross(x, y), atol=1e-15)


def test_tril_layout_is_diagonal_then_rows():
    n = 4
    x = torch.arange(1.0, 11.0, dtype=torch.float64)
    L = tril_from_vector(x, n).numpy()
    expected = np.zeros((n, n))
    expected[np.diag_indices(n)] = [1, 2, 3, 4]
    expected[np.tril_indices(n, -1)] = [5, 6, 7, 8, 9, 10]
    np.testing.assert_array_equal(L, expected)
    Ls = tril_from_vector(torch.full((10,), -50.0, dtype=torch.float64), n, diag=torch.nn.functional.softplus,
                          eps=1e-3)
    assert (torch.diagonal(Ls) >= 1e-3).all()


def test_mlp_same_seed_same_weights():
    make = lambda s: MLP(3, 5, width=8, depth=2, activation="tanh", generator=seeded_generator(s))  # noqa: E731
    a, b, c = make(7), make(7), make(8)
    for pa, pb, pc in zip(a.parameters(), b.parameters(), c.parameters()):
        assert torch.equal(pa, pb)
    assert any(not torch.equal(pa, pc) for pa, pc in zip(a.parameters(), c.parameters()) if pa.abs().sum() > 0)
    with pytest.raises(ConfigError, match="valid activations"):
        MLP(3, 5, width=8, depth=2, activation="swish!", generator=seeded_generator(0))
