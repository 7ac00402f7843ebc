"""The seed's DNN baseline (``hybrid_felan.models.dnn``): it learns a 2-link arm's torques, its decomposition is
the zeroed-input one, it trains through the project's loop, and bad settings are refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hybrid_felan.errors import ConfigError
from hybrid_felan.models import DNN, DNNSettings
from hybrid_felan.models.training import TrainingConfig

from _model_data import one_torch_thread, random_state_dataset  # noqa: F401  (autouse fixture)


def test_dnn_learns_and_decomposes_by_zeroed_inputs(panda):
    rng = np.random.default_rng(0)
    train, test = random_state_dataset(panda, 600, rng), random_state_dataset(panda, 200, rng)
    model = DNN(panda, DNNSettings(width=64), training=TrainingConfig(epochs=60, batch_size=64, lr=3e-3, seed=0))
    model.fit(train)
    pred = model.predict(test.q, test.v, test.a)
    nmse = ((pred - test.tau) ** 2).mean(0) / test.tau.var(0)
    fit = ((model.predict(train.q, train.v, train.a) - train.tau) ** 2).mean(0) / train.tau.var(0)
    # 600 random 7-DOF states generalise poorly (the seed's point about the DNN): measured test 0.81, train below
    assert nmse.mean() < 0.95 and fit.mean() < nmse.mean(), (nmse, fit)
    assert model.history_.epochs_run == 60
    d = model.decompose(test.q, test.v, test.a)
    zero = np.zeros_like(test.v)
    np.testing.assert_allclose(d.gravity, model.predict(test.q, zero, zero), rtol=0, atol=1e-12)
    np.testing.assert_allclose(d.inertial + d.gravity, model.predict(test.q, zero, test.a), rtol=0, atol=1e-12)
    np.testing.assert_allclose(d.total, pred, rtol=0, atol=1e-12)
    assert np.abs(d.friction).max() == 0.0
    # the gravity term learned unsupervised, against Pinocchio's
    g = panda.gravity(test.q)
    assert ((d.gravity - g) ** 2).mean() < ((g - g.mean(0)) ** 2).mean()


def test_dnn_settings_are_checked(panda, b1):
    with pytest.raises(ConfigError, match="DNNSettings.activation must be one of .*sigmoid, got .gelu."):
        DNNSettings(activation="gelu")
    with pytest.raises(ConfigError, match="DNNSettings.width must be an integer >= 1"):
        DNNSettings(width=0)
    with pytest.raises(ConfigError, match="needs a fixed-base robot with nq == nv, got b1"):
        DNN(b1)
    assert DNN(panda)._build_module().net.activation == "sigmoid"


def test_robot_free_dnn_fits_sarcos_and_round_trips(tmp_path):
    """A black box on data without a URDF: ``n_dof`` instead of a robot, the data's tau as the target."""
    from hybrid_felan.data import load_sarcos
    from hybrid_felan.models.loader import load
    data = load_sarcos(Path(__file__).resolve().parents[2] / "shared" / "data" / "sarcos").select(np.arange(400))
    model = DNN(None, DNNSettings(n_dof=7, width=32), training=TrainingConfig(epochs=200, lr=3e-3)).fit(data)
    pred = model.predict(data.q, data.v, data.a)
    nmse = np.mean((pred - data.tau) ** 2, 0) / np.var(data.tau, 0)
    assert nmse.mean() < 0.5  # fits its training data better than the mean (measured 0.08)
    np.testing.assert_array_equal(load(model.save(tmp_path / "m")).predict(data.q, data.v, data.a), pred)


def test_robot_free_dnn_bad_sizes_name_the_field(panda):
    with pytest.raises(ConfigError, match="needs a robot or DNNSettings.n_dof"):
        DNN(None)
    with pytest.raises(ConfigError, match="n_dof must be None or an integer >= 1, got 0"):
        DNNSettings(n_dof=0)
    with pytest.raises(ConfigError, match=r"n_dof=3 contradicts robot panda \(nv=7\)"):
        DNN(panda, DNNSettings(n_dof=3))
