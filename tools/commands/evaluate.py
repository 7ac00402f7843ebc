"""``hybrid-felan evaluate --model DIR --data test.npz``: score a trained model, write metrics JSON beside it.

Metrics (see :mod:`hybrid_felan.models.metrics`): per-joint nMSE ``mean((τ − τ̂)²) / var(τ)``, torque MSE,
the decomposition errors against the simulator's true terms (when the data carry them), per-chain mass errors
against the true robot (``--true``: a simulated data set, whose metadata describe its truth, or a
``TrueRobotSpec`` JSON file), the parameter count.

A score that says nothing is an error: when a headline metric cannot be computed (the nMSE of an actuated
joint whose torque does not vary over the test data, as on motionless data, or a prediction that is not
finite) the command names the metrics and the reason and exits 2 without writing (``--allow-not-computable``
writes them anyway, each as ``{"not_computable": REASON}``; the file is strict JSON, never ``null`` or
``Infinity`` for a number). A model that predicts worse than the mean torque (mean nMSE ≥ 1) gets a warning on
stderr and ``"worse_than_mean": true`` in the file, and with ``--strict`` the exit code 2 (as ``train``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from hybrid_felan.config import read_json
from hybrid_felan.errors import ConfigError, DatasetError
from hybrid_felan.io import atomic_write_text, check_output
from hybrid_felan.robots.source import check_fingerprint
from hybrid_felan.tools.commands.train import worse_than_mean_message

HELP = "Evaluate a trained model on a test data set; writes metrics JSON next to the model."

__all__ = ["HELP", "add_arguments", "run", "load_model", "load_true_robot", "model_files", "not_computable_summary"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, required=True,
                        help="output folder of `hybrid-felan train` (or a saved model folder with model.json)")
    parser.add_argument("--data", type=Path, required=True, help="test data set (.npz)")
    parser.add_argument("--true", "--true-robot", dest="true", type=Path, default=None,
                        help="the truth: a simulated data set (.npz) or a true-robot spec (.json)")
    parser.add_argument("--output", type=Path, default=None,
                        help="metrics file (default: DIR/metrics_<data name>.json)")
    parser.add_argument("--force", action="store_true", help="replace an existing metrics file")
    parser.add_argument("--allow-not-computable", "--allow-degenerate", dest="allow_not_computable",
                        action="store_true",
                        help="write the metrics (exit 0) even when some cannot be computed (motionless data: "
                             "var(τ) = 0); they are marked not computable with the reason")
    parser.add_argument("--strict", action="store_true",
                        help="exit with 2 when the model predicts worse than the mean (mean nMSE >= 1)")


def load_model(folder: Path):
    """The model saved in ``folder`` (a ``train`` output folder, whose ``model/`` it reads, or a saved model
    folder itself), by :func:`hybrid_felan.models.load`."""
    from hybrid_felan.models import load
    from hybrid_felan.models.persistence import MODEL_FILE

    folder = Path(folder)
    saved = folder / "model" if (folder / "model" / MODEL_FILE).is_file() else folder
    if not (saved / MODEL_FILE).is_file():
        raise ConfigError(f"{folder} holds no saved model (no {MODEL_FILE} in it or in {folder / 'model'})")
    return load(saved)


def model_files(folder: Path) -> list[Path]:
    """The files of the saved model that :func:`load_model` reads from ``folder`` (``model.json`` and its
    state files); empty when ``folder`` holds no saved model."""
    from hybrid_felan.models.persistence import MODEL_FILE

    folder = Path(folder)
    saved = folder / "model" if (folder / "model" / MODEL_FILE).is_file() else folder
    if not (saved / MODEL_FILE).is_file():
        return []
    return sorted(p for p in saved.iterdir() if p.is_file())


def load_true_robot(path: Path):
    """The TrueRobot of a simulated data set (.npz) or of a ``TrueRobotSpec`` JSON file."""
    from hybrid_felan.sim.true_robot import TrueRobotSpec, true_robot_from_dataset

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"true-robot file {path} does not exist")
    if path.suffix == ".npz":
        return true_robot_from_dataset(path)
    spec = read_json(path, "true-robot spec", expect=dict)
    return TrueRobotSpec.from_dict(spec, where=f"true-robot spec {path}").build()


def run(args: argparse.Namespace) -> int:
    from hybrid_felan.data import TrajectoryDataset
    from hybrid_felan.models.metrics import evaluate_model

    out = args.output or Path(args.model) / f"metrics_{args.data.stem}.json"
    check_output(out, force=args.force, what="metrics file", flag="--output",
                 inputs=(args.data, args.true, *model_files(args.model)))
    model = load_model(args.model)
    if not args.data.exists():
        raise DatasetError(f"data file {args.data} does not exist")
    data = TrajectoryDataset.load(args.data)
    names = [r.name for r in model.robots]
    if names and data.robot not in names:
        raise DatasetError(f"data set {args.data} is of robot {data.robot!r}; the model has robots {names}")
    for robot in (r for r in model.robots if r.name == data.robot):
        check_fingerprint(robot, data.metadata, f"data set {args.data}")
    true_robot = load_true_robot(args.true) if args.true else None
    if true_robot is not None and true_robot.robot.name != data.robot:
        raise DatasetError(f"--true {args.true} is the truth of robot {true_robot.robot.name!r}; the data set "
                           f"{args.data} is of robot {data.robot!r}")
    if true_robot is not None:
        check_fingerprint(true_robot.robot, data.metadata, f"data set {args.data} (against the truth {args.true})")
    report = evaluate_model(model, data, true_robot=true_robot)
    if report.degenerate and not args.allow_not_computable:
        raise DatasetError(f"cannot score the model on {args.data}: {not_computable_summary(report)}; nothing "
                           "written (--allow-not-computable writes the metrics anyway)")
    truth = None
    if true_robot is not None:
        truth = {"source": str(args.true), "spec": None if true_robot.spec is None else true_robot.spec.to_dict()}
    result = {"model": str(args.model), "family": model.family, "data": str(args.data), "true_robot": truth,
              **report.to_dict()}
    atomic_write_text(out, json.dumps(result, indent=2, allow_nan=False))
    nmse = "not computable" if not math.isfinite(report.nmse_mean) else f"{report.nmse_mean:.4g}"
    mse = "not computable" if not math.isfinite(report.torque_mse) else f"{report.torque_mse:.4g}"
    print(f"{model.family} on {args.data.name} ({report.n_samples} samples): mean nMSE {nmse}, torque MSE {mse}")
    if report.chain_mass is not None:
        cm = report.chain_mass
        print(f"  |Δm| total {cm.total:.3f} kg, base {cm.base}, arm {cm.arm}, legs {cm.legs}")
    print(f"  wrote {out}")
    if report.degenerate:
        print(f"hybrid-felan evaluate: WARNING: {not_computable_summary(report)}; {out} marks them not computable",
              file=sys.stderr)
    if report.worse_than_mean:
        print(f"hybrid-felan evaluate: WARNING: {worse_than_mean_message(report.nmse_mean, 'test')}; {out} says "
              "worse_than_mean", file=sys.stderr)
        if args.strict:
            return 2
    return 0


def not_computable_summary(report) -> str:
    """One line naming the headline metrics of ``report`` that are not computable and the first one's reason."""
    keys = report.degenerate
    return f"{', '.join(keys)} not computable: {report.not_computable[keys[0]]}"
