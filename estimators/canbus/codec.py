"""Frames to joint-side values and back, through the shipped DBC (cantools) and a :class:`CanMapping`.

:class:`CanCodec` decodes a frame's id and payload on a named bus into a :class:`DecodedFrame` (a joint's
``q``, ``q̇``, ``τ`` on the joint side, or an IMU vector), or raises :class:`FrameError` saying why the frame is
unusable (unknown id, unknown motor, truncated payload). It also encodes what a robot would send (the
simulator side), truncating the motor fields as the firmware does.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from ...errors import ConfigError, HybridFelanError, unknown_name_error
from .mapping import CanMapping
from .protocol import (
    COMMAND_BITS, IMU_ACCEL, IMU_GYRO, IMU_QUATERNION, MOTOR_COMMAND, MOTOR_REPLY, REPLY_BITS, load_dbc,
    quantize,
)

__all__ = ["FrameError", "DecodedFrame", "CanCodec", "FRAME_DECODERS", "JOINT", "GYRO", "ACCEL", "QUATERNION"]

JOINT, GYRO, ACCEL, QUATERNION = "joint", "gyro", "accel", "quaternion"
_IMU_FIELDS = {IMU_GYRO: (GYRO, ("gyro_x", "gyro_y", "gyro_z")),
               IMU_ACCEL: (ACCEL, ("acc_x", "acc_y", "acc_z")),
               IMU_QUATERNION: (QUATERNION, ("quat_w", "quat_x", "quat_y", "quat_z"))}


class FrameError(HybridFelanError, ValueError):
    """A frame that cannot be used; ``reason`` is one of ``unknown_id``, ``unknown_motor``, ``truncated``,
    ``unknown_bus``."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class DecodedFrame:
    """One decoded frame: ``kind`` (joint, gyro, accel, quaternion), ``index`` (the joint's index in the
    robot's actuated order; -1 for IMU frames) and ``values`` (joint: ``[q rad, q̇ rad/s, τ N·m]`` joint side;
    gyro rad/s, accel m/s², quaternion ``[w, x, y, z]``, IMU frame)."""

    kind: str
    index: int
    values: np.ndarray


#: the frame decoders by name: cantools (the reference) and byte operations on the same layout
FRAME_DECODERS = ("fast", "cantools")


@dataclass(frozen=True)
class _JointMap:
    """Raw motor fields to joint-side ``(q, q̇, τ)`` of one channel, as Python-float arithmetic (one formula for
    both decoders): ``x_m = u·scale + lo``, then sign, gear ratio and offset, folded into ``x = a·u + b``."""

    ap: float
    bp: float
    av: float
    bv: float
    at: float
    bt: float

    @classmethod
    def of(cls, ch) -> "_JointMap":
        m = ch.model
        scale = {f: (getattr(m, f).hi - getattr(m, f).lo) / (2 ** REPLY_BITS[f] - 1) for f in REPLY_BITS}
        sign, gear = ch.sign, ch.gear_ratio
        return cls(sign * scale["position"] / gear, sign * m.position.lo / gear + ch.offset,
                   sign * scale["velocity"] / gear, sign * m.velocity.lo / gear,
                   sign * scale["torque"] * gear, sign * m.torque.lo * gear)

    def values(self, p: int, v: int, t: int) -> tuple[float, float, float]:
        return (self.ap * p + self.bp, self.av * v + self.bv, self.at * t + self.bt)


def _check_fast_layout(reply, imu: dict) -> None:
    """The byte layout the fast decoder assumes is the DBC's (MIT reply; IMU little-endian signed int16s)."""
    expected = {"motor_id": (7, 8), "position": (15, 16), "velocity": (31, 12), "torque": (35, 12)}
    got = {s.name: (s.start, s.length) for s in reply.signals}
    ok = got == expected and all(s.byte_order == "big_endian" and not s.is_signed for s in reply.signals)
    for message in imu.values():
        ok &= all(s.byte_order == "little_endian" and s.is_signed and s.length == 16 and s.start == 16 * k
                  and s.offset == 0 for k, s in enumerate(message.signals))
    if not ok:
        raise ConfigError("the DBC's layout is not the one the fast decoder unpacks: use decoder='cantools'")


