"""Any data set as the CAN traffic a real robot would send: motor replies and IMU frames with noise and timing.

:func:`encode_dataset` turns a :class:`~hybrid_felan.data.TrajectoryDataset` into time-ordered ``can.Message``
frames through a :class:`CanCodec` (joint side to motor side: sign, offset, gear ratio, the firmware's
fixed-point truncation; the IMU fields as the DBC scales them). :func:`imu_signals` gives what an ideal IMU on
a Pinocchio frame measures; :class:`CanEncodingSettings` adds the sensor noise, biases and bus timing.
:func:`write_truth` stores the data set beside the log with the settings and the log's time origin, so that
estimates read from the log can be scored against it (log time = ``start_time + t``).

Bus timing: every bus is a serial line. A frame of ``n`` data bytes occupies it ``(47 + 8n) / bitrate`` s (a
standard frame without stuff bits); the frames of one tick queue behind each other, so a frame is stamped
``max(start_time + t_k + phase_bus + jitter, previous frame on the bus + its duration)``: jitter delays a burst
but never reorders a bus's frames.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pinocchio as pin

from ...config import Config, is_integer, is_number, to_jsonable
from ...errors import ConfigError, DatasetError
from .codec import CanCodec
from .mapping import CanMapping

__all__ = ["CanEncodingSettings", "imu_signals", "encode_dataset", "frame_duration", "truth_paths", "write_truth",
           "check_log_origin", "BLF_EARLIEST_START"]

#: independent random streams of one seed (changing one noise never changes another's draws)
_STREAMS = ("bias", "gyro", "acc", "quat", "jitter", "drop")
#: s, 1990-01-01: python-can's BLF writer stores an earlier start as "no date", and the log then reads back
#: shifted to start at 0
BLF_EARLIEST_START = 631152000.0
_FRAME_OVERHEAD_BITS = 47  # SOF, 11-bit id, RTR, IDE, r0, DLC, CRC, delimiters, ACK, EOF, IFS


def frame_duration(n_bytes, bitrate: float):
    """Time a standard (11-bit id) data frame of ``n_bytes`` occupies a bus of ``bitrate`` bit/s, s
    (``(47 + 8n) / bitrate``, without stuff bits)."""
    return (_FRAME_OVERHEAD_BITS + 8 * np.asarray(n_bytes)) / bitrate


@dataclass(frozen=True)
class CanEncodingSettings(Config):
    """Sensor noise and bus timing of :func:`encode_dataset` (SI units; one seed for every draw).

    Attributes
    ----------
    gyro_noise, acc_noise : float, rad/s and m/s²
        White-noise standard deviation of each gyro / accelerometer axis, per frame.
    gyro_bias, acc_bias : (3,) floats or None, rad/s and m/s²
        Constant bias of each axis (IMU frame); ``None``: drawn uniformly in ``±gyro_bias_bound`` /
        ``±acc_bias_bound`` from the seed (:meth:`resolved` gives the drawn values).
    gyro_bias_bound, acc_bias_bound : float, rad/s and m/s²
    quat_noise : float, rad
        Standard deviation of each axis of a small rotation applied in the IMU frame, ``q ⊗ Exp(δθ)``.
    joint_period, imu_period : float, s
        Nominal period of each motor's replies and of the IMU's frames; a data set sampled faster is
        decimated (a sample is sent once at least 0.9 period has passed since the last one sent).
    bus_phase : pairs (bus, s) or mapping bus -> s
        Offset of each bus's frames after the sample time (buses not listed: 0).
    jitter : float, s
        Standard deviation of each frame's timing jitter (then queued on its bus, see the module docstring).
    bitrate : float, bit/s
        Of every bus (frame durations, the queueing and the bus-load check).
    drop_probability : float
        Probability that a frame is lost (independently per frame), in [0, 1).
    saturate : bool
        Clip joint values beyond a motor field's range as the firmware does; ``False``: refuse them (the log
        would not carry the data).
    start_time : float, s
        Log time of the data set's ``t = 0``: a frame of sample ``k`` is stamped ``start_time + t_k + …``.
    seed : int
    """

    gyro_noise: float = 0.005
    acc_noise: float = 0.05
    gyro_bias: tuple[float, float, float] | None = None
    acc_bias: tuple[float, float, float] | None = None
    gyro_bias_bound: float = 0.01
    acc_bias_bound: float = 0.1
    quat_noise: float = 0.002
    joint_period: float = 0.001
    imu_period: float = 0.001
    bus_phase: tuple[tuple[str, float], ...] = ()
    jitter: float = 2e-5
    bitrate: float = 1e6
    drop_probability: float = 0.0
    saturate: bool = False
    start_time: float = 0.0
    seed: int = 0

    def __post_init__(self):
        for name in ("gyro_noise", "acc_noise", "gyro_bias_bound", "acc_bias_bound", "quat_noise", "jitter",
                     "start_time"):
            value = getattr(self, name)
            self.require(is_number(value) and math.isfinite(value) and value >= 0, name, "a finite number >= 0")
        for name in ("joint_period", "imu_period", "bitrate"):
            value = getattr(self, name)
            self.require(is_number(value) and math.isfinite(value) and value > 0, name, "a finite number > 0")
        p = self.drop_probability
        self.require(is_number(p) and 0 <= p < 1, "drop_probability", "a probability in [0, 1)")
        self.require(is_integer(self.seed) and self.seed >= 0, "seed", "an integer >= 0")
        self.require(isinstance(self.saturate, bool), "saturate", "true or false")
        for name in ("gyro_bias", "acc_bias"):
            value = getattr(self, name)
            if value is None:
                continue
            ok = isinstance(value, (tuple, list)) and len(value) == 3 and all(
                is_number(x) and math.isfinite(x) for x in value)
            self.require(ok, name, "None or three finite numbers (x, y, z)")
            object.__setattr__(self, name, tuple(float(x) for x in value))
        phase = self.bus_phase
        items = phase.items() if isinstance(phase, dict) else phase
        try:
            pairs = tuple((bus, offset) for bus, offset in items)
        except (TypeError, ValueError):
            pairs = None
        ok = pairs is not None and all(isinstance(bus, str) and is_number(offset) and math.isfinite(offset)
                                       and offset >= 0 for bus, offset in pairs)
        self.require(ok, "bus_phase", "a mapping bus name -> offset (s, finite, >= 0)")
        if len({bus for bus, _ in pairs}) != len(pairs):
            self.require(False, "bus_phase", "a mapping with each bus once")
        object.__setattr__(self, "bus_phase", tuple(sorted((bus, float(offset)) for bus, offset in pairs)))

    @classmethod
    def noiseless(cls, **changes) -> "CanEncodingSettings":
        """Every noise, bias, jitter and frame drop zero (the DBC's quantisation stays); ``changes`` override."""
        base = cls(gyro_noise=0.0, acc_noise=0.0, gyro_bias=(0.0, 0.0, 0.0), acc_bias=(0.0, 0.0, 0.0),
                   gyro_bias_bound=0.0, acc_bias_bound=0.0, quat_noise=0.0, jitter=0.0, drop_probability=0.0)
        return base.replace(**changes) if changes else base

    def phase(self, bus: str) -> float:
        """Offset of ``bus``'s frames after the sample time, s."""
        return dict(self.bus_phase).get(bus, 0.0)

    def generators(self) -> dict[str, np.random.Generator]:
        """One generator per random stream (bias, gyro, acc, quat, jitter, drop), all from ``seed``."""
        children = np.random.SeedSequence(self.seed).spawn(len(_STREAMS))
        return {name: np.random.default_rng(child) for name, child in zip(_STREAMS, children)}

    def resolved(self) -> "CanEncodingSettings":
        """These settings with the biases drawn (from the seed) where they were ``None``: the same frames."""
        if self.gyro_bias is not None and self.acc_bias is not None:
            return self
        rng = self.generators()["bias"]
        gyro = rng.uniform(-1, 1, 3) * self.gyro_bias_bound
        acc = rng.uniform(-1, 1, 3) * self.acc_bias_bound
        return self.replace(gyro_bias=self.gyro_bias if self.gyro_bias is not None else tuple(gyro.tolist()),
                            acc_bias=self.acc_bias if self.acc_bias is not None else tuple(acc.tolist()))


# ---------------------------------------------------------------------------------------------- the IMU
def _quat_wxyz(rotations: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions ``[w, x, y, z]`` with ``w >= 0`` of (N, 3, 3) rotation matrices."""
    out = np.empty((rotations.shape[0], 4))
    for i, rot in enumerate(rotations):
        x, y, z, w = pin.Quaternion(rot).coeffs()
        out[i] = (w, x, y, z)
    out[out[:, 0] < 0] *= -1
    return out


def _quat_multiply(p: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Hamilton products ``p ⊗ r`` of (N, 4) quaternions ``[w, x, y, z]``."""
    pw, pv, rw, rv = p[:, :1], p[:, 1:], r[:, :1], r[:, 1:]
    return np.concatenate([pw * rw - np.sum(pv * rv, axis=1, keepdims=True),
                           pw * rv + rw * pv + np.cross(pv, rv)], axis=1)


def _quat_exp(theta: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions ``[w, x, y, z]`` of (N, 3) rotation vectors, rad."""
    angle = np.linalg.norm(theta, axis=1, keepdims=True)
    half = 0.5 * angle
    scale = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    return np.concatenate([np.cos(half), scale * theta], axis=1)


def imu_signals(robot, q, v, a, frame: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What an ideal IMU mounted on a Pinocchio frame measures (Pinocchio's classical frame acceleration).

    Parameters
    ----------
    robot : RobotModel
    q : (N, nq), v : (N, nv), a : (N, nv)
        Configuration, velocity and acceleration (Pinocchio convention: floating-base twist local).
    frame : str
        The IMU's frame (usually one of the base body); its axes are the IMU's.

    Returns
    -------
    gyro : (N, 3) rad/s
        Angular velocity of the frame, in the frame's axes.
    acc : (N, 3) m/s²
        Proper acceleration (specific force) of the frame's origin ``Rᵀ(p̈ − g)``, in the frame's axes.
    quat_wxyz : (N, 4)
        Orientation ``R`` (frame -> world) as ``[w, x, y, z]`` with ``w >= 0``.

    Raises
    ------
    RobotModelError
        Unknown frame.
    DatasetError
        Arrays of the wrong shape.
    """
    fid = robot.frame_id(frame)
    q, v, a = (np.atleast_2d(np.asarray(x, dtype=float)) for x in (q, v, a))
    if q.shape[1:] != (robot.nq,) or v.shape[1:] != (robot.nv,) or a.shape != v.shape or q.shape[0] != v.shape[0]:
        raise DatasetError(f"{robot.name}: imu_signals needs q (N, {robot.nq}), v and a (N, {robot.nv}); got "
                           f"{q.shape}, {v.shape}, {a.shape}")
    model, data = robot.model, robot.new_data()
    gravity = np.asarray(model.gravity.linear)
    n = q.shape[0]
    gyro, acc, rot = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3, 3))
    for i in range(n):
        pin.forwardKinematics(model, data, q[i], v[i], a[i])
        placement = pin.updateFramePlacement(model, data, fid)
        gyro[i] = pin.getFrameVelocity(model, data, fid, pin.LOCAL).angular
        rot[i] = placement.rotation
        acc[i] = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL).linear - rot[i].T @ gravity
    return gyro, acc, _quat_wxyz(rot)


