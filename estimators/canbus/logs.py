"""CAN logs through python-can: write and read candump ``.log``, ``.asc`` and ``.blf`` with bus names kept, and
replay a log (or any time-ordered frames) into a :class:`StreamAssembler` tick by tick.

candump logs name each frame's interface (``can0``); ASC and BLF number channels from 1. The writer numbers the
mapping's buses in order and the reader maps the numbers back, so a frame returns on the bus it was sent on.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Iterator

import can

from ...errors import ConfigError, DatasetError
from .assembler import StreamAssembler, StreamSample

__all__ = ["LOG_SUFFIXES", "bus_numbers", "write_log", "read_log", "replay"]

LOG_SUFFIXES = (".log", ".asc", ".blf")
_NUMBERED = (".asc", ".blf")


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in LOG_SUFFIXES:
        raise ConfigError(f"CAN log {path}: unsupported format {suffix!r}; supported: {', '.join(LOG_SUFFIXES)}")
    return suffix


def bus_numbers(buses: Iterable[str]) -> dict[str, int]:
    """Bus name -> 1-based channel number of the numbered log formats, in the mapping's bus order."""
    return {bus: k + 1 for k, bus in enumerate(buses)}


def write_log(path, messages: Iterable[can.Message], buses: Iterable[str]) -> Path:
    """Write time-ordered frames (``msg.channel`` = bus name) to a log whose format follows the suffix.

    The file is written to a temporary name and renamed when complete (an interrupted write leaves no log).
    """
    path = Path(path)
    suffix = _suffix(path)
    numbers = bus_numbers(buses)
    tmp = path.with_name(path.name + ".part" + suffix)
    with can.Logger(str(tmp)) as writer:
        for msg in messages:
            if suffix in _NUMBERED:
                if msg.channel not in numbers:
                    raise ConfigError(f"frame on bus {msg.channel!r}, which is not one of {list(numbers)}")
                msg = can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id, data=msg.data,
                                  is_extended_id=msg.is_extended_id, is_error_frame=msg.is_error_frame,
                                  dlc=msg.dlc, channel=numbers[msg.channel])
            writer.on_message_received(msg)
    tmp.replace(path)
    return path


def read_log(path, buses: Iterable[str]) -> Iterator[can.Message]:
    """The frames of a log with ``channel`` set to the bus name (absolute timestamps for every format)."""
    path = Path(path)
    suffix = _suffix(path)
    if not path.is_file():
        raise DatasetError(f"CAN log {path} does not exist")
    names = {n: bus for bus, n in bus_numbers(buses).items()}
    reader = can.ASCReader(str(path), relative_timestamp=False) if suffix == ".asc" else can.LogReader(str(path))
    try:
        for msg in reader:
            if suffix in _NUMBERED:
                msg.channel = names.get(msg.channel, msg.channel)
            yield msg
    except (ValueError, IndexError, KeyError, OSError) as err:  # a corrupt line or block
        raise DatasetError(f"CAN log {path} is unreadable: {err}") from err
    finally:
        reader.stop()


def replay(messages: Iterable[can.Message], assembler: StreamAssembler, *, tick: float,
           start: float | None = None, stop: float | None = None) -> Iterator[StreamSample]:
    """Feed time-ordered frames to ``assembler`` and yield its sample at every tick ``t_k = start + k·tick`` (s).

    ``start`` defaults to the first frame's timestamp plus one tick. A frame stamped at or before ``t_k`` is in
    the sample of ``t_k``; the last sample is the first tick at or after the last frame (or the last tick
    before ``stop``).
    """
    if not tick > 0:
        raise ConfigError(f"tick must be > 0 s, got {tick!r}")
    origin, k = None, 0
    for msg in messages:
        if origin is None:
            origin = msg.timestamp + tick if start is None else float(start)
        while msg.timestamp > origin + k * tick:
            if stop is not None and origin + k * tick > stop:
                return
            yield assembler.sample(origin + k * tick)
            k += 1
        assembler.on_message_received(msg)
    if origin is not None and (stop is None or origin + k * tick <= stop):
        yield assembler.sample(origin + k * tick)
