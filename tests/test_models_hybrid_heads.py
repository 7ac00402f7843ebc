"""The hybrid's per-joint heads inside the model: export equality, settings, and learning an out-of-class truth."""

import dataclasses

import numpy as np
import pytest
import torch

from hybrid_felan.errors import ConfigError
from hybrid_felan.models import HybridModel, HybridSettings
from hybrid_felan.models.hybrid import HybridNetwork
from hybrid_felan.models.training import TrainingConfig
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.joint_effects import JointEffects

from _model_data import one_torch_thread, random_state_dataset  # noqa: F401  (autouse fixture)

HEADS = ("potential", "offset", "position_friction")


@pytest.fixture(scope="module")
def panda():
    return RobotModel.from_name("panda")


def _fitted(robot, data, **settings):
    s = HybridSettings(**{"residual": False, "friction": True, "armature": False, "com_lo": None, "com_hi": None,
                          "lm_iterations": 15, **settings})
    return HybridModel(robot, s, training=TrainingConfig(epochs=1, batch_size=256, val_fraction=0.0,
                                                         progress=False)).fit(data)


def _out_of_class(robot, n, seed, effects):
    """Random states of the CAD robot plus the joint effects' torques (an independent truth)."""
    data = random_state_dataset(robot, n, np.random.default_rng(seed), v_scale=0.5)
    fx = effects.bind(robot.n_actuated)
    tau = data.tau + fx.torque(data.q, data.v)
    return dataclasses.replace(data, tau=tau), fx


def test_exported_evaluator_equals_the_torch_model_with_heads(panda):
    """Random head coefficients: every term of the NumPy evaluator equals the torch model's to 1e-12."""
    data, _ = _out_of_class(panda, 64, 0, JointEffects())
    model = _fitted(panda, data, joint_heads=HEADS, lm_iterations=1, select_terms=False)
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in model.module_.part("panda").heads.parameters():
            p.copy_(0.5 * torch.randn(p.shape, generator=gen, dtype=torch.float64))
    ev = model.export()
    d_model, d_ev = model.decompose(data.q, data.v, data.a), ev.decompose(data.q, data.v, data.a)
    for name in ("inertial", "coriolis", "gravity", "friction"):
        np.testing.assert_allclose(getattr(d_ev, name), getattr(d_model, name), rtol=0, atol=1e-12, err_msg=name)
    assert np.abs(d_model.gravity - panda.gravity(data.q)).max() > 0.1  # the heads are in the gravity term
    np.testing.assert_allclose(ev.gravity(data.q[:3]), model.gravity(data.q[:3]), rtol=0, atol=1e-12)
    H, nle = ev.evaluate(data.q[0], data.v[0])
    np.testing.assert_allclose(nle, model.nonlinear_effects(data.q[:1], data.v[:1])[0], atol=1e-12)


def test_saved_evaluator_keeps_the_heads(panda, tmp_path):
    data, _ = _out_of_class(panda, 64, 1, JointEffects(spring=2.0, cable=0.5))
    ev = _fitted(panda, data, joint_heads=("potential",), lm_iterations=3).export()
    path = ev.save(tmp_path / "hybrid.npz")
    back = type(ev).load(path)
    np.testing.assert_allclose(back.inverse_dynamics(data.q, data.v, data.a), ev.inverse_dynamics(data.q, data.v,
                                                                                                 data.a), atol=1e-12)
    assert back.heads.keys() == ev.heads.keys() == {"spring", "potential"}


def test_heads_learn_an_out_of_class_spring_and_cable_on_unseen_states(panda):
    """A truth with joint springs, a cable torque and position-dependent friction (outside the rigid-body class): the
    warm start with the heads on fits it; on unseen states the mean nMSE falls from 0.33 (heads off, the rigid part
    alone) to 4e-7 (measured: 0.794 and 3.96e-7) — required: below 1e-3 and below a tenth of the heads-off model's."""
    effects = JointEffects(spring=3.0, spring_rest=0.2, cable=1.0, cable_harmonics=2, position_friction=0.4, seed=2)
    train, _ = _out_of_class(panda, 1500, 10, effects)
    test, _ = _out_of_class(panda, 500, 11, effects)

    def nmse(model):
        err = model.predict(test.q, test.v, test.a) - test.tau
        return float(np.mean(np.mean(err ** 2, 0) / np.var(test.tau, 0)))

    off = nmse(_fitted(panda, train))
    on_model = _fitted(panda, train, joint_heads=HEADS, head_harmonics=3, head_prior=1e-6)
    on = nmse(on_model)
    print(f"nMSE heads off {off:.3g}, on {on:.3g}")
    assert on < 1e-3 and on < 0.1 * off
    masses = on_model.corrected_robot().inertial_parameters()[:, 0]
    np.testing.assert_allclose(masses, panda.inertial_parameters()[:, 0], rtol=0.05)  # the bodies stayed CAD