# ---------------------------------------------------------------------------------------------- checks
def _check_data(data, codec: CanCodec, robot) -> None:
    if codec.mapping.robot != robot.name:
        raise ConfigError(f"the codec's CAN mapping is for robot {codec.mapping.robot!r}, not {robot.name!r}")
    data.check_robot(robot)
    if len(data.trajectories) > 1:
        raise DatasetError(f"data set of {data.robot} has {len(data.trajectories)} trajectories; a CAN log is one "
                           "recording: select one (data.select(data.trajectory == k))")
    for name in ("t", "q", "v", "a", "tau"):
        bad = ~np.isfinite(getattr(data, name))
        if bad.any():
            row = int(np.flatnonzero(bad.reshape(bad.shape[0], -1).any(axis=1))[0])
            raise DatasetError(f"data set field {name!r} has a non-finite value at sample {row}")
    if not data.tau[:, robot.actuated_v_slice].any():
        raise DatasetError(f"data set of {data.robot} has no joint torques (tau is zero on every actuated row): "
                           "motor replies need the motors' torques")


def _joint_columns(robot) -> tuple[list, np.ndarray]:
    """Per actuated joint (robot order), how to read its angle from q, and its column of v."""
    model = robot.model
    first = 2 if robot.floating_base else 1
    readers, v_cols = [], []
    for jid in range(first, model.njoints):
        joint = model.joints[jid]
        if joint.nv != 1 or joint.nq not in (1, 2):
            raise ConfigError(f"{robot.name}: joint {model.names[jid]!r} is not a 1-DOF joint; a motor reply "
                              "carries one angle")
        readers.append((joint.idx_q, joint.nq))
        v_cols.append(joint.idx_v)
    return readers, np.array(v_cols)


