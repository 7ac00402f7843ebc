"""Loaders of the reference data sets (DeLaN's 2-DOF characters, SARCOS, the Panda of Gaz et al. 2019).

Each loader takes a path (the toolkit never assumes where the files live) and returns a validated
:class:`TrajectoryDataset`. What each file holds is described in the shared data folder's README; what the
loaders add (a time axis, filtered accelerations, the analytic reference trajectory) is documented here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatasetError
from .dataset import TrajectoryDataset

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


def _require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise DatasetError(f"{what} file not found: {path}")
    return path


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
        Missing file or missing arrays.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "character_data.npz"
    _require_file(path, "DeLaN character data")
    needed = ("t", "qp", "qv", "qa", "tau", "m", "c", "g", "mass_matrix", "trajectory_index", "labels")
    with np.load(path, allow_pickle=False) as npz:
        missing = [k for k in needed if k not in npz.files]
        if missing:
            raise DatasetError(f"{path} lacks arrays {missing}")
        d = {k: npz[k] for k in needed}
    labels = [str(x) for x in d["labels"]]
    return TrajectoryDataset(
        t=d["t"], q=d["qp"], v=d["qv"], a=d["qa"], tau=d["tau"], robot="delan_2dof",
        trajectory=d["trajectory_index"].astype(np.int64),
        extras={"inertial": d["m"], "coriolis": d["c"], "gravity": d["g"], "friction": np.zeros_like(d["tau"]),
                "mass_matrix": d["mass_matrix"]},
        metadata={
            "origin": "Deep Lagrangian Networks reference implementation (M. Lutter, MIT license), character data",
            "source_file": str(path),
            "labels": labels,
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
    """
    from scipy.io import loadmat

    path = Path(path)
    if path.is_dir():
        path = path / "sarcos_inv_test.mat"
    _require_file(path, "SARCOS")
    try:
        mat = loadmat(str(path))
    except (OSError, ValueError) as err:
        raise DatasetError(f"{path} is not a readable MATLAB file: {err}") from err
    arrays = [v for k, v in mat.items() if not k.startswith("__")]
    if "sarcos_inv_test" in mat:
        x = np.asarray(mat["sarcos_inv_test"], dtype=float)
    elif len(arrays) == 1:
        x = np.asarray(arrays[0], dtype=float)
    else:
        raise DatasetError(f"{path} has no variable 'sarcos_inv_test'")
    if x.ndim != 2 or x.shape[1] != 28:
        raise DatasetError(f"{path}: expected an (N, 28) array, got {x.shape}")
    if not dt > 0:
        raise DatasetError(f"dt must be positive, got {dt}")
    return TrajectoryDataset(
        t=np.arange(x.shape[0]) * dt, q=x[:, 0:7], v=x[:, 7:14], a=x[:, 14:21], tau=x[:, 21:28], robot="sarcos",
        metadata={
            "origin": "SARCOS anthropomorphic arm, GPML book data (Vijayakumar et al.), test split",
            "source_file": str(path),
            "dt": dt,
            "time_axis": f"the file has no time stamps: t = sample index * {dt} s (nominal, not measured)",
            "units": "rad, rad/s, rad/s², N·m",
        },
    )


# ---------------------------------------------------------------------- Panda (Gaz et al. 2019)
def _read_column_file(path: Path, width: int) -> np.ndarray:
    _require_file(path, "Panda Gaz 2019")
    try:
        x = np.loadtxt(path)
    except ValueError as err:
        raise DatasetError(f"{path} is not a numeric text file: {err}") from err
    if width > 1:
        if x.size % width:
            raise DatasetError(f"{path} has {x.size} values, not a multiple of {width}")
        x = x.reshape(-1, width)
    return x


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
    """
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
    """
    from scipy.optimize import minimize_scalar

    folder = Path(folder)
    t = _read_column_file(folder / "exciting_traj_time.txt", 1).ravel()
    q = _read_column_file(folder / "exciting_traj_positions.txt", 7)
    res = minimize_scalar(lambda d: np.mean((panda_gaz2019_reference(folder, t, delay=d)[0] - q) ** 2),
                          bounds=bounds, method="bounded", options={"xatol": 1e-6})
    return float(res.x)


def load_panda_gaz2019(folder: str | Path, *, dt: float = 1e-3, cutoff_hz: float = 5.0,
                       filter_order: int = 4) -> TrajectoryDataset:
    """The real Panda excitation log of Gaz et al. (RA-L 2019), resampled and differentiated.

    Processing: (1) the log (about 1 kHz, unevenly spaced 0.7-8.8 ms) is linearly interpolated onto the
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
    """
    from scipy.signal import butter, filtfilt

    folder = Path(folder)
    t_raw = _read_column_file(folder / "exciting_traj_time.txt", 1).ravel()
    q_raw = _read_column_file(folder / "exciting_traj_positions.txt", 7)
    v_raw = _read_column_file(folder / "exciting_traj_velocity.txt", 7)
    tau_raw = _read_column_file(folder / "exciting_traj_torques.txt", 7)
    n = t_raw.shape[0]
    for name, x in (("positions", q_raw), ("velocity", v_raw), ("torques", tau_raw)):
        if x.shape[0] != n:
            raise DatasetError(f"{folder}: exciting_traj_{name}.txt has {x.shape[0]} samples, time has {n}")
    if np.any(np.diff(t_raw) <= 0):
        raise DatasetError(f"{folder}: exciting_traj_time.txt is not strictly increasing")
    nyquist = 0.5 / dt
    if not (dt > 0 and 0 < cutoff_hz < nyquist):
        raise DatasetError(f"cutoff_hz must be in (0, {nyquist}) for dt = {dt}, got {cutoff_hz}")
    t = np.arange(t_raw[0], t_raw[-1] + 0.5 * dt, dt)
    t = t[t <= t_raw[-1]]

    def interp(x):
        return np.stack([np.interp(t, t_raw, x[:, j]) for j in range(x.shape[1])], axis=1)

    q, v_meas, tau = interp(q_raw), interp(v_raw), interp(tau_raw)
    b, a_coef = butter(filter_order, cutoff_hz / nyquist)
    v = filtfilt(b, a_coef, v_meas, axis=0)
    acc = np.gradient(v, dt, axis=0)
    return TrajectoryDataset(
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
