"""``hybrid-felan simulate-can``: a true robot in MuJoCo, written as the CAN log it would send (plus its truth).

The true robot is the catalogue robot's CAD model perturbed (seeded, ``--perturb``) with an unmodelled payload
on the trunk of ``--payload-ratio`` of the robot's weight (10 % by default; 0 for none). The scenarios:

- ``stand``: standing still;
- ``weight_shift``: the trunk sways over the planted feet;
- ``foot_lift``: the weight moves over three feet, one foot lifts off the ground and is put back;
- ``push``: standing, pushed on the base (horizontal pushes of ``push_force_ratio`` of the weight);
- ``arm``: standing while the arm moves (a robot with an arm, e.g. ``b1_z1``);
- ``hold``: the arm moves holding a 2-kg load (``(0, 0, −20)`` N at the end effector from 0.5 s: estimate it with
  ``estimate --wrench-frame ee``);
- ``excite``: every joint excited by sums of sinusoids (the ``simulate --scenario contact`` default).

The log (``--out``: ``.log``, ``.asc`` or ``.blf``) is what ``encode-can`` makes of the MuJoCo data set; the
truth (the data set itself) goes to ``<stem>.truth.npz`` and the mapping to ``<stem>.mapping.json`` beside it,
where ``hybrid-felan estimate --log`` finds them.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from hybrid_felan.config import to_jsonable
from hybrid_felan.conventions import GRAVITY
from hybrid_felan.errors import ConfigError
from hybrid_felan.robots import RobotModel
from hybrid_felan.tools.arguments import parse_assignments

HELP = "Simulate a true robot (perturbed CAD + trunk payload) in a contact scenario and write its CAN log and truth."

#: scenario -> ContactSimConfig overrides
SCENARIOS: dict[str, dict] = {
    "stand": {"leg_amplitude": 0.0, "arm_amplitude": 0.0, "push_rate": 0.0},
    "weight_shift": {"motion": "weight_shift", "leg_amplitude": 0.0, "arm_amplitude": 0.0, "push_rate": 0.0},
    "foot_lift": {"motion": "foot_lift", "leg_amplitude": 0.0, "arm_amplitude": 0.0, "push_rate": 0.0},
    "push": {"leg_amplitude": 0.0, "arm_amplitude": 0.0, "push_rate": 1.0, "push_force_ratio": 0.15},
    "arm": {"leg_amplitude": 0.0, "arm_amplitude": 0.4, "push_rate": 0.0},
    "hold": {"leg_amplitude": 0.0, "arm_amplitude": 0.2, "push_rate": 0.0, "hand_load": (0.0, 0.0, -20.0)},
    "excite": {"push_rate": 0.0},
}

__all__ = ["HELP", "SCENARIOS", "add_arguments", "run", "trunk_payload", "simulate_can"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="b1", help="catalogue floating-base robot (default b1)")
    parser.add_argument("--scenario", default="stand", choices=tuple(SCENARIOS), help="what the robot does")
    parser.add_argument("--out", type=Path, required=True, help="CAN log to write (.log, .asc, .blf)")
    parser.add_argument("--duration", type=float, default=4.0, help="recorded time, s (default 4)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the motion, the pushes and the CAN noise")
    parser.add_argument("--robot-seed", type=int, help="seed of the CAD perturbation (default: --seed)")
    parser.add_argument("--perturb", type=float, default=0.1, metavar="REL",
                        help="relative bound of the true robot's mass / inertia perturbation (default 0.1)")
    parser.add_argument("--perturb-com", type=float, default=0.01, metavar="M",
                        help="bound of the true robot's CoM shift per axis, m (default 0.01)")
    parser.add_argument("--payload-ratio", type=float, default=0.1,
                        help="trunk payload as a fraction of the robot's weight (default 0.1; 0: none)")
    parser.add_argument("--payload-com", type=float, nargs=3, default=(0.05, 0.02, 0.04), metavar=("X", "Y", "Z"),
                        help="payload centre of mass in the trunk frame, m (default 0.05 0.02 0.04)")
    parser.add_argument("--noiseless", action="store_true", help="no IMU noise, bias or timing jitter (the "
                                                                  "DBC's quantisation stays)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a ContactSimConfig key (sim.KEY=VALUE) or CanEncodingSettings key (can.KEY=VALUE); "
                             "VALUE parsed as JSON when it can be (repeatable)")
    parser.add_argument("--force", action="store_true", help="overwrite existing outputs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def trunk_payload(robot: RobotModel, ratio: float, com) -> dict | None:
    """The payload entry of a TrueRobotSpec: ``ratio`` of the robot's weight on its trunk (the base body)."""
    if ratio == 0:
        return None
    if not (0 < ratio <= 1):
        raise ConfigError(f"--payload-ratio must be in [0, 1], got {ratio}")
    frames = [f.name for f in robot.model.frames if f.parentJoint == 1 and str(f.type) == "BODY"]
    frame = "trunk" if "trunk" in frames else frames[0]
    return {"frame": frame, "mass": ratio * robot.total_mass, "com": [float(c) for c in com]}


