"""``hybrid-felan import``: real data into a validated data set (``.npz``) that ``calibrate``, ``split`` and
``score`` read.

Three sources (one of):

- ``--csv FILE --robot R --map q=COL1,...`` (``--map v=``, ``a=``, ``tau=``; ranges ``q=q1..q7``): columns by header
  name, in the robot's joint order (``hybrid-felan info R``); ``q`` and ``tau`` required;
- ``--gaz2019 FOLDER``: the real Panda log of Gaz et al. 2019 (``load_panda_gaz2019``; robot ``panda``);
- ``--candump RUN.log [--mapping M.json]``: a CAN log of ``encode-can`` / ``simulate-can`` read tick by tick
  (``--tick``, default 1 ms) through the mapping and the shipped DBC, as ``estimate`` reads it: the joint side
  (q, q̇, τ); on a floating base the base orientation and angular velocity from the IMU on the base, while the
  base position and linear velocity, which no frame carries, are zeros (a warning says so; the metadata list
  them under ``imported.unmeasured``). The mapping defaults to ``<log stem>.mapping.json`` beside the log, else
  the robot's default mapping.

Every source is resampled onto a uniform grid (``--dt``, default the median spacing), its velocity filtered by a
zero-phase Butterworth (``--cutoff-hz``, ``--filter-order``; the velocity is the central difference of ``q`` when
not given) and its acceleration the central difference of that filtered velocity unless given
(:func:`hybrid_felan.data.loaders.resample_and_differentiate`). The data set's metadata name the source, the
column mapping, the processing and the robot's kinematic fingerprint.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import warnings
from pathlib import Path

import numpy as np

from hybrid_felan.errors import ConfigError, DatasetError
from hybrid_felan.io import check_output

HELP = "Import real data (CSV with a column map, the Gaz 2019 Panda folder, a candump CAN log) as a data set (.npz)."

__all__ = ["HELP", "add_arguments", "run", "write_dataset", "read_candump"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_argument_group("source (one of)")
    src.add_argument("--csv", type=Path, help="CSV file with a header row")
    src.add_argument("--gaz2019", type=Path, help="the Gaz et al. 2019 Panda folder (exciting_traj_*.txt)")
    src.add_argument("--candump", type=Path, help="CAN log (.log candump, .asc, .blf)")
    parser.add_argument("--robot", help="catalogue robot or URDF (required with --csv; panda with --gaz2019; "
                                        "default the mapping's robot with --candump)")
    parser.add_argument("--floating-base", action="store_true", help="with a URDF path: add a free flyer")
    parser.add_argument("--map", action="append", default=[], metavar="QUANTITY=COLS",
                        help="CSV columns of q, v, a or tau: q=COL1,...,COLn or q=q1..q7 (repeatable)")
    parser.add_argument("--time-column", default="t", help="CSV time column, s (default t)")
    parser.add_argument("--mapping", type=Path, help="CAN mapping JSON (default <log stem>.mapping.json beside "
                                                     "the log, else the robot's default mapping)")
    parser.add_argument("--tick", type=float, default=0.001, help="candump: sampling period of the stream, s "
                                                                  "(default 0.001)")
    parser.add_argument("--dt", type=float, default=None, help="uniform grid period, s (default: the median "
                                                               "spacing; 0.001 for --gaz2019)")
    parser.add_argument("--cutoff-hz", type=float, default=5.0, help="velocity low-pass cutoff, Hz (default 5)")
    parser.add_argument("--filter-order", type=int, default=4, help="Butterworth order (default 4; applied "
                                                                    "forwards and backwards)")
    parser.add_argument("--out", type=Path, required=True, help="data set to write (.npz)")
    parser.add_argument("--force", action="store_true", help="replace an existing output file")


def write_dataset(dataset, path: Path) -> Path:
    """Save a data set atomically (temporary file, fsync, rename): a failed write leaves the previous file."""
    return dataset.save(Path(path))


def read_candump(log: Path, robot, mapping, *, tick: float):
    """``(t, q, v, tau, extras, unmeasured)`` of a robot from a CAN log, one sample per tick from the first tick
    at which every joint (and the IMU, on a floating base) has reported (:class:`StreamAssembler` fed by
    :func:`replay`, as ``estimate`` reads it).

    On a floating base the log carries the joints and the IMU only: the base orientation is the IMU's
    quaternion and the base angular velocity its gyro (both moved from the IMU frame to the base frame); the
    base position and linear velocity are not measured and are zeros (listed in ``unmeasured``); the IMU's
    specific force goes to ``extras["imu_acc"]`` (m/s², IMU frame).

    Returns
    -------
    t : (N,) s (log clock); q : (N, nq); v : (N, nv); tau : (N, nv) N·m (zero on base rows); extras : dict;
    unmeasured : list of str

    Raises
    ------
    DatasetError
        A robot with multi-coordinate joints; a floating base whose mapping has no IMU on the base body; a log
        in which some channel never reports, or goes stale after the start (the joints and the tick named).
    """
    from hybrid_felan.estimators.canbus.assembler import StreamAssembler, StreamLimits
    from hybrid_felan.estimators.canbus.codec import CanCodec
    from hybrid_felan.estimators.canbus.logs import read_log, replay

    base = 7 if robot.floating_base else 0
    if robot.nq - base != robot.nv - (6 if robot.floating_base else 0):
        raise DatasetError(f"CAN log {log}: robot {robot.name!r} has joints of several coordinates (continuous "
                           "joints): not supported")
    rot = None
    if robot.floating_base:
        frame = None if mapping.imu is None else robot.model.frames[robot.frame_id(mapping.imu.frame)]
        if frame is None or frame.parentJoint != 1:
            raise DatasetError(f"CAN log {log}: robot {robot.name!r} has a floating base; its orientation comes "
                               "from an IMU on the base body, and the mapping has "
                               + ("no IMU" if frame is None else f"its IMU on {mapping.imu.frame!r}, not on the base"))
        rot = np.asarray(frame.placement.rotation)  # IMU frame in the base frame
    codec = CanCodec(mapping, robot)
    assembler = StreamAssembler(codec, limits=StreamLimits(joint_period=tick, imu_period=tick))
    rows, started = [], False
    for s in replay(read_log(log, mapping.buses), assembler, tick=tick):
        fresh = not s.stale.any() and np.isfinite(s.q).all()
        if rot is not None:
            fresh = fresh and not s.imu_stale and np.isfinite(s.quat).all() and np.isfinite(s.gyro).all()
        if not started and not fresh:
            continue
        if not fresh:  # a channel went quiet: the data set would hide the gap
            names = [robot.joint_names[i] for i in np.flatnonzero(s.stale | ~np.isfinite(s.q))]
            names += ["the IMU"] if rot is not None and s.imu_stale else []
            raise DatasetError(f"CAN log {log}: {', '.join(names)} stale at t = {s.t:.6f} s (no frame for more "
                               f"than {assembler.limits.joint_stale} s): the log has a gap")
        started = True
        rows.append((s.t, s.q, s.v, s.tau, s.quat, s.gyro, s.acc))
    if not rows:
        silent = [robot.joint_names[i] for i in np.flatnonzero(~np.isfinite(assembler.sample(np.inf).q))]
        raise DatasetError(f"CAN log {log}: no tick at which every joint{' and the IMU' if rot is not None else ''} "
                           "has reported" + (f" (never heard: {', '.join(silent)})" if silent else "")
                           + f"; {assembler.stats.frames} frames, {assembler.stats.used} usable")
    t = np.array([r[0] for r in rows])
    q, v, tau, quat, gyro, acc = (np.stack([r[k] for r in rows]) for k in range(1, 7))
    if rot is None:
        return t, q, v, tau, {}, []
    n = t.shape[0]
    from scipy.spatial.transform import Rotation

    # R_base = R_imu · R_ifᵀ; scipy's quaternions are [x, y, z, w], Pinocchio's too (the stream's are [w, x, y, z])
    r_base = Rotation.from_quat(quat[:, [1, 2, 3, 0]]) * Rotation.from_matrix(rot).inv()
    xyzw = r_base.as_quat()
    xyzw *= np.where(xyzw[:, 3:] < 0, -1.0, 1.0)
    q_full = np.concatenate([np.zeros((n, 3)), xyzw, q], axis=1)
    v_full = np.concatenate([np.zeros((n, 3)), gyro @ rot.T, v], axis=1)
    tau_full = np.concatenate([np.zeros((n, 6)), tau], axis=1)
    unmeasured = ["base position (zeros)", "base linear velocity (zeros)"]
    return t, q_full, v_full, tau_full, {"imu_acc": acc}, unmeasured


def run(args: argparse.Namespace) -> int:
    from hybrid_felan.data.importers import dataset_from_log, import_csv, parse_column_map
    from hybrid_felan.tools.commands.info import load_robot

    sources = [(flag, p) for flag, p in (("--csv", args.csv), ("--gaz2019", args.gaz2019),
                                          ("--candump", args.candump)) if p is not None]
    if len(sources) != 1:
        raise ConfigError("give one source: --csv FILE, --gaz2019 FOLDER or --candump LOG"
                          + (f" (got {', '.join(f for f, _ in sources)})" if sources else ""))
    flag, src = sources[0]
    if args.map and flag != "--csv":
        raise ConfigError("--map belongs to --csv")
    if args.mapping is not None and flag != "--candump":
        raise ConfigError("--mapping belongs to --candump")
    if args.out.suffix != ".npz":
        raise ConfigError(f"--out {args.out}: a data set is written as .npz")
    mapping_path = args.mapping
    if flag == "--candump" and mapping_path is None:
        side = src.with_name(src.stem + ".mapping.json")
        mapping_path = side if side.is_file() else None
    robot_file = args.robot if args.robot and Path(args.robot).is_file() else None
    out = check_output(args.out, force=args.force, what="data set", inputs=(src, mapping_path, robot_file))
    if not src.exists():
        raise DatasetError(f"{flag} {src} does not exist")

    if flag == "--csv":
        if args.robot is None:
            raise ConfigError("--csv needs --robot (catalogue name or URDF)")
        if not args.map:
            raise ConfigError("--csv needs the column map: --map q=COL1,...  --map tau=COL1,...")
        robot = load_robot(args.robot, args.floating_base)
        data = import_csv(src, robot, parse_column_map(args.map), time_column=args.time_column, dt=args.dt,
                          cutoff_hz=args.cutoff_hz, filter_order=args.filter_order)
    elif flag == "--gaz2019":
        from hybrid_felan.data import load_panda_gaz2019
        from hybrid_felan.robots import RobotModel
        from hybrid_felan.robots.source import FINGERPRINT_KEY

        if args.robot not in (None, "panda"):
            raise ConfigError(f"--gaz2019 is the Franka Emika Panda's log: --robot must be panda, got {args.robot!r}")
        robot = RobotModel.from_name("panda")
        data = load_panda_gaz2019(src, dt=1e-3 if args.dt is None else args.dt, cutoff_hz=args.cutoff_hz,
                                  filter_order=args.filter_order)
        data = dataclasses.replace(data, metadata={**data.metadata, FINGERPRINT_KEY: robot.fingerprint(),
                                                   "imported": {"format": "gaz2019", "folder": str(src)}})
    else:
        from hybrid_felan.estimators.canbus import CanMapping, default_mapping
        from hybrid_felan.robots import RobotModel

        if not (np.isfinite(args.tick) and args.tick > 0):
            raise ConfigError(f"--tick must be > 0 s, got {args.tick}")
        mapping = CanMapping.read(mapping_path) if mapping_path is not None else None
        name = args.robot or (mapping.robot if mapping else None)
        if name is None:
            raise ConfigError("--candump needs --robot or a mapping file (--mapping, or <log stem>.mapping.json)")
        robot = load_robot(name, args.floating_base)
        if mapping is not None and mapping.robot != robot.name:
            raise ConfigError(f"the CAN mapping {mapping_path} is of robot {mapping.robot!r}, not {robot.name!r}")
        mapping = mapping or default_mapping(robot)
        t, q, v, tau, extras, unmeasured = read_candump(src, robot, mapping, tick=args.tick)
        source = {"format": "candump", "file": str(src), "mapping": None if mapping_path is None else str(mapping_path),
                  "tick": args.tick, "log_time_origin": float(t[0]), "unmeasured": unmeasured}
        data = dataset_from_log(robot, t - t[0], q, tau, v=v, dt=args.dt, cutoff_hz=args.cutoff_hz,
                                filter_order=args.filter_order, where=f"CAN log {src}", source=source,
                                extras=extras)
        if unmeasured:
            warnings.warn(f"{src}: the log does not carry the {' or the '.join(u.split(' (')[0] for u in unmeasured)} "
                          "(set to zero: the base rows of this data set are not a measurement; the joints and "
                          "the base orientation are)", stacklevel=1)
    write_dataset(data, out)
    span = float(data.t[-1] - data.t[0])
    print(f"wrote {len(data)} samples ({span:.3f} s at dt = {data.metadata.get('dt')} s) of {data.robot!r} from "
          f"{src} to {out}", file=sys.stdout)
    return 0
