"""The hybrid's sensor-delay term (``HybridSettings.sensor_delay``): estimated, kept only where it earns its place,
applied by the torch model and the exported evaluator alike, saved with the model."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from hybrid_felan.data.delay import advance_states
from hybrid_felan.errors import ConfigError
from hybrid_felan.models import HybridModel, HybridSettings, load
from hybrid_felan.models.export import HybridEvaluator
from hybrid_felan.models.export.hybrid import shift_states
from hybrid_felan.models.training import TrainingConfig
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.excitation import ExcitationConfig, simulate_excitation
from hybrid_felan.sim.joint_effects import JointEffects
from hybrid_felan.sim.true_robot import make_true_robot

from _model_data import one_torch_thread  # noqa: F401  (autouse fixture)

PERIOD, N = 10.0, 150  # 4 trajectories of one period, dt = 67 ms (the benchmark's protocol, smaller)


@pytest.fixture(scope="module")
def panda():
    return RobotModel.from_name("panda")


def _data(cad, delay: float, seed: int = 0):
    true = make_true_robot(cad, seed=1, armature=0.01, coulomb=0.3, viscous=0.05,
                           effects=JointEffects(delay=delay) if delay else None)
    return simulate_excitation(true, ExcitationConfig(
        n_samples=N, dt=PERIOD / N, n_sinusoids=6, omega_f=2 * np.pi / PERIOD, limit_scale=0.8,
        coefficient_bound="per_draw", noise_std=0.01, seed=seed, n_trajectories=4))


def _fit(cad, data, **settings):
    s = dict(residual=False, lm_iterations=10, sensor_delay="estimate")
    return HybridModel(cad, HybridSettings(**{**s, **settings}), training=TrainingConfig(epochs=0)).fit(data)


@pytest.fixture(scope="module")
def delayed(panda):
    data = _data(panda, 0.005)
    return data, _fit(panda, data)


def test_a_5ms_delay_is_recovered_and_kept_by_the_holdout(delayed):
    """Measured: 5.02 ms estimated; holdout nMSE of the rigid probes 8.7e-4 without, 2.9e-4 with the delay."""
    data, model = delayed
    sel = model.selection_["terms"]["sensor_delay"]
    assert sel["kept"] and sel["rule"] == "validation", sel
    assert model.sensor_delay_ == pytest.approx(0.005, abs=3e-4)
    assert "sensor_delay" in model.kept_terms()
    assert sel["validation_nmse_with"] < 0.6 * sel["validation_nmse_without"], sel


def test_without_holdout_the_residual_curve_decides(panda, delayed):
    data, _ = delayed
    model = _fit(panda, data, holdout_fraction=0.0)
    sel = model.selection_["terms"]["sensor_delay"]
    assert sel["rule"] == "residual curve" and sel["kept"] and sel["residual_drop"] > 0.2, sel


def test_no_delay_in_the_truth_is_not_kept_and_zero_is_used(panda):
    data = _data(panda, 0.0)
    model = _fit(panda, data)
    sel = model.selection_["terms"]["sensor_delay"]
    assert not sel["kept"] and model.sensor_delay_ == 0.0 and "sensor_delay" not in model.kept_terms(), sel
    plain = _fit(panda, data, sensor_delay="none")
    assert "sensor_delay" not in plain.selection_["terms"]
    np.testing.assert_allclose(model.predict(data.q, data.v, data.a), plain.predict(data.q, data.v, data.a),
                               rtol=0, atol=1e-9)


def test_a_delay_beyond_the_grid_is_refused_with_a_warning(panda):
    data = _data(panda, 0.012)
    with pytest.warns(UserWarning, match=r"at max_sensor_delay = 0.006 s .*not kept"):
        model = _fit(panda, data, max_sensor_delay=0.006)
    assert model.sensor_delay_ == 0.0 and not model.selection_["terms"]["sensor_delay"]["kept"]


def test_prediction_shifts_the_recorded_states(panda, delayed):
    """A kept delay makes ``predict`` on the recorded states the model at the shifted states: against the states
    interpolated by ``advance_states`` (the truth's states at the torque's time) the Taylor shift costs little."""
    data, model = delayed
    d = model.sensor_delay_
    exact = advance_states(data, d)
    keep = np.concatenate([data.t[data.trajectory == k] + d <= data.t[data.trajectory == k][-1]
                           for k in data.trajectories])
    got = model.predict(data.q[keep], data.v[keep], data.a[keep])
    model.sensor_delay_ = 0.0
    try:
        at_exact = model.predict(exact.q, exact.v, exact.a)
        unshifted = model.predict(data.q[keep], data.v[keep], data.a[keep])
    finally:
        model.sensor_delay_ = d
    err, off = np.abs(got - at_exact).max(), np.abs(unshifted - at_exact).max()
    # the acceleration is not shifted (no jerk): at dt = 67 ms, 10 s periods, measured 0.19 N·m from the exact
    # advance against 0.47 N·m unshifted; the position and velocity shifts take the rest
    assert err < 0.5 * off, (err, off)


def test_shift_states_is_exact_on_a_quadratic_motion(panda):
    t = np.linspace(0, 1, 5)[:, None]
    c0, c1, c2 = (np.random.default_rng(k).normal(size=(1, 7)) for k in range(3))
    q, v, a = c0 + c1 * t + c2 * t ** 2, c1 + 2 * c2 * t, 2 * c2 + 0 * t
    d = 0.03
    qs, vs, as_ = shift_states(panda, q, v, a, d)
    np.testing.assert_allclose(qs, c0 + c1 * (t + d) + c2 * (t + d) ** 2, rtol=0, atol=1e-14)
    np.testing.assert_allclose(vs, c1 + 2 * c2 * (t + d), rtol=0, atol=1e-14)
    assert as_ is a and shift_states(panda, q, v, None, d)[2] is None


def test_exported_evaluator_equals_the_torch_model_with_a_delay(panda, delayed, tmp_path):
    data, model = delayed
    ev = model.export()
    assert ev.sensor_delay == model.sensor_delay_ > 0
    q, v, a = data.q[:200], data.v[:200], data.a[:200]
    d = model.decompose(q, v, a)
    e = ev.decompose(q, v, a)
    for name in ("inertial", "coriolis", "gravity", "friction"):
        np.testing.assert_allclose(getattr(e, name), getattr(d, name), rtol=0, atol=1e-12)
    np.testing.assert_allclose(ev.predict(q, v, a), model.predict(q, v, a), rtol=0, atol=1e-12)
    np.testing.assert_allclose(ev.nonlinear_effects(q, v), model.nonlinear_effects(q, v), rtol=0, atol=1e-12)
    np.testing.assert_allclose(ev.evaluate(q[0], v[0])[1], model.nonlinear_effects(q[0], v[0]), rtol=0, atol=1e-12)
    back = HybridEvaluator.load(ev.save(tmp_path / "ev.npz"))
    np.testing.assert_allclose(back.predict(q, v, a), ev.predict(q, v, a), rtol=0, atol=1e-12)
    # the shift matters: the same evaluator without it is far off
    ev.sensor_delay = 0.0
    assert np.abs(ev.predict(q, v, a) - model.predict(q, v, a)).max() > 0.1


def test_save_load_round_trip_and_old_saves_read_as_no_delay(delayed, tmp_path):
    data, model = delayed
    folder = model.save(tmp_path / "m")
    back = load(folder)
    assert back.sensor_delay_ == model.sensor_delay_ and back.kept_terms() == model.kept_terms()
    np.testing.assert_allclose(back.predict(data.q, data.v, data.a), model.predict(data.q, data.v, data.a),
                               rtol=0, atol=1e-12)
    meta_path = folder / "model.json"
    meta = json.loads(meta_path.read_text())
    del meta["state"]["sensor_delay"]
    meta_path.write_text(json.dumps(meta))
    assert load(folder).sensor_delay_ == 0.0


@pytest.mark.parametrize("kwargs, match", [
    ({"sensor_delay": "guess"}, r"sensor_delay.*'guess'.*estimate"),
    ({"sensor_delay": True}, r"sensor_delay"),
    ({"max_sensor_delay": 0.0}, r"'max_sensor_delay' must be a finite number > 0 \(s\), got 0.0"),
    ({"max_sensor_delay": float("nan")}, r"'max_sensor_delay' must be a finite number > 0 \(s\), got nan"),
    ({"max_sensor_delay": "5ms"}, r"'max_sensor_delay' must be a finite number > 0 \(s\), got '5ms'"),
])
def test_bad_delay_settings(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        HybridSettings(**kwargs)


def test_settings_round_trip():
    s = HybridSettings(sensor_delay="estimate", max_sensor_delay=0.01)
    assert HybridSettings.from_dict(s.to_dict()) == s
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert HybridSettings().sensor_delay == "none"
