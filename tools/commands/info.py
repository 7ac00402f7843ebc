"""``hybrid-felan info ROBOT``: chains, joints, masses and DOF of a robot."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from hybrid_felan.errors import unknown_name_error
from hybrid_felan.robots import RobotModel

HELP = "Show a robot's chains, joints, body masses and degrees of freedom."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("robot", help=f"catalogue name ({', '.join(RobotModel.available())}) or a URDF path")
    parser.add_argument("--floating-base", action="store_true", help="with a URDF path: add a free flyer")
    parser.add_argument("--lock", nargs="*", default=None, metavar="JOINT", help="joints to lock")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")


def load_robot(name_or_path: str, floating_base: bool = False, lock=None) -> RobotModel:
    """A catalogue robot by name, else a URDF file."""
    if name_or_path in RobotModel.available():
        return RobotModel.from_name(name_or_path, locked_joints=lock)
    if not name_or_path.endswith(".urdf") and not Path(name_or_path).is_file():
        raise unknown_name_error("robot", name_or_path, RobotModel.available())
    return RobotModel.from_urdf(name_or_path, floating_base=floating_base, locked_joints=lock or ())


def describe(robot: RobotModel) -> dict:
    params = robot.inertial_parameters()
    chains = []
    for chain in robot.all_chains:
        chains.append({
            "name": chain.name, "joints": list(chain.joint_names), "nv": chain.nv,
            "v_range": [chain.v_slice.start, chain.v_slice.stop],
            "mass": float(params[list(chain.body_indices), 0].sum()),
        })
    return {
        "robot": robot.name, "urdf": str(robot.urdf_path), "floating_base": robot.floating_base,
        "nq": robot.nq, "nv": robot.nv, "n_actuated": robot.n_actuated, "n_bodies": robot.n_bodies,
        "total_mass": robot.total_mass, "locked_joints": list(robot.locked_joints),
        "contact_frames": list(robot.contact_frames), "end_effector": robot.end_effector,
        "chains": chains,
        "bodies": [{"joint": n, "mass": float(m)} for n, m in zip(robot.body_names, params[:, 0])],
    }


def run(args: argparse.Namespace) -> int:
    robot = load_robot(args.robot, args.floating_base, args.lock)
    info = describe(robot)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{info['robot']}: nq={info['nq']} nv={info['nv']} actuated={info['n_actuated']} "
          f"bodies={info['n_bodies']} total mass={info['total_mass']:.3f} kg")
    print(f"  urdf: {info['urdf']}")
    if robot.locked_joints:
        print(f"  locked joints: {', '.join(robot.locked_joints)}")
    if robot.contact_frames:
        print(f"  contact frames: {', '.join(robot.contact_frames)}")
    if robot.end_effector:
        print(f"  end effector: {robot.end_effector}")
    print(f"  {'chain':<8} {'dof':>3} {'v range':>9} {'mass kg':>9}  joints")
    for c in info["chains"]:
        rng = f"{c['v_range'][0]}:{c['v_range'][1]}"
        print(f"  {c['name']:<8} {c['nv']:>3} {rng:>9} {c['mass']:>9.3f}  {', '.join(c['joints'])}")
    masses = np.array([b["mass"] for b in info["bodies"]])
    print(f"  body masses: min {masses.min():.3g} kg, max {masses.max():.3g} kg")
    return 0