def _overrides(items: list[str]) -> tuple[dict, dict]:
    """``--set`` items split into the simulator's (``sim.``) and the encoder's (``can.``) settings."""
    bad = [item for item in items if not item.startswith(("sim.", "can."))]
    if bad:
        raise ConfigError(f"--set expects sim.KEY=VALUE or can.KEY=VALUE, got {bad[0]!r}")
    values = parse_assignments(items)
    return ({k[4:]: v for k, v in values.items() if k.startswith("sim.")},
            {k[4:]: v for k, v in values.items() if k.startswith("can.")})


def simulate_can(robot_name: str, scenario: str, *, duration: float, seed: int, robot_seed: int | None,
                 perturb: float, perturb_com: float = 0.01, payload_ratio: float, payload_com, sim_overrides: dict | None = None,
                 progress: bool = False):
    """(TrajectoryDataset, TrueRobot) of the scenario: the MuJoCo run that ``simulate-can`` encodes."""
    from hybrid_felan.sim.contact import ContactSimConfig, simulate_contact
    from hybrid_felan.sim.true_robot import TrueRobotSpec

    if scenario not in SCENARIOS:
        raise ConfigError(f"unknown scenario {scenario!r}; valid scenarios: {', '.join(SCENARIOS)}")
    cad = RobotModel.from_name(robot_name)
    if not cad.floating_base:
        raise ConfigError(f"simulate-can needs a floating-base robot; {robot_name!r} has a fixed base")
    if scenario in ("arm", "hold") and cad.end_effector is None:
        raise ConfigError(f"scenario 'arm' needs a robot with an arm; {robot_name!r} has none (try b1_z1)")
    if not (perturb >= 0 and perturb_com >= 0):
        raise ConfigError(f"--perturb and --perturb-com must be >= 0, got {perturb}, {perturb_com}")
    spec = TrueRobotSpec.from_dict({
        "robot": robot_name, "seed": seed if robot_seed is None else robot_seed,
        "bounds": {"mass": perturb, "inertia": perturb, "com": perturb_com},
        "payload": trunk_payload(cad, payload_ratio, payload_com)})
    true = spec.build(cad)
    values = {**SCENARIOS[scenario], "duration": duration, "seed": seed, **(sim_overrides or {})}
    data = simulate_contact(true, ContactSimConfig.from_dict(values), progress=progress)
    return data, true


def run(args: argparse.Namespace) -> int:
    from hybrid_felan.estimators.canbus import default_mapping
    from hybrid_felan.estimators.canbus.codec import CanCodec
    from hybrid_felan.estimators.canbus.encoder import CanEncodingSettings, encode_dataset, write_truth
    from hybrid_felan.estimators.canbus.logs import LOG_SUFFIXES, write_log

    out = args.out
    if out.suffix.lower() not in LOG_SUFFIXES:
        raise ConfigError(f"--out {out}: a CAN log needs one of the suffixes {', '.join(LOG_SUFFIXES)}")
    side = [out, out.with_name(out.stem + ".truth.npz"), out.with_name(out.stem + ".mapping.json")]
    existing = [str(p) for p in side if p.exists()]
    if existing and not args.force:
        raise ConfigError(f"{', '.join(existing)} exist: choose another --out or pass --force to overwrite")
    sim_values, can_values = _overrides(args.set)
    encoding = (CanEncodingSettings.noiseless() if args.noiseless else CanEncodingSettings())
    encoding = CanEncodingSettings.from_dict({**encoding.to_dict(), "seed": args.seed, **can_values})
    data, true = simulate_can(args.robot, args.scenario, duration=args.duration, seed=args.seed,
                              robot_seed=args.robot_seed, perturb=args.perturb,
                              perturb_com=args.perturb_com, payload_ratio=args.payload_ratio,
                              payload_com=args.payload_com, sim_overrides=sim_values, progress=not args.no_progress)
    metadata = dict(data.metadata)
    metadata["simulate_can"] = {"robot": args.robot, "scenario": args.scenario, "payload_ratio": args.payload_ratio,
                                "perturb": args.perturb, "seed": args.seed, "robot_seed": args.robot_seed,
                                "weight_N": true.robot.total_mass * float(abs(GRAVITY[2]))}
    data = dataclasses.replace(data, metadata=to_jsonable(metadata))
    robot = RobotModel.from_name(args.robot)
    mapping = default_mapping(robot)
    codec = CanCodec(mapping, robot)
    messages = encode_dataset(data, codec, encoding, robot=robot)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_log(out, messages, mapping.buses)
    write_truth(out, data, encoding, mapping)
    print(f"wrote {len(data)} samples of {args.robot!r} ({args.scenario}, payload {100 * args.payload_ratio:.0f} % "
          f"of the weight) as {out}, with {side[1].name} and {side[2].name}", file=sys.stdout)
    return 0