def _joint_angles(robot, q: np.ndarray) -> np.ndarray:
    """(N, n_actuated) joint angles, rad (a continuous joint's ``(cos, sin)`` as its angle)."""
    readers, _ = _joint_columns(robot)
    return np.stack([q[:, i] if nq == 1 else np.arctan2(q[:, i + 1], q[:, i]) for i, nq in readers], axis=1)


def _check_ranges(codec: CanCodec, robot, values: dict) -> None:
    """A ConfigError naming the first joint whose motor-side values leave a field's range (``values``: field ->
    (N, n_actuated) joint-side q, q̇, τ)."""
    for index, name in enumerate(robot.joint_names):
        ch = codec.joint_channel[index]
        motor = {"position": ch.sign * (values["position"][:, index] - ch.offset) * ch.gear_ratio,
                 "velocity": ch.sign * values["velocity"][:, index] * ch.gear_ratio,
                 "torque": ch.sign * values["torque"][:, index] / ch.gear_ratio}
        for field, x in motor.items():
            rng = getattr(ch.model, field)
            outside = (x < rng.lo) | (x > rng.hi)
            if outside.any():
                k = int(np.flatnonzero(outside)[0])
                raise ConfigError(
                    f"joint {name!r} (bus {ch.bus!r}, motor id {ch.motor_id}): motor-side {field} {x[k]:.4g} at "
                    f"sample {k} is outside the motor's range [{rng.lo:g}, {rng.hi:g}] ({int(outside.sum())} "
                    f"samples; peak {np.abs(x).max():.4g}): give the mapping's gear_ratio / offset / motor model "
                    "that carries it, or set saturate=true to clip as the firmware does")


