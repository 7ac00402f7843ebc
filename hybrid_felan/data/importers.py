"""Real data into a :class:`TrajectoryDataset`: a CSV file with a column mapping, or any log's arrays.

A log is rarely on a uniform grid and rarely carries accelerations; :func:`dataset_from_log` does to any log what
the Panda loader does to Gaz et al.'s (:func:`hybrid_felan.data.loaders.resample_and_differentiate`: linear
resampling, a zero-phase Butterworth on the velocity, central differences) and records the robot's kinematic
fingerprint, so that ``calibrate`` and ``evaluate`` check the data set against the robot they use.
:func:`import_csv` reads the columns by header name (``q=q1..q7`` or ``q=a,b,c``).
"""

from __future__ import annotations

import csv
import re
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..errors import DatasetError
from ..robots.source import FINGERPRINT_KEY
from .dataset import TrajectoryDataset, one_line
from .loaders import check_filter, resample_and_differentiate

__all__ = ["QUANTITIES", "parse_column_map", "read_csv", "dataset_from_log", "import_csv"]

QUANTITIES = {"q": "nq", "v": "nv", "a": "nv", "tau": "nv"}
"""The quantities a column mapping can name, and the robot size each needs as its number of columns."""

_RANGE = re.compile(r"^(?P<prefix>.*?)(?P<start>\d+)\.\.(?P=prefix)?(?P<stop>\d+)$")


def _expand(item: str) -> list[str]:
    """``q1..q7`` -> ``q1, …, q7`` (also ``q1..7``); any other name is itself."""
    m = _RANGE.match(item)
    if m is None:
        return [item]
    start, stop = int(m["start"]), int(m["stop"])
    if stop < start:
        raise DatasetError(f"column range {item!r} runs backwards ({start} > {stop})")
    return [f"{m['prefix']}{k}" for k in range(start, stop + 1)]


def parse_column_map(items: Sequence[str]) -> dict[str, tuple[str, ...]]:
    """``["q=q1..q7", "tau=t1,t2"]`` -> ``{"q": ("q1", …, "q7"), "tau": ("t1", "t2")}``.

    Raises
    ------
    DatasetError
        An item without ``=``, an unknown quantity (valid: q, v, a, tau), a quantity mapped twice, an empty
        list, a column named twice, a backwards range.
    """
    out: dict[str, tuple[str, ...]] = {}
    for item in items:
        if "=" not in item:
            raise DatasetError(f"column map {item!r} must be QUANTITY=COL1,COL2,... (or QUANTITY=q1..q7)")
        name, cols = (s.strip() for s in item.split("=", 1))
        if name not in QUANTITIES:
            raise DatasetError(f"column map {item!r}: unknown quantity {name!r}; valid quantities: "
                               f"{', '.join(QUANTITIES)}")
        if name in out:
            raise DatasetError(f"column map: quantity {name!r} is mapped twice")
        columns = [c for part in cols.split(",") if part.strip() for c in _expand(part.strip())]
        if not columns:
            raise DatasetError(f"column map {item!r} names no column")
        out[name] = tuple(columns)
    seen: dict[str, str] = {}
    for name, columns in out.items():
        for c in columns:
            if c in seen:
                raise DatasetError(f"column {c!r} is mapped to both {seen[c]!r} and {name!r}")
            seen[c] = name
    return out


