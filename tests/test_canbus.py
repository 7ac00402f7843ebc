"""The CAN protocol: the shipped DBC against the MIT motor layout packed by hand, fixed-point round trips within
one LSB, joint-side conversions, the mapping's validation and the decoder's refusals."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from hybrid_felan.errors import ConfigError
from hybrid_felan.estimators.canbus import (
    REPLY_BITS, CanMapping, FieldRange, JointChannel, MotorModel, default_mapping, dequantize, load_dbc, quantize,
)
from hybrid_felan.estimators.canbus.codec import ACCEL, GYRO, JOINT, QUATERNION, CanCodec, FrameError


def mit_pack_reply(motor_id: int, p: int, v: int, t: int) -> bytes:
    """The reply bytes as the MIT mini-cheetah firmware packs them (independent of the DBC)."""
    return bytes([motor_id, p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (t >> 8), t & 0xFF])


def mit_pack_command(p: int, v: int, kp: int, kd: int, t: int) -> bytes:
    return bytes([p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (kp >> 8), kp & 0xFF, kd >> 4,
                  ((kd & 0xF) << 4) | (t >> 8), t & 0xFF])


@pytest.fixture(scope="module")
def codec(b1):
    return CanCodec(default_mapping(b1, geared=False), b1)


@given(st.integers(0, 255), st.integers(0, 2 ** 16 - 1), st.integers(0, 4095), st.integers(0, 4095))
@settings(max_examples=300, deadline=None)
def test_dbc_reply_layout_is_the_mit_layout(motor_id, p, v, t):
    reply = load_dbc().get_message_by_name("MotorReply")
    payload = reply.encode({"motor_id": motor_id, "position": p, "velocity": v, "torque": t}, scaling=False)
    assert payload == mit_pack_reply(motor_id, p, v, t)
    assert reply.decode(payload, scaling=False) == {"motor_id": motor_id, "position": p, "velocity": v, "torque": t}


@given(*(st.integers(0, 2 ** b - 1) for b in (16, 12, 12, 12, 12)))
@settings(max_examples=200, deadline=None)
def test_dbc_command_layout_is_the_mit_layout(p, v, kp, kd, t):
    command = load_dbc().get_message_by_name("MotorCommand")
    raw = {"position": p, "velocity": v, "kp": kp, "kd": kd, "torque": t}
    assert command.encode(raw, scaling=False) == mit_pack_command(p, v, kp, kd, t)


def test_quantize_truncates_like_the_firmware():
    rng = FieldRange(-12.5, 12.5)
    assert quantize(-12.5, rng, 16) == 0 and quantize(12.5, rng, 16) == 65535
    assert quantize(100.0, rng, 16) == 65535 and quantize(-100.0, rng, 16) == 0  # clipped
    lsb = 25.0 / 65535
    x = dequantize(1000, rng, 16)
    assert quantize(x + 0.9 * lsb, rng, 16) == 1000  # truncation, where rounding would give 1001
    with pytest.raises(ConfigError, match="finite lo < hi"):
        FieldRange(1.0, 1.0)


@given(st.floats(-12.5, 12.5), st.floats(-65, 65), st.floats(-18, 18), st.integers(0, 11))
@example(q=0.0, v=0.0, tau=17.999999999999996, joint=0)  # rounds up to the top code
@settings(max_examples=300, deadline=None)
def test_joint_reply_round_trip_within_one_lsb(codec, q, v, tau, joint):
    bus, frame_id, payload = codec.encode_reply(joint, q, v, tau)
    frame = codec.decode(bus, frame_id, payload)
    assert frame.kind == JOINT and frame.index == joint
    model = MotorModel()
    for x, got, field in zip((q, v, tau), frame.values, ("position", "velocity", "torque")):
        lsb = model.lsb(field)
        assert -1e-9 * lsb <= x - got <= lsb * (1 + 1e-9)  # truncation: not above (to rounding), under one LSB


@given(st.lists(st.floats(-30, 30), min_size=3, max_size=3), st.lists(st.floats(-300, 300), min_size=3, max_size=3),
       st.lists(st.floats(-1, 1), min_size=4, max_size=4))
@settings(max_examples=200, deadline=None)
def test_imu_round_trip_within_one_lsb(codec, gyro, acc, quat):
    decoded = {f.kind: f.values for f in (codec.decode(*frame) for frame in codec.encode_imu(gyro, acc, quat))}
    assert np.all(np.abs(decoded[GYRO] - gyro) <= 0.001 * (1 + 1e-9))
    assert np.all(np.abs(decoded[ACCEL] - acc) <= 0.01 * (1 + 1e-9))
    assert np.all(np.abs(decoded[QUATERNION] - quat) <= 1 / 32767 * (1 + 1e-9))


def test_sign_gear_and_offset_convert_motor_side_to_joint_side(b1):
    mapping = default_mapping(b1)
    chans = list(mapping.joints)
    chans[2] = replace(chans[2], sign=-1, gear_ratio=9.0, offset=0.2)
    codec = CanCodec(replace(mapping, joints=tuple(chans)), b1)
    bus, frame_id, payload = codec.encode_reply(2, 0.7, 1.5, 30.0)
    raw = load_dbc().get_message_by_name("MotorReply").decode(payload, scaling=False)
    model = MotorModel()
    # motor side: θ = -(0.7 - 0.2)·9, θ̇ = -1.5·9, τ_m = -30 / 9
    assert dequantize(raw["position"], model.position, 16) == pytest.approx(-4.5, abs=model.lsb("position"))
    assert dequantize(raw["velocity"], model.velocity, 12) == pytest.approx(-13.5, abs=model.lsb("velocity"))
    assert dequantize(raw["torque"], model.torque, 12) == pytest.approx(-30 / 9, abs=model.lsb("torque"))
    q, v, tau = codec.decode(bus, frame_id, payload).values
    assert q == pytest.approx(0.7, abs=model.lsb("position") / 9)
    assert v == pytest.approx(1.5, abs=model.lsb("velocity") / 9)
    assert tau == pytest.approx(30.0, abs=model.lsb("torque") * 9)


def test_decoder_refuses_unusable_frames_with_their_reason(codec):
    bus, frame_id, payload = codec.encode_reply(0, 0.0, 0.0, 0.0)
    cases = [((bus, frame_id, payload[:5]), "truncated", "has 5 bytes, expected 6"),
             ((bus, 0x3FF, payload), "unknown_id", "unknown CAN id 0x3FF"),
             ((bus, frame_id, bytes([77]) + payload[1:]), "unknown_motor", "motor id 77"),
             (("can9", frame_id, payload), "unknown_bus", "bus 'can9'"),
             ((bus, 0x100, bytes(6)), "unknown_id", "0x100 on bus 'can0'")]  # an IMU id on a motor bus
    for args, reason, message in cases:
        with pytest.raises(FrameError, match=message) as err:
            codec.decode(*args)
        assert err.value.reason == reason


def test_mapping_validation_names_the_bad_entry(b1, panda):
    mapping = default_mapping(b1)
    assert mapping.buses == ("can0", "can1", "can2", "can3", "can_imu")
    assert mapping.validate(b1) is mapping
    bad = replace(mapping, joints=mapping.joints[:-1] + (replace(mapping.joints[-1], joint="RR_knee"),))
    with pytest.raises(ConfigError, match="joint 'RR_knee' .*is not an actuated joint"):
        bad.validate(b1)
    with pytest.raises(ConfigError, match=r"no channel for joints \['RR_calf_joint'\]"):
        replace(mapping, joints=mapping.joints[:-1]).validate(b1)
    with pytest.raises(ConfigError, match="share bus 'can0' motor id 1"):
        replace(mapping, joints=mapping.joints + (replace(mapping.joints[0], joint="extra"),))
    with pytest.raises(ConfigError, match="is mapped twice"):
        replace(mapping, joints=mapping.joints + (replace(mapping.joints[0], motor_id=9),))
    with pytest.raises(ConfigError, match="for robot 'b1', not 'panda'"):
        mapping.validate(panda)
    with pytest.raises(ConfigError, match="IMU frame 'nowhere'"):
        replace(mapping, imu=replace(mapping.imu, frame="nowhere")).validate(b1)
    with pytest.raises(ConfigError, match="sign must be 1 or -1"):
        JointChannel(joint="j", bus="can0", motor_id=1, sign=2)
    with pytest.raises(ConfigError, match="unknown motor model 'ak70'"):
        JointChannel(joint="j", bus="can0", motor_id=1, motor="ak70")
    with pytest.raises(ConfigError, match="motor_id must be an integer in 0..255"):
        JointChannel(joint="j", bus="can0", motor_id=300)


def test_mapping_file_round_trips_and_rejects_unknown_keys(b1, tmp_path):
    mapping = default_mapping(b1)
    path = tmp_path / "mapping.json"
    path.write_text(json.dumps(mapping.to_dict()))
    assert CanMapping.read(path) == mapping
    d = mapping.to_dict()
    d["joints"][3]["gear"] = 6
    path.write_text(json.dumps(d))
    with pytest.raises(ConfigError, match=r"unknown keys \['gear'\] in CAN mapping .*joints\[3\]"):
        CanMapping.read(path)


def test_reply_bits_match_the_dbc():
    reply = load_dbc().get_message_by_name("MotorReply")
    assert {s.name: s.length for s in reply.signals if s.name in REPLY_BITS} == REPLY_BITS


@pytest.fixture(scope="module")
def reference_codec(b1):
    return CanCodec(default_mapping(b1, geared=False), b1, decoder="cantools")


@given(st.sampled_from(["can0", "can1", "can2", "can3", "can_imu", "can9"]),
       st.one_of(st.just(0), st.sampled_from([0x100, 0x101, 0x102]), st.integers(0, 0x7FF)),
       st.binary(min_size=0, max_size=8))
@settings(max_examples=3000, deadline=None)
def test_fast_decoder_is_bit_exact_against_cantools_on_random_frames(codec, reference_codec, bus, frame_id, payload):
    """Every frame: the same values to the bit, or the same refusal."""
    try:
        expected = reference_codec.decode(bus, frame_id, payload)
    except FrameError as err:
        with pytest.raises(FrameError) as got:
            codec.decode(bus, frame_id, payload)
        assert got.value.reason == err.reason and str(got.value) == str(err)
        return
    frame = codec.decode(bus, frame_id, payload)
    assert (frame.kind, frame.index) == (expected.kind, expected.index)
    assert frame.values.tobytes() == expected.values.tobytes()


def test_fast_decoder_is_bit_exact_on_every_frame_of_a_stream(b1):
    chans = list(default_mapping(b1).joints)
    chans[4] = replace(chans[4], sign=-1, gear_ratio=6.33, offset=0.1)
    mapping = replace(default_mapping(b1), joints=tuple(chans))
    fast, ref = CanCodec(mapping, b1), CanCodec(mapping, b1, decoder="cantools")
    rng = np.random.default_rng(0)
    frames = [fast.encode_reply(j, *rng.uniform(-1, 1, 3) * (1.5, 20, 15)) for _ in range(100) for j in range(12)]
    frames += [f for _ in range(100) for f in fast.encode_imu(rng.normal(size=3), rng.normal(size=3) * 5,
                                                               rng.uniform(-1, 1, 4))]
    for bus, frame_id, payload in frames:
        assert fast.decode(bus, frame_id, payload).values.tobytes() == ref.decode(bus, frame_id, payload).values.tobytes()



def test_unknown_decoder_is_named(b1):
    with pytest.raises(ConfigError, match="unknown frame decoder 'numba'.*cantools, fast"):
        CanCodec(default_mapping(b1), b1, decoder="numba")


def test_the_default_mapping_gears_each_motor_to_its_joint(b1):
    """The MIT motor carries ±18 N·m and ±12.5 rad motor side: the default gear fits each joint's URDF effort
    limit into the torque field (b1's knees: 140 N·m) and its offset centres the joint limits in the position
    field (independent check from the URDF's limits)."""
    mapping = default_mapping(b1)
    model = b1.model
    for ch in mapping.joints:
        j = model.getJointId(ch.joint)
        effort = model.effortLimit[model.joints[j].idx_v]
        lo, hi = model.lowerPositionLimit[model.joints[j].idx_q], model.upperPositionLimit[model.joints[j].idx_q]
        assert effort / ch.gear_ratio <= 18.0 < 1.05 * effort / ch.gear_ratio
        assert ch.gear_ratio * max(hi - ch.offset, ch.offset - lo) <= 12.5
    knee = next(ch for ch in mapping.joints if ch.joint == "FL_calf_joint")
    assert knee.gear_ratio == pytest.approx(1.02 * 140 / 18, abs=0.01) and knee.offset == pytest.approx(-1.6)
    assert {ch.gear_ratio for ch in default_mapping(b1, geared=False).joints} == {1.0}

