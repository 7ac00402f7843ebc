"""Loaders of the reference data sets (DeLaN's 2-DOF characters, SARCOS, the Panda of Gaz et al. 2019).

Each loader takes a path (the toolkit never assumes where the files live) and returns a validated
:class:`TrajectoryDataset`. What each file holds is described in the shared data folder's README; what the
loaders add (a time axis, filtered accelerations, the analytic reference trajectory) is documented here.
"""

from __future__ import annotations

import io
import struct
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import is_integer, is_number
from ..errors import DatasetError
from .dataset import READ_ERRORS, TrajectoryDataset, one_line, read_npz

__all__ = [
    "load_delan_character",
    "delan_test_trajectories",
    "DELAN_TEST_CHARACTERS",
    "load_sarcos",
    "SARCOS_DT",
    "load_panda_gaz2019",
    "panda_gaz2019_reference",
    "fit_panda_gaz2019_delay",
    "PANDA_GAZ2019_OMEGA_F",
    "PANDA_GAZ2019_DELAY",
    "ResampledMotion",
    "check_filter",
    "resample_and_differentiate",
]

DELAN_TEST_CHARACTERS = ("e", "q", "v")
"""The DeLaN reference implementation's usual test characters."""

SARCOS_DT = 0.01
"""s. The SARCOS file has no time stamps; samples are numbered and spaced by this nominal period."""

PANDA_GAZ2019_OMEGA_F = 0.15 * np.pi
"""rad/s, fundamental angular frequency of the commanded Fourier series (Gaz et al.'s generator)."""

_GAZ_RAMP = 1.0  # s, total time of the velocity ramps (T/2 up at the start, T/2 down at the end)
_GAZ_DURATION = 20.0  # s, duration of the Fourier phase
_GAZ_HARMONICS = 5

PANDA_GAZ2019_DELAY = 0.0174
"""s, delay of the measured positions behind the commanded reference, fitted on the published log (the
fit gives 17.4 ms; see :func:`fit_panda_gaz2019_delay`)."""


_MAX_UPSAMPLING = 100
"""The Panda loader refuses a ``dt`` that would resample the log onto more than this many times its samples."""


_MAX_FILTER_ORDER = 20
"""Above it a Butterworth filter in transfer-function form is unstable at any useful cutoff."""


def _require_file(path: Path, what: str) -> Path:
    if path.is_dir():
        raise DatasetError(f"{what} file {path} is a directory, not a file")
    if not path.is_file():
        raise DatasetError(f"{what} file not found: {path}")
    return path


def _positive(value, name: str) -> float:
    """``float(value)`` for a finite positive real number; DatasetError naming the parameter otherwise."""
    if not is_number(value) or not np.isfinite(value) or value <= 0:
        raise DatasetError(f"{name} must be a finite positive number, got {value!r}")
    return float(value)


def _built(source: Path, **fields) -> TrajectoryDataset:
    """``TrajectoryDataset(**fields)``, its DatasetError prefixed with the file or folder it was read from."""
    try:
        return TrajectoryDataset(**fields)
    except DatasetError as err:
        raise DatasetError(f"{source}: {err}") from err


