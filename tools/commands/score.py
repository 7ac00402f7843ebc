"""``hybrid-felan score --calibration DIR/calibration.json --data TEST.npz``: a calibration on test data, beside CAD.

Per generalised-force row ``j`` the nMSE ``mean((τ_j − τ̂_j)²) / var(τ_j)`` (:func:`hybrid_felan.models.metrics.
nmse_per_joint`, the convention of ``evaluate`` and of the real-Panda benchmark) and the RMSE (N·m; N on base
rows) of the calibrated model (:meth:`CalibrationResult.predict`: rigid body, friction, offsets) and of CAD alone
(``RobotModel.rnea``); the mean nMSE over the actuated joints. The target is the data set's generalised force
(:func:`hybrid_felan.data.generalized_force_target`, what ``calibrate`` fitted: ``Sᵀτ + Σ J_cᵀ f_c`` on a
floating base), scored on the rows the calibration used that the test data also know. Writes a JSON (default
``DIR/scores_<data stem>.json``) and prints a table.

As ``train`` and ``evaluate`` do, a calibration that predicts worse than the mean torque (mean nMSE >= 1) gets a
warning on stderr and ``"worse_than_mean": true`` in the JSON; with ``--strict`` the exit code is then 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np

from hybrid_felan.errors import ConfigError, DatasetError

HELP = "Score a calibration on test data (per-joint nMSE and RMSE beside CAD); writes scores JSON."

__all__ = ["HELP", "add_arguments", "run", "row_names", "score_calibration"]

_BASE_ROWS = ("base_fx", "base_fy", "base_fz", "base_mx", "base_my", "base_mz")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--calibration", type=Path, required=True, help="calibration.json of `hybrid-felan calibrate`")
    parser.add_argument("--data", type=Path, required=True, help="test data set (.npz)")
    parser.add_argument("--robot", default=None, help="the CAD robot: catalogue name or URDF (default: the "
                                                      "calibration's catalogue robot)")
    parser.add_argument("--floating-base", action="store_true", help="with a URDF path: add a free flyer")
    parser.add_argument("--out", type=Path, default=None,
                        help="scores file (default: <calibration folder>/scores_<data stem>.json)")
    parser.add_argument("--force", action="store_true", help="replace an existing scores file")
    parser.add_argument("--strict", action="store_true",
                        help="exit with 2 when the calibration predicts worse than the mean (mean nMSE >= 1)")


def row_names(robot) -> list[str]:
    """A name per generalised-force row: the base wrench's components (floating base), then the joints."""
    act = robot.actuated_v_slice
    return [*_BASE_ROWS[:act.start], *robot.joint_names]


def score_calibration(result, robot, data) -> dict:
    """Per-row nMSE and RMSE of the calibration and of CAD on ``data``, on the rows both know.

    Parameters
    ----------
    result : CalibrationResult
    robot : RobotModel, the CAD model the calibration applies to
    data : TrajectoryDataset of ``robot``

    Returns
    -------
    dict
        ``rows`` (indices), ``row_names``, ``target_source``, ``n_samples``, and per model (``calibrated``,
        ``cad``): ``nmse_per_joint``, ``rmse_per_joint`` (N·m; N on base rows), ``nmse_mean`` (actuated rows).

    Raises
    ------
    DatasetError
        No row both used by the calibration and known in the test data; torques that do not vary on any scored
        actuated row (nMSE undefined).
    """
    from hybrid_felan.data import generalized_force_target
    from hybrid_felan.models.metrics import nmse_per_joint

    target = generalized_force_target(data, robot)
    used = set(result.rows_used) if result.rows_used else set(range(robot.nv))
    rows = np.array(sorted(used & set(target.known_indices.tolist())), dtype=int)
    if rows.size == 0:
        raise DatasetError(f"no row to score: the calibration used rows {sorted(used)}, the test data know rows "
                           f"{target.known_indices.tolist()} ({target.source})")
    if len(rows) < len(used):
        warnings.warn(f"the test data do not know rows {sorted(used - set(rows.tolist()))} that the calibration "
                      f"used ({target.source}): scoring rows {rows.tolist()} only", stacklevel=2)
    tau = target.values[:, rows]
    act = robot.actuated_v_slice
    actuated = (rows >= act.start) & (rows < act.stop)
    names = row_names(robot)
    out = {"rows": rows.tolist(), "row_names": [names[r] for r in rows], "target_source": target.source,
           "n_samples": len(data)}
    predictions = {"calibrated": result.predict(robot, data.q, data.v, data.a)[:, rows],
                   "cad": robot.rnea(data.q, data.v, data.a)[:, rows]}
    for name, pred in predictions.items():
        nmse = nmse_per_joint(tau, pred)
        rmse = np.sqrt(np.mean((tau - pred) ** 2, axis=0))
        mean_rows = nmse[actuated] if actuated.any() else nmse
        if not np.isfinite(mean_rows).any():
            raise DatasetError(f"the test data's generalised force does not vary on any scored row "
                               f"({', '.join(out['row_names'])}): the nMSE is undefined (motionless data?)")
        out[name] = {"nmse_per_joint": [None if not np.isfinite(x) else float(x) for x in nmse],
                     "rmse_per_joint": rmse.tolist(), "nmse_mean": float(np.nanmean(mean_rows))}
    return out


