"""Scripted motions of the MuJoCo contact simulator: weight shift and one foot lifted and put back.

Every check reads what MuJoCo recorded (``q``, contact forces, contact states and points) and measures it
with Pinocchio on the true robot; the controller only knows the CAD model. Measured values in brackets
(true b1 / b1_z1, seeded, 1 kHz, no leg excitation).
"""

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.errors import ConfigError, SimulationError
from hybrid_felan.sim.contact import MOTIONS, ContactSimConfig, simulate_contact
from hybrid_felan.sim.mujoco_model import foot_geometries
from hybrid_felan.sim.true_robot import make_true_robot

G = 9.81


def _rotations(q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) base rotations from Pinocchio's xyzw quaternions."""
    return np.array([pin.Quaternion(x[6], x[3], x[4], x[5]).toRotationMatrix() for x in q])


def _tilt_degrees(q: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(_rotations(q)[:, 2, 2].min(), -1.0, 1.0))))


def _base_com(robot, q: np.ndarray) -> np.ndarray:
    """(N, 3) world position of the base body's centre of mass."""
    return q[:, :3] + np.einsum("nij,j->ni", _rotations(q), np.asarray(robot.model.inertias[1].lever))


def _sphere_kinematics(robot, q: np.ndarray):
    """Per foot sphere: lowest point height (N, n_feet), m, and joint rotations (N, n_feet, 3, 3)."""
    feet = foot_geometries(robot)
    data = robot.new_data()
    low = np.empty((q.shape[0], len(feet)))
    rot = np.empty((q.shape[0], len(feet), 3, 3))
    for i, qi in enumerate(q):
        pin.forwardKinematics(robot.model, data, qi)
        for k, foot in enumerate(feet):
            low[i, k] = data.oMi[foot.joint_id].act(np.asarray(foot.center))[2] - foot.radius
            rot[i, k] = data.oMi[foot.joint_id].rotation
    return feet, low, rot


