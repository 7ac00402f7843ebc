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


@dataclass(frozen=True)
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
        self._joint = np.full((n, 3), np.nan)
        self._joint_t = np.full(n, -np.inf)
        self._joint_last = [None] * n
        self._imu = {GYRO: np.full(3, np.nan), ACCEL: np.full(3, np.nan), QUATERNION: np.full(4, np.nan)}
        self._imu_t = {k: -np.inf for k in _IMU_KINDS}
        self._imu_last = {k: None for k in _IMU_KINDS}
        self._counts = dict.fromkeys(FRAME_COUNTERS, 0)
        self._stale: tuple[int, ...] = ()

    # ------------------------------------------------------------------------------------------ frames
    def on_message_received(self, msg: can.Message) -> None:
        """python-can's Listener hook: one frame from a bus, a Notifier or a log."""
        bus = self.channel_names.get(msg.channel, msg.channel)
        self.push(bus, msg.arbitration_id, msg.data, msg.timestamp, is_error=msg.is_error_frame)

    def push(self, bus, arbitration_id: int, data, timestamp: float, *, is_error: bool = False) -> bool:
        """Take one frame; True when it updated the state. Never raises on a bad frame: it is counted."""
        with self._lock:
            counts = self._counts
            counts["frames"] += 1
            if is_error:
                counts["error_frames"] += 1
                return False
            try:
                frame = self.codec.decode(str(bus), arbitration_id, data)
            except FrameError as err:
                counts[err.reason] += 1
                return False
            if frame.kind == JOINT:
                return self._take(frame.index, frame.values, timestamp, bytes(data), self._joint_t,
                                  self._joint_last, self._joint, self.limits.joint_period)
            return self._take(frame.kind, frame.values, timestamp, bytes(data), self._imu_t, self._imu_last,
                              self._imu, self.limits.imu_period)

    def _take(self, key, values, timestamp, payload, times, last, store, period) -> bool:
        counts = self._counts
        previous = times[key]
        if timestamp < previous:
            counts["out_of_order"] += 1
            return False
        if timestamp == previous and last[key] == payload:
            counts["duplicated"] += 1
            return False
        gap = timestamp - previous
        if previous != -math.inf and gap > self.limits.drop_factor * period:
            counts["dropped"] += int(round(gap / period)) - 1
        times[key] = timestamp
        last[key] = payload
        store[key] = values
        counts["used"] += 1
        return True

    # ------------------------------------------------------------------------------------------ state
    def sample(self, t: float) -> StreamSample:
        """The state at time ``t`` (s, the frames' clock): latest values, ages, stale channels."""
        with self._lock:
            joint_age = t - self._joint_t
            imu_age = np.array([t - self._imu_t[k] for k in _IMU_KINDS])
            stale = joint_age > self.limits.joint_stale
            self._stale = tuple(int(i) for i in np.flatnonzero(stale))
            return StreamSample(t=float(t), q=self._joint[:, 0].copy(), v=self._joint[:, 1].copy(),
                                tau=self._joint[:, 2].copy(), gyro=self._imu[GYRO].copy(),
                                acc=self._imu[ACCEL].copy(), quat=self._imu[QUATERNION].copy(),
                                joint_age=joint_age, imu_age=imu_age, stale=stale,
                                imu_stale=bool(self.codec.imu_bus is not None
                                               and (imu_age > self.limits.imu_stale).any()))

    @property
    def stats(self) -> StreamStats:
        """A snapshot of the counters."""
        with self._lock:
            return StreamStats(**self._counts, stale_joints=self._stale)
