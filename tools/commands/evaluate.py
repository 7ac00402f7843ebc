"""``hybrid-felan evaluate --model DIR --data test.npz``: score a trained model, write metrics JSON beside it.

Metrics (see :mod:`hybrid_felan.models.metrics`): per-joint nMSE ``mean((τ − τ̂)²) / var(τ)``, torque MSE,
the decomposition errors against the simulator's true terms (when the data carry them), per-chain mass errors
against the true robot (``--true``: a simulated data set, whose metadata describe its truth, or a
``TrueRobotSpec`` JSON file), the parameter count.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hybrid_felan.config import read_json
from hybrid_felan.errors import ConfigError, DatasetError
from hybrid_felan.io import atomic_write_text, check_output
from hybrid_felan.robots.source import check_fingerprint

HELP = "Evaluate a trained model on a test data set; writes metrics JSON next to the model."

__all__ = ["HELP", "add_arguments", "run", "load_model", "load_true_robot", "model_files"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, required=True,
                        help="output folder of `hybrid-felan train` (or a saved model folder with model.json)")
    parser.add_argument("--data", type=Path, required=True, help="test data set (.npz)")
    parser.add_argument("--true", "--true-robot", dest="true", type=Path, default=None,
                        help="the truth: a simulated data set (.npz) or a true-robot spec (.json)")
    parser.add_argument("--output", type=Path, default=None,
                        help="metrics file (default: DIR/metrics_<data name>.json)")
    parser.add_argument("--force", action="store_true", help="replace an existing metrics file")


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
    report = evaluate_model(model, data, true_robot=true_robot)
    truth = None
    if true_robot is not None:
        truth = {"source": str(args.true), "spec": None if true_robot.spec is None else true_robot.spec.to_dict()}
    result = {"model": str(args.model), "family": model.family, "data": str(args.data), "true_robot": truth,
              **report.to_dict()}
    atomic_write_text(out, json.dumps(result, indent=2))
    print(f"{model.family} on {args.data.name} ({report.n_samples} samples): "
          f"mean nMSE {report.nmse_mean:.4g}, torque MSE {report.torque_mse:.4g}")
    if report.chain_mass is not None:
        cm = report.chain_mass
        print(f"  |Δm| total {cm.total:.3f} kg, base {cm.base}, arm {cm.arm}, legs {cm.legs}")
    print(f"  wrote {out}")
    return 0