def _table(scores: dict) -> str:
    names = scores["row_names"]
    width = max(len("mean (joints)"), *(len(n) for n in names))
    cal, cad = scores["calibrated"], scores["cad"]

    def cell(x):
        return f"{'—':>10}" if x is None else f"{x:10.4g}"

    unit = "N·m" if all(not n.startswith("base_f") for n in names) else "N·m | N"
    lines = [f"  {'row':<{width}}  {'nMSE cal':>10}  {'nMSE CAD':>10}  {'RMSE cal':>10}  {'RMSE CAD':>10}  [{unit}]"]
    for k, n in enumerate(names):
        lines.append(f"  {n:<{width}}  {cell(cal['nmse_per_joint'][k])}  {cell(cad['nmse_per_joint'][k])}  "
                     f"{cal['rmse_per_joint'][k]:10.4g}  {cad['rmse_per_joint'][k]:10.4g}")
    lines.append(f"  {'mean (joints)':<{width}}  {cal['nmse_mean']:10.4g}  {cad['nmse_mean']:10.4g}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from hybrid_felan.calibration import CalibrationResult
    from hybrid_felan.config import read_json
    from hybrid_felan.data import TrajectoryDataset
    from hybrid_felan.io import atomic_write_text, check_output
    from hybrid_felan.robots.source import check_fingerprint
    from hybrid_felan.tools.commands.info import load_robot

    robot_file = args.robot if args.robot and Path(args.robot).is_file() else None
    out = args.out or args.calibration.parent / f"scores_{args.data.stem}.json"
    check_output(out, force=args.force, what="scores file", inputs=(args.calibration, args.data, robot_file))
    if not args.calibration.is_file():
        raise ConfigError(f"calibration result not found: {args.calibration}")
    raw = read_json(args.calibration, "calibration result", expect=dict)
    robot = load_robot(args.robot, args.floating_base) if args.robot else None
    try:
        result = CalibrationResult.load(args.calibration, robot=robot)
    except (KeyError, TypeError, ValueError) as err:
        if isinstance(err, ConfigError):
            raise
        raise ConfigError(f"{args.calibration} is not a readable calibration result: {err!r}") from err
    if result.cad is None:
        raise ConfigError(f"{args.calibration} is a calibration of {result.robot!r}, which is not a catalogue robot "
                          "(or not its bodies): give its URDF with --robot")
    robot = result.cad
    check_fingerprint(robot, raw.get("metadata", raw), f"calibration {args.calibration}")
    if not args.data.exists():
        raise DatasetError(f"data file {args.data} does not exist")
    data = TrajectoryDataset.load(args.data)
    if data.robot != result.robot:
        raise DatasetError(f"data set {args.data} is of robot {data.robot!r}; the calibration {args.calibration} "
                           f"is of {result.robot!r}")
    data.check_robot(robot)
    check_fingerprint(robot, data.metadata, f"data set {args.data}")
    scores = score_calibration(result, robot, data)
    worse = scores["calibrated"]["nmse_mean"] >= 1.0
    report = {"calibration": str(args.calibration), "data": str(args.data), "robot": robot.name,
              "certified": result.certificate.certified, **scores,
              "metric": "nMSE_j = mean((tau_j - tau_hat_j)^2) / var(tau_j) on the test data; mean over actuated "
                        "joints; RMSE in N·m (N on base force rows)",
              "worse_than_mean": bool(worse)}
    atomic_write_text(out, json.dumps(report, indent=2))
    print(f"{robot.name}: calibration {args.calibration} on {args.data.name} ({scores['n_samples']} samples); "
          f"target {scores['target_source']}")
    print(_table(scores))
    if not result.certificate.certified:
        print(f"  note: the calibration is UNCERTIFIED ({result.certificate.status})")
    print(f"  wrote {out}")
    if worse:
        print(f"hybrid-felan score: WARNING: the calibration predicts worse than the mean torque: mean nMSE "
              f"{scores['calibrated']['nmse_mean']:.3g} >= 1 on {args.data} (CAD alone: "
              f"{scores['cad']['nmse_mean']:.3g}); check the data, the robot and the freed parameters; "
              f"{out.name} says worse_than_mean", file=sys.stderr)
        if args.strict:
            return 2
    return 0
