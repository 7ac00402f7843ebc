"""The robot's CAN protocol: the shipped DBC (cantools) and the per-motor fixed-point maps of the MIT layout.

Motor replies carry raw unsigned fields (16-bit position, 12-bit velocity, 12-bit torque); a motor model
gives their ranges and ``x = u (x_max − x_min) / (2^bits − 1) + x_min`` maps them to SI units. Encoding
truncates toward ``x_min`` as the motor firmware does (``(int)((x − x_min) · (2^bits − 1) / (x_max − x_min))``);
cantools would round. IMU frames are plain scaled signed fields decoded by cantools.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import cantools
import numpy as np

from ...config import Config
from ...errors import ConfigError, unknown_name_error

__all__ = [
    "DBC_FILE", "load_dbc", "FieldRange", "MotorModel", "MOTOR_MODELS", "motor_model", "quantize", "dequantize",
    "REPLY_BITS", "COMMAND_BITS", "MOTOR_REPLY", "MOTOR_COMMAND", "IMU_GYRO", "IMU_ACCEL", "IMU_QUATERNION",
]

DBC_FILE = "robot.dbc"
MOTOR_REPLY, MOTOR_COMMAND = "MotorReply", "MotorCommand"
IMU_GYRO, IMU_ACCEL, IMU_QUATERNION = "ImuGyro", "ImuAccel", "ImuQuaternion"
#: raw field widths of a reply and of a command (bits)
REPLY_BITS = {"position": 16, "velocity": 12, "torque": 12}
COMMAND_BITS = {"position": 16, "velocity": 12, "kp": 12, "kd": 12, "torque": 12}


@lru_cache(maxsize=1)
def load_dbc() -> cantools.database.Database:
    """The DBC shipped with the package (motor replies and commands, IMU gyro, accelerometer, quaternion)."""
    text = resources.files(__package__).joinpath(DBC_FILE).read_text()
    return cantools.database.load_string(text, database_format="dbc")


@dataclass(frozen=True)
class FieldRange(Config):
    """The physical range ``[lo, hi]`` of one fixed-point field (SI units of the field)."""

    lo: float
    hi: float

    def __post_init__(self):
        if not (np.isfinite(self.lo) and np.isfinite(self.hi) and self.hi > self.lo):
            raise ConfigError(f"a field range needs finite lo < hi, got [{self.lo!r}, {self.hi!r}]")


@dataclass(frozen=True)
class MotorModel(Config):
    """Ranges of a motor's fixed-point fields: rad, rad/s, N·m (motor side), N·m/rad, N·m·s/rad."""

    position: FieldRange = FieldRange(-12.5, 12.5)
    velocity: FieldRange = FieldRange(-65.0, 65.0)
    torque: FieldRange = FieldRange(-18.0, 18.0)
    kp: FieldRange = FieldRange(0.0, 500.0)
    kd: FieldRange = FieldRange(0.0, 5.0)

    def lsb(self, field: str) -> float:
        """One least significant bit of ``field`` in SI units."""
        r = getattr(self, field)
        bits = {**REPLY_BITS, **COMMAND_BITS}[field]
        return (r.hi - r.lo) / (2 ** bits - 1)


#: motor models by name; a mapping may also give its own ranges
MOTOR_MODELS = {"mit_mini_cheetah": MotorModel()}


def motor_model(name_or_model) -> MotorModel:
    """A MotorModel from a registered name, a mapping of ranges, or a MotorModel."""
    if isinstance(name_or_model, MotorModel):
        return name_or_model
    if isinstance(name_or_model, str):
        if name_or_model not in MOTOR_MODELS:
            raise unknown_name_error("motor model", name_or_model, MOTOR_MODELS, ConfigError)
        return MOTOR_MODELS[name_or_model]
    return MotorModel.from_dict(name_or_model, where="motor model")


def quantize(x, rng: FieldRange, bits: int) -> np.ndarray:
    """Raw unsigned integers of physical values ``x`` as the firmware computes them (clip, then truncate)."""
    top = 2 ** bits - 1
    x = np.clip(np.asarray(x, dtype=float), rng.lo, rng.hi)
    return np.floor((x - rng.lo) * (top / (rng.hi - rng.lo))).astype(np.int64).clip(0, top)


def dequantize(u, rng: FieldRange, bits: int) -> np.ndarray:
    """Physical values of raw unsigned integers ``u``: ``u (hi − lo) / (2^bits − 1) + lo``."""
    return np.asarray(u, dtype=float) * ((rng.hi - rng.lo) / (2 ** bits - 1)) + rng.lo
