"""The user's calibration jobs: an unknown payload on a frame, an arm bolted onto a quadruped."""

from __future__ import annotations

from hybrid_felan.robots import RobotModel

from .constraints import Box
from .identification import CalibrationResult, identify
from .regressor import parse_free
from .solver import SolverSettings

__all__ = ["calibrate_payload", "calibrate_arm_on_quadruped"]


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
        Generalised forces including the base-wrench rows (from measured contact forces on a real robot).
    arm : str
        The arm chain's name.
    legs_from : CalibrationResult, optional
        An earlier calibration of the legs (same robot layout: e.g. a ``b1`` calibration transferred to
        ``b1_z1`` bodies); default the CAD legs.
    """
    tokens = [f"chain:{arm}"] + (["bodies:" + robot.base.joint_names[0]] if include_mount and robot.base else [])
    free = parse_free(robot, tokens)
    return identify(robot, data, free, prior=legs_from, weights=weights, settings=settings, total_mass=total_mass)
