"""The online path end to end on CAN traffic: live virtual buses give the estimates of the replayed log, a
200-ms drop-out of one bus is survived and recovered from within 100 ms, a long replay keeps the covariance
positive definite, and the scoring helpers against hand-made cases."""

from __future__ import annotations

import threading
import time

import can
import numpy as np
import pytest

from hybrid_felan.data import TrajectoryDataset
from hybrid_felan.errors import DatasetError
from hybrid_felan.estimators.canbus import default_mapping
from hybrid_felan.estimators.canbus.assembler import StreamAssembler
from hybrid_felan.estimators.canbus.codec import CanCodec
from hybrid_felan.estimators.canbus.encoder import CanEncodingSettings, encode_dataset
from hybrid_felan.estimators.canbus.live import LiveSource
from hybrid_felan.estimators.canbus.logs import read_log, replay, write_log
from hybrid_felan.estimators.ekf import ContactEKF, ContactEKFSettings
from hybrid_felan.estimators.online import run_estimator, score, steady_mask, truth_indices
from hybrid_felan.sim.contact import ContactSimConfig, simulate_contact

TICK = 0.001


@pytest.fixture(scope="module")
def codec(b1):
    return CanCodec(default_mapping(b1), b1)


@pytest.fixture(scope="module")
def standing(b1):
    """1.2 s of the CAD b1 standing, legs excited, no pushes (MuJoCo)."""
    return simulate_contact(b1, ContactSimConfig(duration=1.2, push_rate=0.0, leg_amplitude=0.05, seed=4))


@pytest.fixture(scope="module")
def frames(b1, codec, standing):
    return encode_dataset(standing, codec, CanEncodingSettings(seed=4), robot=b1)


def estimate(b1, codec, samples):
    ekf = ContactEKF(b1, b1, imu_frame=codec.mapping.imu.frame, settings=ContactEKFSettings(dt=TICK))
    return run_estimator(samples, ekf, name="ekf", frames=tuple(b1.contact_frames))


def test_live_virtual_buses_give_the_estimates_of_the_replayed_log(b1, codec, frames, tmp_path):
    """Five virtual buses (4 legs + IMU), a producer thread at real-time rate, one Notifier: the LiveSource's
    reorder buffer samples tick k with exactly the frames stamped up to it, so fed the frames of a candump log
    the EKF's forces equal those of the replayed log to the bit."""
    log = write_log(tmp_path / "run.log", [m for m in frames if m.timestamp < 0.3], codec.mapping.buses)
    part = list(read_log(log, codec.mapping.buses))  # the log's frames (candump keeps µs timestamps)
    replayed = estimate(b1, codec, replay(part, StreamAssembler(codec), tick=TICK))

    channels = {bus: f"hf-online-{bus}" for bus in codec.mapping.buses}
    rx = [can.Bus(interface="virtual", channel=channels[b]) for b in codec.mapping.buses]
    tx = {b: can.Bus(interface="virtual", channel=channels[b], preserve_timestamps=True) for b in codec.mapping.buses}

    def produce():
        time.sleep(0.05)
        start = time.perf_counter()
        for m in part:
            delay = m.timestamp - part[0].timestamp - (time.perf_counter() - start)
            if delay > 0:
                time.sleep(delay)
            tx[m.channel].send(m)

    producer = threading.Thread(target=produce)
    producer.start()
    try:
        assembler = StreamAssembler(codec, channel_names={v: k for k, v in channels.items()})
        live = estimate(b1, codec, LiveSource(rx, assembler, tick=TICK, latency=0.05, idle=0.3))
    finally:
        producer.join(timeout=30)
        for bus in [*rx, *tx.values()]:
            bus.shutdown()
    assert assembler.stats.frames == len(part) and assembler.stats.bad == 0
    n = min(len(live), len(replayed))
    assert n >= 290
    np.testing.assert_array_equal(live.t[:n], replayed.t[:n])
    np.testing.assert_array_equal(live.forces[:n], replayed.forces[:n])


def test_a_200_ms_bus_drop_out_is_survived_and_recovered_within_100_ms(b1, codec, frames, standing):
    """Bus can0 (the front-left leg) silent from 0.4 to 0.6 s: the assembler reports its joints stale, the EKF
    flags those ticks degraded, its covariance stays positive definite, and from 100 ms after the bus returns
    every foot's force RMSE is within 10 % of the run without the drop-out (measured: equal to 0.01 N, 0.8-5.6 N
    per foot)."""
    dropped = [m for m in frames if not (m.channel == "can0" and 0.4 <= m.timestamp < 0.6)]
    assert len(frames) - len(dropped) == 200 * 3
    asm = StreamAssembler(codec)
    out = estimate(b1, codec, replay(dropped, asm, tick=TICK))
    ref = estimate(b1, codec, replay(frames, StreamAssembler(codec), tick=TICK))
    assert asm.stats.dropped == 3 * 200 and asm.stats.bad == 0
    degraded = out.t[out.degraded]
    # stale once the newest frame is older than the 10-ms limit, fresh again at the bus's first frame
    assert 0.405 <= degraded.min() <= 0.415 and 0.595 <= degraded.max() <= 0.605
    assert np.all(np.linalg.eigvalsh(out.force_cov) > 0)
    truth = np.stack([standing.contact_forces[f] for f in b1.contact_frames], 1)
    idx = truth_indices(out.t, standing.t, 0.0)
    after = (out.t >= 0.7) & (idx >= 0)
    err_out = np.sqrt(np.mean((out.forces[after] - truth[idx[after]]) ** 2, axis=(0, 2)))
    after_ref = (ref.t >= 0.7) & (truth_indices(ref.t, standing.t, 0.0) >= 0)
    idx_ref = truth_indices(ref.t, standing.t, 0.0)
    err_ref = np.sqrt(np.mean((ref.forces[after_ref] - truth[idx_ref[after_ref]]) ** 2, axis=(0, 2)))
    assert np.all(err_out <= 1.1 * err_ref + 0.1), (err_out, err_ref)


