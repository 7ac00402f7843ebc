"""Stream assembly: CAN frames from any number of buses into one robot state per control tick.

:class:`StreamAssembler` is a ``can.Listener`` (give it to a ``can.Notifier`` over one or several buses, or feed
it a log with :func:`hybrid_felan.estimators.canbus.logs.replay`). It keeps the latest joint and IMU values with
their frame timestamps; :meth:`StreamAssembler.sample` gives the state at a tick with each channel's age and the
joints that went stale. Bad frames never raise: dropped (gaps), duplicated, out-of-order, truncated, unknown-id,
unknown-motor, unknown-bus and error frames are counted in :class:`StreamStats`.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Mapping

import can
import numpy as np

from ...config import Config
from ...errors import ConfigError
from .codec import ACCEL, GYRO, JOINT, QUATERNION, CanCodec, FrameError

__all__ = ["StreamLimits", "StreamStats", "StreamSample", "StreamAssembler", "FRAME_COUNTERS"]

#: the counters of :class:`StreamStats`, in report order
FRAME_COUNTERS = ("frames", "used", "duplicated", "out_of_order", "dropped", "truncated", "unknown_id",
                  "unknown_motor", "unknown_bus", "error_frames")
_IMU_KINDS = (GYRO, ACCEL, QUATERNION)


@dataclass(frozen=True)
class StreamLimits(Config):
    """Timing of the streams (s): the nominal period of each joint's and IMU field's frames (a gap longer than
    ``drop_factor`` periods counts the missing frames as dropped) and the age beyond which a channel is stale."""

    joint_period: float = 0.001
    imu_period: float = 0.001
    drop_factor: float = 1.5
    joint_stale: float = 0.010
    imu_stale: float = 0.010

    def __post_init__(self):
        for name in ("joint_period", "imu_period", "joint_stale", "imu_stale"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ConfigError(f"stream limit {name} must be > 0 s, got {getattr(self, name)!r}")
        if not self.drop_factor > 1:
            raise ConfigError(f"stream limit drop_factor must be > 1, got {self.drop_factor!r}")


@dataclass(frozen=True)
class StreamStats:
    """Frame counters (see ``FRAME_COUNTERS``) and the joints (robot order indices) stale at the last sample."""

    frames: int
    used: int
    duplicated: int
    out_of_order: int
    dropped: int
    truncated: int
    unknown_id: int
    unknown_motor: int
    unknown_bus: int
    error_frames: int
    stale_joints: tuple[int, ...]

    @property
    def bad(self) -> int:
        """Frames that carried nothing usable."""
        return self.frames - self.used

    def to_dict(self) -> dict:
        return {**{k: getattr(self, k) for k in FRAME_COUNTERS}, "stale_joints": list(self.stale_joints)}


@dataclass(slots=True)
class StreamSample:
    """The robot's state at time ``t`` from the latest frames (joint side, robot order; IMU frame).

    Attributes
    ----------
    t : float, s
    q, v, tau : (n_actuated,) rad, rad/s, N·m (NaN until a joint's first frame)
    gyro, acc : (3,) rad/s, m/s²; quat : (4,) ``[w, x, y, z]``
    joint_age : (n_actuated,) s since each joint's frame (inf before the first)
    imu_age : (3,) s since the gyro, accelerometer and quaternion frames
    stale : (n_actuated,) bool, joints older than the limit; ``imu_stale`` bool

    A plain (slotted) dataclass: one is made per control tick, and a frozen one costs a third more.
    """

    t: float
    q: np.ndarray
    v: np.ndarray
    tau: np.ndarray
    gyro: np.ndarray
    acc: np.ndarray
    quat: np.ndarray
    joint_age: np.ndarray
    imu_age: np.ndarray
    stale: np.ndarray
    imu_stale: bool

    @property
    def complete(self) -> bool:
        """Every joint and IMU field is fresh."""
        return not (self.stale.any() or self.imu_stale)


class StreamAssembler(can.Listener):
    """Latest joint and IMU values of one robot from CAN frames, with statistics and staleness.

    Parameters
    ----------
    codec : CanCodec
    limits : StreamLimits
    channel_names : mapping, optional
        ``msg.channel`` -> bus name of the mapping, for interfaces and log formats whose channels are numbers or
        device names (ASC / BLF channels ``1, 2, …``); by default the channel is the bus name.
    """

    def __init__(self, codec: CanCodec, *, limits: StreamLimits | None = None,
                 channel_names: Mapping | None = None):
        self.codec = codec
        self.limits = limits or StreamLimits()
        self.channel_names = dict(channel_names or {})
        n = len(codec.joint_channel)
        self.n_joints = n
        self._lock = threading.Lock()
        self._joint = [(math.nan,) * 3] * n  # latest (q, q̇, τ) per joint: tuples, arrays only at sample time
        self._joint_t = [-math.inf] * n
        self._joint_last = [None] * n
        self._imu = {GYRO: (math.nan,) * 3, ACCEL: (math.nan,) * 3, QUATERNION: (math.nan,) * 4}
        self._imu_t = {k: -np.inf for k in _IMU_KINDS}
        self._imu_last = {k: None for k in _IMU_KINDS}
        self._counts = dict.fromkeys(FRAME_COUNTERS, 0)
        self._stale: tuple[int, ...] = ()
        self._decode = codec.decode_values
        self._joint_gap = self.limits.drop_factor * self.limits.joint_period
        self._imu_gap = self.limits.drop_factor * self.limits.imu_period

    # ------------------------------------------------------------------------------------------ frames
    def on_message_received(self, msg: can.Message) -> None:
        """python-can's Listener hook: one frame from a bus, a Notifier or a log."""
        channel = msg.channel
        self._push(self.channel_names.get(channel, channel), msg.arbitration_id, msg.data, msg.timestamp,
                   msg.is_error_frame)

    def push(self, bus, arbitration_id: int, data, timestamp: float, *, is_error: bool = False) -> bool:
        """Take one frame; True when it updated the state. Never raises on a bad frame: it is counted."""
        return self._push(bus, arbitration_id, data, timestamp, is_error)

    def _push(self, bus, arbitration_id: int, data, timestamp: float, is_error: bool) -> bool:
        with self._lock:
            counts = self._counts
            counts["frames"] += 1
            if is_error:
                counts["error_frames"] += 1
                return False
            try:
                kind, index, values = self._decode(bus if bus.__class__ is str else str(bus), arbitration_id, data)
            except FrameError as err:
                counts[err.reason] += 1
                return False
            if kind == JOINT:
                return self._take(index, values, timestamp, data, self._joint_t, self._joint_last, self._joint,
                                  self._joint_gap)
            return self._take(kind, values, timestamp, data, self._imu_t, self._imu_last, self._imu, self._imu_gap)

    def _take(self, key, values, timestamp, payload, times, last, store, gap_limit) -> bool:
        counts = self._counts
        previous = times[key]
        if timestamp < previous:
            counts["out_of_order"] += 1
            return False
        payload = bytes(payload)
        if timestamp == previous and last[key] == payload:
            counts["duplicated"] += 1
            return False
        if timestamp - previous > gap_limit and previous != -math.inf:
            counts["dropped"] += int(round((timestamp - previous) / (gap_limit / self.limits.drop_factor))) - 1
        times[key] = timestamp
        last[key] = payload
        store[key] = values
        counts["used"] += 1
        return True

    # ------------------------------------------------------------------------------------------ state
    def sample(self, t: float) -> StreamSample:
        """The state at time ``t`` (s, the frames' clock): latest values, ages, stale channels."""
        with self._lock:
            limits = self.limits
            ages = [t - x for x in self._joint_t]
            stale_idx = tuple(i for i, a in enumerate(ages) if a > limits.joint_stale)
            self._stale = stale_idx
            stale = np.zeros(self.n_joints, dtype=bool)
            if stale_idx:
                stale[list(stale_idx)] = True
            imu_ages = [t - self._imu_t[k] for k in _IMU_KINDS]
            joint = np.array(self._joint, dtype=float).T
            imu = self._imu
            return StreamSample(t=float(t), q=joint[0], v=joint[1], tau=joint[2], gyro=np.array(imu[GYRO]),
                                acc=np.array(imu[ACCEL]), quat=np.array(imu[QUATERNION]),
                                joint_age=np.array(ages), imu_age=np.array(imu_ages), stale=stale,
                                imu_stale=self.codec.imu_bus is not None and max(imu_ages) > limits.imu_stale)

    @property
    def stats(self) -> StreamStats:
        """A snapshot of the counters."""
        with self._lock:
            return StreamStats(**self._counts, stale_joints=self._stale)
