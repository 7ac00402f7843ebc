"""Out-of-class joint effects (hybrid_felan.sim.joint_effects): analytic and finite-difference checks."""

import numpy as np
import pytest

from hybrid_felan.errors import ConfigError
from hybrid_felan.sim.joint_effects import EFFECT_TERMS, JointEffects

ALL_ON = JointEffects(spring=(3.0, 0.0, 5.0), spring_rest=(0.1, 0.0, -0.4), cable=0.8, ripple=0.3, stribeck=0.5,
                      position_friction=0.2, seed=3)


def test_conservative_terms_are_the_gradient_of_the_potential():
    """∂V/∂q by central differences (h = 1e-6) equals the spring + cable + ripple torque: measured 4e-9."""
    fx = ALL_ON.bind(3)
    q = np.random.default_rng(0).uniform(-2, 2, (20, 3))
    h = 1e-6
    fd = np.stack([(fx.potential(q + h * e) - fx.potential(q - h * e)) / (2 * h) for e in np.eye(3)], -1)
    np.testing.assert_allclose(fd, fx.position_torque(q), atol=1e-7)
    assert np.abs(fx.position_torque(q)).max() > 0.5  # not a zero comparison


def test_spring_is_hookes_law_and_friction_terms_dissipate():
    fx = JointEffects(spring=4.0, spring_rest=0.25, stribeck=0.5, position_friction=0.2).bind(2)
    q = np.array([[0.75, -0.25]])
    np.testing.assert_allclose(fx.terms(q, np.zeros_like(q))["spring"], [[2.0, -2.0]])
    rng = np.random.default_rng(1)
    q, v = rng.uniform(-2, 2, (200, 2)), rng.uniform(-1, 1, (200, 2))
    power = fx.terms(q, v)["stribeck"] * v
    assert (power >= 0).all() and power.max() > 0  # opposes motion when subtracted: never feeds energy
    np.testing.assert_array_equal(fx.friction(q, np.zeros_like(v)), 0.0)  # no friction at rest
    # Stribeck: the breakaway torque at v ≈ 3 v_c, then decays to 0 at large speed
    slow = fx.terms(np.zeros((1, 2)), np.full((1, 2), 3 * 0.01))["stribeck"]
    fast = fx.terms(np.zeros((1, 2)), np.full((1, 2), 1.0))["stribeck"]
    assert slow[0, 0] > 0.3 and abs(fast[0, 0]) < 1e-100


def test_seeded_and_off_by_default():
    q, v = np.ones((4, 3)), np.ones((4, 3))
    np.testing.assert_array_equal(ALL_ON.bind(3).torque(q, v), ALL_ON.bind(3).torque(q, v))
    other = JointEffects.from_dict({**ALL_ON.to_dict(), "seed": 4}).bind(3)
    assert np.abs(other.torque(q, v) - ALL_ON.bind(3).torque(q, v)).max() > 1e-3
    off = JointEffects()
    assert not off.active and ALL_ON.active and JointEffects(delay=0.01).active
    np.testing.assert_array_equal(off.bind(3).torque(q, v), 0.0)
    assert set(off.bind(3).terms(q, v)) == set(EFFECT_TERMS)
    assert JointEffects.from_dict(ALL_ON.to_dict()) == ALL_ON


@pytest.mark.parametrize("kwargs, match", [
    ({"spring": -1.0}, "'spring' must be finite and >= 0"),
    ({"cable": float("nan")}, "'cable' must be a finite number >= 0"),
    ({"stribeck_velocity": 0.0}, "'stribeck_velocity' must be a finite number > 0"),
    ({"ripple_periods": 0}, "'ripple_periods' must be an integer >= 1"),
    ({"ripple": "big"}, "'ripple' must be a number or a list"),
    ({"delay": -0.01}, "'delay' must be a finite number >= 0"),
    ({"seed": -1}, "'seed' must be an integer >= 0"),
    ({"flexibility": -5.0, "motor_inertia": 0.1}, "'flexibility' must be finite and >= 0"),
    ({"flexibility": 100.0}, r"'motor_inertia' must be > 0 .* joint index 0 has flexibility 100.0"),
    ({"flexibility": (0.0, 50.0), "motor_inertia": (0.1, 0.0)}, "joint index 1 has flexibility 50.0"),
    ({"motor_inertia": float("inf")}, "'motor_inertia' must be finite"),
])
def test_bad_values_are_refused(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        JointEffects(**kwargs)


def test_per_joint_length_must_match_the_robot():
    with pytest.raises(ConfigError, match="'spring' has 3 values for a robot of 7 actuated joints"):
        ALL_ON.bind(7)
    with pytest.raises(ConfigError, match="q must have 3 joint columns"):
        ALL_ON.bind(3).potential(np.zeros((2, 4)))


def test_flexible_joint_motor_side_by_hand():
    """θ = q + τ/K, θ̇ = q̇ + τ̇/K, θ̈ = q̈ + τ̈/K and τ_m = τ + B θ̈ on the flexible joint (K = 200, B = 0.5), the
    link's motion and τ on the rigid one; a motor inertia alone switches nothing on."""
    fx = JointEffects(flexibility=(200.0, 0.0), motor_inertia=0.5).bind(2)
    q, v, a = np.array([[0.1, -0.2]]), np.array([[1.0, 2.0]]), np.array([[3.0, -4.0]])
    tau, rate, curvature = np.array([[20.0, 7.0]]), np.array([[-40.0, 1.0]]), np.array([[100.0, 9.0]])
    m = fx.motor_side(q, v, a, tau, rate, curvature)
    np.testing.assert_allclose(m.position, [[0.1 + 0.1, -0.2]])
    np.testing.assert_allclose(m.velocity, [[1.0 - 0.2, 2.0]])
    np.testing.assert_allclose(m.acceleration, [[3.0 + 0.5, -4.0]])
    np.testing.assert_allclose(m.torque, [[20.0 + 0.5 * 3.5, 7.0]])
    assert fx.flexible.tolist() == [True, False]
    assert not JointEffects(motor_inertia=0.5).active and JointEffects(flexibility=1.0, motor_inertia=0.5).active
    again = JointEffects.from_dict(JointEffects(flexibility=[200.0, 0.0], motor_inertia=0.5).to_dict())
    assert again.flexibility == (200.0, 0.0) and again.motor_inertia == 0.5


def test_flexibility_length_must_match_the_robot():
    with pytest.raises(ConfigError, match="'flexibility' has 2 values for a robot of 7 actuated joints"):
        JointEffects(flexibility=(1.0, 2.0), motor_inertia=0.1).bind(7)
    with pytest.raises(ConfigError, match="'motor_inertia' has 3 values for a robot of 2 actuated joints"):
        JointEffects(flexibility=(1.0, 2.0), motor_inertia=(0.1, 0.1, 0.1)).bind(2)
