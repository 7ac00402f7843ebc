"""Robots shipped in the ``example-robot-data`` PyPI package, chosen by name.

Nothing is downloaded: the wheel installs the URDFs under ``<site-packages>/cmeel.prefix/share``.
"""

from __future__ import annotations

import importlib.metadata
from dataclasses import dataclass
from pathlib import Path

from ..errors import RobotModelError, unknown_name_error

__all__ = ["RobotSpec", "ROBOTS", "robot_spec", "example_robot_data_root", "package_dirs"]


@dataclass(frozen=True)
class RobotSpec:
    """How to load one catalogue robot.

    Attributes
    ----------
    urdf : str
        Path relative to the example-robot-data ``robots`` folder.
    floating_base : bool
        Add a free-flyer root joint.
    locked_joints : tuple of str
        Joints fixed at their neutral position (fingers, grippers).
    contact_frames : tuple of str
        Frames that touch the environment (feet).
    end_effector : str or None
        The tool / flange frame, if any.
    """

    urdf: str
    floating_base: bool
    locked_joints: tuple[str, ...] = ()
    contact_frames: tuple[str, ...] = ()
    end_effector: str | None = None


_UNITREE_FEET = ("FL_foot", "FR_foot", "RL_foot", "RR_foot")
_ANYMAL_FEET = ("LF_FOOT", "LH_FOOT", "RF_FOOT", "RH_FOOT")

ROBOTS: dict[str, RobotSpec] = {
    "panda": RobotSpec(
        "panda_description/urdf/panda.urdf", False,
        locked_joints=("panda_finger_joint1", "panda_finger_joint2"), end_effector="panda_link8",
    ),
    "z1": RobotSpec("z1_description/urdf/z1.urdf", False, locked_joints=("jointGripper",),
                    end_effector="gripperStator"),
    "b1": RobotSpec("b1_description/urdf/b1.urdf", True, contact_frames=_UNITREE_FEET),
    "b1_z1": RobotSpec(
        "b1_description/urdf/b1-z1.urdf", True, locked_joints=("jointGripper",),
        contact_frames=_UNITREE_FEET, end_effector="gripperStator",
    ),
    "go2": RobotSpec("go2_description/urdf/go2.urdf", True, contact_frames=_UNITREE_FEET),
    "anymal": RobotSpec("anymal_b_simple_description/robots/anymal.urdf", True, contact_frames=_ANYMAL_FEET),
    "anymal_kinova": RobotSpec(
        "anymal_b_simple_description/robots/anymal-kinova.urdf", True, contact_frames=_ANYMAL_FEET,
        end_effector="j2s6s200_end_effector",
    ),
    "solo12": RobotSpec(
        "solo_description/robots/solo12.urdf", True, contact_frames=("FL_FOOT", "FR_FOOT", "HL_FOOT", "HR_FOOT"),
    ),
}


def example_robot_data_root() -> Path:
    """The folder that holds ``example-robot-data``'s robots.

    Raises
    ------
    RobotModelError
        If the package is not installed.
    """
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as err:
        raise RobotModelError(
            "the 'example-robot-data' package is not installed: pip install example-robot-data"
        ) from err
    root = Path(dist.locate_file("cmeel.prefix/share/example-robot-data/robots"))
    if not root.is_dir():
        raise RobotModelError(f"example-robot-data is installed but {root} does not exist")
    return root


def package_dirs() -> list[str]:
    """Folders against which ``package://`` URIs of the catalogue URDFs resolve."""
    root = example_robot_data_root()
    return [str(root.parent.parent), str(root)]


def robot_spec(name: str) -> RobotSpec:
    """The catalogue entry of ``name``; an unknown name lists the valid ones."""
    try:
        return ROBOTS[name]
    except KeyError:
        raise unknown_name_error("robot", name, ROBOTS) from None