def read_csv(path, columns: Sequence[str]) -> dict[str, np.ndarray]:
    """The named columns of a CSV file with a header row, as float arrays (N,).

    Raises
    ------
    DatasetError
        Missing or empty file, no header, not text; a missing column (the message lists the available ones); a
        row with another number of cells; a non-numeric cell (its line and column); a non-finite value; no
        data rows.
    """
    path = Path(path)
    if path.is_dir():
        raise DatasetError(f"CSV file {path} is a directory, not a file")
    if not path.is_file():
        raise DatasetError(f"CSV file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (UnicodeDecodeError, OSError) as err:
        raise DatasetError(f"CSV file {path} is not readable text: {one_line(err)}") from err
    rows = [r for r in csv.reader(text.splitlines()) if any(c.strip() for c in r)]
    if not rows:
        raise DatasetError(f"CSV file {path} is empty: no header row")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in columns if c not in header]
    if missing:
        raise DatasetError(f"CSV file {path} has no column{'s' if len(missing) > 1 else ''} "
                           f"{', '.join(map(repr, missing))}; available columns: {', '.join(header)}")
    if len(rows) == 1:
        raise DatasetError(f"CSV file {path} has a header but no data rows")
    index = {c: header.index(c) for c in columns}
    out = {c: np.empty(len(rows) - 1) for c in columns}
    for r, row in enumerate(rows[1:]):
        line = r + 2  # 1-based, the header is line 1 (blank lines skipped)
        if len(row) != len(header):
            raise DatasetError(f"CSV file {path}, data row {r + 1} (line {line}): {len(row)} cells, the header has "
                               f"{len(header)}")
        for c, j in index.items():
            try:
                value = float(row[j])
            except ValueError:
                raise DatasetError(f"CSV file {path}, data row {r + 1} (line {line}), column {c!r}: "
                                   f"{row[j]!r} is not a number") from None
            if not np.isfinite(value):
                raise DatasetError(f"CSV file {path}, data row {r + 1} (line {line}), column {c!r}: non-finite "
                                   f"value {row[j].strip()!r}")
            out[c][r] = value
    return out


def dataset_from_log(robot, t, q, tau, *, v=None, a=None, dt: float | None = None, cutoff_hz: float = 5.0,
                     filter_order: int = 4, where: str = "log", source: Mapping | None = None,
                     extras: Mapping | None = None) -> TrajectoryDataset:
    """A data set of ``robot`` from a log's arrays: resampled, filtered and differentiated.

    See :func:`hybrid_felan.data.loaders.resample_and_differentiate`; a floating base's quaternions are
    renormalised after interpolation. The metadata record the source, the processing and the robot's kinematic
    fingerprint (``robot_fingerprint``).

    Parameters
    ----------
    robot : RobotModel
    t : (N,) s, strictly increasing
    q : (N, nq); tau : (N, nv) N·m; v, a : (N, nv) optional (default: differentiated, see above)
    dt : float, s, optional
        The grid's period (default: the median spacing of ``t``).
    cutoff_hz, filter_order
        The velocity's Butterworth filter.
    where : str
        The file the log came from, for the messages.
    source : mapping, optional
        What the log was (file, format, column mapping), recorded as ``metadata["imported"]``.
    extras : mapping name -> (N, k), optional
        Further columns, interpolated onto the grid.

    Raises
    ------
    DatasetError
        Arrays of the wrong width for the robot (naming the quantity and the counts), fewer than two samples, a
        time axis that is not strictly increasing (naming the sample), non-finite values, the filter's checks.
    """
    t = np.asarray(t, dtype=float)
    arrays = {"q": q, "tau": tau, "v": v, "a": a}
    for name, x in list(arrays.items()):
        if x is None:
            continue
        x = np.asarray(x, dtype=float)
        need = getattr(robot, QUANTITIES[name])
        if x.ndim != 2 or x.shape[1] != need or x.shape[0] != t.shape[0]:
            raise DatasetError(f"{where}: robot {robot.name!r} has {QUANTITIES[name]} = {need}: quantity {name!r} "
                               f"needs {need} columns of {t.shape[0]} samples, got shape {x.shape}")
        if not np.isfinite(x).all():
            row = int(np.flatnonzero(~np.isfinite(x).all(axis=1))[0])
            raise DatasetError(f"{where}: quantity {name!r} has a non-finite value at sample {row}")
        arrays[name] = x
    if t.ndim != 1 or t.shape[0] < 2:
        raise DatasetError(f"{where}: {t.shape[0] if t.ndim == 1 else t.shape} samples: at least 2 are needed")
    if not np.isfinite(t).all():
        raise DatasetError(f"{where}: time has a non-finite value at sample {int(np.flatnonzero(~np.isfinite(t))[0])}")
    steps = np.diff(t)
    if (steps <= 0).any():
        k = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise DatasetError(f"{where}: time is not strictly increasing at sample {k} (t[{k - 1}] = {float(t[k - 1])!r}, "
                           f"t[{k}] = {float(t[k])!r})")
    if robot.floating_base and v is None:
        raise DatasetError(f"{where}: robot {robot.name!r} has a floating base: differentiating q does not give "
                           "the base twist; give the velocity")
    dt = float(np.median(steps)) if dt is None else dt
    try:
        filt = check_filter(dt, cutoff_hz, filter_order)
    except DatasetError as err:
        raise DatasetError(f"{where}: {err}") from err
    motion = resample_and_differentiate(t, arrays["q"], arrays["tau"], v=arrays["v"], a=arrays["a"], dt=dt,
                                        cutoff_hz=cutoff_hz, filter_order=filter_order, where=where,
                                        filter_coefficients=filt)
    q_grid = motion.q
    if robot.floating_base:  # interpolated unit quaternions are shorter than one
        q_grid = q_grid.copy()
        q_grid[:, 3:7] /= np.linalg.norm(q_grid[:, 3:7], axis=1, keepdims=True)
    grid_extras = {}
    for key, x in (extras or {}).items():
        x = np.asarray(x, dtype=float).reshape(t.shape[0], -1)
        grid_extras[key] = np.stack([np.interp(motion.t, t, x[:, j]) for j in range(x.shape[1])], axis=1)
    if motion.v_measured is not None:
        grid_extras["velocity_measured"] = motion.v_measured
    metadata = {
        "imported": dict(source or {}),
        "source_file": (source or {}).get("file", where),
        "dt": float(dt),
        "processing": motion.processing,
        "cutoff_hz": cutoff_hz,
        "filter_order": filter_order,
        "units": "rad, rad/s, rad/s², N·m (m, m/s, N on a floating base's linear rows)",
        FINGERPRINT_KEY: robot.fingerprint(),
    }
    try:
        return TrajectoryDataset(t=motion.t, q=q_grid, v=motion.v, a=motion.a, tau=motion.tau, robot=robot.name,
                                 extras=grid_extras, metadata=metadata)
    except DatasetError as err:
        raise DatasetError(f"{where}: {err}") from err