def _longest_run(mask: np.ndarray) -> np.ndarray:
    """Indices of the longest run of True in a (N,) bool mask."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return idx
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    return max(runs, key=len)


def _inside_triangle(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """(N,) smallest signed distance of (N, 2) points inside the triangle of (3, 2) corners (positive inside)."""
    centre = corners.mean(axis=0)
    out = np.full(points.shape[0], np.inf)
    for a in range(3):
        edge = corners[(a + 1) % 3] - corners[a]
        normal = np.array([-edge[1], edge[0]]) / np.linalg.norm(edge)
        normal *= np.sign((centre - corners[a]) @ normal)
        out = np.minimum(out, (points - corners[a]) @ normal)
    return out


# ---------------------------------------------------------------------- weight shift
def test_weight_shift_moves_the_base_on_its_circle_with_the_feet_planted(robots):
    """Over one period after the ramp the base centre of mass stays on a circle of the commanded radius:
    mean radius within 10 % [31.2 mm for 30 mm, +4 %], every sample within ±20 % [28.7 - 32.1 mm]; its
    fore-aft and sideways half-ranges within 15 % [31 / 32 mm]; height within 3 mm [1.2 mm], tilt < 1° [0.3°].
    Every foot is in contact at every sample; MuJoCo's contact points move < 5 mm [3.4 mm] (the spheres
    roll) and, the roll ``r·(Δφ × ẑ)`` taken off, slip < 2.5 mm [1.7 mm, soft-contact creep]."""
    cad = robots["b1"]
    true = make_true_robot(cad, seed=1, coulomb=0.1, viscous=0.02)
    amplitude, period, ramp = 0.03, 2.0, 0.5
    config = ContactSimConfig(motion="weight_shift", shift_amplitude=amplitude, shift_period=period, ramp=ramp,
                              duration=ramp + period, leg_amplitude=0.0, push_rate=0.0, seed=0)
    ds = simulate_contact(true, config)
    robot = true.robot
    assert ds.metadata["motion"] == {"name": "weight_shift", "radius": amplitude, "period": period}

    com = _base_com(robot, ds.q)
    steady = com[ds.t >= ramp]
    centre = steady[:, :2].mean(axis=0)
    radius = np.linalg.norm(steady[:, :2] - centre, axis=1)
    assert radius.mean() == pytest.approx(amplitude, rel=0.10)
    assert np.all(np.abs(radius / amplitude - 1.0) < 0.20)
    half_range = np.ptp(steady[:, :2], axis=0) / 2
    np.testing.assert_allclose(half_range, amplitude, rtol=0.15)
    assert np.ptp(com[:, 2]) < 3e-3
    assert _tilt_degrees(ds.q) < 1.0

    assert ds.extras["contact_state"].all()
    points = ds.extras["contact_point"][:, :, :2]
    moved = np.linalg.norm(points - points[0], axis=2)
    assert moved.max() < 5e-3
    feet, _, rot = _sphere_kinematics(robot, ds.q)
    for k, foot in enumerate(feet):
        phi = np.array([pin.log3(r @ rot[0, k].T) for r in rot[:, k]])
        roll = foot.radius * np.stack([phi[:, 1], -phi[:, 0]], axis=1)
        slip = np.linalg.norm(points[:, k] - points[0, k] - roll, axis=1)
        assert slip.max() < 2.5e-3, foot.frame
    # the feet carry the weight throughout
    total = sum(ds.contact_forces[f][:, 2] for f in robot.contact_frames)
    assert np.all(np.abs(total / (robot.total_mass * G) - 1.0) < 0.05)  # [0.995 - 1.003]


# ---------------------------------------------------------------------- foot lift
@pytest.mark.parametrize("name, foot", [("b1", None), ("b1_z1", "RR_foot")])
def test_foot_lift_takes_one_foot_off_and_puts_it_back(robots, name, foot):
    """One contiguous out-of-contact interval of the lifted foot, ≥ 500 ms [558 / 702 ms; commanded 600 ms],
    with exactly zero recorded force; its sphere's lowest point reaches ≥ 0.8·lift_height [79 / 82 mm for
    80 mm]. Meanwhile the other three feet carry m·g within 12 % [0.91 - 1.06], each ≥ 3 % of it [≥ 7.7 %],
    and the whole-body centre of mass stays ≥ 20 mm inside their triangle [36 / 45 mm; margin 40 mm, CAD
    model]. The robot stands again: all four feet in contact over the last 0.2 s, base back within 1 cm of
    where it started [2.5 / 3.1 mm], tilt < 3° over the whole motion [0.3° / 0.7°]. On b1_z1 the arm keeps its
    excitation."""
    cad = robots[name]
    true = make_true_robot(cad, seed=1, coulomb=0.1, viscous=0.02)
    height = 0.08
    config = ContactSimConfig(motion="foot_lift", lift_foot=foot, lift_height=height, duration=2.2,
                              leg_amplitude=0.0, push_rate=0.0, seed=0)
    ds = simulate_contact(true, config)
    robot = true.robot
    frames = robot.contact_frames
    lifted = frames.index(foot or frames[0])
    others = [k for k in range(len(frames)) if k != lifted]
    motion = ds.metadata["motion"]
    assert motion["name"] == "foot_lift" and motion["lift_foot"] == frames[lifted]

    state = ds.extras["contact_state"]
    air = _longest_run(~state[:, lifted])
    assert np.array_equal(np.flatnonzero(~state[:, lifted]), air)  # one interval, no bouncing
    dt = ds.t[1] - ds.t[0]
    assert air.size * dt >= 0.5
    assert motion["lift_off"] - 0.05 <= ds.t[air[0]] and ds.t[air[-1]] <= motion["touch_down"] + 0.1
    assert np.all(ds.contact_forces[frames[lifted]][air] == 0.0)
    _, low, _ = _sphere_kinematics(robot, ds.q)
    assert low[air, lifted].max() >= 0.8 * height
    assert np.all(state[np.ix_(air, others)])

    weight = robot.total_mass * G
    normal = np.stack([ds.contact_forces[f][air, 2] for f in frames], axis=1)
    assert np.all(np.abs(normal[:, others].sum(axis=1) / weight - 1.0) < 0.12)
    assert normal[:, others].min() >= 0.03 * weight

    data = robot.new_data()
    com = np.array([pin.centerOfMass(robot.model, data, q) for q in ds.q[air]])
    corners = np.array([robot.frame_position(ds.q[0], frames[k])[:2] for k in others])
    assert _inside_triangle(com[:, :2], corners).min() >= 0.02

    end = ds.t >= config.duration - 0.2
    assert state[end].all()
    assert np.linalg.norm(ds.q[-1, :3] - ds.q[0, :3]) < 0.01
    assert _tilt_degrees(ds.q) < 3.0
    arm = [i for i, j in enumerate(robot.joint_names) if not j.startswith(("FL", "FR", "RL", "RR"))]
    if arm:
        assert np.all(ds.q[:, 7 + np.array(arm)].std(axis=0) > 1e-3)


def test_scripted_motions_are_deterministic_and_kept_in_the_metadata(robots, tmp_path):
    true = make_true_robot(robots["b1"], seed=2, coulomb=0.1)
    config = ContactSimConfig(motion="foot_lift", lift_foot="RL_foot", duration=1.8, lift_start=0.1,
                              lift_duration=0.5, lift_transition=0.35, leg_amplitude=0.02, push_rate=2.0,
                              push_force_ratio=0.03, seed=5)
    first = simulate_contact(true, config)
    assert simulate_contact(true, config).equals(first)
    assert ContactSimConfig.from_dict(first.metadata["config"]) == config
    assert first.metadata["motion"]["lift_foot"] == "RL_foot"
    assert first.metadata["motion"]["shift_end"] == pytest.approx(0.1 + 3 * 0.35 + 0.5)
    path = first.save(tmp_path / "lift.npz")
    assert type(first).load(path).equals(first)


# ---------------------------------------------------------------------- errors
@pytest.mark.parametrize("bad", [
    {"motion": "walk"}, {"motion": 3}, {"shift_amplitude": -0.01}, {"shift_period": 0.0},
    {"lift_foot": ""}, {"lift_height": 0.0}, {"lift_start": -0.1}, {"lift_duration": 0.0},
    {"lift_transition": -1.0}, {"support_margin": -0.01}, {"shift_amplitude": "3 cm"},
])
def test_config_rejects_bad_motion_values(bad):
    field = next(iter(bad))
    with pytest.raises(ConfigError, match=rf"ContactSimConfig\.{field} has an invalid value"):
        ContactSimConfig(**bad)


def test_config_motion_names_and_sequence_length():
    with pytest.raises(ConfigError, match="valid: excite, weight_shift, foot_lift"):
        ContactSimConfig(motion="trot")
    assert MOTIONS == ("excite", "weight_shift", "foot_lift")
    with pytest.raises(ConfigError, match=r"ContactSimConfig\.duration 1\.5 s ends before the foot_lift sequence.*2 s"):
        ContactSimConfig(motion="foot_lift", duration=1.5)  # 0.2 + 3·0.4 + 0.6 = 2.0 s
    ContactSimConfig(motion="weight_shift", duration=1.5)  # the sequence bounds only the foot lift
    config = ContactSimConfig(motion="foot_lift", duration=2.0, lift_foot="RR_foot")
    assert ContactSimConfig.from_dict(config.to_dict()) == config
    assert config.lift_end == pytest.approx(2.0)


def test_simulate_time_errors_name_the_input(robots):
    b1 = robots["b1"]
    with pytest.raises(ConfigError, match=r"lift_foot 'XX_foot'.*FL_foot, FR_foot, RL_foot, RR_foot"):
        simulate_contact(b1, ContactSimConfig(motion="foot_lift", lift_foot="XX_foot", duration=2.0))
    with pytest.raises(ConfigError, match=r"support_margin 0\.2 m does not fit .*FR_foot, RL_foot, RR_foot"):
        simulate_contact(b1, ContactSimConfig(motion="foot_lift", support_margin=0.2, duration=2.0))
    with pytest.raises(ConfigError, match=r"motion 'weight_shift' needs a floating-base robot.*panda"):
        simulate_contact(robots["panda"], ContactSimConfig(motion="weight_shift", duration=0.2))
    with pytest.raises(SimulationError, match=r"cannot reach at t = .*shift_amplitude"):
        simulate_contact(b1, ContactSimConfig(motion="weight_shift", shift_amplitude=0.8, duration=0.6,
                                              ramp=0.5, push_rate=0.0))


@pytest.mark.parametrize("field, value", [("duration", float("inf")), ("duration", float("nan")), ("seed", -3),
                                          ("push_rate", float("inf")), ("settle", -1.0)])
def test_non_finite_or_negative_settings_are_refused(field, value):
    with pytest.raises(ConfigError, match=f"ContactSimConfig.{field}"):
        ContactSimConfig(**{field: value})