def test_a_long_replay_keeps_the_covariance_symmetric_positive_definite(b1, codec, standing):
    """8 s of a pushed, excited b1 through its CAN log: the filter never raises (it checks definiteness every
    tick), every force covariance is SPD, the 99th percentile of NIS per degree of freedom stays below 5
    (measured 0.58) and the force RMSE below 1 % of the weight (measured 0.73 N)."""
    data = simulate_contact(b1, ContactSimConfig(duration=8.0, push_rate=1.0, leg_amplitude=0.05, seed=6))
    messages = encode_dataset(data, codec, CanEncodingSettings(seed=6), robot=b1)
    out = estimate(b1, codec, replay(messages, StreamAssembler(codec), tick=TICK))
    assert len(out) >= 7990
    cov = out.force_cov
    assert np.all(np.linalg.eigvalsh(cov) > 0) and np.allclose(cov, np.swapaxes(cov, -1, -2))
    assert np.isfinite(out.nis).all() and np.percentile(out.nis / np.maximum(out.dof, 1), 99) < 5
    s = score(out, data, weight=b1.total_mass * 9.81)
    assert s.rmse_all < 0.01 * s.weight, s


def test_steady_mask_and_truth_indices_on_hand_made_cases():
    state = np.array([[1, 1, 1, 0, 1, 1, 1, 1, 1]], dtype=bool).T
    np.testing.assert_array_equal(steady_mask(state, half=1)[:, 0], [0, 1, 0, 0, 0, 1, 1, 1, 0])
    t = np.arange(5) * 0.01
    np.testing.assert_array_equal(truth_indices(np.array([5.0, 5.0104, 5.046, 5.1]), t, 5.0), [0, 1, -1, -1])


def test_scoring_needs_contact_truth(b1, codec, frames, standing):
    out = estimate(b1, codec, replay([m for m in frames if m.timestamp < 0.1], StreamAssembler(codec), tick=TICK))
    bare = TrajectoryDataset(t=standing.t, q=standing.q, v=standing.v, a=standing.a, tau=standing.tau, robot="b1")
    with pytest.raises(DatasetError, match="no contact forces / states"):
        score(out, bare, weight=1.0)
    with pytest.raises(DatasetError, match="no tick of the estimate falls on a truth sample"):
        score(out, standing, weight=1.0, origin=100.0)
    with pytest.raises(DatasetError, match="gave no complete sample"):
        estimate(b1, codec, iter(()))


def test_an_imu_mounted_rotated_and_off_centre_gives_the_same_forces(b1, standing):
    """The IMU on a frame turned by (0.3, −0.2, 1.0) rad RPY and 12 cm off the base origin: the encoder measures
    there (its rigid-body transport is checked in test_canbus_encoder), the EKF maps the gyro, accelerometer and
    quaternion back through that placement; the forces equal those of the aligned ``imu_link`` within 0.2 N RMS
    (measured 0.014 N: only the fixed-point rounding of the IMU fields differs)."""
    import pinocchio as pin

    model = b1.model.copy()
    placement = pin.SE3(pin.rpy.rpyToMatrix(0.3, -0.2, 1.0), np.array([0.1, -0.05, 0.07]))
    model.addFrame(pin.Frame("imu_tilted", 1, 0, placement, pin.FrameType.OP_FRAME))
    tilted = b1.with_model(model)
    out = {}
    for frame in ("imu_link", "imu_tilted"):
        mapping = default_mapping(tilted, imu_frame=frame)
        codec = CanCodec(mapping, tilted)
        frames = encode_dataset(standing, codec, CanEncodingSettings.noiseless(), robot=tilted)
        ekf = ContactEKF(tilted, tilted, imu_frame=frame, settings=ContactEKFSettings(dt=TICK))
        out[frame] = run_estimator(replay(frames, StreamAssembler(codec), tick=TICK), ekf, name=frame,
                                   frames=tuple(b1.contact_frames))
    a, b = out["imu_link"], out["imu_tilted"]
    np.testing.assert_array_equal(a.t, b.t)
    assert np.sqrt(np.mean((a.forces[50:] - b.forces[50:]) ** 2)) < 0.2
    assert score(b, standing, weight=b1.total_mass * 9.81).rmse_all < 0.01 * b1.total_mass * 9.81
