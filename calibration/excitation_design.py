"""Excitation trajectories: finite Fourier series within limits that minimise the regressor's condition number.

Each coordinate ``k`` (a joint; on a floating base also the base position and ZYX Euler angles) follows
(Swevers et al. 1997)::

    q_k(t) = q0_k + Σ_l [ a_kl/(ω_f l) sin(ω_f l t) − b_kl/(ω_f l) cos(ω_f l t) ]
    q̇_k(t) = Σ_l [ a_kl cos(ω_f l t) + b_kl sin(ω_f l t) ]
    q̈_k(t) = Σ_l ω_f l [ −a_kl sin(ω_f l t) + b_kl cos(ω_f l t) ]

so positions, velocities and accelerations are analytic. Each coordinate's coefficients are scaled so that
its position stays within ``position_fraction`` of its half range around ``q0`` and its velocity and
acceleration within their limits; the designer then minimises ``cond(Y_free D)`` (unit column norms) over the
coefficients, on ``n_eval`` samples of one period.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import scipy.optimize
import scipy.spatial.transform

from hybrid_felan.errors import ConfigError
from hybrid_felan.robots import RobotModel

from .regressor import FreeSpec, ParameterLayout, full_regressor, payload_attachment

__all__ = ["FourierTrajectory", "ExcitationLimits", "design_excitation", "trajectory_states", "regressor_condition",
           "sample_dataset"]


@dataclass(frozen=True)
class FourierTrajectory:
    """Finite Fourier series of ``n`` coordinates.

    Attributes
    ----------
    base_frequency : float, Hz
    q0 : (n,) offsets (rad, or m / rad for the base coordinates)
    a, b : (n, H) coefficients (rad/s)
    """

    base_frequency: float
    q0: np.ndarray
    a: np.ndarray
    b: np.ndarray

    @property
    def period(self) -> float:
        return 1.0 / self.base_frequency

    def evaluate(self, t: np.ndarray):
        """Positions, velocities, accelerations at times ``t`` (N,): three (N, n) arrays."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        w = 2.0 * np.pi * self.base_frequency
        harm = np.arange(1, self.a.shape[1] + 1)
        wl = w * harm  # (H,)
        s, c = np.sin(np.outer(t, wl)), np.cos(np.outer(t, wl))  # (N, H)
        q = self.q0 + s @ (self.a / wl).T - c @ (self.b / wl).T
        v = c @ self.a.T + s @ self.b.T
        acc = -s @ (self.a * wl).T + c @ (self.b * wl).T
        return q, v, acc

    def to_dict(self) -> dict:
        return {"base_frequency": self.base_frequency, "q0": self.q0.tolist(), "a": self.a.tolist(),
                "b": self.b.tolist()}


@dataclass(frozen=True)
class ExcitationLimits:
    """Limits of the excitation.

    Attributes
    ----------
    position_fraction : float
        Fraction of each joint's half range (around the range's middle) used.
    velocity : float or None, rad/s
        Joint speed limit; None uses the URDF's ``velocityLimit`` times ``velocity_fraction``.
    velocity_fraction : float
    acceleration : float, rad/s²
    base_position : float, m
        Amplitude of the base translation (floating base).
    base_angle : float, rad
        Amplitude of the base ZYX Euler angles.
    base_velocity, base_acceleration : float, m/s (rad/s) and m/s² (rad/s²)
    """

    position_fraction: float = 0.8
    velocity: float | None = None
    velocity_fraction: float = 0.6
    acceleration: float = 8.0
    base_position: float = 0.05
    base_angle: float = 0.15
    base_velocity: float = 0.3
    base_acceleration: float = 2.0


