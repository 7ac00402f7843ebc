"""Where a RobotModel comes from, as plain data that round-trips through JSON: :class:`RobotSource`.

A catalogue name (``"b1_z1"``) or a URDF file with its base and locked joints, plus the inertial parameters and
armature where they differ from the file's (an identified or a perturbed robot). Saved models
(``hybrid_felan.models``) and configs (``hybrid-felan train``) name their robots this way.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..config import Config
from ..errors import ConfigError, RobotModelError, unknown_name_error
from .catalog import ROBOTS, example_robot_data_root
from .robot_model import RobotModel

__all__ = ["RobotSource", "robot_source", "build_robot", "check_fingerprint", "FINGERPRINT_KEY"]

FINGERPRINT_KEY = "robot_fingerprint"
"""Metadata key under which data sets record :meth:`RobotModel.fingerprint` of the robot they were recorded on."""


@dataclass(frozen=True)
class RobotSource(Config):
    """Where a RobotModel comes from: a catalogue robot or a URDF, plus what differs from that file.

    Attributes
    ----------
    catalog : str or None
        A catalogue name (``RobotModel.available()``); exclusive with ``urdf``.
    urdf : str or None
        Path of a URDF file.
    floating_base : bool or None
        Needed with ``urdf``.
    locked_joints : tuple of str or None
        Joints fixed at their neutral position (None: the catalogue's default, none for a URDF).
    name : str or None
        The robot's name when it differs from the catalogue name / the file stem.
    contact_frames, end_effector : frame names (URDF robots).
    inertial_parameters : (n_bodies, 10) nested tuple or None
        Parameters replacing the file's (an identified or a perturbed robot), Pinocchio's order.
    armature : (n_actuated,) tuple or None
        Rotor armature, kg·m².
    """

    catalog: str | None = None
    urdf: str | None = None
    floating_base: bool | None = None
    locked_joints: tuple[str, ...] | None = None
    name: str | None = None
    contact_frames: tuple[str, ...] = ()
    end_effector: str | None = None
    inertial_parameters: tuple | None = None
    armature: tuple | None = None

    def __post_init__(self):
        if (self.catalog is None) == (self.urdf is None):
            raise ConfigError(f"a robot source names exactly one of 'catalog' and 'urdf', got catalog="
                              f"{self.catalog!r}, urdf={self.urdf!r}")
        if self.urdf is not None and not isinstance(self.floating_base, bool):
            raise ConfigError(f"robot source {self.urdf}: 'floating_base' must be true or false")
        if self.locked_joints is not None:
            object.__setattr__(self, "locked_joints", tuple(self.locked_joints))

    @classmethod
    def parse(cls, spec, *, base: Path | None = None) -> "RobotSource":
        """From a catalogue name or a mapping; a relative ``urdf`` is resolved against ``base``."""
        if isinstance(spec, RobotSource):
            return spec
        if isinstance(spec, str):
            return cls(catalog=spec)
        src = cls.from_dict(spec, where="robot source")
        if src.urdf is not None and base is not None and not Path(src.urdf).expanduser().is_absolute():
            src = src.replace(urdf=str(base / Path(src.urdf).expanduser()))
        return src

    def build(self):
        """The RobotModel."""
        if self.catalog is not None:
            if self.catalog not in RobotModel.available():
                raise unknown_name_error("robot", self.catalog, RobotModel.available(), ConfigError)
            robot = RobotModel.from_name(self.catalog, locked_joints=self.locked_joints)
        else:
            robot = RobotModel.from_urdf(self.urdf, floating_base=self.floating_base,
                                         locked_joints=self.locked_joints or (), name=self.name,
                                         contact_frames=self.contact_frames, end_effector=self.end_effector)
        if self.inertial_parameters is not None or (self.name is not None and self.name != robot.name):
            params = robot.inertial_parameters() if self.inertial_parameters is None else \
                np.asarray(self.inertial_parameters, dtype=float)
            robot = robot.with_inertial_parameters(params, name=self.name)
        if self.armature is not None:
            robot = robot.with_armature(np.asarray(self.armature, dtype=float))
        return robot

    def to_json(self):
        """The short form (a catalogue name) when nothing else is set, else the dict."""
        if self.catalog is not None and self == RobotSource(catalog=self.catalog):
            return self.catalog
        return {k: v for k, v in self.to_dict().items() if v is not None and v != []}


def robot_source(robot) -> RobotSource:
    """The :class:`RobotSource` that rebuilds ``robot`` (its URDF or catalogue entry, name, parameters)."""
    if robot.urdf_path is None:
        raise RobotModelError(f"robot {robot.name!r} has no URDF file: it cannot be saved by reference")
    catalog = None
    for name, spec in ROBOTS.items():
        if (Path(robot.urdf_path).resolve() == (example_robot_data_root() / spec.urdf).resolve()
                and spec.floating_base == robot.floating_base
                and spec.contact_frames == robot.contact_frames and spec.end_effector == robot.end_effector):
            catalog = name if (name == robot.name or catalog is None) else catalog
    if catalog is not None:
        locked = None if tuple(ROBOTS[catalog].locked_joints) == robot.locked_joints else robot.locked_joints
        src = RobotSource(catalog=catalog, locked_joints=locked, name=None if robot.name == catalog else robot.name)
        plain = RobotModel.from_name(catalog, locked_joints=locked)
    else:
        src = RobotSource(urdf=str(Path(robot.urdf_path).resolve()), floating_base=robot.floating_base,
                          locked_joints=robot.locked_joints or None, name=robot.name,
                          contact_frames=robot.contact_frames, end_effector=robot.end_effector)
        plain = RobotModel.from_urdf(robot.urdf_path, floating_base=robot.floating_base,
                                     locked_joints=robot.locked_joints, name=robot.name,
                                     contact_frames=robot.contact_frames, end_effector=robot.end_effector)
    params = robot.inertial_parameters()
    if params.shape != plain.inertial_parameters().shape:
        raise RobotModelError(f"robot {robot.name!r} does not have the bodies of its URDF {robot.urdf_path}")
    if not np.array_equal(params, plain.inertial_parameters()):
        src = src.replace(inertial_parameters=tuple(tuple(row) for row in params.tolist()))
    if not np.array_equal(robot.armature, plain.armature):
        src = src.replace(armature=tuple(float(x) for x in robot.armature))
    return src


def build_robot(spec, *, base: Path | None = None) -> RobotModel:
    """A RobotModel from a catalogue name, a :class:`RobotSource` or its dict (relative URDFs from ``base``)."""
    return RobotSource.parse(spec, base=base).build()


def check_fingerprint(robot: RobotModel, metadata: Mapping[str, Any] | None, what: str) -> None:
    """Check that ``robot`` has the kinematic tree the metadata were recorded on.

    ``metadata[FINGERPRINT_KEY]`` (written by the simulators and ``hybrid-felan simulate``) is compared with
    :meth:`RobotModel.fingerprint`; metadata without one (older or imported data sets) pass. The parts of a
    concatenated data set (``metadata["concatenated"]``, a list of metadata) are checked one by one.

    Parameters
    ----------
    robot : RobotModel
        The robot the caller is about to use with the data (a prior, a model's robot).
    metadata : mapping or None
        A data set's (or a saved calibration's) metadata.
    what : str
        What the metadata belong to, for the message (``"data set runs/b1.npz"``).

    Raises
    ------
    ConfigError
        The recorded fingerprint differs from the robot's, or is not a string.
    """
    if metadata is None:
        return
    if not isinstance(metadata, Mapping):
        raise ConfigError(f"{what}: metadata must be a mapping, got {type(metadata).__name__}")
    recorded = metadata.get(FINGERPRINT_KEY)
    if recorded is not None:
        if not isinstance(recorded, str):
            raise ConfigError(f"{what}: metadata {FINGERPRINT_KEY!r} must be a string, got {recorded!r}")
        actual = robot.fingerprint()
        if recorded != actual:
            raise ConfigError(
                f"{what} was recorded on a robot with kinematic fingerprint {recorded}; robot {robot.name!r} "
                f"(URDF {robot.urdf_path}) has {actual}: not the same joint tree (names, types, parents or "
                "placements differ)"
            )
    parts = metadata.get("concatenated")
    if isinstance(parts, (list, tuple)):
        for k, part in enumerate(parts):
            if isinstance(part, Mapping):
                check_fingerprint(robot, part, f"{what} (part {k})")
