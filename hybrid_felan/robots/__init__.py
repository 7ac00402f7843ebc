"""The robot layer: Pinocchio models of URDF robots, their kinematic chains and batched nominal dynamics.

The "true robot" (CAD perturbed, payload, friction) lives next to the simulators, in
:mod:`hybrid_felan.sim.true_robot`.
"""

from .catalog import ROBOTS, RobotSpec, example_robot_data_root
from .chains import Chain, detect_chains
from .robot_model import ChainInertia, RobotModel
from .source import RobotSource, build_robot, robot_source

__all__ = [
    "ROBOTS", "RobotSpec", "example_robot_data_root", "Chain", "detect_chains", "ChainInertia", "RobotModel",
    "RobotSource", "build_robot", "robot_source",
]