def _sent_samples(t: np.ndarray, period: float) -> np.ndarray:
    """Indices of the samples a stream of nominal ``period`` sends: the first, then each one at least 0.9
    period after the last one sent (every sample when the data are slower than the stream)."""
    if np.all(np.diff(t) >= 0.9 * period):
        return np.arange(t.shape[0])
    out, last = [], -np.inf
    for k, tk in enumerate(t):
        if tk - last >= 0.9 * period:
            out.append(k)
            last = tk
    return np.array(out, dtype=int)


def _check_bus_load(codec: CanCodec, settings: CanEncodingSettings, data_period: float) -> None:
    """A ConfigError for a bus whose frames per period take longer than the period."""
    reply = frame_duration(codec.reply.length, settings.bitrate)
    imu = sum(frame_duration(m.length, settings.bitrate) for m in codec.imu.values())
    for bus in codec.mapping.buses:
        n_motors = sum(ch.bus == bus for ch in codec.mapping.joints)
        busy = n_motors * reply / max(settings.joint_period, data_period)
        if bus == codec.imu_bus:
            busy += imu / max(settings.imu_period, data_period)
        if busy > 1:
            raise ConfigError(f"bus {bus!r} would be loaded to {100 * busy:.0f} % ({n_motors} motor replies"
                              f"{' and the IMU' if bus == codec.imu_bus else ''} at {settings.bitrate:g} bit/s): "
                              "raise the period or the bitrate, or spread the motors over more buses")