@pytest.mark.parametrize("kwargs, match", [
    ({"joint_heads": ("gravity",)}, r"unknown heads \['gravity'\]"),
    ({"joint_heads": "potential"}, "'joint_heads' must be a list of head names"),
    ({"head_harmonics": 0}, "'head_harmonics' must be an integer >= 1"),
    ({"head_prior": -1.0}, "'head_prior' must be a number >= 0"),
])
def test_bad_head_settings(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        HybridSettings(**kwargs)


def test_settings_round_trip_and_module_without_heads(panda):
    s = HybridSettings(joint_heads=["potential", "offset"], head_harmonics=2)
    assert HybridSettings.from_dict(s.to_dict()) == s and s.joint_heads == ("potential", "offset")
    net = HybridNetwork([panda], HybridSettings(residual=False, com_lo=None, com_hi=None))
    assert net.rigid_correction().heads == {"panda": None}


def test_validation_keeps_the_head_the_truth_needs_and_drops_a_residual_that_does_not_help(panda, tmp_path):
    """Spring truth, 4 trajectories (one held out by default): the potential head lowers the held-out loss and is
    kept; untrained residual networks (large random output layer, no epoch) only add error and are switched off
    exactly, and the rigid part and the head are fitted again without them — the exported evaluator then has no
    network, and the choice survives save / load."""
    effects = JointEffects(spring=3.0, cable=0.5, seed=1)
    train, _ = _out_of_class(panda, 800, 20, effects)
    model = _fitted(panda, train, residual=True, residual_scale=2.0, joint_heads=("potential",))
    sel = model.selection_
    assert sel["selected"] and sel["validation_samples"] == 200  # one of the four trajectories
    assert sel["terms"]["potential"]["kept"] and not sel["terms"]["residual"]["kept"], sel
    assert sel["terms"]["residual"]["validation_loss_without"] < sel["validation_loss"]
    assert sel["terms"]["potential"]["validation_loss_without"] > 10 * sel["validation_loss_refit"]
    assert "without residual" in sel["refit"]
    assert model.kept_terms() == ("potential",)
    ev = model.export()
    assert not ev.has_residual and set(ev.heads) == {"spring", "potential"}
    np.testing.assert_allclose(ev.inverse_dynamics(train.q, train.v, train.a),
                               model.predict(train.q, train.v, train.a), rtol=0, atol=1e-9)
    from hybrid_felan.models import load

    back = load(model.save(tmp_path / "m"))
    assert back.selection_ == sel and back.kept_terms() == ("potential",)


def test_one_trajectory_holds_nothing_out_and_says_so(panda):
    """One trajectory (or fewer than four at the default quarter): nothing held out, nothing selected, all kept."""
    data, _ = _out_of_class(panda, 64, 3, JointEffects())
    data = dataclasses.replace(data, trajectory=np.zeros(len(data), dtype=int), t=0.01 * np.arange(len(data)))
    model = _fitted(panda, data, joint_heads=("offset",), lm_iterations=2)
    assert not model.selection_["selected"] and "fewer than 1 / holdout_fraction" in model.selection_["reason"]
    assert model.kept_terms() == ("offset",)


def test_residual_prior_is_the_mean_squared_output_layer_weight(panda):
    """``residual_prior·mean(W_out², b_out²)`` over the chain networks' output layers enters the loss (a prior toward
    ΔH = 0); 0 leaves the loss as it was."""
    data, _ = _out_of_class(panda, 32, 4, JointEffects())
    plain = _fitted(panda, data, residual=True, lm_iterations=1, select_terms=False, holdout_fraction=0.0)
    prior = HybridModel(panda, plain.settings.replace(residual_prior=5.0), training=plain.training).fit(data)
    batch = plain.tensors(data)
    prior.module_.load_state_dict(plain.module_.state_dict())
    l0, _ = plain.module_.loss(batch)
    l1, logs = prior.module_.loss(batch)
    out = plain.module_.nets["arm"].layers[-1]
    mean_sq = float(torch.cat([out.weight.reshape(-1), out.bias]).detach().pow(2).mean())
    assert mean_sq > 0 and logs["residual_prior"] == pytest.approx(mean_sq, rel=1e-12)
    assert float(l1 - l0) == pytest.approx(5.0 * mean_sq, rel=1e-9)
