"""The nominal rigid-body model under the common model contract."""

import numpy as np

from hybrid_felan.models import NominalModel
from hybrid_felan.robots import PerturbationBounds, make_true_robot


def test_nominal_decomposition_matches_true_robot(robots, rng):
    cad = robots["b1_z1"]
    true = make_true_robot(cad, seed=0, bounds=PerturbationBounds(0, 0, 0), coulomb=0.4, viscous=0.1)
    model = NominalModel(cad, coulomb=true.coulomb, viscous=true.viscous)
    q = cad.random_configurations(6, rng)
    v, a = rng.standard_normal((6, cad.nv)), rng.standard_normal((6, cad.nv))
    parts = model.decompose(q, v, a)
    np.testing.assert_allclose(parts.total, true.generalized_forces(q, v, a), atol=1e-9)
    np.testing.assert_allclose(parts.inertial, np.einsum("nij,nj->ni", cad.mass_matrix(q), a), atol=1e-9)
    np.testing.assert_allclose(parts.coriolis, np.einsum("nij,nj->ni", cad.coriolis_matrix(q, v), v), atol=1e-9)
    np.testing.assert_allclose(parts.gravity, cad.gravity(q), atol=1e-12)
    np.testing.assert_array_equal(parts.friction[:, :6], 0.0)
    np.testing.assert_allclose(model.predict(q, v, a), parts.total)
    assert model.mass_matrix(q).shape == (6, 24, 24)
    assert set(model.chain_inertia(q)) == {"base", "FL", "FR", "RL", "RR", "arm"}