def _zyx(e: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations ``Rz(α) Ry(β) Rx(γ)`` of ZYX angles (N, 3)."""
    al, be, ga = e[:, 0], e[:, 1], e[:, 2]
    ca, sa, cb, sb, cg, sg = np.cos(al), np.sin(al), np.cos(be), np.sin(be), np.cos(ga), np.sin(ga)
    r = np.empty((e.shape[0], 3, 3))
    r[:, 0, 0], r[:, 0, 1], r[:, 0, 2] = ca * cb, ca * sb * sg - sa * cg, ca * sb * cg + sa * sg
    r[:, 1, 0], r[:, 1, 1], r[:, 1, 2] = sa * cb, sa * sb * sg + ca * cg, sa * sb * cg - ca * sg
    r[:, 2, 0], r[:, 2, 1], r[:, 2, 2] = -sb, cb * sg, cb * cg
    return r


def _base_states(x: np.ndarray, xd: np.ndarray, xdd: np.ndarray):
    """Free-flyer q (N, 7), local twist (N, 6) and its derivative from position + ZYX angles and their rates."""
    p, pd, pdd = x[:, :3], xd[:, :3], xdd[:, :3]
    e, ed, edd = x[:, 3:], xd[:, 3:], xdd[:, 3:]
    rot = _zyx(e)
    be, ga = e[:, 1], e[:, 2]
    cb, sb, cg, sg = np.cos(be), np.sin(be), np.cos(ga), np.sin(ga)
    zero = np.zeros_like(be)
    E = np.stack([np.stack([-sb, zero, zero + 1], -1), np.stack([cb * sg, cg, zero], -1),
                  np.stack([cb * cg, -sg, zero], -1)], -2)
    dE_db = np.stack([np.stack([-cb, zero, zero], -1), np.stack([-sb * sg, zero, zero], -1),
                      np.stack([-sb * cg, zero, zero], -1)], -2)
    dE_dg = np.stack([np.stack([zero, zero, zero], -1), np.stack([cb * cg, -sg, zero], -1),
                      np.stack([-cb * sg, -cg, zero], -1)], -2)
    omega = np.einsum("nij,nj->ni", E, ed)
    Edot = dE_db * ed[:, 1, None, None] + dE_dg * ed[:, 2, None, None]
    omega_dot = np.einsum("nij,nj->ni", E, edd) + np.einsum("nij,nj->ni", Edot, ed)
    v_lin = np.einsum("nji,nj->ni", rot, pd)
    a_lin = np.einsum("nji,nj->ni", rot, pdd) - np.cross(omega, v_lin)
    quat = np.array([pin.Quaternion(r).coeffs() for r in rot])  # xyzw
    q = np.concatenate([p, quat], axis=1)
    return q, np.concatenate([v_lin, omega], axis=1), np.concatenate([a_lin, omega_dot], axis=1)


def trajectory_states(robot: RobotModel, trajectory: FourierTrajectory, t: np.ndarray):
    """(q, v, a) of the robot along a Fourier trajectory at times t.

    Fixed base: the trajectory's coordinates are the joints. Floating base: its first six are the base
    position (world, m) and ZYX Euler angles (rad); ``v``'s base part is the local twist and ``a`` its time
    derivative (Pinocchio's convention), exactly.
    """
    x, xd, xdd = trajectory.evaluate(t)
    if not robot.floating_base:
        return x, xd, xdd
    qb, vb, ab = _base_states(x[:, :6], xd[:, :6], xdd[:, :6])
    return (np.concatenate([qb, x[:, 6:]], axis=1), np.concatenate([vb, xd[:, 6:]], axis=1),
            np.concatenate([ab, xdd[:, 6:]], axis=1))


def _amplitude_limits(robot: RobotModel, limits: ExcitationLimits):
    """Per-coordinate centre, position amplitude, velocity and acceleration limits."""
    model = robot.model
    first = 1 if robot.floating_base else 0
    lo = np.array(model.lowerPositionLimit, dtype=float)[robot.nq - robot.n_actuated:]
    hi = np.array(model.upperPositionLimit, dtype=float)[robot.nq - robot.n_actuated:]
    bad = ~(np.isfinite(lo) & np.isfinite(hi)) | (np.abs(lo) > 1e3) | (np.abs(hi) > 1e3)
    lo[bad], hi[bad] = -np.pi, np.pi
    centre = 0.5 * (lo + hi)
    amp = 0.5 * (hi - lo) * limits.position_fraction
    vlim = np.array(model.velocityLimit, dtype=float)[robot.actuated_v_slice]
    if limits.velocity is not None:
        vmax = np.full(robot.n_actuated, float(limits.velocity))
    else:
        vmax = np.where((vlim > 0) & np.isfinite(vlim), vlim, 2.0) * limits.velocity_fraction
    amax = np.full(robot.n_actuated, limits.acceleration)
    if first:
        centre = np.concatenate([np.zeros(6), centre])
        amp = np.concatenate([np.full(3, limits.base_position), np.full(3, limits.base_angle), amp])
        vmax = np.concatenate([np.full(6, limits.base_velocity), vmax])
        amax = np.concatenate([np.full(6, limits.base_acceleration), amax])
    return centre, amp, vmax, amax


def _scaled(a, b, q0, freq, amp, vmax, amax, t_eval):
    traj = FourierTrajectory(freq, q0, a, b)
    q, v, acc = traj.evaluate(t_eval)
    rq = np.abs(q - q0).max(axis=0)
    rv = np.abs(v).max(axis=0)
    ra = np.abs(acc).max(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.nanmin(np.stack([amp / rq, vmax / rv, amax / ra]), axis=0)
    s = np.where(np.isfinite(s), s, 0.0)
    return FourierTrajectory(freq, q0, a * s[:, None], b * s[:, None])


def regressor_condition(robot: RobotModel, free: FreeSpec, q, v, a, *, rank_revealing: bool = True) -> float:
    """Condition number of the column-normalised regressor of the free columns at samples (q, v, a).

    With ``rank_revealing`` the ratio is over the singular values above ``1e-9·σ_max`` (the base parameters),
    so free sets with structurally unidentifiable combinations still get a finite figure.
    """
    layout = ParameterLayout(robot.name, robot.body_names, robot.joint_names, free.payload)
    idx = layout.free_indices(free)
    attach = payload_attachment(robot, free.payload) if free.payload else None
    y = full_regressor(robot, layout, q, v, a, attach)[:, :, idx].reshape(-1, idx.size)
    norms = np.linalg.norm(y, axis=0)
    if np.any(norms == 0):
        return np.inf
    s = np.linalg.svd(y / norms, compute_uv=False)
    if rank_revealing:
        s = s[s > 1e-9 * s[0]]  # structurally unidentifiable directions (regrouped parameters) excluded
    return float(s[0] / s[-1]) if s[-1] > 0 else np.inf


def design_excitation(
    robot: RobotModel,
    free: FreeSpec,
    *,
    seed: int,
    n_harmonics: int = 5,
    base_frequency: float = 0.1,
    limits: ExcitationLimits | None = None,
    n_eval: int = 120,
    n_candidates: int = 16,
    max_evaluations: int = 0,
    moving: tuple[str, ...] | None = None,
) -> tuple[FourierTrajectory, float]:
    """Design a Fourier excitation for the free parameters.

    Parameters
    ----------
    robot : RobotModel
    free : FreeSpec
        The parameters to excite (the condition number is that of their regressor columns).
    seed : int
    n_harmonics : int
    base_frequency : float, Hz (period ``1 / base_frequency``)
    limits : ExcitationLimits
    n_eval : int
        Samples per period at which the condition number is evaluated.
    n_candidates : int
        Random coefficient draws; the best is kept.
    max_evaluations : int
        Further condition-number evaluations of a local refinement (Powell) of the best draw; 0 skips it.
    moving : tuple of str, optional
        Joints that move (default all; the base moves on a floating base); others stay at their centre.

    Returns
    -------
    trajectory : FourierTrajectory
    condition : float
        Condition number of the free columns' regressor on the evaluation samples.
    """
    if n_harmonics < 1 or n_candidates < 1:
        raise ConfigError("n_harmonics and n_candidates must be >= 1")
    limits = limits or ExcitationLimits()
    rng = np.random.default_rng(seed)
    centre, amp, vmax, amax = _amplitude_limits(robot, limits)
    n = centre.size
    mask = np.ones(n, dtype=bool)
    if moving is not None:
        unknown = set(moving) - set(robot.joint_names)
        if unknown:
            raise ConfigError(f"unknown moving joints {sorted(unknown)}")
        first = 6 if robot.floating_base else 0
        mask[first:] = [j in moving for j in robot.joint_names]
    t_eval = np.arange(n_eval) / n_eval / base_frequency

    def make(flat):
        ab = flat.reshape(2, n, n_harmonics) * mask[None, :, None]
        return _scaled(ab[0], ab[1], centre, base_frequency, amp, vmax, amax, t_eval)

    def cost(flat):
        traj = make(flat)
        q, v, acc = trajectory_states(robot, traj, t_eval)
        c = regressor_condition(robot, free, q, v, acc)
        return np.log(c) if np.isfinite(c) else 1e3

    best, best_cost = None, np.inf
    for _ in range(n_candidates):
        flat = rng.standard_normal(2 * n * n_harmonics)
        c = cost(flat)
        if c < best_cost:
            best, best_cost = flat, c
    if max_evaluations > 0:
        res = scipy.optimize.minimize(cost, best, method="Powell",
                                      options={"maxfev": int(max_evaluations), "xtol": 1e-3, "ftol": 1e-4})
        if res.fun < best_cost:
            best, best_cost = res.x, float(res.fun)
    return make(best), float(np.exp(best_cost)) if best_cost < 700 else float("inf")


def sample_dataset(true_robot, trajectory: FourierTrajectory, *, duration: float, rate: float, noise: float | np.ndarray,
                   seed: int, t0: float = 0.0, trajectory_index: int = 0):
    """A TrajectoryDataset of a TrueRobot along a Fourier trajectory, generalised forces plus Gaussian noise.

    ``true_robot.generalized_forces(q, v, a) + N(0, noise²)`` is recorded as the data set's target
    (:func:`hybrid_felan.data.generalized_force_target`): the joint rows in ``tau``; on a floating base the
    base rows, the wrench that realises the prescribed base motion (a fixture, or measured contact forces on
    a real robot), as ``contact_forces[<root joint>]``: a world-frame wrench ``[f, m]`` at the base origin.
    The noiseless generalised forces are ``extras['tau_true']``.

    Parameters
    ----------
    duration : float, s
    rate : float, Hz
    noise : float or (nv,), N·m (N on base translation rows)
    """
    from hybrid_felan.data import TrajectoryDataset

    robot = true_robot.robot
    t = t0 + np.arange(int(round(duration * rate))) / rate
    q, v, a = trajectory_states(robot, trajectory, t)
    tau_true = true_robot.generalized_forces(q, v, a)
    rng = np.random.default_rng(seed)
    noisy = tau_true + rng.standard_normal(tau_true.shape) * np.broadcast_to(np.asarray(noise, float), (robot.nv,))
    tau = np.zeros_like(noisy)
    tau[:, robot.actuated_v_slice] = noisy[:, robot.actuated_v_slice]
    contact = {}
    if robot.floating_base:
        # base rows are Jᵀ[f, m] with the world-aligned base Jacobian [[R, 0], [0, R]]: f = R·row[:3], m = R·row[3:]
        rot = scipy.spatial.transform.Rotation.from_quat(q[:, 3:7]).as_matrix()  # xyzw, as Pinocchio
        wrench = np.concatenate([np.einsum("nij,nj->ni", rot, noisy[:, :3]),
                                 np.einsum("nij,nj->ni", rot, noisy[:, 3:6])], axis=1)
        contact[robot.model.names[1]] = wrench
    return TrajectoryDataset(
        t=t, q=q, v=v, a=a, tau=tau, robot=robot.name, contact_forces=contact,
        trajectory=np.full(t.size, trajectory_index), extras={"tau_true": tau_true},
        metadata={"source": "calibration.excitation_design.sample_dataset", "seed": seed, "noise": np.broadcast_to(
            np.asarray(noise, float), (robot.nv,)).tolist(), "rate": rate, "excitation": trajectory.to_dict(),
            "base_rows": (f"wrench of the prescribed base motion, contact_forces[{robot.model.names[1]!r}]"
                          if robot.floating_base else None)},
    )
