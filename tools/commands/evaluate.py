"""``hybrid-felan evaluate --model DIR --data test.npz``: score a trained model, write metrics JSON beside it.

Metrics (see :mod:`hybrid_felan.models.metrics`): per-joint nMSE ``mean((τ − τ̂)²) / var(τ)``, torque MSE,
the decomposition errors against the simulator's true terms (when the data carry them), per-chain mass errors
against a true robot (``--true-robot spec.json``: the arguments of ``make_true_robot``), the parameter count.
"""

from __future__ import annotations

import argparse
import inspect
import json
from pathlib import Path

from hybrid_felan.errors import ConfigError, DatasetError

from .train import _exact_keys, build_model, build_robot, model_families

HELP = "Evaluate a trained model on a test data set; writes metrics JSON next to the model."

TRUE_ROBOT_KEYS = ("robot", "seed", "bounds", "armature", "coulomb", "viscous", "payload")

__all__ = ["HELP", "add_arguments", "run", "load_model", "load_true_robot", "TRUE_ROBOT_KEYS"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, required=True, help="output folder of `hybrid-felan train`")
    parser.add_argument("--data", type=Path, required=True, help="test data set (.npz)")
    parser.add_argument("--true-robot", type=Path, default=None,
                        help="JSON with keys " + ", ".join(TRUE_ROBOT_KEYS) + " (make_true_robot arguments)")
    parser.add_argument("--output", type=Path, default=None,
                        help="metrics file (default: DIR/metrics_<data name>.json)")


def load_model(folder: Path):
    """Rebuild a trained model from its ``train`` output folder (the family's ``load``, or its config for a
    family with nothing learned)."""
    cfg_path = Path(folder) / "config.json"
    if not cfg_path.exists():
        raise ConfigError(f"{folder} is not a training output folder: no config.json")
    cfg = json.loads(cfg_path.read_text())
    family = cfg["model"]["family"]
    cls = model_families().get(family)
    if cls is None:
        raise ConfigError(f"model family {family!r} of {folder} is not registered")
    saved = Path(folder) / "model"
    loader = getattr(cls, "load", None)
    if loader is not None and saved.exists():
        params = inspect.signature(loader).parameters
        if "robot" in params or "robots" in params:
            specs = cfg["robot"] if isinstance(cfg["robot"], list) else [cfg["robot"]]
            robots = [build_robot(s) for s in specs]
            key = "robots" if "robots" in params else "robot"
            return loader(saved, **{key: robots if isinstance(cfg["robot"], list) else robots[0]}), cfg
        return loader(saved), cfg
    if saved.exists() and hasattr(cls, "load_weights"):  # rebuild from the config, then the weights
        model, _ = build_model(cfg)
        return model.load_weights(saved), cfg
    if cfg.get("training") is not None:
        raise ConfigError(f"{folder} has no saved model ('model/') for the learned family {family!r}")
    model, _ = build_model(cfg)
    return model, cfg


def load_true_robot(path: Path):
    """A TrueRobot from a JSON spec of ``make_true_robot`` arguments."""
    from hybrid_felan.robots.true_robot import Payload, PerturbationBounds, make_true_robot

    try:
        spec = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(f"cannot read true-robot spec {path}: {err}") from err
    spec = _exact_keys(spec, TRUE_ROBOT_KEYS, f"true-robot spec {path}")
    payload = None if spec["payload"] is None else Payload(**spec["payload"])
    return make_true_robot(build_robot(spec["robot"]), seed=int(spec["seed"]),
                           bounds=PerturbationBounds(**spec["bounds"]), payload=payload,
                           armature=spec["armature"], coulomb=spec["coulomb"], viscous=spec["viscous"])


def run(args: argparse.Namespace) -> int:
    from hybrid_felan.data import TrajectoryDataset
    from hybrid_felan.models.metrics import model_robot, evaluate_model

    model, cfg = load_model(args.model)
    if not args.data.exists():
        raise DatasetError(f"data file {args.data} does not exist")
    data = TrajectoryDataset.load(args.data)
    robot = model_robot(model, data.robot)
    if robot is None and getattr(model, "robots", None):
        raise DatasetError(f"data set {args.data} is of robot {data.robot!r}; the model has robots "
                           f"{[r.name for r in model.robots]}")
    if robot is not None:
        data.check_robot(robot)
    true_robot = load_true_robot(args.true_robot) if args.true_robot else None
    report = evaluate_model(model, data, robot=robot, true_robot=true_robot)
    out = args.output or Path(args.model) / f"metrics_{args.data.stem}.json"
    result = {"model": str(args.model), "family": cfg["model"]["family"], "data": str(args.data),
              "true_robot": None if args.true_robot is None else json.loads(Path(args.true_robot).read_text()),
              **report.to_dict()}
    out.write_text(json.dumps(result, indent=2))
    print(f"{cfg['model']['family']} on {args.data.name} ({report.n_samples} samples): "
          f"mean nMSE {report.nmse_mean:.4g}, torque MSE {report.torque_mse:.4g}")
    if report.chain_mass is not None:
        cm = report.chain_mass
        print(f"  |Δm| total {cm.total:.3f} kg, base {cm.base}, arm {cm.arm}, legs {cm.legs}")
    print(f"  wrote {out}")
    return 0
