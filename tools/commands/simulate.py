"""``hybrid-felan simulate``: make a data set from a true robot and a scenario, with a progress bar.

The true robot is the catalogue robot's CAD model perturbed (seeded), with optional payload, armature and
joint friction. Settings come from a JSON config file and/or flags; flags override the file; unknown keys
are errors. The data set's metadata carry the full config and the :class:`TrueRobotSpec` (``true_robot_spec``,
which ``true_robot_from_dataset`` rebuilds), so that a data set explains itself.

Config file layout (every key optional; ``true_robot`` holds the ``TrueRobotSpec`` keys but ``robot``)::

    {
      "robot": "panda",
      "scenario": "excitation",
      "true_robot": {"seed": 0, "bounds": {"mass": 0.1, "com": 0.01, "inertia": 0.1},
                     "payload": {"frame": "panda_link8", "mass": 1.0, "com": [0, 0, 0.05]},
                     "armature": 0.0, "coulomb": 0.0, "viscous": 0.0},
      "simulation": {...the scenario's config keys (ExcitationConfig, FreeFloatingConfig, ContactSimConfig)...}
    }

A payload without a ``frame`` goes on the robot's end effector. ``--perturb-only chain:arm`` (or
``bodies:J,...``, repeatable; the config's ``true_robot.perturb_bodies``) perturbs only those bodies, the others
stay CAD; the spec records them as ``perturb_bodies`` (joint names).

Physically invalid requests are refused before anything is simulated or written (exit 2, one line): durations,
periods and sample counts that are not finite and positive, negative seeds, perturbation bounds that could give
a body a negative mass or a non-physical inertia (``--perturb`` below 1/3, ``bounds.mass`` below 1), payloads,
armature and friction that are negative or not finite. The data set records the robot's kinematic fingerprint
(``metadata["robot_fingerprint"]``, :meth:`RobotModel.fingerprint`).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

from hybrid_felan.config import check_keys, read_json, to_jsonable
from hybrid_felan.errors import ConfigError
from hybrid_felan.robots import RobotModel
from hybrid_felan.robots.source import FINGERPRINT_KEY
from hybrid_felan.sim.scenarios import get_scenario, scenario_names
from hybrid_felan.sim.true_robot import MAX_INERTIA_BOUND, TrueRobot, TrueRobotSpec
from hybrid_felan.tools.arguments import parse_assignments

HELP = "Simulate a true robot (perturbed CAD, payload, friction) in a scenario and write a data set (.npz)."

_TOP_KEYS = ("robot", "scenario", "true_robot", "simulation")
_TRUE_ROBOT_KEYS = tuple(k for k in TrueRobotSpec.field_names() if k != "robot")
# flag -> scenario config field
_FLAG_FIELDS = {"samples": "n_samples", "duration": "duration", "dt": "dt", "seed": "seed",
                "trajectories": "n_trajectories"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", help=f"catalogue robot ({', '.join(RobotModel.available())})")
    parser.add_argument("--scenario", help=f"one of {', '.join(scenario_names())}")
    parser.add_argument("--config", type=Path, help="JSON config file (flags override it)")
    parser.add_argument("--out", type=Path, required=True, help="output data set (.npz)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing output file")
    sim = parser.add_argument_group("simulation (override the config file's 'simulation')")
    sim.add_argument("--samples", type=int, help="recorded samples per trajectory")
    sim.add_argument("--duration", type=float, help="simulated time per trajectory, s (excitation: samples = duration / dt)")
    sim.add_argument("--dt", type=float, help="sampling / integration period, s (excitation, free_floating)")
    sim.add_argument("--trajectories", type=int, help="number of trajectories (excitation, free_floating)")
    sim.add_argument("--seed", type=int, help="simulation seed (also the true robot's unless --robot-seed)")
    sim.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="any scenario setting; VALUE is parsed as JSON when it can be (repeatable)")
    sim.add_argument("--no-progress", action="store_true", help="no progress bar")
    true = parser.add_argument_group("true robot (override the config file's 'true_robot')")
    true.add_argument("--robot-seed", type=int, help="seed of the CAD perturbation (default: --seed, else 0)")
    true.add_argument("--perturb", type=float, metavar="REL",
                      help="relative bound of the mass and inertia perturbation (0: CAD bodies)")
    true.add_argument("--perturb-com", type=float, metavar="M", help="bound of the CoM shift per axis, m")
    true.add_argument("--perturb-only", action="append", metavar="chain:NAMES|bodies:NAMES",
                      help="perturb only these chains' or bodies' bodies, the others stay CAD (repeatable)")
    true.add_argument("--payload-mass", type=float, metavar="KG", help="add a payload of this mass")
    true.add_argument("--payload-frame", help="frame carrying the payload (default: the robot's end effector)")
    true.add_argument("--payload-com", type=float, nargs=3, metavar=("X", "Y", "Z"),
                      help="payload centre of mass in its frame, m")
    true.add_argument("--armature", type=float, help="rotor armature of every joint, kg·m²")
    true.add_argument("--coulomb", type=float, help="Coulomb friction of every joint, N·m")
    true.add_argument("--viscous", type=float, help="viscous friction of every joint, N·m·s/rad")
    true.add_argument("--effect", action="append", default=[], metavar="KEY=VALUE",
                      help="a joint effect outside the rigid-body class (hybrid_felan.sim.joint_effects.JointEffects: "
                           "spring, spring_rest, cable, ripple, stribeck, position_friction, delay, flexibility, "
                           "motor_inertia, seed, ...; a number or a list per joint; repeatable), e.g. --effect spring=3")


def _read_config(path: Path | None) -> dict:
    if path is None:
        return {}
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    config = check_keys(read_json(path, "config file", expect=dict), _TOP_KEYS, "config")
    config["true_robot"] = check_keys(config.get("true_robot", {}), _TRUE_ROBOT_KEYS, "true_robot")
    if not isinstance(config.get("simulation", {}), dict):
        raise ConfigError("config 'simulation' must be a JSON object of the scenario's settings")
    return config


def true_robot_spec(cad: RobotModel, section: dict) -> TrueRobotSpec:
    """The TrueRobotSpec of ``cad`` from a ``true_robot`` config section (see the module docstring)."""
    section = check_keys(section, _TRUE_ROBOT_KEYS, "true_robot")
    payload = section.get("payload")
    if payload is not None and not payload.get("frame"):
        if cad.end_effector is None:
            raise ConfigError(f"{cad.name} has no end effector: give the payload's frame (--payload-frame)")
        section["payload"] = {**payload, "frame": cad.end_effector}
    return TrueRobotSpec.from_dict({**section, "robot": cad.name})


def perturbed_bodies(cad: RobotModel, tokens) -> tuple[str, ...]:
    """Joint names of the bodies that ``--perturb-only`` tokens (``chain:NAMES``, ``bodies:NAMES``) name, in
    the robot's order.

    Raises
    ------
    ConfigError
        Another kind of token, or an unknown chain or body (the valid ones listed).
    """
    from hybrid_felan.calibration import parse_free

    bodies: set[str] = set()
    for token in tokens:
        if token.partition(":")[0] not in ("chain", "bodies"):
            raise ConfigError(f"--perturb-only {token!r}: give chain:NAMES or bodies:NAMES (chains of {cad.name}: "
                              f"{', '.join(c.name for c in cad.all_chains)})")
        bodies.update(parse_free(cad, token, friction=False, offsets=False).bodies)
    return tuple(b for b in cad.body_names if b in bodies)


def describe_true_robot(true: TrueRobot) -> dict:
    """JSON-serialisable description of a true robot (parameters in Pinocchio's order, per body)."""
    return {
        "seed": int(true.seed),
        "bounds": true.bounds.to_dict(),
        "perturb_bodies": None if true.spec is None or true.spec.perturb_bodies is None
        else list(true.spec.perturb_bodies),
        "payload": None if true.payload is None else {
            "frame": true.payload.frame, "mass": true.payload.mass, "com": list(true.payload.com),
            "inertia": [list(row) for row in true.payload.inertia],
        },
        "armature": true.robot.armature.tolist(),
        "coulomb": np.asarray(true.coulomb).tolist(),
        "viscous": np.asarray(true.viscous).tolist(),
        "effects": None if true.spec is None or true.spec.effects is None else true.spec.effects.to_dict(),
        "joint_names": list(true.robot.joint_names),
        "body_names": list(true.robot.body_names),
        "parameters": true.true_parameters().tolist(),
        "cad_parameters": true.cad.inertial_parameters().tolist(),
        "total_mass": true.robot.total_mass,
        "cad_total_mass": true.cad.total_mass,
    }


def _check_flags(args: argparse.Namespace) -> None:
    """Refuse flag values no scenario can simulate, naming the flag (before any robot is loaded)."""
    def finite(x) -> bool:
        return x is not None and math.isfinite(x)

    checks = (
        ("samples", lambda x: x >= 1, "an integer >= 1"),
        ("duration", lambda x: finite(x) and x > 0, "finite and > 0 (s)"),
        ("dt", lambda x: finite(x) and x > 0, "finite and > 0 (s)"),
        ("trajectories", lambda x: x >= 1, "an integer >= 1"),
        ("seed", lambda x: x >= 0, "an integer >= 0"),
        ("robot_seed", lambda x: x >= 0, "an integer >= 0"),
        ("perturb", lambda x: finite(x) and 0 <= x < MAX_INERTIA_BOUND, "in [0, 1/3) (largest allowed: just below "
         "1/3, e.g. 0.33; it bounds the relative mass and inertia perturbation, and inertia bounds of 1/3 or more can "
         "give non-physical bodies; a config file's true_robot.bounds sets a mass bound up to < 1 apart)"),
        ("perturb_com", lambda x: finite(x) and x >= 0, "finite and >= 0 (m)"),
        ("payload_mass", lambda x: finite(x) and x > 0, "finite and > 0 (kg)"),
        ("payload_com", lambda x: all(finite(c) for c in x), "three finite coordinates (m)"),
        ("armature", lambda x: finite(x) and x >= 0, "finite and >= 0 (kg·m²)"),
        ("coulomb", lambda x: finite(x) and x >= 0, "finite and >= 0 (N·m)"),
        ("viscous", lambda x: finite(x) and x >= 0, "finite and >= 0 (N·m·s/rad)"),
    )
    for name, ok, what in checks:
        value = getattr(args, name)
        if value is not None and not ok(value):
            shown = " ".join(map(str, value)) if isinstance(value, (list, tuple)) else value
            raise ConfigError(f"--{name.replace('_', '-')} {shown}: must be {what}")


def _check_simulation_values(values: dict, where: str) -> None:
    """Refuse non-finite numbers and negative seeds among the scenario settings (file and ``--set``)."""
    for key, value in values.items():
        items = value if isinstance(value, (list, tuple)) else [value]
        for item in items:
            if isinstance(item, float) and not math.isfinite(item):
                raise ConfigError(f"{where} setting {key!r} must be finite, got {value!r}")
        if key == "seed" and isinstance(value, int) and value < 0:
            raise ConfigError(f"{where} setting 'seed' must be an integer >= 0, got {value!r}")


def _convertible(fields: list[str]) -> bool:
    """Whether --samples and --duration can be turned into each other for a config with these fields."""
    return ("n_samples" in fields and "dt" in fields) or (
        "duration" in fields and ({"dt", "record_every"} <= set(fields) or {"timestep", "decimation"} <= set(fields)))


def _samples_or_duration(config_class, values: dict, samples: int | None, duration: float | None) -> dict:
    """Apply --samples / --duration, converting one into the other where the scenario counts the other.

    Excitation counts samples (``duration / dt`` of them); the integrating simulators count time
    (``samples × dt × record_every``, or ``× timestep × decimation`` for MuJoCo).
    """
    fields = [f.name for f in dataclasses.fields(config_class)]
    if not _convertible(fields) or (samples is None and duration is None):
        return values
    if samples is not None and duration is not None:
        raise ConfigError("give --samples or --duration, not both")
    values = dict(values)
    defaults = config_class()
    if "n_samples" in fields:
        if samples is not None:
            values["n_samples"] = samples
        else:
            dt = values.get("dt", defaults.dt)
            if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
                raise ConfigError(f"{config_class.__name__}.dt must be finite and > 0 (s), got {dt!r}")
            n = int(round(duration / dt))
            if n < 2:
                raise ConfigError(f"--duration {duration:g} s at dt {dt:g} s gives {n} sample(s); this scenario "
                                  "needs at least 2 (a longer --duration or a smaller --dt)")
            values["n_samples"] = n
        return values
    if duration is not None:
        values["duration"] = duration
        return values
    if "record_every" in fields:
        period = values.get("dt", defaults.dt) * values.get("record_every", defaults.record_every)
    else:
        period = values.get("timestep", defaults.timestep) * values.get("decimation", defaults.decimation)
    values["duration"] = samples * period
    return values


def run(args: argparse.Namespace) -> int:
    _check_flags(args)
    config = _read_config(args.config)
    robot_name = args.robot or config.get("robot")
    scenario_name = args.scenario or config.get("scenario")
    if robot_name is None:
        raise ConfigError(f"no robot: give --robot (one of {', '.join(RobotModel.available())})")
    if scenario_name is None:
        raise ConfigError(f"no scenario: give --scenario (one of {', '.join(scenario_names())})")
    out = args.out if args.out.suffix == ".npz" else args.out.with_suffix(".npz")
    if out.exists() and not args.force:
        raise ConfigError(f"{out} exists: choose another --out or pass --force to overwrite it")
    scenario = get_scenario(scenario_name)
    cad = RobotModel.from_name(robot_name)
    if scenario.floating_base is not None and scenario.floating_base != cad.floating_base:
        kind = "a floating" if scenario.floating_base else "a fixed"
        raise ConfigError(f"scenario {scenario_name!r} needs {kind}-base robot; {robot_name!r} is not one")

    # scenario settings: file, then flags
    sim_values = dict(config.get("simulation", {}))
    fields = [f.name for f in dataclasses.fields(scenario.config_class)]
    for flag, field in _FLAG_FIELDS.items():
        value = getattr(args, flag)
        if value is None or (flag in ("samples", "duration") and _convertible(fields)):
            continue
        if field not in fields:
            raise ConfigError(
                f"--{flag} does not apply to scenario {scenario_name!r} (no setting {field!r}); "
                f"its settings: {', '.join(fields)}"
            )
        sim_values[field] = value
    sim_values.update(parse_assignments(args.set))
    _check_simulation_values(sim_values, f"scenario {scenario_name!r}")
    sim_values = _samples_or_duration(scenario.config_class, sim_values, args.samples, args.duration)
    sim_config = scenario.config_class.from_dict(sim_values)

    # true robot: file, then flags
    true_spec = dict(config.get("true_robot", {}))
    if args.robot_seed is not None:
        true_spec["seed"] = args.robot_seed
    elif "seed" not in true_spec and args.seed is not None:
        true_spec["seed"] = args.seed
    bounds = dict(true_spec.get("bounds") or {})
    if args.perturb is not None:
        bounds.update(mass=args.perturb, inertia=args.perturb)
    if args.perturb_com is not None:
        bounds["com"] = args.perturb_com
    true_spec["bounds"] = bounds
    if args.payload_mass is not None or args.payload_frame is not None or args.payload_com is not None:
        payload = dict(true_spec.get("payload") or {})
        for key, value in (("mass", args.payload_mass), ("frame", args.payload_frame), ("com", args.payload_com)):
            if value is not None:
                payload[key] = value
        true_spec["payload"] = payload
    for key in ("armature", "coulomb", "viscous"):
        if getattr(args, key) is not None:
            true_spec[key] = getattr(args, key)
    if args.perturb_only:
        true_spec["perturb_bodies"] = list(perturbed_bodies(cad, args.perturb_only))
    if args.effect:
        true_spec["effects"] = {**(true_spec.get("effects") or {}), **parse_assignments(args.effect, flag="--effect")}
    spec = true_robot_spec(cad, true_spec)
    true = spec.build(cad)

    dataset = scenario.simulate(true, sim_config, progress=not args.no_progress)
    to_dict = getattr(sim_config, "to_dict", None)
    metadata = dict(dataset.metadata)
    metadata[FINGERPRINT_KEY] = true.robot.fingerprint()
    metadata["simulate"] = {
        "robot": robot_name,
        "scenario": scenario_name,
        "simulation": to_dict() if to_dict else dataclasses.asdict(sim_config),
        "true_robot": describe_true_robot(true),
        "config_file": None if args.config is None else str(args.config),
    }
    dataset = dataclasses.replace(dataset, metadata=to_jsonable(metadata))
    path = dataset.save(out)
    print(f"wrote {len(dataset)} samples ({len(dataset.trajectories)} trajectories) of {robot_name!r}, "
          f"scenario {scenario_name!r}, to {path}", file=sys.stdout)
    return 0
