"""One contract for every model family (``hybrid_felan.models.base``), checked family by family.

Each family is built by a factory on a tiny data set (a few hundred samples, two epochs) and must: refuse to
predict before ``fit``; return itself from ``fit``; predict and decompose one sample and a batch, the terms
summing to the prediction; meet ``Dynamics`` (itself or through ``for_robot``); report composite inertias as
``dict[str, ChainInertia]``; save and load back (``hybrid_felan.models.load``) to identical predictions;
refit from scratch to the same weights; export a NumPy evaluator equal to it; reject unknown settings keys.
A family joins the suite by adding one entry to ``FAMILIES``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import pytest
import torch

import hybrid_felan.models as models
from hybrid_felan.config import Config
from hybrid_felan.data import DatasetCollection
from hybrid_felan.dynamics import is_dynamics
from hybrid_felan.errors import ConfigError, NotFittedError
from hybrid_felan.models.training import TrainingConfig
from hybrid_felan.robots import ChainInertia

from _model_data import one_torch_thread, random_state_dataset  # noqa: F401  (autouse fixture)

TRAINING = TrainingConfig(epochs=2, batch_size=64, lr=1e-3, seed=0)


@dataclass
class Case:
    """A family on its tiny data set: ``make(settings=None, warm_start=False)`` builds an unfitted model."""

    family: str
    make: Callable
    data: object
    robot: str  # the robot whose view the checks use
    chains: set  # the keys of chain_inertia
    linear_in_a: bool = True  # H(q) a is the inertial term (False for the black boxes: H e_k = m(q, e_k))
    export_atol: float = 1e-12  # evaluator vs model, N·m


def _friction(v):
    return 0.3 * np.tanh(v / 1e-2) + 0.1 * v


def _nominal(robots, rng):
    b1 = robots["b1"]
    data = random_state_dataset(b1, 200, rng, friction=_friction)
    make = lambda settings=None, warm_start=False: models.NominalModel(  # noqa: E731
        b1, settings or models.NominalSettings(fit_friction=True), warm_start=warm_start)
    return Case("nominal", make, data, "b1", {"base", "FL", "FR", "RL", "RR"})


def _delan(robots, rng):
    panda = robots["panda"]
    data = random_state_dataset(panda, 300, rng)
    make = lambda settings=None, warm_start=False: models.DeLaN(  # noqa: E731
        panda, settings or models.DeLaNSettings(width=16, depth=2, friction=True, seed=3), training=TRAINING,
        warm_start=warm_start)
    return Case("delan", make, data, "panda", set())


def _felan(robots, rng):
    b1 = robots["b1"]
    data = random_state_dataset(b1, 200, rng)
    make = lambda settings=None, warm_start=False: models.FeLaN(  # noqa: E731
        b1, settings or models.FeLaNSettings(width=8, total_mass_guess=b1.total_mass, seed=1), training=TRAINING,
        warm_start=warm_start)
    return Case("felan", make, data, "b1", {"total"})


def _modular_felan(robots, rng):
    b1, b1_z1 = robots["b1"], robots["b1_z1"]
    data = DatasetCollection((random_state_dataset(b1, 128, rng), random_state_dataset(b1_z1, 128, rng)))
    make = lambda settings=None, warm_start=False: models.ModularFeLaN(  # noqa: E731
        (b1, b1_z1), settings or models.ModularFeLaNSettings(width=8, w_m=1e-3, total_mass_guess=40.0, seed=2),
        training=TRAINING, warm_start=warm_start)
    return Case("modular_felan", make, data, "b1_z1", {"base", "FL", "FR", "RL", "RR", "arm"})


def _hybrid(robots, rng):
    from hybrid_felan.models.hybrid import HybridSettings

    b1, b1_z1 = robots["b1"], robots["b1_z1"]
    data = DatasetCollection((random_state_dataset(b1, 128, rng), random_state_dataset(b1_z1, 128, rng)))
    make = lambda settings=None, warm_start=False: models.HybridModel(  # noqa: E731
        (b1, b1_z1), settings or HybridSettings(width=8, lm_iterations=3, seed=4), training=TRAINING,
        warm_start=warm_start)
    return Case("hybrid", make, data, "b1_z1", {"base", "FL", "FR", "RL", "RR", "arm"})


def _gp(family):
    def build(robots, rng):
        from hybrid_felan.models.gp import GIPSettings, RBFGPSettings

        panda = robots["panda"]
        data = random_state_dataset(panda, 120, rng)
        cls, settings = {"gip": (models.GIPModel, GIPSettings(friction=True, iterations=0)),
                         "rbf_gp": (models.RBFGPModel, RBFGPSettings(iterations=0))}[family]
        make = lambda settings_=None, warm_start=False: cls(panda, settings_ or settings,  # noqa: E731
                                                            warm_start=warm_start)
        # GIP: α ~ 1/σ² amplifies the rounding of a reordered sum (Panda, 500 samples: 3e-12 N·m on 60 N·m)
        return Case(family, lambda settings=None, warm_start=False: make(settings, warm_start), data, "panda",
                    set(), linear_in_a=family == "gip", export_atol=1e-10)
    return build


def _dnn(robots, rng):
    panda = robots["panda"]
    data = random_state_dataset(panda, 200, rng)
    make = lambda settings=None, warm_start=False: models.DNN(  # noqa: E731
        panda, settings or models.DNNSettings(width=32, seed=5), training=TRAINING, warm_start=warm_start)
    return Case("dnn", make, data, "panda", set(), linear_in_a=False)


FAMILIES = {
    "nominal": _nominal,
    "gip": _gp("gip"),
    "rbf_gp": _gp("rbf_gp"),
    "dnn": _dnn,
    "delan": _delan,
    "felan": _felan,
    "modular_felan": _modular_felan,
    "hybrid": _hybrid,
}


@pytest.fixture(scope="module", params=sorted(FAMILIES))
def case(request, robots):
    return FAMILIES[request.param](robots, np.random.default_rng(7))


@pytest.fixture(scope="module")
def fitted(case):
    torch.set_num_threads(1)
    return case.make().fit(case.data)


def _robot_data(case):
    return case.data[case.robot] if isinstance(case.data, DatasetCollection) else case.data


def learned_state(model) -> dict[str, np.ndarray]:
    """Every learned array of a model: the torch module's state_dict, else the ``*_`` numpy attributes."""
    module = getattr(model, "module_", None)
    if module is not None:
        return {k: v.detach().numpy().copy() for k, v in module.state_dict().items()}
    return {k: np.array(v) for k, v in vars(model).items() if k.endswith("_") and isinstance(v, np.ndarray)}


