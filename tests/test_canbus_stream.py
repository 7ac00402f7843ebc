"""Stream assembly and logs: every bad frame counted and none fatal (fuzzed), staleness after a bus drop-out,
candump / ASC / BLF round trips, and a live virtual bus giving the same states as the replayed log."""

from __future__ import annotations

import functools
import threading
import time

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybrid_felan.errors import ConfigError, DatasetError
from hybrid_felan.estimators.canbus import default_mapping
from hybrid_felan.estimators.canbus.assembler import FRAME_COUNTERS, StreamAssembler, StreamLimits
from hybrid_felan.estimators.canbus.codec import CanCodec
from hybrid_felan.estimators.canbus.logs import read_log, replay, write_log
from hybrid_felan.robots import RobotModel

T0 = 1.7e9  # calendar timestamps (BLF stores a calendar start time)
TICK = 0.001


@pytest.fixture(scope="module")
def codec(b1):
    return CanCodec(default_mapping(b1, geared=False), b1)


def joint_state(k: int, n: int) -> np.ndarray:
    """(n, 3) smooth joint-side values at tick k."""
    t = k * TICK
    j = np.arange(n)
    return np.stack([0.5 * np.sin(3 * t + j), 2 * np.cos(3 * t + j), 5 * np.sin(2 * t - j)], -1)


def tick_frames(codec, k: int, *, skip_buses=()) -> list[can.Message]:
    """The frames a robot sends in tick k: every motor's reply, then the IMU's three frames."""
    out = []
    state = joint_state(k, codec.mapping.joints.__len__())
    for j, (q, v, tau) in enumerate(state):
        bus, frame_id, payload = codec.encode_reply(j, q, v, tau)
        if bus not in skip_buses:
            out.append(can.Message(timestamp=T0 + k * TICK + 1e-5 * j, arbitration_id=frame_id, data=payload,
                                   is_extended_id=False, channel=bus))
    for bus, frame_id, payload in codec.encode_imu([0.1, 0.0, -0.1], [0.0, 0.2, 9.81], [1.0, 0.0, 0.0, 0.0]):
        if bus not in skip_buses:
            out.append(can.Message(timestamp=T0 + k * TICK + 5e-4, arbitration_id=frame_id, data=payload,
                                   is_extended_id=False, channel=bus))
    return out


def stream(codec, ticks: int, **kw) -> list[can.Message]:
    return [m for k in range(ticks) for m in tick_frames(codec, k, **kw)]


def test_a_clean_stream_is_used_whole_and_decoded_within_one_lsb(codec):
    asm = StreamAssembler(codec)
    samples = list(replay(stream(codec, 50), asm, tick=TICK, start=T0 + TICK * 0.9))
    stats = asm.stats
    assert stats.frames == stats.used == 50 * 15 and stats.bad == 0 and stats.dropped == 0
    last = samples[-1]
    assert last.complete and not last.stale.any()
    truth = joint_state(49, 12)
    assert np.all(np.abs(last.q - truth[:, 0]) <= 25 / 65535) and np.all(np.abs(last.tau - truth[:, 2]) <= 36 / 4095)
    np.testing.assert_allclose(last.acc, [0.0, 0.2, 9.81], atol=0.01)


def test_each_kind_of_bad_frame_is_counted_once(codec):
    asm = StreamAssembler(codec)
    good = tick_frames(codec, 0)
    for m in good:
        asm.on_message_received(m)
    first = good[0]
    asm.on_message_received(first)  # duplicated: same payload, same time
    asm.on_message_received(can.Message(timestamp=first.timestamp - 1e-3, arbitration_id=0, data=first.data,
                                        channel="can0"))  # out of order
    asm.on_message_received(can.Message(timestamp=T0 + 1, arbitration_id=0, data=first.data[:4], channel="can0"))
    asm.on_message_received(can.Message(timestamp=T0 + 1, arbitration_id=0x555, data=bytes(8), channel="can0"))
    asm.on_message_received(can.Message(timestamp=T0 + 1, arbitration_id=0, data=bytes([99]) + bytes(5),
                                        channel="can0"))
    asm.on_message_received(can.Message(timestamp=T0 + 1, arbitration_id=0, data=first.data, channel="can7"))
    asm.on_message_received(can.Message(timestamp=T0 + 1, is_error_frame=True, channel="can0"))
    s = asm.stats
    assert (s.used, s.duplicated, s.out_of_order, s.truncated, s.unknown_id, s.unknown_motor, s.unknown_bus,
            s.error_frames) == (15, 1, 1, 1, 1, 1, 1, 1)
    assert s.frames == 22


frames_strategy = st.lists(
    st.tuples(st.sampled_from(["can0", "can1", "can2", "can3", "can_imu", "can9", 3]),
              st.one_of(st.just(0), st.sampled_from([0x100, 0x101, 0x102]), st.integers(0, 0x7FF)),
              st.binary(min_size=0, max_size=8), st.floats(-1.0, 1.0), st.integers(0, 20)),
    min_size=200, max_size=200)


@functools.lru_cache(maxsize=1)
def fuzz_codec() -> CanCodec:
    robot = RobotModel.from_name("b1")
    return CanCodec(default_mapping(robot), robot)


