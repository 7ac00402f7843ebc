"""Trajectory data sets: validated arrays plus metadata, saved and loaded bit-exactly.

A :class:`TrajectoryDataset` holds one robot's samples (possibly several trajectories, marked by
``trajectory``); a :class:`DatasetCollection` holds data sets of different robots (a quadruped with and one
without an arm) as one training set.
"""

from __future__ import annotations

import dataclasses
import json
import struct
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..config import is_integer
from ..errors import DatasetError

__all__ = ["TrajectoryDataset", "DatasetCollection", "concatenate", "FORMAT_VERSION", "READ_ERRORS", "read_npz", "one_line"]

FORMAT_VERSION = 1
_ARRAYS = ("t", "q", "v", "a", "tau")


_EXTRA_KINDS = "biufUS"  # bool, integers, floats, text; never object (needs pickle) or complex

# What parsing a damaged file can raise from numpy's .npy reader, zipfile (bad CRC, a flipped "encrypted" or
# compression-method flag), zlib or struct; each means "not a readable file" at this boundary.
READ_ERRORS = (
    OSError, EOFError, ValueError, TypeError, KeyError, IndexError, RuntimeError, NotImplementedError,
    OverflowError, MemoryError, zipfile.BadZipFile, zlib.error, struct.error,
)


def _first_bad_row(mask: np.ndarray) -> int:
    rows = np.flatnonzero(mask.reshape(mask.shape[0], -1).any(axis=1))
    return int(rows[0])


def _as_array(name: str, value: Any) -> np.ndarray:
    """``np.asarray(value)``; a DatasetError naming the field for ragged or unconvertible input."""
    try:
        return np.asarray(value)
    except (ValueError, TypeError, OverflowError) as err:
        raise DatasetError(f"field {name} is not a rectangular array: {err}") from err