# ---------------------------------------------------------------------------------------------- encoding
def encode_dataset(data, codec: CanCodec, settings: CanEncodingSettings | None = None, *,
                   robot) -> list[can.Message]:
    """The frames a robot would send while doing what ``data`` recorded, time-ordered.

    Per sent sample ``k`` (see ``joint_period`` / ``imu_period``): every motor's reply on its bus, in the
    mapping's order, and, when the mapping has an IMU, its gyro, accelerometer and quaternion frames
    (:func:`imu_signals` on the mapping's IMU frame, plus bias and white noise; a small random rotation on the
    quaternion). Frame times are ``start_time + t_k + phase_bus + jitter`` (none before ``start_time + t_0``),
    queued per bus (module docstring); ``msg.channel`` is the bus name.

    Parameters
    ----------
    data : TrajectoryDataset
        One trajectory of ``robot`` (its nq, nv), with the motors' torques in ``tau``.
    codec : CanCodec
        Of the mapping to encode with (its robot must be ``robot``).
    settings : CanEncodingSettings, optional
        Default: ``CanEncodingSettings()`` (realistic noise, seed 0).
    robot : RobotModel

    Returns
    -------
    list of can.Message
        Sorted by timestamp (s, log time); each bus's frames in the order it sent them.

    Raises
    ------
    DatasetError
        A data set of another robot or size, several trajectories, non-finite values, no joint torques.
    ConfigError
        A mapping of another robot, a ``bus_phase`` of an unknown bus, an overloaded bus, a joint value beyond
        its motor field's range (unless ``saturate``).
    """
    settings = (settings or CanEncodingSettings()).resolved()
    _check_data(data, codec, robot)
    unknown = sorted(set(dict(settings.bus_phase)) - set(codec.mapping.buses))
    if unknown:
        raise ConfigError(f"CanEncodingSettings.bus_phase names buses {unknown} that the mapping does not have; "
                          f"its buses: {', '.join(codec.mapping.buses)}")
    t = data.t
    data_period = float(np.median(np.diff(t))) if t.shape[0] > 1 else settings.joint_period
    _check_bus_load(codec, settings, data_period)
    rngs = settings.generators()

    streams: dict[str, list] = {bus: [] for bus in codec.mapping.buses}  # bus -> [(nominal times, payloads, id)]
    # joints: in each bus's mapping order, every sent sample
    angles = _joint_angles(robot, data.q)
    _, v_cols = _joint_columns(robot)
    vel, tau = data.v[:, v_cols], data.tau[:, v_cols]
    if not settings.saturate:
        _check_ranges(codec, robot, {"position": angles, "velocity": vel, "torque": tau})
    sent = _sent_samples(t, settings.joint_period)
    order = {name: i for i, name in enumerate(robot.joint_names)}
    for bus in codec.mapping.buses:
        joints = [order[ch.joint] for ch in codec.mapping.joints if ch.bus == bus]
        if not joints:
            continue
        times = np.repeat(t[sent], len(joints)) + settings.start_time + settings.phase(bus)
        frames = [codec.encode_reply(j, angles[k, j], vel[k, j], tau[k, j]) for k in sent for j in joints]
        streams[bus].append((times, frames))
    # the IMU
    if codec.mapping.imu is not None:
        sent = _sent_samples(t, settings.imu_period)
        gyro, acc, quat = imu_signals(robot, data.q[sent], data.v[sent], data.a[sent], codec.mapping.imu.frame)
        n = sent.shape[0]
        gyro = gyro + np.asarray(settings.gyro_bias) + settings.gyro_noise * rngs["gyro"].standard_normal((n, 3))
        acc = acc + np.asarray(settings.acc_bias) + settings.acc_noise * rngs["acc"].standard_normal((n, 3))
        if settings.quat_noise > 0:
            quat = _quat_multiply(quat, _quat_exp(settings.quat_noise * rngs["quat"].standard_normal((n, 3))))
        bus = codec.imu_bus
        times = np.repeat(t[sent], 3) + settings.start_time + settings.phase(bus)
        frames = [f for k in range(n) for f in codec.encode_imu(gyro[k], acc[k], quat[k])]
        streams[bus].append((times, frames))
    return _schedule(streams, settings, rngs, settings.start_time + float(t[0]))