@given(frames_strategy)
@settings(max_examples=60, deadline=None)
def test_fuzzed_frames_never_crash_and_every_frame_is_accounted_for(frames):
    """60 × 200 = 12,000 random or corrupted frames (random ids, payloads of 0-8 bytes, unknown buses, times
    jumping back and forth, one in 21 an error frame)."""
    asm = StreamAssembler(fuzz_codec())
    for bus, frame_id, payload, dt, err in frames:
        asm.push(bus, frame_id, payload, T0 + dt, is_error=err == 0)
        asm.sample(T0 + dt)
    s = asm.stats
    accounted = sum(getattr(s, k) for k in FRAME_COUNTERS if k not in ("frames", "dropped"))
    assert s.frames == len(frames) == accounted


def test_a_bus_drop_out_makes_its_joints_stale_and_they_recover(codec):
    asm = StreamAssembler(codec, limits=StreamLimits(joint_stale=0.010))
    frames = stream(codec, 100) + [m for k in range(100, 300) for m in tick_frames(codec, k, skip_buses=("can1",))] \
        + stream_from(codec, 300, 400)
    samples = {round((s.t - T0) / TICK): s for s in replay(frames, asm, tick=TICK, start=T0 + 0.9 * TICK)}
    leg = [j for j, ch in codec.joint_channel.items() if ch.bus == "can1"]
    assert not samples[99].stale.any()
    during = samples[250]
    assert set(np.flatnonzero(during.stale)) == set(leg) and during.joint_age[leg].min() > 0.1
    assert not samples[302].stale.any()
    assert asm.stats.dropped == 200 * 3  # three motors of can1, ticks 100-299 missing


def stream_from(codec, k0: int, k1: int) -> list[can.Message]:
    return [m for k in range(k0, k1) for m in tick_frames(codec, k)]


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_logs_round_trip_frames_buses_and_times(codec, tmp_path, suffix):
    frames = stream(codec, 20)
    path = write_log(tmp_path / f"run{suffix}", frames, codec.mapping.buses)
    back = list(read_log(path, codec.mapping.buses))
    assert [(m.channel, m.arbitration_id, bytes(m.data)) for m in back] == \
        [(m.channel, m.arbitration_id, bytes(m.data)) for m in frames]
    assert max(abs(a.timestamp - b.timestamp) for a, b in zip(back, frames)) < 1e-6
    direct = list(replay(frames, StreamAssembler(codec), tick=TICK))
    replayed = list(replay(back, StreamAssembler(codec), tick=TICK))
    assert len(direct) == len(replayed) == 20
    for a, b in zip(direct, replayed):
        np.testing.assert_array_equal(a.q, b.q)
        np.testing.assert_array_equal(a.tau, b.tau)


def test_log_errors_name_the_file(codec, tmp_path):
    with pytest.raises(ConfigError, match=r"unsupported format '.csv'"):
        write_log(tmp_path / "x.csv", [], codec.mapping.buses)
    with pytest.raises(DatasetError, match="does not exist"):
        list(read_log(tmp_path / "missing.log", codec.mapping.buses))
    with pytest.raises(ConfigError, match="tick must be > 0"):
        list(replay([], StreamAssembler(codec), tick=0))


def test_live_virtual_buses_give_the_states_of_the_replayed_log(codec, tmp_path):
    """Four leg buses and the IMU bus on python-can's virtual interface, a producer thread sending at real-time
    rate, one Notifier over the five buses; the same frames replayed from a candump log give the same states."""
    ticks = 120
    frames = stream(codec, ticks)
    buses = codec.mapping.buses
    rx = [can.Bus(interface="virtual", channel=f"hf-test-{b}", preserve_timestamps=True) for b in buses]
    tx = {b: can.Bus(interface="virtual", channel=f"hf-test-{b}", preserve_timestamps=True) for b in buses}
    names = {f"hf-test-{b}": b for b in buses}
    live = StreamAssembler(codec, channel_names=names)
    notifier = can.Notifier(rx, [live], timeout=0.01)

    def produce():
        start = time.perf_counter()
        for m in frames:
            delay = (m.timestamp - T0) - (time.perf_counter() - start)
            if delay > 0:
                time.sleep(delay)
            tx[m.channel].send(m)

    thread = threading.Thread(target=produce)
    thread.start()
    thread.join(timeout=30)
    deadline = time.time() + 5
    while live.stats.frames < len(frames) and time.time() < deadline:
        time.sleep(0.01)
    notifier.stop()
    for bus in [*rx, *tx.values()]:
        bus.shutdown()
    assert live.stats.frames == live.stats.used == len(frames)
    path = write_log(tmp_path / "live.log", frames, buses)
    replayed = StreamAssembler(codec)
    *_, last = replay(read_log(path, buses), replayed, tick=TICK)
    t_end = last.t
    a, b = live.sample(t_end), replayed.sample(t_end)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.v, b.v)
    np.testing.assert_allclose(a.joint_age, b.joint_age, atol=1e-6)  # candump keeps microseconds
    np.testing.assert_array_equal(a.quat, b.quat)
