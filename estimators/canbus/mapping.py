"""Which CAN bus and motor id is which joint: the robot-side mapping file, validated against the robot model.

Joint side from motor side: ``q = sign · θ_m / gear + offset``, ``q̇ = sign · θ̇_m / gear``,
``τ = sign · gear · τ_m`` (``θ_m`` the motor's reported position, before the gearbox).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...config import Config, read_json
from ...errors import ConfigError
from .protocol import MOTOR_MODELS, MotorModel, motor_model

__all__ = ["JointChannel", "ImuChannel", "CanMapping", "default_mapping"]


@dataclass(frozen=True)
class JointChannel(Config):
    """One motor: its joint (Pinocchio joint name), bus name, motor id (byte 0 of its replies), sign, offset
    (rad, joint side), gear ratio (motor turns per joint turn) and motor model (name or ranges)."""

    joint: str
    bus: str
    motor_id: int
    sign: int = 1
    offset: float = 0.0
    gear_ratio: float = 1.0
    motor: str = "mit_mini_cheetah"

    def __post_init__(self):
        where = f"joint channel {self.joint!r}"
        if not isinstance(self.motor_id, int) or isinstance(self.motor_id, bool) or not 0 <= self.motor_id <= 255:
            raise ConfigError(f"{where}: motor_id must be an integer in 0..255, got {self.motor_id!r}")
        if self.sign not in (1, -1):
            raise ConfigError(f"{where}: sign must be 1 or -1, got {self.sign!r}")
        if not (np.isfinite(self.gear_ratio) and self.gear_ratio > 0):
            raise ConfigError(f"{where}: gear_ratio must be > 0, got {self.gear_ratio!r}")
        if not np.isfinite(self.offset):
            raise ConfigError(f"{where}: offset must be finite, got {self.offset!r}")
        if self.motor not in MOTOR_MODELS:
            raise ConfigError(f"{where}: unknown motor model {self.motor!r}; valid motor models: "
                              f"{', '.join(sorted(MOTOR_MODELS))}")

    @property
    def model(self) -> MotorModel:
        return motor_model(self.motor)


@dataclass(frozen=True)
class ImuChannel(Config):
    """The IMU: its bus and the frame it is mounted on (a Pinocchio frame; its axes are the IMU's)."""

    bus: str
    frame: str


@dataclass(frozen=True)
class CanMapping(Config):
    """The robot's CAN layout: one channel per actuated joint, the IMU, and the motors' reply id."""

    robot: str
    joints: tuple[JointChannel, ...]
    imu: ImuChannel | None = None
    reply_id: int = 0
    buses: tuple[str, ...] = field(default=())

    def __post_init__(self):
        seen: dict[tuple[str, int], str] = {}
        names: set[str] = set()
        for ch in self.joints:
            if not isinstance(ch, JointChannel):
                raise ConfigError(f"mapping of {self.robot}: joints must be JointChannel entries, got {ch!r}")
            if ch.joint in names:
                raise ConfigError(f"mapping of {self.robot}: joint {ch.joint!r} is mapped twice")
            names.add(ch.joint)
            key = (ch.bus, ch.motor_id)
            if key in seen:
                raise ConfigError(f"mapping of {self.robot}: joints {seen[key]!r} and {ch.joint!r} share bus "
                                  f"{ch.bus!r} motor id {ch.motor_id}")
            seen[key] = ch.joint
        buses = tuple(dict.fromkeys([ch.bus for ch in self.joints] + ([self.imu.bus] if self.imu else [])))
        if self.buses and set(self.buses) != set(buses):
            raise ConfigError(f"mapping of {self.robot}: buses {list(self.buses)} differ from the buses the "
                              f"channels use {list(buses)}")
        object.__setattr__(self, "buses", self.buses or buses)

    @classmethod
    def read(cls, path) -> "CanMapping":
        """Read a mapping JSON file (unknown keys and bad entries raise a ConfigError naming them)."""
        return cls.from_dict(read_json(path, "CAN mapping", expect=dict), where=f"CAN mapping {path}")

    def validate(self, robot) -> "CanMapping":
        """Check the mapping against a RobotModel: every actuated joint mapped once, no unknown joint, the IMU
        frame exists. Returns self.

        Raises
        ------
        ConfigError
            Naming the unknown joint, the unmapped joints or the unknown IMU frame.
        """
        if robot.name != self.robot:
            raise ConfigError(f"the CAN mapping is for robot {self.robot!r}, not {robot.name!r}")
        actuated = robot.joint_names
        for ch in self.joints:
            if ch.joint not in actuated:
                raise ConfigError(f"CAN mapping of {self.robot}: joint {ch.joint!r} (bus {ch.bus!r}, motor id "
                                  f"{ch.motor_id}) is not an actuated joint of the robot; actuated joints: "
                                  f"{', '.join(actuated)}")
        missing = [j for j in actuated if j not in {ch.joint for ch in self.joints}]
        if missing:
            raise ConfigError(f"CAN mapping of {self.robot}: no channel for joints {missing}")
        if self.imu is not None:
            try:
                robot.frame_id(self.imu.frame)
            except Exception as err:  # RobotModelError: re-raised in the mapping's words
                raise ConfigError(f"CAN mapping of {self.robot}: IMU frame {self.imu.frame!r} is not a frame of "
                                  "the robot") from err
        return self

    def joint_order(self, robot) -> np.ndarray:
        """(n_actuated,) index into ``joints`` of each actuated joint of ``robot``, in the robot's order."""
        index = {ch.joint: i for i, ch in enumerate(self.joints)}
        return np.array([index[j] for j in robot.joint_names], dtype=int)


def _default_imu_frame(robot) -> str:
    """The frame named ``imu`` / ``imu_link`` on the base when the URDF has one, else the base's first body."""
    frames = [f for f in robot.model.frames if f.parentJoint == 1]
    for name in ("imu", "imu_link"):
        if any(f.name == name for f in frames):
            return name
    bodies = [f.name for f in frames if str(f.type) == "BODY"]
    if not bodies:
        raise ConfigError(f"robot {robot.name} has no body frame on its base for the IMU: give imu_frame")
    return bodies[0]


def _gear_and_offset(robot, name: str, model: MotorModel) -> tuple[float, float]:
    """A gear ratio that fits the joint's effort limit into the motor's torque field (2 % margin, at least 1) and
    the offset of the middle of its position limits (0 without finite limits), so that its range fits."""
    j = robot.model.getJointId(name)
    iv, iq = robot.model.joints[j].idx_v, robot.model.joints[j].idx_q
    effort = float(robot.model.effortLimit[iv])
    gear = 1.0
    if np.isfinite(effort) and 0 < effort < 1e6:
        gear = max(1.0, round(1.02 * effort / model.torque.hi, 2))
    lo, hi = float(robot.model.lowerPositionLimit[iq]), float(robot.model.upperPositionLimit[iq])
    offset = round(0.5 * (lo + hi), 4) if np.isfinite(lo) and np.isfinite(hi) and hi - lo < 1e6 else 0.0
    return gear, offset


def default_mapping(robot, *, imu_frame: str | None = None, geared: bool = True) -> CanMapping:
    """One bus per chain (``can0``, ``can1``, …: a bus per leg, as quadrupeds are wired), motor ids 1, 2, … along
    each chain, unit sign, MIT mini-cheetah motors geared to the URDF's effort limits (gear ratio ``≥ 1.02 ×
    effort / 18 N·m``) and centred on the joint limits (offset); the IMU on the base's ``imu`` frame (or its
    first body) on its own bus ``can_imu`` for a floating base (none on a fixed base unless ``imu_frame`` is
    given). ``geared=False``: direct drive (gear ratio 1, no offset)."""
    motor = motor_model("mit_mini_cheetah")
    channels = []
    for b, chain in enumerate(robot.chains):
        for k, name in enumerate(chain.joint_names):
            gear, offset = _gear_and_offset(robot, name, motor) if geared else (1.0, 0.0)
            channels.append(JointChannel(joint=name, bus=f"can{b}", motor_id=k + 1, gear_ratio=gear, offset=offset))
    imu = None
    if robot.floating_base or imu_frame is not None:
        imu = ImuChannel(bus="can_imu", frame=imu_frame or _default_imu_frame(robot))
    return CanMapping(robot=robot.name, joints=tuple(channels), imu=imu)