def _schedule(streams: dict, settings: CanEncodingSettings, rngs: dict, origin: float) -> list[can.Message]:
    """Jitter (never before ``origin``, s), queue each bus's frames (stable in nominal time), drop, and merge
    the buses by time."""
    stamps, frames = [], []
    for bus, parts in streams.items():
        if not parts:
            continue
        nominal = np.concatenate([times for times, _ in parts])
        bus_frames = [f for _, fs in parts for f in fs]
        order = np.argsort(nominal, kind="stable")
        nominal = nominal[order]
        bus_frames = [bus_frames[i] for i in order]
        if settings.jitter > 0:  # no frame before the recording's first instant
            jittered = nominal + settings.jitter * rngs["jitter"].standard_normal(nominal.shape[0])
            nominal = np.maximum(jittered, min(nominal[0], origin))
        # s_i = max(n_i, s_{i-1} + d_{i-1}): with D_i = Σ_{j<i} d_j, s_i = D_i + max_{j<=i}(n_j − D_j)
        durations = frame_duration([len(payload) for _, _, payload in bus_frames], settings.bitrate)
        before = np.concatenate([[0.0], np.cumsum(durations[:-1])])
        stamps.append(before + np.maximum.accumulate(nominal - before))
        frames.extend(bus_frames)
    if not frames:
        return []
    stamps = np.concatenate(stamps)
    keep = np.ones(stamps.shape[0], dtype=bool)
    if settings.drop_probability > 0:
        keep = rngs["drop"].random(stamps.shape[0]) >= settings.drop_probability
    order = np.flatnonzero(keep)[np.argsort(stamps[keep], kind="stable")]
    return [can.Message(timestamp=float(stamps[i]), arbitration_id=frames[i][1], data=frames[i][2],
                        is_extended_id=False, dlc=len(frames[i][2]), channel=frames[i][0]) for i in order]


# ---------------------------------------------------------------------------------------------- the truth
def truth_paths(log_path) -> tuple[Path, Path]:
    """``(<stem>.truth.npz, <stem>.mapping.json)`` beside a log ``<stem>.log|.asc|.blf``."""
    log_path = Path(log_path)
    return (log_path.with_name(log_path.stem + ".truth.npz"), log_path.with_name(log_path.stem + ".mapping.json"))


def check_log_origin(path, settings: CanEncodingSettings) -> None:
    """Raise a ConfigError when the log at ``path`` could not keep the time origin ``settings.start_time``
    (BLF stores a calendar start: it needs ``start_time >= BLF_EARLIEST_START``, 1990-01-01)."""
    if Path(path).suffix.lower() == ".blf" and settings.start_time < BLF_EARLIEST_START:
        raise ConfigError(f"{path}: a BLF log stores its start as a calendar date; start_time "
                          f"{settings.start_time:g} s is before 1990 and the log would read back shifted: give a "
                          "Unix time (e.g. start_time=1.7e9) or write .log / .asc")


def write_truth(path, data, settings: CanEncodingSettings, mapping: CanMapping) -> tuple[Path, Path]:
    """Write the truth of a log beside it: the data set and the mapping its frames were encoded with.

    The data set (``<stem>.truth.npz``, :meth:`TrajectoryDataset.save`) keeps its arrays; its metadata gain
    ``can_encoding``: the settings with the drawn biases (:meth:`CanEncodingSettings.resolved`), the log's
    file name, its time origin (``start_time``: log time = ``start_time + t``) and the mapping's file name.
    The mapping goes to ``<stem>.mapping.json`` (:meth:`CanMapping.to_dict`), where the estimator finds it.

    Returns
    -------
    (truth path, mapping path)

    Raises
    ------
    ConfigError
        A time origin the log format cannot keep (:func:`check_log_origin`).
    """
    check_log_origin(path, settings)
    truth, mapping_path = truth_paths(path)
    settings = settings.resolved()
    metadata = dict(data.metadata)
    metadata["can_encoding"] = {
        "log": Path(path).name,
        "mapping": mapping_path.name,
        "time_origin": settings.start_time,
        "time_axis": "log time = time_origin + t (s)",
        "settings": settings.to_dict(),
    }
    truth = dataclasses.replace(data, metadata=to_jsonable(metadata)).save(truth)
    tmp = mapping_path.with_name(mapping_path.name + ".part")
    tmp.write_text(json.dumps(mapping.to_dict(), indent=2) + "\n")
    tmp.replace(mapping_path)
    return truth, mapping_path