# ---------------------------------------------------------------------- DeLaN characters
def load_delan_character(path: str | Path) -> TrajectoryDataset:
    """The DeLaN reference's simulated 2-DOF planar arm drawing 20 characters.

    Parameters
    ----------
    path : str or Path
        ``character_data.npz`` (or the folder holding it).

    Returns
    -------
    TrajectoryDataset
        Robot ``"delan_2dof"``; ``trajectory`` the character index; extras ``inertial`` (= ``m``, ``H q̈``),
        ``coriolis`` (``c``), ``gravity`` (``g``), ``friction`` (zeros), each (N, 2) N·m, and ``mass_matrix``
        (N, 2, 2); metadata ``labels`` (the character of each trajectory index), ``test_characters``, ``dt``.

    Raises
    ------
    DatasetError
        Missing, empty or corrupted file; missing arrays, wrong dtypes or shapes, non-finite values, a
        ``trajectory_index`` outside ``labels``. The message names the file.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "character_data.npz"
    needed = ("t", "qp", "qv", "qa", "tau", "m", "c", "g", "mass_matrix", "trajectory_index", "labels")
    npz = read_npz(path, "DeLaN character data")
    missing = [k for k in needed if k not in npz]
    if missing:
        raise DatasetError(f"{path} lacks arrays {missing}")
    d = {k: npz[k] for k in needed}
    labels, index = d["labels"], d["trajectory_index"]
    if labels.ndim != 1 or labels.dtype.kind not in "US" or labels.size == 0:
        raise DatasetError(f"{path}: 'labels' must be a non-empty 1-D text array, got dtype {labels.dtype}, "
                           f"shape {labels.shape}")
    if index.dtype.kind not in "iu" or index.ndim != 1:
        raise DatasetError(f"{path}: 'trajectory_index' must be a 1-D integer array, got dtype {index.dtype}, "
                           f"shape {index.shape}")
    if index.size and (index.min() < 0 or index.max() >= labels.size):
        raise DatasetError(f"{path}: 'trajectory_index' must index 'labels' (0 to {labels.size - 1}), got values "
                           f"{index.min()} to {index.max()}")
    tau_shape = np.shape(d["tau"])
    for key in ("m", "c", "g", "mass_matrix"):
        if d[key].dtype.kind not in "fiu":
            raise DatasetError(f"{path}: '{key}' must be a real numeric array, got dtype {d[key].dtype}")
    for key in ("m", "c", "g"):
        if d[key].shape != tau_shape:
            raise DatasetError(f"{path}: '{key}' must have the shape of 'tau' {tau_shape}, got {d[key].shape}")
    if len(tau_shape) != 2 or d["mass_matrix"].shape != (tau_shape[0], tau_shape[1], tau_shape[1]):
        raise DatasetError(f"{path}: 'mass_matrix' must have shape (N, n, n) for 'tau' of shape (N, n) = "
                           f"{tau_shape}, got {d['mass_matrix'].shape}")
    return _built(
        path,
        t=d["t"], q=d["qp"], v=d["qv"], a=d["qa"], tau=d["tau"], robot="delan_2dof",
        trajectory=index.astype(np.int64),
        extras={"inertial": d["m"], "coriolis": d["c"], "gravity": d["g"], "friction": np.zeros(tau_shape),
                "mass_matrix": d["mass_matrix"]},
        metadata={
            "origin": "Deep Lagrangian Networks reference implementation (M. Lutter, MIT license), character data",
            "source_file": str(path),
            "labels": [str(x) for x in labels],
            "test_characters": list(DELAN_TEST_CHARACTERS),
            "dt": 0.04,
            "units": "rad, rad/s, rad/s², N·m",
        },
    )


def delan_test_trajectories(dataset: TrajectoryDataset,
                            characters: tuple[str, ...] = DELAN_TEST_CHARACTERS) -> list[int]:
    """Trajectory indices of the given characters (default: the reference's test split ``e, q, v``).

    Raises
    ------
    DatasetError
        A data set without ``labels`` metadata, or a character that is not in it.
    """
    labels = dataset.metadata.get("labels")
    if labels is None:
        raise DatasetError("data set has no 'labels' metadata: load it with load_delan_character")
    out = []
    for ch in characters:
        if ch not in labels:
            raise DatasetError(f"unknown character {ch!r}; valid characters: {', '.join(sorted(labels))}")
        out.append(labels.index(ch))
    return out


# ---------------------------------------------------------------------- SARCOS
def load_sarcos(path: str | Path, *, dt: float = SARCOS_DT) -> TrajectoryDataset:
    """The SARCOS 7-DOF arm's inverse-dynamics test split (GPML book data).

    Parameters
    ----------
    path : str or Path
        ``sarcos_inv_test.mat`` (or the folder holding it): MATLAB v5, variable ``sarcos_inv_test``
        (N, 28) with columns 0-6 q, 7-13 q̇, 14-20 q̈, 21-27 τ.
    dt : float, s
        The file has no time stamps: ``t = sample index · dt`` (nominal, recorded in the metadata).

    Returns
    -------
    TrajectoryDataset
        Robot ``"sarcos"`` (no URDF exists: black-box and structure-only models only).

    Raises
    ------
    DatasetError
        ``dt`` not a finite positive number; a missing, empty, corrupted or non-MATLAB file; no numeric
        (N, 28) matrix with N > 0; non-finite values. The message names the file.
    """
    from scipy.io import loadmat
    from scipy.io.matlab import MatReadError

    dt = _positive(dt, "dt")
    path = Path(path)
    if path.is_dir():
        path = path / "sarcos_inv_test.mat"
    _require_file(path, "SARCOS")
    try:
        raw = path.read_bytes()
        if not raw:
            raise DatasetError(f"SARCOS file {path} is empty (0 bytes)")
        _check_mat5(path, raw)
        mat = loadmat(io.BytesIO(raw))
    except DatasetError:
        raise
    except (MatReadError, NameError, *READ_ERRORS) as err:  # NameError: scipy's UnboundLocalError
        raise DatasetError(f"{path} is not a readable MATLAB v5 file: {one_line(err)}") from err
    arrays = [v for k, v in mat.items() if not k.startswith("__")]
    if "sarcos_inv_test" in mat:
        x = mat["sarcos_inv_test"]
    elif len(arrays) == 1:
        x = arrays[0]
    else:
        raise DatasetError(f"{path} has no variable 'sarcos_inv_test'")
    if not isinstance(x, np.ndarray) or x.dtype.kind not in "fiu":
        raise DatasetError(f"{path}: the SARCOS variable must be a real numeric matrix, got "
                           f"{getattr(x, 'dtype', type(x).__name__)}")
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] != 28:
        raise DatasetError(f"{path}: expected an (N, 28) array, got {x.shape}")
    if x.shape[0] == 0:
        raise DatasetError(f"{path}: the SARCOS matrix has no samples (0 rows)")
    return _built(
        path,
        t=np.arange(x.shape[0]) * dt, q=x[:, 0:7], v=x[:, 7:14], a=x[:, 14:21], tau=x[:, 21:28], robot="sarcos",
        metadata={
            "origin": "SARCOS anthropomorphic arm, GPML book data (Vijayakumar et al.), test split",
            "source_file": str(path),
            "dt": dt,
            "time_axis": f"the file has no time stamps: t = sample index * {dt} s (nominal, not measured)",
            "units": "rad, rad/s, rad/s², N·m",
        },
    )


_MI_TYPES = {1, 2, 3, 4, 5, 6, 7, 9, 12, 13, 14, 15, 16, 17, 18}  # MAT v5 data types (miINT8 ... miUTF32)
_MI_NUMERIC_SIZE = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 9: 8, 12: 8, 13: 8}  # bytes per element


def _check_mat5(path: Path, raw: bytes) -> None:
    """Walk the data-element tags of a MATLAB v5 file before scipy reads it.

    scipy's compiled reader dereferences an unknown data type code (a single flipped bit) and kills the
    process (SIGSEGV / SIGBUS), which no ``except`` catches; this walk rejects such files first: every
    variable must be a numeric matrix (flags, dimensions, name, real [and imaginary] part) whose tags are MAT
    v5 types, whose elements fit inside their parent and whose data fit its dimensions (compressed variables
    inflated). Cells, structs and text are refused here (a SARCOS file holds one numeric matrix).

    Raises
    ------
    DatasetError
        Not a MATLAB v5 file (v4, v7.3 / HDF5, too short) or a malformed element, naming the byte offset.
    """
    if len(raw) < 128 or raw[126:128] not in (b"IM", b"MI"):
        raise DatasetError(f"{path} is not a MATLAB v5 file (no 128-byte v5 header; v4 files are not read)")
    order = "<" if raw[126:128] == b"IM" else ">"
    version = struct.unpack(order + "H", raw[124:126])[0]
    if version != 0x0100:
        raise DatasetError(f"{path} is a MATLAB file of version {version:#06x}, not v5 (0x0100): save it with "
                           "-v7 or -v6 (v7.3 / HDF5 is not read)")

    def elements(buf: bytes, start: int, end: int, base: str):
        """(type, body offset, size, tag offset) of each data element in buf[start:end]."""
        o = start
        while o < end:
            if end - o < 8:
                raise DatasetError(f"{path}: truncated data element at byte {o}{base}")
            first, second = struct.unpack(order + "II", buf[o:o + 8])
            small = first >> 16
            typ, size = (first & 0xFFFF, small) if small else (first, second)
            if typ not in _MI_TYPES or (small and (size > 4 or typ in (14, 15))):
                raise DatasetError(f"{path}: unknown MAT data type {typ} at byte {o}{base}: file corrupted")
            body = o + (4 if small else 8)
            if body + size > end:
                raise DatasetError(f"{path}: data element at byte {o}{base} claims {size} bytes beyond its end: "
                                   "file truncated or corrupted")
            yield typ, body, size, o
            o = o + 8 if small else body + size + (0 if typ == 15 else (-size) % 8)

    def matrix(buf: bytes, body: int, size: int, at: str) -> None:
        """A numeric matrix: flags, dimensions, name, real part (and imaginary part), sizes consistent."""
        parts = list(elements(buf, body, body + size, f" (in the variable at {at})"))
        if len(parts) not in (4, 5) or parts[0][0] != 6 or parts[0][2] != 8 or parts[1][0] != 5:
            raise DatasetError(f"{path}: variable at {at} is not a numeric matrix (cell, struct, text or corrupted)")
        flags = struct.unpack(order + "I", buf[parts[0][1]:parts[0][1] + 4])[0]
        if not 6 <= flags & 0xFF <= 15 or (flags & 0x800) != (len(parts) == 5) * 0x800:
            raise DatasetError(f"{path}: variable at {at} is not a numeric matrix (MATLAB class {flags & 0xFF})")
        if parts[1][2] % 4 or parts[1][2] < 8:
            raise DatasetError(f"{path}: variable at {at} has malformed dimensions")
        dims = struct.unpack(order + f"{parts[1][2] // 4}i", buf[parts[1][1]:parts[1][1] + parts[1][2]])
        count = int(np.prod(dims, dtype=np.int64)) if min(dims) >= 0 else -1
        for typ, _, nbytes, o in parts[3:]:
            if typ not in _MI_NUMERIC_SIZE or count < 0 or nbytes != count * _MI_NUMERIC_SIZE[typ]:
                raise DatasetError(f"{path}: the data at byte {o} (in the variable at {at}) do not fit dimensions {dims}: file corrupted")

    for typ, body, size, o in elements(raw, 128, len(raw), ""):
        if typ == 15:
            try:
                inner = zlib.decompress(raw[body:body + size])
            except zlib.error as err:
                raise DatasetError(f"{path}: compressed element at byte {o} does not inflate: {err}") from err
            for typ2, body2, size2, o2 in elements(inner, 0, len(inner), f" (in the compressed element at byte {o})"):
                if typ2 != 14:
                    raise DatasetError(f"{path}: compressed element {o} holds no matrix")
                matrix(inner, body2, size2, f"byte {o2} of the compressed element at byte {o}")
        elif typ == 14:
            matrix(raw, body, size, f"byte {o}")
        else:
            raise DatasetError(f"{path}: top-level element of type {typ} at byte {o} is not a matrix")


# ---------------------------------------------------------------------- resampling and filtered differentiation
@dataclass(frozen=True, eq=False)
class ResampledMotion:
    """A log on a uniform time grid, its velocity low-pass filtered and its acceleration differentiated from it.

    Attributes
    ----------
    t : (M,) s, the uniform grid ``t_raw[0] + k·dt`` within the logged span
    q : (M, nq) positions, interpolated (unfiltered)
    v : (M, nv) velocity, zero-phase filtered (the measured one, or the central difference of ``q``)
    a : (M, nv) acceleration: the given one interpolated, or the central difference of the filtered ``v``
    tau : (M, nv) torques, interpolated (unfiltered)
    v_measured : (M, nv) or None, the given velocity interpolated, unfiltered
    processing : str, what was done, for a data set's metadata
    """

    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    a: np.ndarray
    tau: np.ndarray
    v_measured: np.ndarray | None
    processing: str


def check_filter(dt, cutoff_hz, filter_order) -> tuple[np.ndarray, np.ndarray]:
    """The ``(b, a)`` coefficients of the order-``filter_order`` Butterworth low-pass at ``cutoff_hz`` for a
    grid of period ``dt`` (``scipy.signal.butter``), checked before any data are read.

    Raises
    ------
    DatasetError
        ``dt`` not a finite positive number (s); ``cutoff_hz`` not in (0, Nyquist ``1/(2 dt)``); ``filter_order``
        not an integer from 1 to 20; a filter that is numerically unstable.
    """
    from scipy.signal import butter

    dt = _positive(dt, "dt")
    nyquist = 0.5 / dt
    if not (is_number(cutoff_hz) and 0 < cutoff_hz < nyquist):
        raise DatasetError(f"cutoff_hz must be in (0, {nyquist}) for dt = {dt}, got {cutoff_hz!r}")
    if not is_integer(filter_order) or not 1 <= filter_order <= _MAX_FILTER_ORDER:
        raise DatasetError(f"filter_order must be an integer from 1 to {_MAX_FILTER_ORDER}, got {filter_order!r}")
    wn = cutoff_hz / nyquist
    if not 0 < wn < 1:  # a dt so small that cutoff / Nyquist underflows
        raise DatasetError(f"cutoff_hz / Nyquist = {wn} for dt = {dt} s, cutoff_hz = {cutoff_hz}: must be in (0, 1)")
    b, a_coef = butter(int(filter_order), wn)
    if not (np.isfinite(a_coef).all() and np.isfinite(b).all() and np.all(np.abs(np.roots(a_coef)) < 1.0)):
        raise DatasetError(f"a Butterworth filter of order {filter_order} at {cutoff_hz} Hz for dt = {dt} s is "
                           "numerically unstable: lower filter_order or raise cutoff_hz")
    return b, a_coef


def resample_and_differentiate(t_raw: np.ndarray, q: np.ndarray, tau: np.ndarray, *, v: np.ndarray | None = None,
                               a: np.ndarray | None = None, dt: float = 1e-3, cutoff_hz: float = 5.0,
                               filter_order: int = 4, where: str = "log",
                               filter_coefficients: tuple | None = None) -> ResampledMotion:
    """Resample a log onto a uniform grid and differentiate it through a zero-phase low-pass filter.

    (1) Every column is linearly interpolated (``np.interp``) onto ``t = t_raw[0] + k·dt`` within the logged span;
    (2) the velocity (the given one, else ``np.gradient`` of the interpolated ``q``) is low-pass filtered by a
    Butterworth filter (:func:`check_filter`) applied forwards and backwards (``scipy.signal.filtfilt``: the
    effective order doubles, no phase lag); (3) the acceleration, unless given, is the central difference
    (``np.gradient``) of that filtered velocity, so ``v`` and ``a`` are filtered consistently. Positions and
    torques stay unfiltered. The loader of the Gaz 2019 Panda log and ``hybrid_felan.data.importers`` use it.

    Parameters
    ----------
    t_raw : (N,) s, strictly increasing (checked by the caller)
    q : (N, nq) rad (m on a floating base's position)
    tau : (N, nv) N·m
    v : (N, nv) rad/s, optional; default: differentiate ``q`` (needs ``nq == nv``)
    a : (N, nv) rad/s², optional; default: differentiate the filtered ``v``
    dt : float, s
    cutoff_hz : float, Hz
    filter_order : int
    where : str
        The file or folder the log came from, prefixed to the messages.
    filter_coefficients : (b, a), optional
        Already checked by :func:`check_filter` for these settings.

    Raises
    ------
    DatasetError
        Settings out of range (:func:`check_filter`); a ``dt`` that would upsample the log more than 100-fold;
        a log too short for the filter's edge padding; no ``v`` while ``nq != nv``.
    """
    from scipy.signal import filtfilt

    b, a_coef = filter_coefficients if filter_coefficients is not None else check_filter(dt, cutoff_hz, filter_order)
    dt = float(dt)
    n = t_raw.shape[0]
    n_grid = (t_raw[-1] - t_raw[0]) // dt + 1  # float: may be huge (or inf) for a tiny dt
    if n_grid > _MAX_UPSAMPLING * n:
        raise DatasetError(f"{where}: dt = {dt} s would resample the {n}-sample log onto {n_grid:.3g} samples "
                           f"(more than {_MAX_UPSAMPLING}x): choose a larger dt")
    pad = 3 * max(len(a_coef), len(b))  # filtfilt's default edge padding
    if n_grid <= pad:
        raise DatasetError(f"{where}: the log spans {t_raw[-1] - t_raw[0]:g} s, {int(n_grid)} samples at dt = {dt} s; "
                           f"the order-{filter_order} zero-phase filter needs more than {pad}")
    if v is None and q.shape[1] != tau.shape[1]:
        raise DatasetError(f"{where}: q has {q.shape[1]} columns and tau {tau.shape[1]}: differentiating q does not "
                           "give the velocity (a floating base's quaternion): give the velocity")
    t = np.arange(t_raw[0], t_raw[-1] + 0.5 * dt, dt)
    t = t[t <= t_raw[-1]]

    def interp(x):
        return np.stack([np.interp(t, t_raw, x[:, j]) for j in range(x.shape[1])], axis=1)

    q_grid, tau_grid = interp(q), interp(tau)
    v_meas = None if v is None else interp(v)
    v_in = np.gradient(q_grid, dt, axis=0) if v is None else v_meas
    try:
        v_f = filtfilt(b, a_coef, v_in, axis=0)
    except ValueError as err:
        raise DatasetError(f"{where}: filtering the velocity failed: {one_line(err)}") from err
    acc = np.gradient(v_f, dt, axis=0) if a is None else interp(a)
    steps = [f"linear interpolation onto a uniform {dt} s grid",
             f"velocity {'measured' if v is not None else '= np.gradient of q'}, filtered by a zero-phase Butterworth "
             f"(order {filter_order}, cutoff {cutoff_hz} Hz, scipy.signal.filtfilt)",
             "acceleration interpolated, unfiltered" if a is not None else
             "acceleration = np.gradient of the filtered velocity",
             "positions and torques interpolated, unfiltered"]
    return ResampledMotion(t=t, q=q_grid, v=v_f, a=acc, tau=tau_grid, v_measured=v_meas, processing="; ".join(steps))


# ---------------------------------------------------------------------- Panda (Gaz et al. 2019)
def _read_column_file(path: Path, width: int) -> np.ndarray:
    """The numbers of a whitespace-separated text file; reshaped to (N, width) when ``width > 1``.

    Raises
    ------
    DatasetError
        Missing, unreadable, not numeric text, empty, a non-finite value, or a count not a multiple of ``width``.
    """
    _require_file(path, "Panda Gaz 2019")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": reported below
            x = np.loadtxt(path)
    except (ValueError, OSError, IndexError) as err:
        raise DatasetError(f"{path} is not a numeric text file: {one_line(err)}") from err
    if x.size == 0:
        raise DatasetError(f"{path} is empty: no numeric values")
    bad = ~np.isfinite(x)
    if bad.any():
        row = int(np.flatnonzero(bad.reshape(x.shape[0] if x.ndim else 1, -1).any(axis=1))[0])
        raise DatasetError(f"{path} has a non-finite value at data row {row} "
                           f"(value {x.flat[np.flatnonzero(bad)[0]]})")
    if width > 1:
        if x.size % width:
            raise DatasetError(f"{path} has {x.size} values, not a multiple of {width}")
        x = x.reshape(-1, width)
    return x


def _read_panda_log(folder: Path, names: tuple[str, ...]) -> tuple[np.ndarray, ...]:
    """``exciting_traj_time.txt`` (N,) and the ``exciting_traj_<name>.txt`` (N, 7) of a Gaz 2019 folder.

    Raises
    ------
    DatasetError
        A file that does not read (see :func:`_read_column_file`), lengths that differ from the time file's,
        fewer than two samples, or a time axis that is not strictly increasing.
    """
    t = _read_column_file(folder / "exciting_traj_time.txt", 1).ravel()
    if t.shape[0] < 2:
        raise DatasetError(f"{folder}: exciting_traj_time.txt has {t.shape[0]} sample: at least 2 are needed")
    out = [t]
    for name in names:
        x = _read_column_file(folder / f"exciting_traj_{name}.txt", 7)
        if x.shape[0] != t.shape[0]:
            raise DatasetError(f"{folder}: exciting_traj_{name}.txt has {x.shape[0]} samples, time has {t.shape[0]}")
        out.append(x)
    if np.any(np.diff(t) <= 0):
        row = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
        raise DatasetError(f"{folder}: exciting_traj_time.txt is not strictly increasing (sample {row})")
    return tuple(out)


def panda_gaz2019_reference(folder: str | Path, t: np.ndarray | None = None, *, delay: float = 0.0):
    """The commanded excitation trajectory of Gaz et al., analytic, at times ``t``.

    Their generator (``AutomaticExcTrjGen.m``) builds, per joint ``k``, with ``ω_f = 0.15π`` rad/s, ``L = 5``
    harmonics, ``a`` = rows 0-6 and ``b`` = rows 7-13 of ``gen_params.txt`` (7 × 5 each, joint-major) and
    ``A_k = Σ_l a_kl``:

    - ``0 ≤ t < T/2`` (``T = 1`` s): ``q̇ = (A/2)(1 − cos(2πt/T))``, the velocity ramps from 0 to ``A``;
    - ``T/2 ≤ t < T/2 + 20``, with ``s = t − T/2``: ``q̇ = Σ_l a_l cos(ω_f l s) + b_l sin(ω_f l s)``;
    - after it, with ``u = t − T/2 − 20`` and ``V`` the velocity at the end of the Fourier phase:
      ``q̇ = (V/2)(1 − cos(2π(u + T/2)/T))`` down to 0 at ``u = T/2``, then 0;

    and ``q = q0 + ∫₀ᵗ q̇`` with ``q0`` from ``gen_q0.txt`` (integrated analytically here).

    Parameters
    ----------
    folder : str or Path
        The ``panda_gaz2019`` folder.
    t : (N,) s, optional
        Times at which to evaluate (e.g. the measured log's); default: the generator's own time grid,
        ``gen_time.txt`` (0 to 21 s, about 1 ms apart).
    delay : float, s
        The measured motion lags the command by this much: the reference is evaluated at ``t − delay``
        (:data:`PANDA_GAZ2019_DELAY` fits the published log).

    Returns
    -------
    q, qd, qdd : (N, 7) rad, rad/s, rad/s²

    Raises
    ------
    DatasetError
        A generator file that is missing, empty, not numeric or of the wrong size; ``t`` not a 1-D array of
        finite times; ``delay`` not a finite number.
    """
    if not is_number(delay) or not np.isfinite(delay):
        raise DatasetError(f"delay must be a finite number (s), got {delay!r}")
    if t is not None:
        try:
            t = np.asarray(t, dtype=float)
        except (ValueError, TypeError) as err:
            raise DatasetError(f"t must be a 1-D array of times (s): {one_line(err)}") from err
        if t.ndim != 1 or not np.isfinite(t).all():
            raise DatasetError(f"t must be a 1-D array of finite times (s), got shape {t.shape}")
    folder = Path(folder)
    params = _read_column_file(folder / "gen_params.txt", 1)
    q0 = _read_column_file(folder / "gen_q0.txt", 1).ravel()
    if params.shape != (14, _GAZ_HARMONICS) or q0.shape != (7,):
        raise DatasetError(
            f"{folder}: gen_params.txt must be 14 x {_GAZ_HARMONICS} and gen_q0.txt 7 values, got "
            f"{params.shape} and {q0.shape}"
        )
    if t is None:
        t = _read_column_file(folder / "gen_time.txt", 1).ravel()
    a, b = params[:7], params[7:]
    w = PANDA_GAZ2019_OMEGA_F * np.arange(1, _GAZ_HARMONICS + 1)
    ramp, half, dur = _GAZ_RAMP, 0.5 * _GAZ_RAMP, _GAZ_DURATION
    tt = np.asarray(t, dtype=float)[:, None] - delay
    big_a = a.sum(axis=1)
    k = 2 * np.pi / ramp

    # phase 1: ramp up, clipped so that later phases see its end value
    t1 = np.clip(tt, 0.0, half)
    in1 = (tt >= 0) & (tt < half)
    q = (big_a / 2) * (t1 - np.sin(k * t1) / k)
    qd = np.where(in1, (big_a / 2) * (1 - np.cos(k * t1)), 0.0)
    qdd = np.where(in1, (big_a / 2) * k * np.sin(k * t1), 0.0)
    # phase 2: Fourier series
    s = np.clip(tt - half, 0.0, dur)
    in2 = (tt >= half) & (tt < half + dur)
    ph = s[..., None] * w  # (N, 1, L) broadcast against (7, L)
    q = q + np.sum(a / w * np.sin(ph) - b / w * (np.cos(ph) - 1.0), axis=-1)
    qd = qd + np.where(in2, np.sum(a * np.cos(ph) + b * np.sin(ph), axis=-1), 0.0)
    qdd = qdd + np.where(in2, np.sum(w * (-a * np.sin(ph) + b * np.cos(ph)), axis=-1), 0.0)
    # phase 3: ramp down
    v_end = np.sum(a * np.cos(dur * w) + b * np.sin(dur * w), axis=-1)
    u = np.clip(tt - half - dur, 0.0, half)
    in3 = (tt >= half + dur) & (tt < ramp + dur)
    q = q + (v_end / 2) * (u - (np.sin(k * (u + half)) - np.sin(k * half)) / k)
    qd = qd + np.where(in3, (v_end / 2) * (1 - np.cos(k * (u + half))), 0.0)
    qdd = qdd + np.where(in3, (v_end / 2) * k * np.sin(k * (u + half)), 0.0)
    return q0 + q, qd, qdd


def fit_panda_gaz2019_delay(folder: str | Path, *, bounds: tuple[float, float] = (0.0, 0.1)) -> float:
    """The delay (s) that best aligns :func:`panda_gaz2019_reference` with the measured positions.

    Minimises the mean squared position error over the raw (unevenly spaced) log.

    Raises
    ------
    DatasetError
        ``bounds`` not two finite numbers ``low < high`` (s); a log or generator file that does not read.
    """
    from scipy.optimize import minimize_scalar

    try:
        low, high = bounds
    except (TypeError, ValueError) as err:
        raise DatasetError(f"bounds must be two delays (low, high) in s, got {bounds!r}") from err
    if not all(is_number(b) and np.isfinite(b) for b in (low, high)) or not low < high:
        raise DatasetError(f"bounds must be two finite delays low < high (s), got {bounds!r}")
    folder = Path(folder)
    t, q = _read_panda_log(folder, ("positions",))
    res = minimize_scalar(lambda d: np.mean((panda_gaz2019_reference(folder, t, delay=d)[0] - q) ** 2),
                          bounds=(float(low), float(high)), method="bounded", options={"xatol": 1e-6})
    return float(res.x)


def load_panda_gaz2019(folder: str | Path, *, dt: float = 1e-3, cutoff_hz: float = 5.0,
                       filter_order: int = 4) -> TrajectoryDataset:
    """The real Panda excitation log of Gaz et al. (RA-L 2019), resampled and differentiated.

    Processing (:func:`resample_and_differentiate`): (1) the log (about 1 kHz, unevenly spaced 0.7-8.8 ms) is linearly interpolated onto the
    uniform grid ``t = 0, dt, 2dt, …`` within the logged span; (2) the measured velocity is low-pass filtered
    with a zero-phase Butterworth filter (``scipy.signal.butter`` order ``filter_order``, cutoff
    ``cutoff_hz``, applied forwards and backwards by ``filtfilt``, so the effective order doubles and there
    is no phase lag); (3) the acceleration is the central difference (``np.gradient``) of that filtered
    velocity, so ``v`` and ``a`` are filtered consistently. Positions and torques are the measured ones,
    interpolated, unfiltered. The default 5 Hz cutoff is far above the commanded trajectory's content (its
    5th harmonic is at 0.375 Hz) and removes the encoder and differentiation noise.

    Parameters
    ----------
    folder : str or Path
        The ``panda_gaz2019`` folder (``exciting_traj_*.txt``).
    dt : float, s
        Uniform grid period.
    cutoff_hz : float, Hz
        Butterworth cutoff, below the Nyquist frequency ``1/(2 dt)``.
    filter_order : int

    Returns
    -------
    TrajectoryDataset
        Robot ``"panda"`` (7 joints, fingers locked, ``RobotModel.from_name('panda')``); measured torques in
        ``tau``; extras ``velocity_measured`` (N, 7), the unfiltered interpolated velocity.

    Raises
    ------
    DatasetError
        ``dt``, ``cutoff_hz`` or ``filter_order`` out of range (or a filter that is numerically unstable); a
        missing, empty, non-numeric or non-finite file; files of different lengths; a time axis that is not
        strictly increasing; a log too short for the filter or a ``dt`` that would upsample it more than
        100-fold. The message names the file or folder.
    """
    filt = check_filter(dt, cutoff_hz, filter_order)
    dt = float(dt)
    folder = Path(folder)
    t_raw, q_raw, v_raw, tau_raw = _read_panda_log(folder, ("positions", "velocity", "torques"))
    motion = resample_and_differentiate(t_raw, q_raw, tau_raw, v=v_raw, dt=dt, cutoff_hz=cutoff_hz,
                                        filter_order=filter_order, where=str(folder), filter_coefficients=filt)
    t, q, v, acc, tau, v_meas = motion.t, motion.q, motion.v, motion.a, motion.tau, motion.v_measured
    return _built(
        folder,
        t=t, q=q, v=v, a=acc, tau=tau, robot="panda", extras={"velocity_measured": v_meas},
        metadata={
            "origin": "C. Gaz et al., Dynamic Identification of the Franka Emika Panda Robot, IEEE RA-L 2019 (GPL-3.0)",
            "source_folder": str(folder),
            "dt": dt,
            "processing": (
                f"linear interpolation onto a uniform {dt} s grid; velocity filtered by a zero-phase Butterworth "
                f"(order {filter_order}, cutoff {cutoff_hz} Hz, scipy.signal.filtfilt); acceleration = np.gradient "
                "of the filtered velocity; positions and measured torques interpolated, unfiltered"
            ),
            "cutoff_hz": cutoff_hz,
            "filter_order": filter_order,
            "units": "rad, rad/s, rad/s², N·m",
        },
    )
