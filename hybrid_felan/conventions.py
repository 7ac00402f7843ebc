"""Conventions of the toolkit, written once.

Units are SI throughout (m, kg, s, rad, N, N·m). Gravity points along -z of the world frame.

Inertial parameters of one body, in Pinocchio's order (``pin.Inertia.toDynamicParameters``)::

    π = [m, m·c_x, m·c_y, m·c_z, Ixx, Ixy, Iyy, Ixz, Iyz, Izz]

with ``c`` the centre of mass in the body (joint) frame and ``I`` the rotational inertia about the body
frame's origin (not about the centre of mass). Note ``Iyy`` before ``Ixz``.

Floating base: ``q = [x, y, z, qx, qy, qz, qw, joints]`` (position in the world frame, unit quaternion
xyzw), ``ν = [v_lin, ω, joint velocities]`` with the base twist expressed in the base (local) frame, and the
base acceleration the time derivative of that local twist.

The pseudo-inertia of a body, ``J(π) = [[Σ, h], [hᵀ, m]]`` with ``Σ = ½ tr(Ī)·1 − Ī`` (second moment of
the mass distribution about the body origin) and ``h = m·c``, is linear in π; the body is physically
consistent exactly when ``J(π) ⪰ 0`` (Wensing et al. 2017). Its log-Cholesky parameters θ (Pinocchio's
``LogCholeskyParameters``, Rucker & Wensing 2022) give every consistent body: ``J = U Uᵀ`` with
``U = e^α [[e^{d1}, s12, s13, t1], [0, e^{d2}, s23, t2], [0, 0, e^{d3}, t3], [0, 0, 0, 1]]`` and
``θ = [α, d1, d2, d3, s12, s23, s13, t1, t2, t3]``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "GRAVITY",
    "N_INERTIAL",
    "INERTIAL_PARAMETER_NAMES",
    "pseudo_inertia",
    "pseudo_inertia_to_parameters",
    "parameters_from_mass_com_inertia",
    "mass_com_inertia_from_parameters",
    "rotational_inertia_matrix",
    "is_physically_consistent",
    "COULOMB_VELOCITY_SCALE",
    "friction_torque",
    "log_cholesky_from_parameters",
    "parameters_from_log_cholesky",
    "log_cholesky_jacobian",
    "inv_softplus",
]

GRAVITY = np.array([0.0, 0.0, -9.81])
"""(3,) m/s², world frame: Pinocchio's default ``model.gravity.linear``."""

N_INERTIAL = 10
INERTIAL_PARAMETER_NAMES = ("m", "mcx", "mcy", "mcz", "Ixx", "Ixy", "Iyy", "Ixz", "Iyz", "Izz")

COULOMB_VELOCITY_SCALE = 1e-2
"""rad/s. Coulomb friction is ``f_c · tanh(q̇ / COULOMB_VELOCITY_SCALE)``: smooth, so simulators, models and
the identification regressor share one exact law."""


def friction_torque(v: np.ndarray, coulomb: np.ndarray, viscous: np.ndarray) -> np.ndarray:
    """Joint friction torque ``f_c·tanh(q̇/v_s) + f_v·q̇`` (N·m), opposing motion when subtracted.

    Parameters
    ----------
    v : (..., n_actuated) joint velocities, rad/s
    coulomb, viscous : (n_actuated,) N·m and N·m·s/rad
    """
    v = np.asarray(v, dtype=float)
    return coulomb * np.tanh(v / COULOMB_VELOCITY_SCALE) + viscous * v


def rotational_inertia_matrix(pi: np.ndarray) -> np.ndarray:
    """Rotational inertia about the body origin from parameters.

    Parameters
    ----------
    pi : (..., 10) array
        Inertial parameters in Pinocchio's order.

    Returns
    -------
    (..., 3, 3) array, kg·m², body frame.
    """
    pi = np.asarray(pi, dtype=float)
    ixx, ixy, iyy, ixz, iyz, izz = (pi[..., k] for k in range(4, 10))
    row0 = np.stack([ixx, ixy, ixz], axis=-1)
    row1 = np.stack([ixy, iyy, iyz], axis=-1)
    row2 = np.stack([ixz, iyz, izz], axis=-1)
    return np.stack([row0, row1, row2], axis=-2)


def pseudo_inertia(pi: np.ndarray) -> np.ndarray:
    """Pseudo-inertia matrix ``J(π)`` (4×4), linear in π.

    Parameters
    ----------
    pi : (..., 10) array
        Inertial parameters in Pinocchio's order.

    Returns
    -------
    (..., 4, 4) array: ``[[½tr(Ī)·1 − Ī, h], [hᵀ, m]]``.
    """
    pi = np.asarray(pi, dtype=float)
    inertia = rotational_inertia_matrix(pi)
    trace = np.trace(inertia, axis1=-2, axis2=-1)
    sigma = 0.5 * trace[..., None, None] * np.eye(3) - inertia
    out = np.zeros(pi.shape[:-1] + (4, 4))
    out[..., :3, :3] = sigma
    out[..., :3, 3] = pi[..., 1:4]
    out[..., 3, :3] = pi[..., 1:4]
    out[..., 3, 3] = pi[..., 0]
    return out


