"""The CAN encoder: a MuJoCo data set as the log a robot would send, read back through the logs and the stream
assembler; the IMU model against MuJoCo's recorded IMU, the rigid-body transport and finite differences; the
noise, bias and timing statistics against the settings; the ``encode-can`` command."""

from __future__ import annotations

import json
import re
from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.data import TrajectoryDataset
from hybrid_felan.errors import ConfigError, DatasetError
from hybrid_felan.estimators.canbus import (
    CanEncodingSettings, CanMapping, MotorModel, default_mapping, encode_dataset, frame_duration, imu_signals,
    truth_paths, write_truth,
)
from hybrid_felan.estimators.canbus.assembler import StreamAssembler
from hybrid_felan.estimators.canbus.codec import ACCEL, GYRO, QUATERNION, CanCodec
from hybrid_felan.estimators.canbus.logs import read_log, replay, write_log
from hybrid_felan.robots import RobotModel
from hybrid_felan.sim.contact import ContactSimConfig, simulate_contact
from hybrid_felan.tools.cli import main

START = 1.7e9  # s, log time of the data set's t = 0 (a calendar time, as BLF stores one)
GYRO_LSB, ACC_LSB, QUAT_LSB = 0.001, 0.01, 1 / 32767  # the DBC's IMU scales


@pytest.fixture(scope="module")
def sim(b1):
    """0.5 s of b1 standing and excited in MuJoCo, 1 kHz (500 samples)."""
    return simulate_contact(b1, ContactSimConfig(duration=0.5, push_rate=0))


@pytest.fixture(scope="module")
def geared_mapping(b1):
    """The default mapping with Unitree's 6.33 gearbox on every motor (b1's knees need 62 N·m, the MIT field
    carries ±18 N·m motor side), and sign, another gear ratio and offsets on some joints."""
    chans = [replace(ch, gear_ratio=6.33) for ch in default_mapping(b1).joints]
    chans[1] = replace(chans[1], sign=-1, offset=0.3)
    chans[5] = replace(chans[5], gear_ratio=9.1, offset=-1.3)
    chans[10] = replace(chans[10], sign=-1, offset=-0.2)
    return replace(default_mapping(b1), joints=tuple(chans))


@pytest.fixture(scope="module")
def codec(b1, geared_mapping):
    return CanCodec(geared_mapping, b1)


def base_quat_wxyz(q: np.ndarray) -> np.ndarray:
    """(N, 4) base quaternion of Pinocchio's q as ``[w, x, y, z]`` with ``w >= 0``."""
    quat = q[:, [6, 3, 4, 5]]
    return quat * np.where(quat[:, :1] < 0, -1.0, 1.0)


def with_frame(robot: RobotModel, name: str, parent_joint: int, placement: pin.SE3) -> RobotModel:
    model = robot.model.copy()
    model.addFrame(pin.Frame(name, parent_joint, placement, pin.FrameType.OP_FRAME))
    return robot.with_model(model)