def _real_array(name: str, value: Any) -> np.ndarray:
    """A C-contiguous float64 copy of a real numeric (int / float) array; DatasetError otherwise."""
    arr = _as_array(name, value)
    if arr.dtype.kind not in "fiu":
        raise DatasetError(f"field {name} must be a real numeric array, got dtype {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=np.float64)


def _mapping(name: str, value: Any) -> dict:
    if not isinstance(value, Mapping):
        raise DatasetError(f"field {name!r} must be a mapping (dict), got {type(value).__name__}")
    return dict(value)


def read_npz(path: Path, what: str) -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` file ``path`` (never unpickling); a DatasetError naming the file otherwise.

    Parameters
    ----------
    path : Path
        The file.
    what : str
        What the file should be, for the messages ("data set", "DeLaN character data", ...).

    Raises
    ------
    DatasetError
        Missing, a directory, empty, truncated or corrupted, not a zip of ``.npy`` arrays, a single ``.npy``
        array, or an array that needs pickle (object dtype).
    """
    if path.is_dir():
        raise DatasetError(f"{what} file {path} is a directory, not an .npz file")
    if not path.is_file():
        raise DatasetError(f"{what} file not found: {path}")
    try:
        # our own handle: np.load leaks its handle when the zip directory is unreadable
        with open(path, "rb") as fh:
            if path.stat().st_size == 0:
                raise DatasetError(f"{what} file {path} is empty (0 bytes)")
            try:
                loaded = np.load(fh, allow_pickle=False)
            except ValueError as err:
                if "pickle" not in str(err):
                    raise
                raise DatasetError(f"{what} file {path} is not an .npz file (neither a zip nor .npy; loading it "
                                   "would need unpickling, which is refused)") from err
            if not isinstance(loaded, np.lib.npyio.NpzFile):
                raise DatasetError(f"{what} file {path} is a single .npy array, not an .npz file")
            try:
                return {k: loaded[k] for k in loaded.files}
            except ValueError as err:
                if "allow_pickle" not in str(err):
                    raise
                raise DatasetError(f"{what} file {path} holds an object array, which would need unpickling "
                                   "(refused)") from err
    except DatasetError:
        raise
    except READ_ERRORS as err:
        raise DatasetError(f"{what} file {path} is truncated or corrupted: {one_line(err)}") from err


def one_line(err: BaseException) -> str:
    """The first line of an exception's message (numpy's pickle refusal spans several)."""
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0]}" if text else type(err).__name__


def _read_header(path: Path, raw: np.ndarray) -> dict:
    """The JSON header of a saved data set, checked: a dict with an int ``format_version``, a str ``robot``."""
    try:
        header = json.loads(raw.tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise DatasetError(f"{path}: its 'header' is not UTF-8 JSON ({one_line(err)}): file corrupted") from err
    if not isinstance(header, dict):
        raise DatasetError(f"{path}: its 'header' must be a JSON object, got {type(header).__name__}")
    version = header.get("format_version", 0)
    if not is_integer(version) or version < 0:
        raise DatasetError(f"{path}: header 'format_version' must be a non-negative integer, got {version!r}")
    if version > FORMAT_VERSION:
        raise DatasetError(f"{path} has format version {version} > {FORMAT_VERSION}: written by a newer version")
    if "robot" not in header:
        raise DatasetError(f"{path}: header has no 'robot'")
    if not isinstance(header["robot"], str) or not header["robot"]:
        raise DatasetError(f"{path}: header 'robot' must be a non-empty string, got {header['robot']!r}")
    if not isinstance(header.get("metadata", {}), dict):
        raise DatasetError(f"{path}: header 'metadata' must be a JSON object, got "
                           f"{type(header['metadata']).__name__}")
    return header


@dataclass(frozen=True, eq=False)
class TrajectoryDataset:
    """Samples of one robot.

    Attributes
    ----------
    t : (N,) s
        Time; strictly increasing within each trajectory.
    q : (N, nq)
        Configuration (floating base: ``[xyz, quaternion xyzw, joints]``).
    v : (N, nv)
        Generalised velocity (base twist in the base frame).
    a : (N, nv)
        Generalised acceleration (derivative of ``v``).
    tau : (N, nv)
        Generalised forces applied by the actuators (``Sᵀτ``: zero on an unactuated floating base), N·m. The
        whole applied generalised force, with pushes and contacts, is :func:`generalized_force_target`.
    robot : str
        Robot name (``RobotModel.name``).
    contact_forces : mapping frame name -> (N, 3) or (N, 6)
        World-frame contact forces (or wrenches ``[f, m]``) on the robot, N / N·m; when present, taken as all
        the external contacts.
    trajectory : (N,) int
        Trajectory index of each sample (default: all 0).
    extras : mapping name -> (N, ...) array
        Further per-sample arrays (IMU signals, decomposition truth, ...).
    metadata : dict
        JSON-serialisable description (simulator config, seed, units, origin).
    """

    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    a: np.ndarray
    tau: np.ndarray
    robot: str
    contact_forces: Mapping[str, np.ndarray] = field(default_factory=dict)
    trajectory: np.ndarray | None = None
    extras: Mapping[str, np.ndarray] = field(default_factory=dict)
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        set_ = object.__setattr__
        if not isinstance(self.robot, str) or not self.robot:
            raise DatasetError(f"field 'robot' must be a non-empty string, got {self.robot!r}")
        for name in _ARRAYS:
            set_(self, name, _real_array(repr(name), getattr(self, name)))
        n = self.t.shape[0] if self.t.ndim == 1 else -1
        if self.t.ndim != 1 or n == 0:
            raise DatasetError(f"field 't' must have shape (N,) with N > 0, got {self.t.shape}")
        for name in ("q", "v", "a", "tau"):
            arr = getattr(self, name)
            if arr.ndim != 2 or arr.shape[0] != n or arr.shape[1] == 0:
                raise DatasetError(f"field {name!r} must have shape ({n}, n) with n > 0, got {arr.shape}")
        if self.v.shape[1] != self.a.shape[1] or self.v.shape[1] != self.tau.shape[1]:
            raise DatasetError(
                f"fields 'v', 'a', 'tau' must share their width, got {self.v.shape}, {self.a.shape}, {self.tau.shape}"
            )
        traj = np.zeros(n, dtype=np.int64) if self.trajectory is None else _as_array("'trajectory'", self.trajectory)
        if traj.shape != (n,) or traj.dtype.kind not in "iu":
            raise DatasetError(
                f"field 'trajectory' must be an integer array of shape ({n},), got dtype {traj.dtype}, shape {traj.shape}"
            )
        if traj.dtype.kind == "u" and traj.size and traj.max() > np.iinfo(np.int64).max:
            raise DatasetError("field 'trajectory' has indices beyond int64")
        set_(self, "trajectory", np.ascontiguousarray(traj, dtype=np.int64))
        forces = {}
        for frame, f in _mapping("contact_forces", self.contact_forces).items():
            f = _real_array(f"contact_forces[{frame!r}]", f)
            if f.ndim != 2 or f.shape[0] != n or f.shape[1] not in (3, 6):
                raise DatasetError(f"contact_forces[{frame!r}] must have shape ({n}, 3) or ({n}, 6), got {f.shape}")
            forces[str(frame)] = f
        set_(self, "contact_forces", forces)
        extras = {}
        for key, x in _mapping("extras", self.extras).items():
            x = np.ascontiguousarray(_as_array(f"extras[{key!r}]", x))
            if x.dtype.kind not in _EXTRA_KINDS:
                raise DatasetError(f"extras[{key!r}] must be a bool, numeric (not complex) or text array, "
                                   f"got dtype {x.dtype}")
            if x.ndim == 0 or x.shape[0] != n:
                raise DatasetError(f"extras[{key!r}] must have {n} rows, got shape {x.shape}")
            extras[str(key)] = x
        set_(self, "extras", extras)
        set_(self, "metadata", _mapping("metadata", self.metadata))
        self._check_finite()
        self._check_time()

    def _check_finite(self):
        named = [(k, getattr(self, k)) for k in _ARRAYS]
        named += [(f"contact_forces[{k!r}]", v) for k, v in self.contact_forces.items()]
        named += [(f"extras[{k!r}]", v) for k, v in self.extras.items() if v.dtype.kind == "f"]
        for name, arr in named:
            bad = ~np.isfinite(arr)
            if bad.any():
                row = _first_bad_row(bad)
                raise DatasetError(f"field {name} has a non-finite value at sample {row} (t = {self.t[row]!r})")

    def _check_time(self):
        same = self.trajectory[1:] == self.trajectory[:-1]
        bad = same & (np.diff(self.t) <= 0)
        if bad.any():
            row = int(np.flatnonzero(bad)[0]) + 1
            raise DatasetError(
                f"field 't' is not strictly increasing at sample {row} "
                f"(t[{row - 1}] = {self.t[row - 1]!r}, t[{row}] = {self.t[row]!r}, trajectory {self.trajectory[row]})"
            )

    # ------------------------------------------------------------------ basic views
    def __len__(self) -> int:
        return self.t.shape[0]

    @property
    def nq(self) -> int:
        return self.q.shape[1]

    @property
    def nv(self) -> int:
        return self.v.shape[1]

    @property
    def trajectories(self) -> np.ndarray:
        """Sorted unique trajectory indices."""
        return np.unique(self.trajectory)

    def check_robot(self, robot) -> "TrajectoryDataset":
        """Raise unless the data fit ``robot`` (a RobotModel): name, nq, nv; return self.

        Floating-base quaternions must have unit norm (to 1e-6).
        """
        if robot.name != self.robot:
            raise DatasetError(f"data set is of robot {self.robot!r}, not {robot.name!r}")
        if self.nq != robot.nq or self.nv != robot.nv:
            raise DatasetError(
                f"data set has nq={self.nq}, nv={self.nv}; robot {robot.name!r} has nq={robot.nq}, nv={robot.nv}"
            )
        if robot.floating_base:
            err = np.abs(np.linalg.norm(self.q[:, 3:7], axis=1) - 1.0)
            if (err > 1e-6).any():
                row = int(np.flatnonzero(err > 1e-6)[0])
                raise DatasetError(f"field 'q' has a non-unit base quaternion at sample {row}")
        return self

    def select(self, mask_or_index: np.ndarray) -> "TrajectoryDataset":
        """A new data set with the chosen samples (boolean mask or index array, order kept)."""
        idx = np.asarray(mask_or_index)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        if idx.size == 0:
            raise DatasetError("selection is empty")
        return dataclasses.replace(
            self, t=self.t[idx], q=self.q[idx], v=self.v[idx], a=self.a[idx], tau=self.tau[idx],
            trajectory=self.trajectory[idx],
            contact_forces={k: f[idx] for k, f in self.contact_forces.items()},
            extras={k: x[idx] for k, x in self.extras.items()},
        )

    def split_by_trajectory(self, test: Sequence[int] | float, *, seed: int = 0):
        """Split into (train, test) by whole trajectories, never by shuffled samples.

        Parameters
        ----------
        test : sequence of int or float
            The test trajectory indices, or the fraction of trajectories (at least one) drawn with ``seed``.

        Raises
        ------
        DatasetError
            Fewer than two trajectories, unknown indices, or an empty side.
        """
        trajs = self.trajectories
        if len(trajs) < 2:
            raise DatasetError("split_by_trajectory needs at least two trajectories")
        if isinstance(test, float):
            if not 0.0 < test < 1.0:
                raise DatasetError(f"test fraction must be in (0, 1), got {test}")
            k = min(max(1, int(round(test * len(trajs)))), len(trajs) - 1)
            chosen = np.random.default_rng(seed).choice(trajs, size=k, replace=False)
        else:
            chosen = np.asarray(list(test), dtype=np.int64)
            unknown = np.setdiff1d(chosen, trajs)
            if unknown.size:
                raise DatasetError(f"unknown trajectory indices {unknown.tolist()}; valid: {trajs.tolist()}")
        is_test = np.isin(self.trajectory, chosen)
        if is_test.all() or not is_test.any():
            raise DatasetError("split leaves one side empty")
        return self.select(~is_test), self.select(is_test)

    def split_by_time(self, fraction: float):
        """Split into (first part, later part) at a time fraction of each trajectory's sample count."""
        if not 0.0 < fraction < 1.0:
            raise DatasetError(f"fraction must be in (0, 1), got {fraction}")
        first = np.zeros(len(self), dtype=bool)
        for tr in self.trajectories:
            idx = np.flatnonzero(self.trajectory == tr)
            first[idx[: int(round(fraction * idx.size))]] = True
        return self.select(first), self.select(~first)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> Path:
        """Write an ``.npz`` (uncompressed, bit-exact) atomically; the metadata travel as JSON inside it.

        Raises
        ------
        DatasetError
            Metadata that are not JSON-serialisable.
        ConfigError
            The file or its folder cannot be written.
        """
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {k: getattr(self, k) for k in _ARRAYS}
        arrays["trajectory"] = self.trajectory
        for k, f in self.contact_forces.items():
            arrays[f"contact_forces/{k}"] = f
        for k, x in self.extras.items():
            arrays[f"extras/{k}"] = x
        header = {"format_version": FORMAT_VERSION, "robot": self.robot, "metadata": self.metadata}
        try:
            arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
        except (TypeError, ValueError, RecursionError) as err:  # ValueError: a circular reference
            raise DatasetError(f"metadata is not JSON-serialisable: {err}") from err
        from ..io import atomic_file

        with atomic_file(path, "wb") as fh:  # temporary file, fsync, rename: a failed write keeps the old file
            np.savez(fh, **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "TrajectoryDataset":
        """Read a file written by :meth:`save`.

        Raises
        ------
        DatasetError
            Missing, empty, truncated or corrupted file; not a data set (no or a bad ``header``, missing or
            unknown arrays); a newer format version; invalid contents (dtype, shape, non-finite values, time
            axis). The message starts with the file's path.
        """
        path = Path(path)
        files = read_npz(path, "data set")
        if "header" not in files:
            raise DatasetError(f"{path} has no 'header': not a hybrid_felan data set")
        header = _read_header(path, files.pop("header"))
        missing = [k for k in _ARRAYS if k not in files]
        if missing:
            raise DatasetError(f"{path} lacks fields {missing}")
        known = {*_ARRAYS, "trajectory"}
        unknown = sorted(k for k in files if k not in known and not k.startswith(("contact_forces/", "extras/")))
        if unknown:
            raise DatasetError(f"{path} has unknown arrays {unknown}: not written by TrajectoryDataset.save")
        forces = {k.split("/", 1)[1]: v for k, v in files.items() if k.startswith("contact_forces/")}
        extras = {k.split("/", 1)[1]: v for k, v in files.items() if k.startswith("extras/")}
        try:
            return cls(
                **{k: files[k] for k in _ARRAYS}, robot=header["robot"], contact_forces=forces,
                trajectory=files.get("trajectory"), extras=extras, metadata=header.get("metadata", {}),
            )
        except DatasetError as err:
            raise DatasetError(f"{path}: {err}") from err

    def equals(self, other: "TrajectoryDataset") -> bool:
        """Bit-exact equality of every array, the robot and the metadata."""
        if not isinstance(other, TrajectoryDataset) or self.robot != other.robot:
            return False
        same = all(np.array_equal(getattr(self, k), getattr(other, k)) for k in (*_ARRAYS, "trajectory"))
        for mine, theirs in ((self.contact_forces, other.contact_forces), (self.extras, other.extras)):
            same &= mine.keys() == theirs.keys() and all(
                mine[k].dtype == theirs[k].dtype and np.array_equal(mine[k], theirs[k]) for k in mine
            )
        return bool(same and json.dumps(self.metadata, sort_keys=True) == json.dumps(other.metadata, sort_keys=True))


def concatenate(datasets: Iterable[TrajectoryDataset]) -> TrajectoryDataset:
    """Concatenate data sets of one robot; trajectory indices are renumbered to stay distinct.

    Raises
    ------
    DatasetError
        Different robots (use :class:`DatasetCollection`) or different contact frames / extras.
    """
    parts = list(datasets)
    if not parts:
        raise DatasetError("nothing to concatenate")
    robots = {p.robot for p in parts}
    if len(robots) > 1:
        raise DatasetError(f"cannot concatenate robots {sorted(robots)} into one array: use DatasetCollection")
    for p in parts[1:]:
        if p.contact_forces.keys() != parts[0].contact_forces.keys() or p.extras.keys() != parts[0].extras.keys():
            raise DatasetError("data sets to concatenate must have the same contact frames and extras")
    trajectory, offset = [], 0
    for p in parts:
        _, inverse = np.unique(p.trajectory, return_inverse=True)
        trajectory.append(inverse + offset)
        offset += int(inverse.max()) + 1
    return TrajectoryDataset(
        t=np.concatenate([p.t for p in parts]), q=np.concatenate([p.q for p in parts]),
        v=np.concatenate([p.v for p in parts]), a=np.concatenate([p.a for p in parts]),
        tau=np.concatenate([p.tau for p in parts]), robot=parts[0].robot,
        contact_forces={k: np.concatenate([p.contact_forces[k] for p in parts]) for k in parts[0].contact_forces},
        trajectory=np.concatenate(trajectory),
        extras={k: np.concatenate([p.extras[k] for p in parts]) for k in parts[0].extras},
        metadata={"concatenated": [p.metadata for p in parts]},
    )


@dataclass(frozen=True, eq=False)
class DatasetCollection:
    """Data sets of several robots used as one training set (the modular FeLaN's combined set).

    Attributes
    ----------
    parts : tuple of TrajectoryDataset
        One per robot (data sets of the same robot are concatenated on construction).
    """

    parts: tuple[TrajectoryDataset, ...]

    def __post_init__(self):
        parts = tuple(self.parts)
        if not parts or not all(isinstance(p, TrajectoryDataset) for p in parts):
            raise DatasetError("a DatasetCollection needs at least one TrajectoryDataset")
        by_robot: dict[str, list[TrajectoryDataset]] = {}
        for p in parts:
            by_robot.setdefault(p.robot, []).append(p)
        merged = tuple(ps[0] if len(ps) == 1 else concatenate(ps) for ps in by_robot.values())
        object.__setattr__(self, "parts", merged)

    @property
    def robots(self) -> tuple[str, ...]:
        return tuple(p.robot for p in self.parts)

    def __len__(self) -> int:
        return sum(len(p) for p in self.parts)

    def __getitem__(self, robot: str) -> TrajectoryDataset:
        for p in self.parts:
            if p.robot == robot:
                return p
        raise DatasetError(f"no data of robot {robot!r}; robots: {', '.join(self.robots)}")

    def save(self, folder: str | Path) -> Path:
        """Write one ``<robot>.npz`` per part into ``folder``."""
        folder = Path(folder)
        for p in self.parts:
            p.save(folder / f"{p.robot}.npz")
        return folder

    @classmethod
    def load(cls, folder: str | Path) -> "DatasetCollection":
        """Read every ``*.npz`` of ``folder`` (as written by :meth:`save`).

        Raises
        ------
        DatasetError
            ``folder`` is not a folder or holds no ``.npz``; a file that does not load (the message names it);
            data sets of one robot that cannot be concatenated.
        """
        folder = Path(folder)
        if not folder.is_dir():
            raise DatasetError(f"data set folder not found: {folder}")
        files = sorted(folder.glob("*.npz"))
        if not files:
            raise DatasetError(f"no .npz data sets in {folder}")
        parts = tuple(TrajectoryDataset.load(f) for f in files)
        try:
            return cls(parts)
        except DatasetError as err:
            raise DatasetError(f"{folder}: {err}") from err
