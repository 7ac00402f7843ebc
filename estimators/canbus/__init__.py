"""The robot's CAN bus: the shipped DBC, fixed-point motor maps, and the joint / IMU mapping file.

Torch-free (the online path). Frames are decoded through cantools; python-can provides the buses and logs.
"""

from .encoder import CanEncodingSettings, encode_dataset, frame_duration, imu_signals, truth_paths, write_truth
from .mapping import CanMapping, ImuChannel, JointChannel, default_mapping
from .protocol import (
    COMMAND_BITS, DBC_FILE, IMU_ACCEL, IMU_GYRO, IMU_QUATERNION, MOTOR_COMMAND, MOTOR_MODELS, MOTOR_REPLY, REPLY_BITS,
    FieldRange, MotorModel, dequantize, load_dbc, motor_model, quantize,
)

__all__ = [
    "CanEncodingSettings", "encode_dataset", "frame_duration", "imu_signals", "truth_paths", "write_truth",
    "CanMapping", "ImuChannel", "JointChannel", "default_mapping",
    "COMMAND_BITS", "DBC_FILE", "IMU_ACCEL", "IMU_GYRO", "IMU_QUATERNION", "MOTOR_COMMAND", "MOTOR_MODELS",
    "MOTOR_REPLY", "REPLY_BITS", "FieldRange", "MotorModel", "dequantize", "load_dbc", "motor_model", "quantize",
]
