"""The nominal rigid-body model under the common model contract."""

import numpy as np
import pytest

from hybrid_felan.data import CONTACT_FREE_KEY, TrajectoryDataset
from hybrid_felan.errors import ConfigError
from hybrid_felan.models import NominalModel, NominalSettings, load
from hybrid_felan.sim.true_robot import PerturbationBounds, make_true_robot


def _data(true, rng, n=200):
    cad = true.cad
    q = cad.random_configurations(n, rng)
    v, a = rng.uniform(-2, 2, (n, cad.nv)), rng.standard_normal((n, cad.nv))
    tau = true.generalized_forces(q, v, a)
    return TrajectoryDataset(t=0.01 * np.arange(n), q=q, v=v, a=a, tau=tau, robot=true.robot.name,
                             trajectory=np.zeros(n, dtype=int), metadata={CONTACT_FREE_KEY: True})


def test_nominal_decomposition_matches_true_robot(robots, rng):
    cad = robots["b1_z1"]
    true = make_true_robot(cad, seed=0, bounds=PerturbationBounds(0, 0, 0), coulomb=0.4, viscous=0.1)
    model = NominalModel(cad, NominalSettings(coulomb=tuple(true.coulomb), viscous=tuple(true.viscous)))
    model.fit(_data(true, rng, 20))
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


def test_fit_friction_recovers_the_true_coefficients(robots, rng):
    cad = robots["panda"]
    coulomb, viscous = np.linspace(0.5, 0.1, 7), np.linspace(0.2, 0.02, 7)
    true = make_true_robot(cad, seed=0, bounds=PerturbationBounds(0, 0, 0), coulomb=coulomb, viscous=viscous)
    model = NominalModel(cad, NominalSettings(fit_friction=True)).fit(_data(true, rng))
    np.testing.assert_allclose(model.coulomb_, coulomb, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(model.viscous_, viscous, rtol=1e-8, atol=1e-10)


def test_identified_robot_round_trips_through_save_and_load(robots, rng, tmp_path):
    """A nominal model of a robot whose parameters differ from its URDF (identified, perturbed) keeps them."""
    true = make_true_robot(robots["panda"], seed=3, armature=0.02, coulomb=0.3)
    model = NominalModel(true.robot, NominalSettings(coulomb=(0.3,))).fit(_data(true, rng, 10))
    back = load(model.save(tmp_path / "nominal"))
    assert not (tmp_path / "nominal" / "weights.pt").exists()
    np.testing.assert_array_equal(back.robot.inertial_parameters(), true.robot.inertial_parameters())
    np.testing.assert_array_equal(back.robot.armature, true.robot.armature)
    d = _data(true, rng, 8)
    np.testing.assert_array_equal(back.predict(d.q, d.v, d.a), model.predict(d.q, d.v, d.a))
    np.testing.assert_allclose(back.predict(d.q, d.v, d.a), d.tau, atol=1e-9)


def test_settings_are_checked(robots):
    with pytest.raises(ConfigError, match="coulomb must be a list of finite values >= 0"):
        NominalSettings(coulomb=(-1.0,))
    with pytest.raises(ConfigError, match="has 3 values; robot panda has 7 actuated joints"):
        NominalModel(robots["panda"], NominalSettings(viscous=(0.1, 0.2, 0.3)))
    with pytest.raises(ConfigError, match="does not train"):
        NominalModel(robots["panda"], training=object())
    assert NominalSettings.from_dict({"coulomb": [0.1, 0.2]}).coulomb == (0.1, 0.2)