class CanCodec:
    """Decoder and encoder of one robot's CAN traffic.

    Parameters
    ----------
    mapping : CanMapping
        Validated against ``robot`` here.
    robot : RobotModel
        Gives the actuated joint order (``index`` of decoded joint frames).
    decoder : {"fast", "cantools"}
        How frames are unpacked (the same values to the bit).
    """

    def __init__(self, mapping: CanMapping, robot, *, decoder: str = "fast"):
        if decoder not in FRAME_DECODERS:
            raise unknown_name_error("frame decoder", decoder, FRAME_DECODERS, ConfigError)
        self.mapping = mapping.validate(robot)
        self.decoder = decoder
        self.db = load_dbc()
        self.reply = self.db.get_message_by_name(MOTOR_REPLY)
        self.command = self.db.get_message_by_name(MOTOR_COMMAND)
        self.imu = {name: self.db.get_message_by_name(name) for name in _IMU_FIELDS}
        self.imu_by_id = {m.frame_id: (m, *_IMU_FIELDS[name]) for name, m in self.imu.items()}
        order = {name: i for i, name in enumerate(robot.joint_names)}
        self.channels = {(ch.bus, ch.motor_id): (order[ch.joint], _JointMap.of(ch)) for ch in mapping.joints}
        self.joint_channel = {order[ch.joint]: ch for ch in mapping.joints}
        self.imu_bus = None if mapping.imu is None else mapping.imu.bus
        self.buses = frozenset(mapping.buses)
        self._reply_id, self._reply_length = mapping.reply_id, self.reply.length
        if decoder == "fast":
            _check_fast_layout(self.reply, self.imu)
            self._imu_fast = {m.frame_id: (struct.Struct(f"<{len(fields)}h"),
                                           tuple(m.get_signal_by_name(f).scale for f in fields), m.length)
                              for m, _, fields in self.imu_by_id.values()}

    # ------------------------------------------------------------------------------------------ decode
    def decode(self, bus: str, arbitration_id: int, data: bytes) -> DecodedFrame:
        """The frame's content, joint side; raise :class:`FrameError` for a frame that cannot be used.

        The ``"fast"`` decoder unpacks the DBC's fixed layout with byte operations (checked against the DBC at
        construction, and bit-exact against the ``"cantools"`` decoder on every frame in the tests).
        """
        kind, index, values = self.decode_values(bus, arbitration_id, data)
        return DecodedFrame(kind, index, np.array(values, dtype=float))

    def decode_values(self, bus: str, arbitration_id: int, data: bytes) -> tuple[str, int, tuple[float, ...]]:
        """:meth:`decode` as ``(kind, index, values)`` with a tuple of Python floats: the stream assembler's hot
        path (no array or object per frame)."""
        if bus not in self.buses:
            raise FrameError("unknown_bus", f"frame on bus {bus!r}, which the mapping does not have")
        if arbitration_id == self._reply_id:
            if len(data) < self._reply_length:
                raise FrameError("truncated", f"motor reply on bus {bus!r} has {len(data)} bytes, expected "
                                              f"{self._reply_length}")
            if self.decoder == "fast":
                b = data
                motor_id, p, v, t = b[0], (b[1] << 8) | b[2], (b[3] << 4) | (b[4] >> 4), ((b[4] & 0xF) << 8) | b[5]
            else:
                raw = self.reply.decode(bytes(data[:self._reply_length]), decode_choices=False, scaling=False)
                motor_id, p, v, t = raw["motor_id"], raw["position"], raw["velocity"], raw["torque"]
            found = self.channels.get((bus, motor_id))
            if found is None:
                raise FrameError("unknown_motor", f"reply of motor id {motor_id} on bus {bus!r}, which the "
                                                  "mapping does not have")
            return JOINT, found[0], found[1].values(p, v, t)
        found = self.imu_by_id.get(arbitration_id)
        if found is None or bus != self.imu_bus:
            raise FrameError("unknown_id", f"unknown CAN id 0x{arbitration_id:03X} on bus {bus!r}")
        message, kind, fields = found
        if self.decoder == "fast":
            unpack, scales, length = self._imu_fast[arbitration_id]
            if len(data) < length:
                raise FrameError("truncated", f"{message.name} frame on bus {bus!r} has {len(data)} bytes, "
                                              f"expected {length}")
            return kind, -1, tuple(r * s for r, s in zip(unpack.unpack_from(data), scales))
        if len(data) < message.length:
            raise FrameError("truncated", f"{message.name} frame on bus {bus!r} has {len(data)} bytes, expected "
                                          f"{message.length}")
        decoded = message.decode(bytes(data[:message.length]), decode_choices=False)
        return kind, -1, tuple(float(decoded[f]) for f in fields)

    # ------------------------------------------------------------------------------------------ encode
    def encode_reply(self, index: int, q: float, v: float, tau: float) -> tuple[str, int, bytes]:
        """``(bus, id, payload)`` of the reply of the motor of joint ``index`` (robot order), joint-side values
        converted to the motor side and truncated to the fixed-point fields as the firmware does."""
        ch = self.joint_channel[index]
        model = ch.model
        motor = {"position": ch.sign * (q - ch.offset) * ch.gear_ratio, "velocity": ch.sign * v * ch.gear_ratio,
                 "torque": ch.sign * tau / ch.gear_ratio}
        raw = {f: int(quantize(x, getattr(model, f), REPLY_BITS[f])) for f, x in motor.items()}
        payload = self.reply.encode({"motor_id": ch.motor_id, **raw}, scaling=False)
        return ch.bus, self.mapping.reply_id, payload

    def encode_command(self, index: int, q: float, v: float, kp: float, kd: float, tau: float
                       ) -> tuple[str, int, bytes]:
        """``(bus, id, payload)`` of an MIT-layout command to the motor of joint ``index`` (sent on its own id)."""
        ch = self.joint_channel[index]
        model = ch.model
        motor = {"position": ch.sign * (q - ch.offset) * ch.gear_ratio, "velocity": ch.sign * v * ch.gear_ratio,
                 "kp": kp / ch.gear_ratio ** 2, "kd": kd / ch.gear_ratio ** 2, "torque": ch.sign * tau / ch.gear_ratio}
        raw = {f: int(quantize(x, getattr(model, f), COMMAND_BITS[f])) for f, x in motor.items()}
        return ch.bus, ch.motor_id, self.command.encode(raw, scaling=False)

    def encode_imu(self, gyro, acc, quat_wxyz) -> list[tuple[str, int, bytes]]:
        """The three IMU frames ``(bus, id, payload)`` of one IMU sample (IMU frame; quaternion ``[w, x, y, z]``)."""
        if self.imu_bus is None:
            raise FrameError("unknown_bus", "the mapping has no IMU")
        out = []
        for name, values in ((IMU_GYRO, gyro), (IMU_ACCEL, acc), (IMU_QUATERNION, quat_wxyz)):
            message = self.imu[name]
            _, fields = _IMU_FIELDS[name]
            signals = {}
            for f, x in zip(fields, np.asarray(values, dtype=float)):
                sig = message.get_signal_by_name(f)
                signals[f] = float(np.clip(x, sig.minimum, sig.maximum))
            out.append((self.imu_bus, message.frame_id, message.encode(signals)))
        return out
