"""``hybrid-felan encode-can``: a data set as the CAN log a real robot would send, with its truth beside it.

The robot is the data set's (``RobotModel.from_name``); the mapping is ``--mapping`` or the robot's default one
(a bus per chain, the IMU on its own bus). The settings (:class:`CanEncodingSettings`) start from the realistic
defaults, or from ``--noiseless``; ``--set KEY=VALUE`` and ``--seed`` override them. Beside ``LOG`` go
``<stem>.truth.npz`` (the data set, its metadata extended by the settings and the log's time origin) and
``<stem>.mapping.json`` (the mapping used).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hybrid_felan.data import TrajectoryDataset
from hybrid_felan.errors import ConfigError
from hybrid_felan.estimators.canbus import CanMapping, default_mapping
from hybrid_felan.estimators.canbus.codec import CanCodec
from hybrid_felan.estimators.canbus.encoder import (
    CanEncodingSettings, check_log_origin, encode_dataset, truth_paths, write_truth,
)
from hybrid_felan.estimators.canbus.logs import LOG_SUFFIXES, write_log
from hybrid_felan.robots import RobotModel
from hybrid_felan.tools.arguments import parse_assignments

HELP = "Encode a data set as the CAN log (.log, .asc, .blf) a real robot would send, with its truth beside it."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, required=True, help="data set (.npz) of one trajectory")
    parser.add_argument("--out", type=Path, required=True, help=f"CAN log to write ({', '.join(LOG_SUFFIXES)})")
    parser.add_argument("--mapping", type=Path, help="CAN mapping JSON (default: the robot's default mapping)")
    parser.add_argument("--noiseless", action="store_true",
                        help="no sensor noise, bias, jitter or frame drops (the DBC's quantisation stays)")
    parser.add_argument("--seed", type=int, help="seed of every noise, bias and jitter draw")
    parser.add_argument("--trajectory", type=int, help="encode this trajectory of a multi-trajectory data set")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="any encoding setting (" + ", ".join(CanEncodingSettings.field_names())
                             + "); VALUE is parsed as JSON when it can be (repeatable)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing log, truth and mapping")


def _settings(args: argparse.Namespace) -> CanEncodingSettings:
    values = (CanEncodingSettings.noiseless() if args.noiseless else CanEncodingSettings()).to_dict()
    values.update(parse_assignments(args.set))
    if args.seed is not None:
        values["seed"] = args.seed
    return CanEncodingSettings.from_dict(values, where="encoding settings (--set)")


def run(args: argparse.Namespace) -> int:
    out: Path = args.out
    if out.suffix.lower() not in LOG_SUFFIXES:
        raise ConfigError(f"--out {out}: unsupported log format {out.suffix!r}; supported: {', '.join(LOG_SUFFIXES)}")
    truth, mapping_out = truth_paths(out)
    given_mapping = (args.mapping is not None and mapping_out.exists()
                     and args.mapping.resolve() == mapping_out.resolve())
    existing = [p for p in (out, truth, *(() if given_mapping else (mapping_out,))) if p.exists()]
    if existing and not args.force:
        raise ConfigError(f"{', '.join(map(str, existing))} exist{'s' if len(existing) == 1 else ''}: choose "
                          "another --out or pass --force to overwrite")
    settings = _settings(args)
    check_log_origin(out, settings)
    data = TrajectoryDataset.load(args.data)
    if args.trajectory is not None:
        if args.trajectory not in set(data.trajectories.tolist()):
            raise ConfigError(f"--trajectory {args.trajectory}: {args.data} has trajectories "
                              f"{data.trajectories.tolist()}")
        data = data.select(data.trajectory == args.trajectory)
    robot = RobotModel.from_name(data.robot)
    mapping = CanMapping.read(args.mapping) if args.mapping is not None else default_mapping(robot)
    codec = CanCodec(mapping, robot)
    messages = encode_dataset(data, codec, settings, robot=robot)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_log(out, messages, mapping.buses)
    write_truth(out, data, settings, mapping)
    span = messages[-1].timestamp - messages[0].timestamp if messages else 0.0
    print(f"wrote {len(messages)} frames on {len(mapping.buses)} buses ({', '.join(mapping.buses)}), {span:.3f} s "
          f"of {robot.name!r} from {args.data}, to {out} (truth {truth.name}, mapping {mapping_out.name})",
          file=sys.stdout)
    return 0