def test_the_registry_knows_every_family_of_the_suite():
    assert set(FAMILIES) <= set(models.MODELS)
    for name in FAMILIES:
        cls = models.model_family(name)
        assert cls.family == name and issubclass(cls.Settings, Config)
    with pytest.raises(ConfigError, match=r"unknown model family 'gp'; valid model families: .*delan.*nominal"):
        models.model_family("gp")


def test_predict_before_fit_raises(case):
    model = case.make()
    d = _robot_data(case)
    with pytest.raises(NotFittedError, match=r"is not fitted: call fit\(data\) first"):
        model.for_robot(case.robot).predict(d.q, d.v, d.a)
    with pytest.raises(NotFittedError, match="is not fitted"):
        model.save("never-written")


def test_fit_returns_self(case):
    model = case.make(settings=None)
    assert model.fit(case.data) is model and model.is_fitted


def test_shapes_single_and_batched_and_terms_sum(case, fitted):
    view = fitted.for_robot(case.robot)
    assert is_dynamics(view)
    d = _robot_data(case)
    q, v, a = d.q[:5], d.v[:5], d.a[:5]
    nv = view.nv
    pred = view.predict(q, v, a)
    assert pred.shape == (5, nv) and np.isfinite(pred).all()
    one = view.predict(q[0], v[0], a[0])
    assert one.shape == (nv,)
    np.testing.assert_allclose(one, pred[0], rtol=0, atol=1e-12)
    dec = view.decompose(q, v, a)
    np.testing.assert_allclose(dec.inertial + dec.coriolis + dec.gravity + dec.friction, pred, rtol=0, atol=1e-12)
    assert view.decompose(q[0], v[0], a[0]).inertial.shape == (nv,)
    assert view.mass_matrix(q).shape == (5, nv, nv) and view.mass_matrix(q[0]).shape == (nv, nv)
    assert view.gravity(q).shape == (5, nv) and view.friction(v[0]).shape == (nv,)
    np.testing.assert_allclose(view.nonlinear_effects(q, v) + view.friction(v), view.predict(q, v, 0 * a),
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(view.inverse_dynamics(q, v, a), pred, rtol=0, atol=0)
    H = view.mass_matrix(q)
    if case.linear_in_a:
        np.testing.assert_allclose(np.einsum("nij,nj->ni", H, a), dec.inertial, rtol=1e-9, atol=1e-9)
    else:  # a black box: the columns of H are the inertial terms of unit accelerations
        e1 = np.zeros_like(a)
        e1[:, 1] = 1.0
        np.testing.assert_allclose(H[:, :, 1], view.decompose(q, 0 * v, e1).inertial, rtol=1e-9, atol=1e-9)


def test_chain_inertia_is_a_dict_of_chain_inertias(case, fitted):
    view = fitted.for_robot(case.robot)
    d = _robot_data(case)
    one, batch = view.chain_inertia(d.q[0]), view.chain_inertia(d.q[:4])
    assert set(one) == case.chains and set(batch) == case.chains
    for name in case.chains:
        assert isinstance(one[name], ChainInertia) and isinstance(batch[name], ChainInertia)
        assert np.shape(one[name].mass) == () and one[name].first_moment.shape == (3,)
        assert one[name].rotational_inertia.shape == (3, 3)
        assert batch[name].mass.shape == (4,) and batch[name].rotational_inertia.shape == (4, 3, 3)
        assert float(one[name].mass) > 0


def test_save_then_load_predicts_the_same(case, fitted, tmp_path):
    folder = fitted.save(tmp_path / "saved")
    back = models.load(folder)
    assert type(back) is type(fitted) and back.family == case.family and back.settings == fitted.settings
    assert [r.name for r in back.robots] == [r.name for r in fitted.robots]
    d = _robot_data(case)
    a, b = fitted.for_robot(case.robot), back.for_robot(case.robot)
    np.testing.assert_allclose(b.predict(d.q, d.v, d.a), a.predict(d.q, d.v, d.a), rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.mass_matrix(d.q[:3]), a.mass_matrix(d.q[:3]), rtol=0, atol=1e-12)
    assert models.save(back, tmp_path / "again") == tmp_path / "again"


def test_refit_from_scratch_gives_the_first_weights(case, fitted):
    first = learned_state(fitted)
    assert first
    fitted.fit(case.data)  # a second fit starts again from the seeded initialisation
    again = learned_state(fitted)
    assert first.keys() == again.keys()
    for k in first:
        np.testing.assert_array_equal(again[k], first[k], err_msg=k)


def test_warm_start_continues_from_the_fitted_state(case):
    model = case.make(warm_start=True).fit(case.data)
    first = learned_state(model)
    model.fit(case.data)
    moved = learned_state(model)
    changed = [k for k in first if not np.array_equal(first[k], moved[k])]
    if models.model_family(case.family).trains:
        assert changed, "a warm-started second fit did not continue training"
    else:  # a closed-form fit lands on the same answer however it starts
        assert not changed


def test_unknown_settings_key_lists_the_valid_ones(case):
    cls = models.model_family(case.family)
    first_field = cls.Settings.field_names()[0]
    with pytest.raises(ConfigError, match=rf"unknown keys \['bogus'\] in .*valid keys: {first_field}"):
        cls.Settings.from_dict({"bogus": 1})
    with pytest.raises(ConfigError, match=f"takes a {cls.Settings.__name__} as settings"):
        cls(case.make().robot, settings={"seed": 0})
    assert cls.Settings.from_dict(cls.Settings().to_dict()) == cls.Settings()


#: families whose models export a torch-free NumPy evaluator (``model.export()``)
EXPORTED = ("delan", "felan", "modular_felan", "hybrid", "gip")


def test_export_equals_the_model(case, fitted, tmp_path):
    if case.family not in EXPORTED:
        with pytest.raises(NotImplementedError, match="has no NumPy evaluator"):
            fitted.export()
        return
    view = fitted.for_robot(case.robot)
    ev = fitted.export(case.robot) if fitted.multi_robot else fitted.export()
    assert is_dynamics(ev)
    d = _robot_data(case)
    q, v, a = d.q[:6], d.v[:6], d.a[:6]
    tol = case.export_atol
    np.testing.assert_allclose(ev.inverse_dynamics(q, v, a), view.predict(q, v, a), rtol=0, atol=tol)
    np.testing.assert_allclose(ev.inverse_dynamics(q[0], v[0], a[0]), view.predict(q[0], v[0], a[0]),
                               rtol=0, atol=tol)
    np.testing.assert_allclose(ev.mass_matrix(q), view.mass_matrix(q), rtol=0, atol=tol)
    for term in ("inertial", "coriolis", "gravity", "friction"):
        np.testing.assert_allclose(getattr(ev.decompose(q, v, a), term), getattr(view.decompose(q, v, a), term),
                                   rtol=0, atol=tol, err_msg=term)
    back = type(ev).load(ev.save(tmp_path / "evaluator.npz"))
    np.testing.assert_array_equal(back.inverse_dynamics(q, v, a), ev.inverse_dynamics(q, v, a))
    ours, theirs = view.chain_inertia(q[0]), ev.chain_inertia(q[0])
    assert set(theirs) == set(ours)
    for k in ours:
        np.testing.assert_allclose(theirs[k].rotational_inertia, ours[k].rotational_inertia, rtol=0, atol=1e-12)
