"""The robot layer: Pinocchio models of URDF robots, their kinematic chains, batched nominal dynamics and
"true robot" perturbations."""

from .catalog import ROBOTS, RobotSpec, example_robot_data_root
from .chains import Chain, detect_chains
from .robot_model import ChainInertia, RobotModel
from .true_robot import (
    COULOMB_VELOCITY_SCALE, Payload, PerturbationBounds, TrueRobot, add_payload, as_true_robot, friction_torque,
    make_true_robot,
)

__all__ = [
    "ROBOTS", "RobotSpec", "example_robot_data_root", "Chain", "detect_chains", "ChainInertia", "RobotModel",
    "COULOMB_VELOCITY_SCALE", "Payload", "PerturbationBounds", "TrueRobot", "add_payload", "friction_torque",
    "make_true_robot", "as_true_robot",
]
