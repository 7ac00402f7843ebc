"""A sensor delay estimated from a data set and a rigid-body model, and the data set with its states advanced.

A sensor that reports the joint states ``d`` seconds late gives, at the torque's time stamp ``t``, the states of
``t − d``. The states of ``t`` are then those recorded at ``t + d``: :func:`advance_states` interpolates them along
each trajectory (cubic Hermite for ``q`` with slope ``ν`` and for ``ν`` with slope ``ν̇``, a cubic spline for
``ν̇``), so the rigid-body equation ``Y(q, ν, ν̇) θ = τ_gen`` holds again at ``t``.

:func:`estimate_sensor_delay` finds ``d`` without knowing the robot's parameters: for each candidate delay on a
grid it advances the states and fits the linear model (the joint-torque regressor ``Y`` of every body, Coulomb,
viscous, offset and armature columns per actuated joint; plain least squares) to the generalised-force target
(:func:`hybrid_felan.data.generalized_force_target`, its known rows). The candidate of least residual, refined by
Brent's bounded search between its two neighbours (successive parabolic interpolation), is the estimate.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicHermiteSpline, CubicSpline
from scipy.optimize import minimize_scalar

from ..config import is_integer, is_number
from ..conventions import friction_torque
from ..errors import DatasetError
from .dataset import TrajectoryDataset
from .target import generalized_force_target

__all__ = ["DelayEstimate", "advance_states", "estimate_sensor_delay", "delay_regression_residual",
           "DELAY_METADATA_KEY"]

DELAY_METADATA_KEY = "sensor_delay_advanced"
"""Metadata key of a data set made by :func:`advance_states`: the delay (s) its states were advanced by."""


@dataclass(frozen=True, eq=False)
class DelayEstimate:
    """The result of :func:`estimate_sensor_delay`.

    Attributes
    ----------
    delay : float, s
        The estimated sensor delay (the states lag the torques by this much).
    grid : (K,) s
        The candidate delays.
    residuals : (K,)
        Per candidate, the least-squares residual: the mean over the fitted generalised-force rows of
        ``RSS_j / Σ (τ_j − mean τ_j)²`` (a mean nMSE of the linear model's fit, dimensionless).
    at_bound : bool
        The least residual lies at an end of the grid (not refined: the delay may lie outside it).
    n_samples : int
        Samples used at every candidate (those whose advanced time stays within their trajectory at the
        largest candidate).
    rows : (n_rows,) int
        The generalised-force rows fitted (the target's known rows).
    """

    delay: float
    grid: np.ndarray
    residuals: np.ndarray
    at_bound: bool
    n_samples: int
    rows: np.ndarray

    def to_dict(self) -> dict:
        """JSON summary (delay in s, the grid and residuals as lists)."""
        return {"delay_s": self.delay, "grid_s": self.grid.tolist(), "residuals": self.residuals.tolist(),
                "at_bound": self.at_bound, "n_samples": self.n_samples, "rows": self.rows.tolist()}


def _check_delay(delay, name: str = "delay") -> float:
    if not (is_number(delay) and np.isfinite(delay)):
        raise DatasetError(f"{name} must be a finite number (s), got {delay!r}")
    return float(delay)


def _advanced_states(data: TrajectoryDataset, delay: float, floating_base: bool):
    """``q, ν, ν̇`` interpolated at ``t + delay`` along each trajectory, and the mask of samples kept (those whose
    advanced time lies within their trajectory's time span)."""
    q, v, a = data.q.copy(), data.v.copy(), data.a.copy()
    keep = np.zeros(len(data), dtype=bool)
    nb_q, nb_v = (7, 6) if floating_base else (0, 0)
    if data.nq - nb_q != data.nv - nb_v:
        raise DatasetError(f"advancing the states needs one position coordinate per joint velocity (revolute or "
                           f"prismatic joints{' after the base pose' if floating_base else ''}), got nq={data.nq}, "
                           f"nv={data.nv}")
    for k in data.trajectories:
        idx = np.flatnonzero(data.trajectory == k)
        t = data.t[idx]
        te = t + delay
        inside = (te >= t[0]) & (te <= t[-1])
        keep[idx] = inside
        if idx.size < 2:
            continue
        # the joint coordinates' derivative is their velocity; the base pose's is not (body-frame twist): a
        # spline, the quaternion renormalised
        qj = CubicHermiteSpline(t, data.q[idx, nb_q:], data.v[idx, nb_v:], extrapolate=True)(te)
        q[idx, nb_q:] = qj
        if floating_base:
            base = CubicSpline(t, data.q[idx, :7])(te)
            base[:, 3:7] /= np.linalg.norm(base[:, 3:7], axis=1, keepdims=True)
            q[idx, :7] = base
        v[idx] = CubicHermiteSpline(t, data.v[idx], data.a[idx], extrapolate=True)(te)
        a[idx] = CubicSpline(t, data.a[idx])(te)
    return q, v, a, keep


def advance_states(data: TrajectoryDataset, delay: float, *, floating_base: bool | None = None) -> TrajectoryDataset:
    """The data set with its states advanced by ``delay``: ``q, ν, ν̇`` of each sample at ``t + delay``.

    Interpolated along each trajectory (cubic Hermite for ``q`` with slope ``ν`` and for ``ν`` with slope ``ν̇``,
    a cubic spline for ``ν̇``; a floating base's pose by a spline, the quaternion renormalised). The torques,
    contact forces, extras and time stamps stay those of ``t``; samples whose ``t + delay`` leaves their
    trajectory's time span (the last ``delay`` seconds of each trajectory, the first ones for a negative delay)
    are dropped. The metadata record ``delay`` under :data:`DELAY_METADATA_KEY` (added to an earlier advance).

    Parameters
    ----------
    data : TrajectoryDataset
    delay : float, s
        The sensor delay to undo (> 0: the states lag the torques).
    floating_base : bool, optional
        Whether ``q`` starts with a base pose ``[xyz, quaternion xyzw]`` (default: ``nq == nv + 1``; pass
        ``robot.floating_base`` to be explicit).

    Returns
    -------
    TrajectoryDataset

    Raises
    ------
    DatasetError
        ``delay`` not a finite number; no sample left (every trajectory shorter than ``|delay|``); joints with
        more position coordinates than velocities (continuous joints).
    """
    delay = _check_delay(delay)
    floating = data.nq == data.nv + 1 if floating_base is None else bool(floating_base)
    if delay == 0.0:
        return dataclasses.replace(data, metadata={**data.metadata,
                                                   DELAY_METADATA_KEY: data.metadata.get(DELAY_METADATA_KEY, 0.0)})
    q, v, a, keep = _advanced_states(data, delay, floating)
    if not keep.any():
        raise DatasetError(f"advancing the states by {delay!r} s leaves no sample: every trajectory is shorter")
    shifted = dataclasses.replace(
        data, q=q, v=v, a=a,
        metadata={**data.metadata, DELAY_METADATA_KEY: float(data.metadata.get(DELAY_METADATA_KEY, 0.0)) + delay})
    return shifted if keep.all() else shifted.select(keep)


def _design(robot, q: np.ndarray, v: np.ndarray, a: np.ndarray, rows: np.ndarray, harmonics: int) -> np.ndarray:
    """(N·n_rows, p) the linear model's columns on the fitted rows: ``Y`` of every body, then per actuated joint
    Coulomb, viscous, offset and armature (the project's friction law, :func:`friction_torque`) and, with
    ``harmonics`` H > 0, the hybrid's per-joint head basis (:func:`head_features`): ``q_j``, ``[cos, sin](h q_j)``
    and ``tanh(q̇_j / v_c) [cos, sin](h q_j)``."""
    from ..models.export.heads import head_features

    y = robot.regressor(q, v, a)
    n, nv = v.shape
    act = robot.actuated_v_slice
    n_act = act.stop - act.start
    qa, va = q[:, q.shape[1] - n_act:], v[:, act]
    per_joint = [friction_torque(va, 1.0, 0.0), friction_torque(va, 0.0, 1.0), np.ones_like(va), a[:, act]]
    if harmonics:
        feats = head_features(qa, harmonics)  # (N, n_act, 2H)
        sign = friction_torque(va, 1.0, 0.0)[..., None]
        per_joint += [qa, *np.moveaxis(feats, -1, 0), *np.moveaxis(sign * feats, -1, 0)]
    extra = np.zeros((n, nv, len(per_joint) * n_act))
    j = np.arange(n_act)
    for k, column in enumerate(per_joint):
        extra[:, act.start + j, k * n_act + j] = column
    return np.concatenate([y, extra], axis=2)[:, rows].reshape(n * rows.size, -1)


def delay_regression_residual(data: TrajectoryDataset, robot, delay: float, *, harmonics: int = 0,
                              rows: np.ndarray | None = None, target: np.ndarray | None = None,
                              keep: np.ndarray | None = None) -> float:
    """The linear model's least-squares residual with the states advanced by ``delay`` (see
    :class:`DelayEstimate`'s ``residuals``).

    Parameters
    ----------
    data : TrajectoryDataset
        Checked against ``robot``.
    robot : RobotModel
        The rigid-body model whose regressor is fitted (its parameters are not used).
    delay : float, s
    harmonics : int
        Harmonics of the per-joint position basis (see :func:`estimate_sensor_delay`).
    rows : (n_rows,) int, optional
        Generalised-force rows to fit (default: the target's known rows).
    target : (N, nv), optional
        The generalised-force target's values (default :func:`generalized_force_target`).
    keep : (N,) bool, optional
        Samples to fit (default: those :func:`advance_states` keeps at ``delay``).
    """
    delay = _check_delay(delay)
    data.check_robot(robot)
    if target is None or rows is None:
        gen = generalized_force_target(data, robot)
        target = gen.values if target is None else target
        rows = gen.known_indices if rows is None else rows
    q, v, a, inside = _advanced_states(data, delay, robot.floating_base)
    keep = inside if keep is None else keep
    A = _design(robot, q[keep], v[keep], a[keep], rows, harmonics)
    b = target[keep][:, rows]
    scale = np.sqrt(np.sum((b - b.mean(0)) ** 2, axis=0))
    scale[scale == 0] = 1.0
    A = (A.reshape(b.shape[0], rows.size, -1) / scale[None, :, None]).reshape(A.shape)
    b = (b / scale).reshape(-1)
    norm = np.linalg.norm(A, axis=0)
    norm[norm == 0] = 1.0
    A = A / norm
    # normal equations (the regressor's unidentifiable columns cut by lstsq's singular-value threshold): ~10x faster
    # than an SVD of A, and only the residual is used
    x = np.linalg.lstsq(A.T @ A, A.T @ b, rcond=None)[0]
    return float(np.sum((A @ x - b) ** 2) / rows.size)


def estimate_sensor_delay(data: TrajectoryDataset, robot, *, max_delay: float = 0.02, step: float | None = None,
                          harmonics: int = 0) -> DelayEstimate:
    """The sensor delay that best explains a data set with a rigid-body model (see the module docstring).

    Parameters
    ----------
    data : TrajectoryDataset
        Joint states recorded against torques (checked against ``robot``).
    robot : RobotModel
        The rigid-body model (e.g. the CAD model); only its regressor is used, its parameters are fitted anew.
    max_delay : float, s
        The grid spans ``[0, max_delay]``.
    step : float, s, optional
        Grid spacing (default ``max_delay / 20``: 1 ms for 20 ms).
    harmonics : int, ≥ 0
        0: the rigid bodies, friction, offsets and armature only. H > 0 adds, per actuated joint, the hybrid's
        head basis with H harmonics (a spring, a Fourier potential and a position-dependent Coulomb friction):
        torques outside the rigid-body class otherwise leave a residual that the delay partly absorbs.

    Returns
    -------
    DelayEstimate

    Raises
    ------
    DatasetError
        ``max_delay`` or ``step`` not finite and > 0, ``step > max_delay``, ``harmonics`` not an integer ≥ 0; data
        of another robot; too few samples left within the trajectories to fit the model; no known
        generalised-force row.
    """
    max_delay = _check_delay(max_delay, "max_delay")
    if max_delay <= 0:
        raise DatasetError(f"max_delay must be > 0 (s), got {max_delay!r}")
    step = max_delay / 20 if step is None else _check_delay(step, "step")
    if not 0 < step <= max_delay:
        raise DatasetError(f"step must be in (0, max_delay = {max_delay!r}] (s), got {step!r}")
    if not (is_integer(harmonics) and harmonics >= 0):
        raise DatasetError(f"harmonics must be an integer >= 0, got {harmonics!r}")
    data.check_robot(robot)
    gen = generalized_force_target(data, robot)
    rows = gen.known_indices
    if rows.size == 0:
        raise DatasetError(f"no generalised-force row to fit: the target is {gen.source}")
    grid = np.linspace(0.0, max_delay, int(round(max_delay / step)) + 1)
    # the same samples at every candidate: those still inside their trajectory at the largest delay
    keep = _advanced_states(data, grid[-1], robot.floating_base)[3]
    n_columns = _design(robot, data.q[:1], data.v[:1], data.a[:1], rows, harmonics).shape[1]
    if keep.sum() * rows.size < n_columns:
        raise DatasetError(f"{int(keep.sum())} samples stay within their trajectories at a delay of {grid[-1]!r} s: "
                           f"{int(keep.sum()) * rows.size} equations for {n_columns} columns are too few")
    def residual(d: float) -> float:
        return delay_regression_residual(data, robot, d, harmonics=harmonics, rows=rows, target=gen.values,
                                         keep=keep)

    residuals = np.array([residual(d) for d in grid])
    k = int(np.argmin(residuals))
    at_bound = k in (0, grid.size - 1)
    delay = float(grid[k])
    if not at_bound:
        # Brent's bounded search (successive parabolas) between the neighbours: Coulomb friction's sign changes
        # make the residual lopsided about its minimum, so one parabola through three grid points is biased
        # (0.2-0.5 ms at a 3 ms step on b1_z1)
        step = grid[1] - grid[0]
        found = minimize_scalar(residual, bounds=(grid[k - 1], grid[k + 1]), method="bounded",
                                options={"xatol": step / 100})
        if found.fun <= residuals[k]:
            delay = float(found.x)
    return DelayEstimate(delay=delay, grid=grid, residuals=residuals, at_bound=bool(at_bound),
                         n_samples=int(keep.sum()), rows=rows)