# ---------------------------------------------------------------------------------------------- the IMU model
def test_imu_signals_equal_mujocos_imu_and_its_rigid_body_transport(b1, sim):
    """imu_link (at the base origin, base axes) measures MuJoCo's recorded ``imu_gyro`` / ``imu_acc`` (measured
    max differences 0 and 0 m/s²); a tilted, offset IMU measures them transported by hand:
    ``ω_f = R_fᵀ ω``, ``f_f = R_fᵀ (f + α × p + ω × (ω × p))`` (measured 6e-17 rad/s, 4e-15 m/s²)."""
    gyro, acc, quat = imu_signals(b1, sim.q, sim.v, sim.a, "imu_link")
    np.testing.assert_allclose(gyro, sim.extras["imu_gyro"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(acc, sim.extras["imu_acc"], rtol=0, atol=1e-10)
    np.testing.assert_allclose(quat, base_quat_wxyz(sim.q), rtol=0, atol=1e-12)

    rot = pin.rpy.rpyToMatrix(0.3, -0.5, 1.2)
    p = np.array([0.12, -0.05, 0.08])
    tilted = with_frame(b1, "imu_tilted", 1, pin.SE3(rot, p))
    gyro, acc, quat = imu_signals(tilted, sim.q, sim.v, sim.a, "imu_tilted")
    w, alpha, f = sim.extras["imu_gyro"], sim.a[:, 3:6], sim.extras["imu_acc"]
    np.testing.assert_allclose(gyro, w @ rot, rtol=0, atol=1e-12)
    transported = f + np.cross(alpha, p) + np.cross(w, np.cross(w, p))
    np.testing.assert_allclose(acc, transported @ rot, rtol=0, atol=1e-10)
    base_rot = np.array([pin.Quaternion(x[[1, 2, 3, 0]]).matrix() for x in base_quat_wxyz(sim.q)])
    expected = np.array([pin.Quaternion(r @ rot).coeffs()[[3, 0, 1, 2]] for r in base_rot])
    expected *= np.where(expected[:, :1] < 0, -1.0, 1.0)
    np.testing.assert_allclose(quat, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("frame", ["imu_tilted", "FL_foot"])
def test_imu_signals_equal_finite_differences_of_the_frame_pose(b1, frame):
    """A screw motion of the base (constant body twist) with joints at constant acceleration: the gyro is
    ``log(R(t−h)ᵀ R(t+h)) / 2h``, the accelerometer ``Rᵀ((p(t+h) − 2p(t) + p(t−h)) / h² − g)`` (h = 1e-4 s;
    measured max errors 1.7e-8 rad/s and 8e-8 m/s², round-off of the differences; tolerances 1e-6 and 1e-5;
    the spatial instead of the classical acceleration would be off by ω × v, order 1 m/s²)."""
    robot = with_frame(b1, "imu_tilted", 1, pin.SE3(pin.rpy.rpyToMatrix(0.3, -0.5, 1.2), np.array([0.1, 0.2, 0.05])))
    model, data = robot.model, robot.new_data()
    fid = robot.frame_id(frame)
    rng = np.random.default_rng(1)
    q0 = pin.neutral(model)
    q0[7:] = rng.uniform(-0.5, 0.5, 12)
    v0 = np.concatenate([rng.uniform(-1, 1, 6), rng.uniform(-2, 2, 12)])
    acc_j = rng.uniform(-5, 5, 12)

    def state(t):
        w = t * v0
        w[6:] += 0.5 * t ** 2 * acc_j
        v = v0.copy()
        v[6:] += t * acc_j
        return pin.integrate(model, q0, w), v, np.concatenate([np.zeros(6), acc_j])

    def pose(t):
        pin.framesForwardKinematics(model, data, state(t)[0])
        return data.oMf[fid].copy()

    times = np.linspace(0.0, 0.4, 9)
    q, v, a = (np.array(x) for x in zip(*(state(t) for t in times)))
    gyro, acc, _ = imu_signals(robot, q, v, a, frame)
    h = 1e-4
    for k, t in enumerate(times):
        before, now, after = pose(t - h), pose(t), pose(t + h)
        w_fd = pin.log3(before.rotation.T @ after.rotation) / (2 * h)
        p_dd = (after.translation - 2 * now.translation + before.translation) / h ** 2
        np.testing.assert_allclose(gyro[k], w_fd, rtol=0, atol=1e-6)
        np.testing.assert_allclose(acc[k], now.rotation.T @ (p_dd - model.gravity.linear), rtol=0, atol=1e-5)


# ---------------------------------------------------------------------------------------------- noiseless
def lsb_bounds(mapping: CanMapping, robot: RobotModel) -> np.ndarray:
    """(n_actuated, 3) one LSB of q, q̇, τ on the joint side of each joint (motor LSB through the gear)."""
    model = MotorModel()
    by_joint = {ch.joint: ch for ch in mapping.joints}
    return np.array([[model.lsb("position") / by_joint[j].gear_ratio, model.lsb("velocity") / by_joint[j].gear_ratio,
                      model.lsb("torque") * by_joint[j].gear_ratio] for j in robot.joint_names])


def test_noiseless_log_replays_to_the_data_within_one_lsb(b1, sim, geared_mapping, codec, tmp_path):
    """Encode (noiseless) -> candump log -> read -> replay at 1 kHz, half a tick after each sample: every sample
    has each joint's q, q̇, τ within one LSB of its field (joint side; measured max 0.9999 LSB, truncation) and
    the IMU within one LSB of MuJoCo's recorded IMU and base orientation (measured max 0.5 LSB: rounding)."""
    messages = encode_dataset(sim, codec, CanEncodingSettings.noiseless(start_time=START), robot=b1)
    assert len(messages) == len(sim) * (12 + 3)
    path = write_log(tmp_path / "run.log", messages, geared_mapping.buses)
    asm = StreamAssembler(codec)
    samples = list(replay(read_log(path, geared_mapping.buses), asm, tick=1e-3, start=START + 5e-4))
    assert len(samples) == len(sim)
    assert asm.stats.used == asm.stats.frames == len(messages) and asm.stats.dropped == 0
    assert all(s.complete for s in samples)
    got = np.stack([np.stack([s.q, s.v, s.tau], -1) for s in samples])
    act = b1.actuated_v_slice
    truth = np.stack([sim.q[:, 7:], sim.v[:, act], sim.tau[:, act]], -1)
    err = np.abs(got - truth) / lsb_bounds(geared_mapping, b1)
    assert err.max() <= 1 + 1e-6, err.max()
    imu = {GYRO: (sim.extras["imu_gyro"], GYRO_LSB), ACCEL: (sim.extras["imu_acc"], ACC_LSB),
           QUATERNION: (base_quat_wxyz(sim.q), QUAT_LSB)}
    for kind, attr in ((GYRO, "gyro"), (ACCEL, "acc"), (QUATERNION, "quat")):
        expected, lsb = imu[kind]
        measured = np.stack([getattr(s, attr) for s in samples])
        assert np.abs(measured - expected).max() <= lsb * (1 + 1e-6), kind


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_every_log_format_round_trips_the_encoded_frames(b1, codec, sim, tmp_path, suffix):
    """The frames of a noisy, jittered encoding come back from ASC / BLF on their buses, with their ids and
    payloads, within 1 µs of their times (measured 4.8e-7 s (ASC), 0 (BLF): float64 resolution at 1.7e9 s)."""
    messages = encode_dataset(sim.select(np.arange(200)), codec, CanEncodingSettings(start_time=START, seed=2),
                              robot=b1)
    back = list(read_log(write_log(tmp_path / f"run{suffix}", messages, codec.mapping.buses), codec.mapping.buses))
    assert [(m.channel, m.arbitration_id, bytes(m.data)) for m in back] == \
        [(m.channel, m.arbitration_id, bytes(m.data)) for m in messages]
    assert max(abs(a.timestamp - b.timestamp) for a, b in zip(back, messages)) < 1e-6


def test_a_fixed_base_robot_without_imu_sends_its_joints_only(panda):
    """Panda (default mapping: no IMU) on a smooth trajectory with rnea torques: 7 replies per sample on one
    bus, each within one LSB of the data."""
    t = np.arange(100) * 1e-3
    phase = np.arange(7)
    q = 0.5 * np.sin(2 * t[:, None] + phase)
    v = np.cos(2 * t[:, None] + phase)
    a = -2 * np.sin(2 * t[:, None] + phase)
    data = TrajectoryDataset(t=t, q=q, v=v, a=a, tau=panda.rnea(q, v, a), robot="panda")
    mapping = default_mapping(panda)
    codec = CanCodec(replace(mapping, joints=tuple(replace(ch, gear_ratio=3.0) for ch in mapping.joints)), panda)
    messages = encode_dataset(data, codec, CanEncodingSettings.noiseless(), robot=panda)
    assert len(messages) == 700 and {m.channel for m in messages} == {"can0"}
    assert {m.arbitration_id for m in messages} == {0}
    decoded = np.array([codec.decode(m.channel, m.arbitration_id, m.data).values for m in messages]).reshape(100, 7, 3)
    truth = np.stack([q, v, data.tau], -1)
    assert (np.abs(decoded - truth) / lsb_bounds(codec.mapping, panda)).max() <= 1 + 1e-6


# ---------------------------------------------------------------------------------------------- noise, timing
def decode_imu(codec, messages) -> dict:
    out = {GYRO: [], ACCEL: [], QUATERNION: []}
    for m in messages:
        if m.channel == codec.imu_bus:
            frame = codec.decode(m.channel, m.arbitration_id, m.data)
            out[frame.kind].append(frame.values)
    return {k: np.array(v) for k, v in out.items()}


def test_imu_noise_and_bias_match_the_settings(b1, codec, sim, tmp_path):
    """Errors against MuJoCo's IMU over 500 samples: per-axis mean = the drawn bias within 4 σ/√N + 0.5 LSB,
    std = σ within 10 % (standard error 3.2 %; measured ratios 0.96-1.03), the quaternion's small-angle error
    std = quat_noise within 10 % (measured 0.99-1.02); the drawn biases are within their bounds, the ones the
    truth records, and the same seed gives the same frames."""
    settings = CanEncodingSettings(gyro_noise=0.02, acc_noise=0.2, gyro_bias_bound=0.05, acc_bias_bound=0.5,
                                   quat_noise=0.01, jitter=0.0, seed=7)
    messages = encode_dataset(sim, codec, settings, robot=b1)
    resolved = settings.resolved()
    n = len(sim)
    imu = decode_imu(codec, messages)
    for kind, truth, sigma, bias, bound, lsb in (
            (GYRO, sim.extras["imu_gyro"], 0.02, resolved.gyro_bias, 0.05, GYRO_LSB),
            (ACCEL, sim.extras["imu_acc"], 0.2, resolved.acc_bias, 0.5, ACC_LSB)):
        err = imu[kind] - truth
        assert np.all(np.abs(bias) <= bound) and np.abs(bias).max() > 0.3 * bound
        np.testing.assert_allclose(err.mean(0), bias, rtol=0, atol=4 * sigma / np.sqrt(n) + 0.5 * lsb)
        np.testing.assert_allclose(err.std(0), sigma, rtol=0.10)
    true_q = base_quat_wxyz(sim.q)
    got = imu[QUATERNION] / np.linalg.norm(imu[QUATERNION], axis=1, keepdims=True)
    # small-angle error in the IMU frame: 2·vec(q_trueᶜ ⊗ q_meas)
    rel = np.array([pin.Quaternion(*x).inverse() * pin.Quaternion(*y)
                    for x, y in zip(true_q, got)])
    small = np.array([2 * r.coeffs()[:3] * np.sign(r.coeffs()[3]) for r in rel])
    np.testing.assert_allclose(small.std(0), 0.01, rtol=0.10)
    truth_path, _ = write_truth(tmp_path / "run.log", sim, settings, codec.mapping)
    recorded = TrajectoryDataset.load(truth_path).metadata["can_encoding"]["settings"]
    assert recorded["gyro_bias"] == list(resolved.gyro_bias) and recorded["acc_bias"] == list(resolved.acc_bias)
    again = encode_dataset(sim, codec, settings, robot=b1)
    assert [(m.timestamp, bytes(m.data)) for m in again] == [(m.timestamp, bytes(m.data)) for m in messages]
    other = decode_imu(codec, encode_dataset(sim, codec, settings.replace(seed=8), robot=b1))
    assert not np.array_equal(other[GYRO], imu[GYRO])


def test_jitter_and_phase_keep_each_buses_order(b1, codec, sim):
    """Jitter 50 µs and phases: the log is time-ordered, each bus sends its frames in the noiseless order with
    gaps of at least a frame's duration (95 µs for a reply at 1 Mbit/s); the first frame of each burst is
    ``start + t_k + phase + jitter`` (mean within 5 µs of the phase, measured 1.7 µs; std within 15 % of 50 µs,
    measured 50.0-51.7 µs)."""
    phase = {"can2": 2e-4, "can_imu": 4e-4}
    noisy = encode_dataset(sim, codec, CanEncodingSettings(jitter=5e-5, bus_phase=phase, start_time=START),
                           robot=b1)
    clean = encode_dataset(sim, codec, CanEncodingSettings.noiseless(start_time=START), robot=b1)
    stamps = np.array([m.timestamp for m in noisy])
    assert np.all(np.diff(stamps) >= 0)
    for bus in codec.mapping.buses:
        mine = [m for m in noisy if m.channel == bus]
        assert [(m.arbitration_id, m.data[0] if m.arbitration_id == 0 else None) for m in mine] == \
            [(m.arbitration_id, m.data[0] if m.arbitration_id == 0 else None) for m in clean if m.channel == bus]
        t = np.array([m.timestamp for m in mine])
        durations = frame_duration([len(m.data) for m in mine], 1e6)
        assert np.all(np.diff(t) >= durations[:-1] - 5e-7)  # float64 resolution at 1.7e9 s: 2.4e-7 s
        per_tick = 3
        offset = t[::per_tick][1:] - START - sim.t[1:]  # the first sample may be held at the origin
        assert abs(offset.mean() - phase.get(bus, 0.0)) < 5e-6, bus
        assert offset.std() == pytest.approx(5e-5, rel=0.15), bus
    assert frame_duration(6, 1e6) == pytest.approx(95e-6)


def test_dropped_frames_are_what_the_assembler_counts(b1, codec, sim):
    """drop_probability 0.1: 10 % ± 1 % of 7,500 frames lost (binomial std 0.35 %; measured 9.96 %); the
    assembler's gap count finds each lost one but those at the very start or end of a channel (within 1 %;
    measured 745 of 747)."""
    messages = encode_dataset(sim, codec, CanEncodingSettings(drop_probability=0.1, start_time=START), robot=b1)
    lost = len(sim) * 15 - len(messages)
    assert lost / (len(sim) * 15) == pytest.approx(0.1, abs=0.01)
    asm = StreamAssembler(codec)
    for m in messages:
        asm.on_message_received(m)
    assert 0.99 * lost <= asm.stats.dropped <= lost


# ---------------------------------------------------------------------------------------------- refusals
def test_settings_are_validated_and_round_trip():
    s = CanEncodingSettings(bus_phase={"can1": 1e-4, "can0": 0.0}, gyro_bias=[0.01, 0.0, -0.01])
    assert s.bus_phase == (("can0", 0.0), ("can1", 1e-4)) and s.phase("can1") == 1e-4 and s.phase("can3") == 0.0
    assert CanEncodingSettings.from_dict(json.loads(json.dumps(s.to_dict()))) == s
    quiet = CanEncodingSettings.noiseless()
    assert (quiet.gyro_noise, quiet.acc_noise, quiet.quat_noise, quiet.jitter, quiet.drop_probability) == (0,) * 5
    assert quiet.resolved().gyro_bias == (0.0, 0.0, 0.0) and quiet.resolved().acc_bias == (0.0, 0.0, 0.0)
    cases = [({"gyro_noise": -1.0}, "gyro_noise must be a finite number >= 0"),
             ({"imu_period": 0.0}, "imu_period must be a finite number > 0"),
             ({"drop_probability": 1.0}, r"drop_probability must be a probability in \[0, 1\)"),
             ({"acc_bias": [0.1, 0.2]}, "acc_bias must be None or three finite numbers"),
             ({"bus_phase": {"can0": -1e-3}}, "bus_phase must be a mapping bus name"),
             ({"seed": -2}, "seed must be an integer >= 0"),
             ({"jitter": float("nan")}, "jitter must be a finite number")]
    for change, message in cases:
        with pytest.raises(ConfigError, match=message):
            CanEncodingSettings.from_dict(change)
    with pytest.raises(ConfigError, match=r"unknown keys \['gyro_std'\]"):
        CanEncodingSettings.from_dict({"gyro_std": 0.1})


def test_encoding_refuses_data_it_cannot_send(b1, codec, panda, sim):
    small = sim.select(np.arange(20))
    with pytest.raises(DatasetError, match="data set is of robot 'b1', not 'panda'"):
        encode_dataset(small, CanCodec(default_mapping(panda), panda), robot=panda)
    with pytest.raises(ConfigError, match="mapping is for robot 'b1', not 'panda'"):
        encode_dataset(small, codec, robot=panda)
    bad = sim.select(np.arange(20))
    bad.v[7, 9] = np.nan  # arrays are writable after validation: the encoder checks again
    with pytest.raises(DatasetError, match="field 'v' has a non-finite value at sample 7"):
        encode_dataset(bad, codec, robot=b1)
    no_tau = replace(small, tau=np.zeros_like(small.tau))
    with pytest.raises(DatasetError, match="has no joint torques"):
        encode_dataset(no_tau, codec, robot=b1)
    two = replace(small, trajectory=np.repeat([0, 1], 10), t=np.tile(small.t[:10], 2))
    with pytest.raises(DatasetError, match="has 2 trajectories"):
        encode_dataset(two, codec, robot=b1)
    with pytest.raises(ConfigError, match=r"bus_phase names buses \['can7'\]"):
        encode_dataset(small, codec, CanEncodingSettings(bus_phase={"can7": 1e-4}), robot=b1)
    ungeared = default_mapping(b1)
    ungeared = replace(ungeared, joints=tuple(replace(ch, gear_ratio=1.0, offset=0.0) for ch in ungeared.joints))
    with pytest.raises(ConfigError, match=r"joint 'FL_calf_joint' \(bus 'can0', motor id 3\): motor-side torque "
                                          r".* outside the motor's range \[-18, 18\]"):
        encode_dataset(small, CanCodec(ungeared, b1), CanEncodingSettings.noiseless(), robot=b1)
    clipped = encode_dataset(small, CanCodec(ungeared, b1), CanEncodingSettings.noiseless(saturate=True),
                             robot=b1)
    knee = [CanCodec(ungeared, b1).decode(m.channel, 0, m.data).values[2] for m in clipped
            if m.channel == "can0" and m.data[0] == 3]
    assert max(abs(x) for x in knee) == pytest.approx(18.0)  # the firmware's saturation
    one_bus = default_mapping(b1)
    one_bus = replace(one_bus, joints=tuple(replace(ch, bus="can0", motor_id=k + 1)
                                           for k, ch in enumerate(one_bus.joints)), buses=())
    with pytest.raises(ConfigError, match=r"bus 'can0' would be loaded to 114 %"):
        encode_dataset(small, CanCodec(one_bus, b1), robot=b1)


# ---------------------------------------------------------------------------------------------- the command
def test_encode_can_command_writes_log_truth_and_mapping_and_refuses_to_overwrite(b1, codec, sim, tmp_path, capsys):
    data_path = sim.select(np.arange(100)).save(tmp_path / "b1.npz")
    given = tmp_path / "geared.json"
    given.write_text(json.dumps(codec.mapping.to_dict()))
    out = tmp_path / "logs" / "b1.blf"
    assert main(["encode-can", "--data", str(data_path), "--out", str(out), "--mapping", str(given), "--noiseless",
                 "--set", "start_time=1.7e9"]) == 0
    assert "wrote 1500 frames on 5 buses (can0, can1, can2, can3, can_imu)" in capsys.readouterr().out
    truth_path, mapping_path = truth_paths(out)
    assert truth_path.name == "b1.truth.npz" and mapping_path.name == "b1.mapping.json"
    assert CanMapping.read(mapping_path) == codec.mapping  # the one given, beside the log
    truth = TrajectoryDataset.load(truth_path)
    assert np.array_equal(truth.q, sim.q[:100]) and np.array_equal(truth.tau, sim.tau[:100])
    enc = truth.metadata["can_encoding"]
    assert enc["time_origin"] == 1.7e9 and enc["log"] == "b1.blf" and enc["settings"]["gyro_noise"] == 0.0
    assert truth.metadata["simulator"] == "mujoco"  # the data set's own metadata are kept
    first = next(iter(read_log(out, default_mapping(b1).buses)))
    assert abs(first.timestamp - 1.7e9) < 1e-6
    log_bytes = out.read_bytes()

    assert main(["encode-can", "--data", str(data_path), "--out", str(out), "--mapping", str(given)]) == 2
    assert "exist" in capsys.readouterr().err and out.read_bytes() == log_bytes
    assert main(["encode-can", "--data", str(data_path), "--out", str(out), "--force", "--seed", "3",
                 "--mapping", str(mapping_path), "--set", "start_time=1.7e9"]) == 0
    assert out.read_bytes() != log_bytes  # noisy now
    assert TrajectoryDataset.load(truth_path).metadata["can_encoding"]["settings"]["seed"] == 3


def test_encode_can_command_errors_exit_2_with_a_message(b1, panda, sim, tmp_path, capsys):
    data_path = sim.select(np.arange(20)).save(tmp_path / "b1.npz")
    out = tmp_path / "run.log"
    panda_mapping = tmp_path / "panda.json"
    panda_mapping.write_text(json.dumps(default_mapping(panda).to_dict()))
    direct = tmp_path / "direct_drive.json"  # b1's knees need 62 N·m: a direct-drive MIT motor carries 18
    direct.write_text(json.dumps(default_mapping(b1, geared=False).to_dict()))
    small = sim.select(np.arange(20))
    wrong = replace(small, robot="panda").save(tmp_path / "wrong.npz")  # b1's arrays, labelled panda
    cases = [(["--data", str(tmp_path / "missing.npz")], "data set file not found"),
             (["--data", str(wrong)], "nq=19, nv=18; robot 'panda' has nq=7, nv=7"),
             (["--data", str(data_path), "--mapping", str(panda_mapping)], "is for robot 'panda', not 'b1'"),
             (["--data", str(data_path), "--mapping", str(direct)],
              r"motor-side torque .* outside the motor's range .* set saturate=true"),
             (["--data", str(data_path), "--set", "gyro_std=1"], r"unknown keys \['gyro_std'\]"),
             (["--data", str(data_path), "--trajectory", "4"], r"--trajectory 4: .* has trajectories \[0\]")]
    for flags, message in cases:
        assert main(["encode-can", *flags, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("hybrid-felan encode-can: error:") and re.search(message, err), err
        assert not out.exists()
    assert main(["encode-can", "--data", str(data_path), "--out", str(tmp_path / "run.csv")]) == 2
    assert "unsupported log format '.csv'" in capsys.readouterr().err
    assert main(["encode-can", "--data", str(data_path), "--out", str(tmp_path / "run.blf")]) == 2
    assert "start_time 0 s is before 1990" in capsys.readouterr().err
