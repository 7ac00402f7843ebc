"""The user's calibration jobs: an unknown payload on a frame, an arm bolted onto a quadruped."""

from __future__ import annotations

import warnings

import numpy as np

from hybrid_felan.errors import ConfigError
from hybrid_felan.robots import RobotModel

from .constraints import Box
from .identification import CalibrationResult, UnfingerprintedWarning, identify, joint_fingerprints
from .regressor import parse_free
from .solver import SolverSettings

__all__ = ["calibrate_payload", "calibrate_arm_on_quadruped", "transfer_bodies", "shared_bodies"]


def shared_bodies(earlier: CalibrationResult, robot: RobotModel, *, bodies=None) -> tuple[str, ...]:
    """The bodies of ``robot`` that an earlier calibration (of it or of another robot) can lend: same joint
    name and the same place in the kinematic tree (:func:`~hybrid_felan.calibration.identification.joint_fingerprints`:
    the joint and its ancestors have the same types and placements), in ``robot``'s order.

    Parameters
    ----------
    earlier : CalibrationResult
    robot : RobotModel
    bodies : iterable of str, optional
        Bodies asked for (default: every body of both but the floating base, whose trunk differs between the
        robots, e.g. ``b1_z1``'s carries the arm's mounting plate).

    Raises
    ------
    ConfigError
        A body asked for is missing from either robot, a body of the same name sits elsewhere in the tree
        (both robots and the joints named), or no body is shared.

    Warns
    -----
    UnfingerprintedWarning
        The earlier result records no joint fingerprints (an older file): bodies are matched by name only.
    """
    names = list(earlier.layout.body_names)
    if bodies is None:
        base = robot.base.joint_names[0] if robot.base is not None else None
        bodies = [b for b in robot.body_names if b in names and b != base]
        if not bodies:
            raise ConfigError(f"calibration of {earlier.robot!r} shares no body (joint name) with robot "
                              f"{robot.name!r}: nothing to transfer")
    bodies = list(bodies)
    for b in bodies:
        if b not in names or b not in robot.body_names:
            raise ConfigError(f"body {b!r} is not in both {earlier.robot!r} and {robot.name!r}")
    if not earlier.joint_fingerprints:
        warnings.warn(f"calibration of {earlier.robot!r} records no joint fingerprints (an older file): its bodies "
                      f"are matched to {robot.name!r}'s by joint name only", UnfingerprintedWarning, stacklevel=2)
        return tuple(b for b in robot.body_names if b in set(bodies))
    ours = joint_fingerprints(robot)
    moved = [b for b in bodies if earlier.joint_fingerprints.get(b) != ours[b]]
    if moved:
        raise ConfigError(
            f"calibration of {earlier.robot!r} and robot {robot.name!r} both have bodies {', '.join(moved)} but "
            "at another place in their kinematic trees (joint type or placement, or an ancestor's, differ): "
            "their inertial parameters do not carry over"
        )
    return tuple(b for b in robot.body_names if b in set(bodies))


def transfer_bodies(earlier: CalibrationResult, robot: RobotModel, *, bodies=None) -> np.ndarray:
    """(n_bodies, 10) prior of ``robot``: its CAD bodies, with the bodies of an earlier calibration (of this or
    another robot, e.g. ``b1`` for ``b1_z1``) that it shares (:func:`shared_bodies`: joint name and place in
    the kinematic tree).

    Parameters
    ----------
    earlier : CalibrationResult
    robot : RobotModel
    bodies : iterable of str, optional
        Bodies to take (default: every shared body except the floating base, whose trunk differs between the
        robots).

    Raises
    ------
    ConfigError
        As :func:`shared_bodies`.
    """
    params = robot.inertial_parameters()
    earlier_params = earlier.merged_parameters()
    names = list(earlier.layout.body_names)
    for b in shared_bodies(earlier, robot, bodies=bodies):
        params[robot.body_names.index(b)] = earlier_params[names.index(b)]
    return params


def calibrate_payload(robot: RobotModel, data, frame: str, *, prior: CalibrationResult | None = None,
                      payload_box: Box | None = None, weights=None, settings: SolverSettings | None = None,
                      friction: bool = True) -> CalibrationResult:
    """Identify a rigid payload fixed to ``frame`` (mass, CoM, inertia in that frame), plus joint friction and
    offsets; every body stays at the prior (CAD or an earlier calibration).

    Parameters
    ----------
    robot : RobotModel
        The robot without the payload.
    data : TrajectoryDataset
        Logged with the payload mounted.
    frame : str
        The frame the payload is fixed to (``panda_link8``, ``gripperStator``, ``trunk``).
    payload_box : Box, optional
        Where the payload's mass may lie, in ``frame`` (default ±0.25 m).
    """
    free = parse_free(robot, "payload", payload_frame=frame, friction=friction, offsets=friction)
    return identify(robot, data, free, prior=prior, payload_box=payload_box, weights=weights, settings=settings)


def calibrate_arm_on_quadruped(robot: RobotModel, data, *, arm: str = "arm", legs_from: CalibrationResult | None = None,
                               include_mount: bool = True, weights=None, settings: SolverSettings | None = None,
                               total_mass: float | None = None) -> CalibrationResult:
    """Identify the arm chain of a quadruped with an arm (``b1_z1``) and its mounting, legs held fixed.

    The mounting plate of the arm is merged by Pinocchio into the trunk, so ``include_mount`` frees the trunk
    body too. The trunk / arm mass split is then not identifiable from the generalised forces (flagged in the
    result's identifiability; DESIGN.md): only the total and the base parameters are.

    Parameters
    ----------
    robot : RobotModel
        The quadruped with the arm (CAD).
    data : TrajectoryDataset
        With contact forces (measured or simulated) every row of the generalised force is fitted; without,
        only the arm's rows, which cannot see the trunk: then pass ``include_mount=False``.
    arm : str
        The arm chain's name.
    legs_from : CalibrationResult, optional
        An earlier calibration of the legs — of this robot or of the quadruped alone (``b1`` for ``b1_z1``):
        its non-base bodies are matched by joint name (:func:`transfer_bodies`); default the CAD legs.
    """
    tokens = [f"chain:{arm}"] + (["bodies:" + robot.base.joint_names[0]] if include_mount and robot.base else [])
    free = parse_free(robot, tokens)
    prior = None if legs_from is None else transfer_bodies(legs_from, robot)
    return identify(robot, data, free, prior=prior, weights=weights, settings=settings, total_mass=total_mass)
