"""``hybrid-felan estimate``: contact forces from a robot's CAN traffic (a log, or live buses), tick by tick.

The robot's CAN layout is the mapping file (``--mapping``; by default ``<log stem>.mapping.json`` beside the log,
else the robot's default mapping). The dynamics model is the CAD model (``--model cad``, the default), a saved
NumPy evaluator (``FILE.npz``: torch-free), a saved model folder (exported to its evaluator), or ``true``: the
true robot rebuilt from the truth file (a simulation's oracle). The output folder gets, per estimator,
``<name>.npz`` and ``<name>.csv`` (forces in N, world frame, at each foot's contact point; covariances; contact
states; filter health), ``stream.json`` (frame statistics), ``config.json`` (everything that made the run) and,
with a truth file (``--truth``, by default ``<log stem>.truth.npz`` beside the log), ``scores.json``,
``scores.md`` and one PNG per foot of estimate against truth.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from hybrid_felan.config import read_json, to_jsonable
from hybrid_felan.conventions import GRAVITY
from hybrid_felan.errors import ConfigError, DatasetError
from hybrid_felan.estimators.canbus import CanMapping, default_mapping
from hybrid_felan.estimators.canbus.assembler import StreamAssembler, StreamLimits
from hybrid_felan.estimators.canbus.codec import CanCodec
from hybrid_felan.estimators.canbus.logs import read_log, replay
from hybrid_felan.estimators.ekf import ContactEKF, ContactEKFSettings
from hybrid_felan.estimators.online import EstimateRecord, ForceScore, run_estimator, score, true_contact_set
from hybrid_felan.io import check_output, staged_folder
from hybrid_felan.robots import RobotModel
from hybrid_felan.tools.arguments import parse_assignments

HELP = "Estimate contact forces from CAN traffic (log or live bus) with the EKF and its baselines; score against a truth."

ESTIMATORS = ("ekf", "momentum", "quasi_static")

__all__ = ["HELP", "add_arguments", "run", "ESTIMATORS", "side_file", "load_dynamics", "build_estimator",
           "truth_origin", "true_weight", "score_table"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_argument_group("source (one of)")
    src.add_argument("--log", type=Path, help="CAN log (.log candump, .asc, .blf)")
    src.add_argument("--interface", help="live: python-can interface (e.g. socketcan, virtual); one bus per mapping bus")
    src.add_argument("--channel", action="append", default=[], metavar="BUS=CHANNEL",
                     help="live: the interface channel of a mapping bus (default: the bus name; repeatable)")
    src.add_argument("--duration", type=float, help="live: stop after this many seconds of frames")
    parser.add_argument("--mapping", type=Path, help="CAN mapping JSON (default: <log stem>.mapping.json, else the "
                                                      "robot's default mapping)")
    parser.add_argument("--robot", help="catalogue robot (default: the mapping's robot)")
    parser.add_argument("--model", default="cad", help="dynamics: cad (default), true (the truth file's true robot), "
                                                       "an evaluator FILE.npz or a saved model folder")
    parser.add_argument("--truth", type=Path, help="truth data set to score against (default: <log stem>.truth.npz "
                                                   "when it exists)")
    parser.add_argument("--estimators", default="ekf",
                        help=f"comma-separated, of {', '.join(ESTIMATORS)} (quasi_static needs a truth: it uses the "
                             "true contact set)")
    parser.add_argument("--config", type=Path, help="JSON of ContactEKFSettings keys (the EKF's noises, thresholds)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="one ContactEKFSettings key (repeatable; overrides --config)")
    parser.add_argument("--wrench-frame", help="give the EKF a 6-D wrench state at this frame (ee: the robot's "
                                               "end effector), e.g. a load held by an arm")
    parser.add_argument("--tick", type=float, default=0.001, help="control period, s (default 0.001)")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--force", action="store_true", help="replace an existing output folder")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def side_file(log: Path | None, suffix: str) -> Path | None:
    """``<log stem><suffix>`` beside the log, when the log and that file exist."""
    if log is None:
        return None
    path = log.with_name(log.stem + suffix)
    return path if path.is_file() else None


def _settings(args, tick: float) -> ContactEKFSettings:
    values = {} if args.config is None else read_json(args.config, "EKF settings", expect=dict)
    values.update(parse_assignments(args.set))
    values.setdefault("dt", tick)
    return ContactEKFSettings.from_dict(values, where="EKF settings")


def load_dynamics(spec: str, robot: RobotModel, truth):
    """The dynamics model named by ``--model`` (see the module docstring)."""
    if spec == "cad":
        return robot
    if spec == "true":
        if truth is None:
            raise ConfigError("--model true needs a truth file (--truth, or <log stem>.truth.npz beside the log)")
        from hybrid_felan.sim.true_robot import true_robot_from_dataset
        return true_robot_from_dataset(truth).robot
    path = Path(spec)
    if not path.exists():
        raise ConfigError(f"--model {spec!r}: not cad, true, an evaluator file or a model folder")
    if path.is_file():
        from hybrid_felan.models.export import load_evaluator
        model = load_evaluator(path)
    else:
        from hybrid_felan.models import load  # a model folder: torch is imported to export it
        fitted = load(path)
        model = fitted.export(robot.name) if hasattr(fitted, "export") else fitted
    if (model.nq, model.nv) != (robot.nq, robot.nv):
        raise ConfigError(f"--model {spec}: nq={model.nq}, nv={model.nv}, but {robot.name} has nq={robot.nq}, "
                          f"nv={robot.nv}")
    return model


def build_estimator(name: str, dynamics, robot: RobotModel, imu_frame: str, settings: ContactEKFSettings, *,
                    wrench_frame: str | None = None):
    """One estimator by name, on the same dynamics and contact model (the EKF with an optional wrench frame)."""
    if name == "ekf":
        return ContactEKF(dynamics, robot, imu_frame=imu_frame, settings=settings, wrench_frame=wrench_frame)
    from hybrid_felan.estimators.baselines import MomentumObserver, MomentumObserverSettings, QuasiStaticInversion
    if name == "momentum":
        return MomentumObserver(dynamics, robot, imu_frame=imu_frame,
                                settings=MomentumObserverSettings(dt=settings.dt))
    if name == "quasi_static":
        return QuasiStaticInversion(dynamics, robot, imu_frame=imu_frame)
    raise ConfigError(f"unknown estimator {name!r}; valid estimators: {', '.join(ESTIMATORS)}")


def truth_origin(truth, mapping: CanMapping) -> tuple[float, float]:
    """(log time of the truth's t = 0, latency of its frames), from the ``can_encoding`` metadata that
    ``encode-can`` writes: the latency bounds when the last frame of a sample is on the bus (its bus's phase,
    the frames queued before it, four jitter σ), so that the tick at ``t_k + latency`` holds sample ``k``."""
    from hybrid_felan.estimators.canbus.encoder import CanEncodingSettings, frame_duration

    meta = (truth.metadata or {}).get("can_encoding")
    if not isinstance(meta, dict) or "time_origin" not in meta:
        raise DatasetError("the truth file has no 'can_encoding' metadata (time_origin): it was not written by "
                           "encode-can / simulate-can")
    settings = CanEncodingSettings.from_dict(meta["settings"], where="the truth's can_encoding settings")
    per_bus = {bus: 0.0 for bus in mapping.buses}
    for ch in mapping.joints:
        per_bus[ch.bus] += float(frame_duration([6], settings.bitrate)[0])
    if mapping.imu is not None:
        per_bus[mapping.imu.bus] += float(np.sum(frame_duration([6, 6, 8], settings.bitrate)))
    latency = max(settings.phase(bus) + busy for bus, busy in per_bus.items()) + 4 * settings.jitter
    return float(meta["time_origin"]), latency

def true_weight(truth, robot: RobotModel) -> float:
    """The weight (N) the scores divide by: the true robot's (payload included) when the truth carries its spec,
    else the model robot's."""
    if truth is not None and "true_robot_spec" in (truth.metadata or {}):
        from hybrid_felan.sim.true_robot import true_robot_from_dataset
        return true_robot_from_dataset(truth).robot.total_mass * float(np.linalg.norm(GRAVITY))
    return robot.total_mass * float(np.linalg.norm(GRAVITY))


def _names(text: str, has_truth: bool) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ConfigError("--estimators is empty")
    bad = [n for n in names if n not in ESTIMATORS]
    if bad:
        raise ConfigError(f"unknown estimators {bad}; valid estimators: {', '.join(ESTIMATORS)}")
    if "quasi_static" in names and not has_truth:
        raise ConfigError("the quasi_static estimator needs the true contact set: give a truth file (--truth)")
    return list(dict.fromkeys(names))


def _samples(args, mapping: CanMapping, codec: CanCodec, tick: float, start: float | None):
    assembler = StreamAssembler(codec, limits=StreamLimits(joint_period=tick, imu_period=tick))
    if args.log is not None:
        return assembler, None, replay(read_log(args.log, mapping.buses), assembler, tick=tick, start=start)
    from hybrid_felan.estimators.canbus.live import LiveSource, open_buses
    channels = {}
    for item in args.channel:
        if "=" not in item:
            raise ConfigError(f"--channel expects BUS=CHANNEL, got {item!r}")
        bus, channel = item.split("=", 1)
        if bus not in mapping.buses:
            raise ConfigError(f"--channel {item!r}: {bus!r} is not a bus of the mapping ({', '.join(mapping.buses)})")
        channels[bus] = channel
    buses = open_buses(mapping.buses, args.interface, channels=channels)
    assembler.channel_names = {channels.get(b, b): b for b in mapping.buses}
    return assembler, buses, LiveSource(buses, assembler, tick=tick, duration=args.duration)


def _plot(records: list[EstimateRecord], truth, origin: float, folder: Path) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    frames = records[0].frames
    for k, frame in enumerate(frames):
        fig, axes = plt.subplots(3, 1, sharex=True, figsize=(9, 7))
        f_true = truth.contact_forces[frame]
        for j, axis in enumerate("xyz"):
            ax = axes[j]
            ax.plot(truth.t + origin, f_true[:, j], color="black", lw=1.2, label="truth (MuJoCo)")
            for rec in records:
                ax.plot(rec.t, rec.forces[:, k, j], lw=0.9, label=rec.estimator)
                if rec.force_cov is not None and j == 2:
                    std = np.sqrt(rec.force_cov[:, k, j, j])
                    ax.fill_between(rec.t, rec.forces[:, k, j] - 2 * std, rec.forces[:, k, j] + 2 * std,
                                    alpha=0.2, lw=0, label=f"{rec.estimator} ±2σ")
            ax.set_ylabel(f"f{axis} [N]")
            ax.grid(alpha=0.3)
        axes[0].set_title(f"{frame}: contact force, world frame")
        axes[0].legend(loc="upper right", fontsize=8, ncol=2)
        axes[-1].set_xlabel("time [s] (log clock)")
        fig.tight_layout()
        path = folder / f"forces_{frame}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def score_table(scores: list[ForceScore]) -> str:
    """Markdown table of per-foot force RMSE (N and % of weight) and contact accuracy."""
    frames = scores[0].frames
    lines = ["| estimator | " + " | ".join(f"{f} RMSE [N] (% weight)" for f in frames)
             + " | all feet RMSE [N] | contact accuracy [%] |",
             "|---|" + "---|" * (len(frames) + 2)]
    for s in scores:
        cells = [f"{r:.2f} ({p:.2f} %)" for r, p in zip(s.rmse, s.percent_weight)]
        lines.append(f"| {s.estimator} | " + " | ".join(cells) + f" | {s.rmse_all:.2f} | {100 * s.contact_accuracy:.2f} |")
    for s in scores:
        if s.wrench_force_rmse is not None:
            lines.append(f"\n{s.estimator}: end-effector force RMSE against the held load {s.wrench_force_rmse:.2f} N")
    lines.append("")
    lines.append(f"RMSE over the three axes of each foot's world force, on ticks whose true contact state is steady "
                 f"(±2 ticks), after a 50 ms warm-up; the robot's weight is {scores[0].weight:.1f} N.")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    if (args.log is None) == (args.interface is None):
        raise ConfigError("give one source: --log LOG or --interface IFACE (live)")
    if args.log is not None and not args.log.is_file():
        raise ConfigError(f"CAN log {args.log} does not exist")
    if not (np.isfinite(args.tick) and args.tick > 0):
        raise ConfigError(f"--tick must be > 0 s, got {args.tick}")
    mapping_path = args.mapping or side_file(args.log, ".mapping.json")
    truth_path = args.truth or side_file(args.log, ".truth.npz")
    model_path = None if args.model in ("cad", "true") else args.model
    out = check_output(args.out, force=args.force, folder=True, what="output folder",
                       inputs=(args.log, mapping_path, truth_path, args.config, model_path))
    truth = None
    if truth_path is not None:
        from hybrid_felan.data import TrajectoryDataset
        truth = TrajectoryDataset.load(truth_path)
    mapping = CanMapping.read(mapping_path) if mapping_path is not None else None
    robot_name = args.robot or (mapping.robot if mapping else None) or (truth.robot if truth else None)
    if robot_name is None:
        raise ConfigError("no robot: give --robot or a mapping file (--mapping)")
    robot = RobotModel.from_name(robot_name)
    mapping = mapping or default_mapping(robot)
    codec = CanCodec(mapping, robot)
    if mapping.imu is None:
        raise ConfigError(f"the CAN mapping of {robot.name} has no IMU: the contact estimators need one")
    names = _names(args.estimators, truth is not None)
    if args.interface is not None and len(names) > 1:
        raise ConfigError("a live bus runs one estimator at a time (the stream cannot be repeated): give one")
    settings = _settings(args, args.tick)
    dynamics = load_dynamics(args.model, robot, truth)
    wrench_frame = args.wrench_frame
    if wrench_frame == "ee":
        if robot.end_effector is None:
            raise ConfigError(f"--wrench-frame ee: {robot.name} has no end effector; name a frame")
        wrench_frame = robot.end_effector
    if wrench_frame is not None:
        robot.frame_id(wrench_frame)  # a RobotModelError naming the frame

    origin = latency = 0.0
    start = None
    if truth is not None:
        origin, latency = truth_origin(truth, mapping)
        truth.check_robot(robot)
        start = origin + float(truth.t[0]) + latency  # tick k holds truth sample k's frames
    contact_at = None if truth is None else true_contact_set(truth, origin=origin, latency=latency)
    from tqdm import tqdm
    with staged_folder(out, last=("config.json",)) as folder:
        records, stream = [], None
        for name in names:
            estimator = build_estimator(name, dynamics, robot, mapping.imu.frame, settings, wrench_frame=wrench_frame)
            assembler, buses, samples = _samples(args, mapping, codec, args.tick, start)
            bar = tqdm(desc=f"estimate {name}", unit=" ticks", disable=args.no_progress, file=sys.stderr)
            source = f"log {args.log}" if args.log else f"interface {args.interface}"
            try:
                record = run_estimator(samples, estimator, name=name, frames=tuple(robot.contact_frames),
                                       contact_at=contact_at if name == "quasi_static" else None,
                                       progress=lambda n: bar.update(1))
            except DatasetError as err:
                raise DatasetError(f"{source}: {err}") from err
            finally:
                bar.close()
                for bus in buses or ():
                    bus.shutdown()
            if latency:
                record.t = record.t - latency  # on the truth's clock: tick k is truth sample k
            record.save_npz(folder / f"{name}.npz")
            record.save_csv(folder / f"{name}.csv")
            records.append(record)
            if stream is None:
                stream = assembler.stats.to_dict()
        (folder / "stream.json").write_text(json.dumps(stream, indent=2))
        weight = true_weight(truth, robot)
        config = {"source": str(args.log) if args.log else {"interface": args.interface, "channels": args.channel},
                  "mapping": mapping.to_dict(), "robot": robot.name, "model": args.model,
                  "truth": None if truth_path is None else str(truth_path), "estimators": names,
                  "ekf_settings": settings.to_dict(), "wrench_frame": wrench_frame, "tick": args.tick, "tick_start": start,
                  "truth_latency": latency}
        (folder / "config.json").write_text(json.dumps(to_jsonable(config), indent=2))
        lines = [f"{len(records[0])} ticks of {robot.name} ({stream['frames']} frames, {stream['frames'] - stream['used']} "
                 f"unusable), model {args.model}"]
        if truth is not None:
            scores = [score(r, truth, weight=weight, origin=origin) for r in records]
            (folder / "scores.json").write_text(json.dumps([s.to_dict() for s in scores], indent=2))
            table = score_table(scores)
            (folder / "scores.md").write_text(table)
            _plot(records, truth, origin, folder)
            lines.append(table)
        for r in records:
            lines.append(f"{r.estimator}: median step {1e6 * np.median(r.step_time):.0f} µs")
    print("\n".join(lines + [f"wrote {out}"]))
    return 0