def pseudo_inertia_to_parameters(pseudo: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pseudo_inertia`: (..., 4, 4) → (..., 10)."""
    pseudo = np.asarray(pseudo, dtype=float)
    sigma = pseudo[..., :3, :3]
    inertia = np.trace(sigma, axis1=-2, axis2=-1)[..., None, None] * np.eye(3) - sigma
    out = np.empty(pseudo.shape[:-2] + (10,))
    out[..., 0] = pseudo[..., 3, 3]
    out[..., 1:4] = pseudo[..., :3, 3]
    out[..., 4] = inertia[..., 0, 0]
    out[..., 5] = inertia[..., 0, 1]
    out[..., 6] = inertia[..., 1, 1]
    out[..., 7] = inertia[..., 0, 2]
    out[..., 8] = inertia[..., 1, 2]
    out[..., 9] = inertia[..., 2, 2]
    return out


def parameters_from_mass_com_inertia(mass: float, com: np.ndarray, inertia_com: np.ndarray) -> np.ndarray:
    """Parameters (10,) from mass (kg), CoM (3,) m and rotational inertia (3, 3) about the CoM."""
    com = np.asarray(com, dtype=float)
    inertia_o = np.asarray(inertia_com, dtype=float) + mass * (com @ com * np.eye(3) - np.outer(com, com))
    return np.array([
        mass, *(mass * com),
        inertia_o[0, 0], inertia_o[0, 1], inertia_o[1, 1], inertia_o[0, 2], inertia_o[1, 2], inertia_o[2, 2],
    ])


def mass_com_inertia_from_parameters(pi: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass (kg), CoM (3,) m and rotational inertia about the CoM (3, 3) from parameters (10,).

    Raises
    ------
    ValueError
        If the mass is not positive (the CoM is then undefined).
    """
    pi = np.asarray(pi, dtype=float)
    mass = float(pi[0])
    if not mass > 0.0:
        raise ValueError(f"mass {mass} is not positive: centre of mass undefined")
    com = pi[1:4] / mass
    inertia_c = rotational_inertia_matrix(pi) - mass * (com @ com * np.eye(3) - np.outer(com, com))
    return mass, com, inertia_c


def is_physically_consistent(pi: np.ndarray, tol: float = 0.0) -> bool:
    """True when the smallest eigenvalue of ``J(π)`` is at least ``-tol``."""
    return bool(np.linalg.eigvalsh(pseudo_inertia(pi)).min() >= -tol)


def _log_cholesky_factor(theta: np.ndarray) -> np.ndarray:
    """(..., 4, 4) upper-triangular ``U`` of θ (see the module docstring)."""
    theta = np.asarray(theta, dtype=float)
    u = np.zeros(theta.shape[:-1] + (4, 4))
    u[..., 0, 0], u[..., 1, 1], u[..., 2, 2] = (np.exp(theta[..., k]) for k in (1, 2, 3))
    u[..., 0, 1], u[..., 1, 2], u[..., 0, 2] = theta[..., 4], theta[..., 5], theta[..., 6]
    u[..., 0, 3], u[..., 1, 3], u[..., 2, 3] = theta[..., 7], theta[..., 8], theta[..., 9]
    u[..., 3, 3] = 1.0
    return np.exp(theta[..., 0])[..., None, None] * u


def parameters_from_log_cholesky(theta: np.ndarray) -> np.ndarray:
    """Parameters (..., 10) of log-Cholesky θ (..., 10): ``π`` with ``J(π) = U Uᵀ`` (always consistent)."""
    u = _log_cholesky_factor(theta)
    return pseudo_inertia_to_parameters(u @ np.swapaxes(u, -1, -2))


def log_cholesky_from_parameters(pi: np.ndarray) -> np.ndarray:
    """Log-Cholesky θ (..., 10) of parameters (..., 10); inverse of :func:`parameters_from_log_cholesky`.

    Raises
    ------
    ValueError
        If a pseudo-inertia is not positive definite (θ exists only for strictly consistent bodies).
    """
    j = pseudo_inertia(pi)
    flip = np.eye(4)[::-1]
    try:
        lower = np.linalg.cholesky(flip @ j @ flip)  # J = (P L P)(P L P)ᵀ with P L P upper triangular
    except np.linalg.LinAlgError as err:
        raise ValueError("pseudo-inertia is not positive definite: no log-Cholesky parameters") from err
    u = flip @ lower @ flip
    scale = u[..., 3, 3]
    v = u / scale[..., None, None]
    return np.stack([np.log(scale), np.log(v[..., 0, 0]), np.log(v[..., 1, 1]), np.log(v[..., 2, 2]),
                     v[..., 0, 1], v[..., 1, 2], v[..., 0, 2], v[..., 0, 3], v[..., 1, 3], v[..., 2, 3]], axis=-1)


def log_cholesky_jacobian(theta: np.ndarray) -> np.ndarray:
    """(10, 10) Jacobian ``∂π/∂θ`` at one θ (10,) (Pinocchio's ``LogCholeskyParameters.calculateJacobian``)."""
    import pinocchio as pin

    return np.array(pin.LogCholeskyParameters(np.asarray(theta, dtype=float)).calculateJacobian())


def inv_softplus(x):
    """Inverse of ``softplus(y) = log(1 + e^y)`` for x > 0 (float in, float out; arrays elementwise).

    Raises
    ------
    ValueError
        If some ``x`` is not positive.
    """
    arr = np.asarray(x, dtype=float)
    if not np.all(arr > 0):
        raise ValueError(f"inv_softplus needs x > 0, got {x!r}")
    out = arr + np.log(-np.expm1(-arr))  # = log(e^x − 1), without overflow for large x
    return float(out) if out.ndim == 0 else out