def import_csv(path, robot, columns: Mapping[str, Sequence[str]], *, time_column: str = "t",
               dt: float | None = None, cutoff_hz: float = 5.0, filter_order: int = 4) -> TrajectoryDataset:
    """A data set of ``robot`` from a CSV file with a header row (see :func:`dataset_from_log`).

    Parameters
    ----------
    path : str or Path
    robot : RobotModel
    columns : mapping quantity -> column names
        ``q`` (nq columns) and ``tau`` (nv) are required; ``v`` and ``a`` (nv each) optional (see
        :func:`parse_column_map`). Columns in the robot's joint order (``robot.joint_names``).
    time_column : str
        The time column, s.
    dt, cutoff_hz, filter_order
        See :func:`dataset_from_log`.

    Raises
    ------
    DatasetError
        ``q`` or ``tau`` not mapped; a count of columns that is not the robot's (naming robot, quantity,
        count); any problem of :func:`read_csv` or :func:`dataset_from_log`, naming the file.
    """
    path = Path(path)
    for name in ("q", "tau"):
        if name not in columns:
            raise DatasetError(f"the column map has no {name!r}: map it with --map {name}=COL1,...")
    for name, cols in columns.items():
        if name not in QUANTITIES:
            raise DatasetError(f"unknown quantity {name!r}; valid quantities: {', '.join(QUANTITIES)}")
        need = getattr(robot, QUANTITIES[name])
        if len(cols) != need:
            raise DatasetError(f"robot {robot.name!r} has {QUANTITIES[name]} = {need}; the column map gives "
                               f"{name!r} {len(cols)} column{'s' if len(cols) != 1 else ''} ({', '.join(cols)})")
    if time_column in {c for cols in columns.values() for c in cols}:
        raise DatasetError(f"the time column {time_column!r} is also mapped to a quantity")
    values = read_csv(path, [time_column, *(c for cols in columns.values() for c in cols)])
    arrays = {name: np.stack([values[c] for c in cols], axis=1) for name, cols in columns.items()}
    source = {"format": "csv", "file": str(path), "time_column": time_column,
              "columns": {name: list(cols) for name, cols in columns.items()},
              "joint_order": list(robot.joint_names)}
    return dataset_from_log(robot, values[time_column], arrays["q"], arrays["tau"], v=arrays.get("v"),
                            a=arrays.get("a"), dt=dt, cutoff_hz=cutoff_hz, filter_order=filter_order,
                            where=f"CSV file {path}", source=source)
