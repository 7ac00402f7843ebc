"""Live buses: frames from any python-can buses (one per leg is normal) into one state sample per control tick.

:class:`LiveSource` puts a ``can.Notifier`` over the buses with a ``can.BufferedReader``. Frames of several buses
reach the reader from several threads, so a frame stamped before a tick can arrive after a frame stamped after
it; the source therefore keeps a reorder buffer and samples tick ``t_k`` once the wall clock has passed ``t_k``
by ``latency`` (s): every frame stamped at or before ``t_k`` is in that sample and none stamped later, exactly
as :func:`hybrid_felan.estimators.canbus.logs.replay` does with a log. Live and replayed estimates of the same
frames are therefore equal (a test holds it) as long as no frame arrives more than ``latency`` late.

The frame clock is the frames' own timestamps; the wall clock is tied to it at the first frame.
"""

from __future__ import annotations

import heapq
import itertools
import time
from typing import Iterator, Sequence

import can

from ...errors import ConfigError
from .assembler import StreamAssembler, StreamSample

__all__ = ["LiveSource", "open_buses"]


def open_buses(buses: Sequence[str], interface: str, *, channels: dict | None = None, **kwargs) -> list[can.BusABC]:
    """One python-can bus per mapping bus name (``channel`` = the name, or ``channels[name]``), any interface."""
    channels = channels or {}
    opened = []
    try:
        for name in buses:
            opened.append(can.Bus(interface=interface, channel=channels.get(name, name), **kwargs))
    except (can.CanError, OSError, ValueError, ImportError) as err:
        for bus in opened:
            bus.shutdown()
        raise ConfigError(f"cannot open CAN bus {name!r} on interface {interface!r}: {err}") from err
    return opened


class LiveSource:
    """Samples of a live stream, tick by tick.

    Parameters
    ----------
    buses : sequence of can.BusABC
        Open buses (the caller owns them and shuts them down).
    assembler : StreamAssembler
    tick : float, s
        Control period; tick ``k`` is at ``first frame + (k + 1)·tick`` (the replay's default start).
    latency : float, s
        How long after a tick's time its sample waits for late frames.
    duration : float, s, optional
        Stop after this much frame time (default: until ``idle`` s pass without a frame).
    idle : float, s
        Stop when no frame arrived for this long (wall clock).
    """

    def __init__(self, buses: Sequence[can.BusABC], assembler: StreamAssembler, *, tick: float,
                 latency: float = 0.02, duration: float | None = None, idle: float = 1.0):
        if not tick > 0:
            raise ConfigError(f"tick must be > 0 s, got {tick!r}")
        if not latency >= 0:
            raise ConfigError(f"latency must be >= 0 s, got {latency!r}")
        if duration is not None and not duration > 0:
            raise ConfigError(f"duration must be > 0 s, got {duration!r}")
        self.buses, self.assembler = list(buses), assembler
        self.tick, self.latency, self.duration, self.idle = float(tick), float(latency), duration, float(idle)
        self.frames = 0

    def __iter__(self) -> Iterator[StreamSample]:
        reader = can.BufferedReader()
        notifier = can.Notifier(self.buses, [reader], timeout=0.01)
        pending: list = []  # heap of (timestamp, arrival order, message)
        order = itertools.count()
        try:
            first = reader.get_message(timeout=self.idle)
            if first is None:
                return
            offset = time.time() - first.timestamp  # wall clock minus frame clock
            heapq.heappush(pending, (first.timestamp, next(order), first))
            deadline = time.time() + self.latency  # frames of other buses stamped earlier may still arrive
            while (msg := reader.get_message(timeout=max(deadline - time.time(), 0.0))) is not None:
                heapq.heappush(pending, (msg.timestamp, next(order), msg))
                if time.time() >= deadline:
                    break
            earliest = pending[0][0]
            origin = earliest + self.tick  # the replay's default start: the first frame's time plus a tick
            last_arrival = time.time()
            for k in itertools.count():
                t_k = origin + k * self.tick
                if self.duration is not None and t_k > earliest + self.duration:
                    return
                while True:  # collect frames until the tick's deadline
                    wait = t_k + offset + self.latency - time.time()
                    msg = reader.get_message(timeout=max(wait, 0.0)) if wait > 0 else reader.get_message(0.0)
                    if msg is None:
                        if wait <= 0:
                            break
                        continue
                    last_arrival = time.time()
                    heapq.heappush(pending, (msg.timestamp, next(order), msg))
                if time.time() - last_arrival > self.idle and not pending:
                    return
                while pending and pending[0][0] <= t_k:
                    self.assembler.on_message_received(heapq.heappop(pending)[2])
                    self.frames += 1
                yield self.assembler.sample(t_k)
        finally:
            notifier.stop()
