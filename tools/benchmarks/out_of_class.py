"""Out-of-class truths on the 7-DOF Panda: the hybrid against its own rigid part and the consistent identification.

Each truth is one true robot ``make_true_robot(panda, seed=TRUE_SEED, armature, coulomb, viscous)`` (CAD bodies
perturbed ±10 % mass / 1 cm CoM / ±10 % inertia) with or without joint effects outside the rigid-body class
(:class:`hybrid_felan.sim.joint_effects.JointEffects`): in class (rigid + friction + armature only), joint springs
(a gravity-compensation spring on joints 2 and 4) + a cable torque, Stribeck + position-dependent friction, torque
ripple, a sensor delay (5 ms) and all of them combined.

Data: the fixed-base excitation (``simulate_excitation``, 50-sinusoid protocol of the second seed with ``L`` and
``ω_f`` changed). The default ``ExcitationConfig`` (dt 0.1 s, ω_f 0.02 rad/s) spans 1/6 of the fundamental period
in 500 samples, so most of the joint space is never seen; here every trajectory spans exactly one period
(``dt = T / n_samples``, ``ω_f = 2π / T``), with ``coefficient_bound="per_draw"`` (each trajectory uses its whole
scaled range): the eight training trajectories (T = 30 s, limit scale 0.9) cover 63–74 % of every joint's range.
The test trajectories are unseen motions with other periods and amplitudes (T = 12 s at limit scale 0.7 and
T = 20 s at 0.5, other seeds); the torques carry 0.01 N·m noise.

Models per truth, trained on the same data:

- ``hybrid``: ``HybridModel`` with the per-joint heads (potential, offset, position-dependent friction), the residual
  networks and the term selection on the held-out quarter of the training trajectories (all defaults but
  ``HYBRID``);
- ``residual-off``: the same settings with ``residual=False`` and ``joint_heads=()`` (its rigid part alone);
- ``identification``: ``calibration.identify(panda, train, parse_free(panda, "all"))`` with friction and offsets
  (the settings of ``calibration_panda_real``).

Metric: on the test set, nMSE_j = MSE_j / Var(τ_j) per joint, the mean over the 7 joints. Body masses are reported
as the ratio of each model's masses to the true robot's.

Usage: ``python tools/benchmarks/out_of_class.py [--quick] [--truths NAME ...] [--output PATH]`` (results JSON and a
Markdown table beside it).
"""

from __future__ import annotations

import argparse
import os
import sys

# one BLAS / torch thread: the machine is shared
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from hybrid_felan.tools.benchmarks._common import commit, machine_notes, save_results  # noqa: E402

SPRING = {"spring": (0.0, 15.0, 0.0, 8.0, 0.0, 0.0, 0.0), "spring_rest": (0.0, 0.3, 0.0, -1.5, 0.0, 0.0, 0.0),
          "cable": 1.0, "cable_harmonics": 3}
FRICTION = {"stribeck": 0.5, "stribeck_velocity": 0.05, "position_friction": 0.4}
RIPPLE = {"ripple": 0.3, "ripple_periods": 6}
DELAY = {"delay": 0.005}
TRUTHS = {
    "in class": None,
    "spring + cable": dict(SPRING, seed=3),
    "Stribeck + position friction": dict(FRICTION, seed=4),
    "torque ripple": dict(RIPPLE, seed=5),
    "sensor delay 5 ms": dict(DELAY),
    "all combined": dict(SPRING, **FRICTION, **RIPPLE, **DELAY, seed=6),
}
"""Joint effects of each truth (``JointEffects`` keyword arguments; None: inside the rigid-body class)."""

HYBRID = {"joint_heads": ("potential", "offset", "position_friction"), "head_harmonics": 6, "parameter_prior": 0.1}
"""Hybrid settings beside the defaults. ``head_harmonics`` 6 reaches the ripple's 6 periods per revolution;
``parameter_prior`` 0.1 (default 1e-3) keeps the bodies the torques cannot place at CAD: on the spring truth, 1e-3
(1e-2) left link 3's mass at 0.19× (0.32×) the truth's and the residual-off model's link 2 at 10.8× (6.1×)."""

FULL = {
    "robot": "panda", "true_seed": 1, "armature": 0.01, "coulomb": 0.3, "viscous": 0.05,
    "train": [{"period_s": 30.0, "limit_scale": 0.9, "n_trajectories": 8, "seed": 0}],
    "test": [{"period_s": 12.0, "limit_scale": 0.7, "n_trajectories": 2, "seed": 100},
             {"period_s": 20.0, "limit_scale": 0.5, "n_trajectories": 2, "seed": 101}],
    "n_samples": 500, "n_sinusoids": 8, "noise_std": 0.01, "coefficient_bound": "per_draw",
    "hybrid": HYBRID, "training": {"epochs": 20, "batch_size": 512, "lr": 1e-3, "seed": 0},
    "identification": {"free": "all", "weights": "auto", "box_margin": 0.02, "regularization": 1e-4},
    "truths": TRUTHS,
}
QUICK = dict(FULL, n_samples=120, training=dict(FULL["training"], epochs=2),
             hybrid=dict(HYBRID, lm_iterations=10),
             train=[dict(FULL["train"][0], n_trajectories=4)],
             test=[dict(t, n_trajectories=1) for t in FULL["test"]],
             truths={k: TRUTHS[k] for k in ("in class", "spring + cable")})

TARGETS = {"out_of_class_ratio": 0.5, "in_class_ratio": 1.1, "mass_factor": 2.0}
"""Hybrid mean nMSE ≤ 0.5× the identification's and the residual-off model's (out of class), ≤ 1.1× the
residual-off model's (in class); every body mass within 2× of the truth's."""


def excitation(true, cfg: dict, part: dict):
    """One excitation set: ``n_trajectories`` of ``n_samples`` spanning one fundamental period each."""
    from hybrid_felan.sim.excitation import ExcitationConfig, simulate_excitation

    n, period = cfg["n_samples"], part["period_s"]
    return simulate_excitation(true, ExcitationConfig(
        n_samples=n, dt=period / n, n_sinusoids=cfg["n_sinusoids"], omega_f=2 * np.pi / period,
        limit_scale=part["limit_scale"], coefficient_bound=cfg["coefficient_bound"], noise_std=cfg["noise_std"],
        seed=part["seed"], n_trajectories=part["n_trajectories"]))


def data_sets(true, cfg: dict):
    """Training and test sets of one truth (each the concatenation of its parts)."""
    from hybrid_felan.data.dataset import concatenate

    return tuple(concatenate([excitation(true, cfg, p) for p in cfg[key]]) for key in ("train", "test"))


def coverage(robot, data) -> list[float]:
    """Per joint, the fraction of its position range the data visit (max − min over the range)."""
    lo, hi = robot.model.lowerPositionLimit, robot.model.upperPositionLimit
    return ((data.q.max(0) - data.q.min(0)) / (hi - lo)).tolist()


def fit_models(panda, train, cfg: dict):
    """The three fitted models of one truth and their wall times (s)."""
    from hybrid_felan.calibration import SolverSettings, identify, parse_free
    from hybrid_felan.models import HybridModel, HybridSettings
    from hybrid_felan.models.training import TrainingConfig

    training = TrainingConfig(**cfg["training"])
    hybrid = HybridSettings(**cfg["hybrid"])
    ident = cfg["identification"]
    makers = {
        "hybrid": lambda: HybridModel(panda, hybrid, training=training).fit(train),
        "residual-off": lambda: HybridModel(panda, hybrid.replace(residual=False, joint_heads=()),
                                            training=training).fit(train),
        "identification": lambda: identify(panda, train, parse_free(panda, ident["free"]), weights=ident["weights"],
                                           box_margin=ident["box_margin"],
                                           settings=SolverSettings(regularization=ident["regularization"])),
    }
    models, seconds = {}, {}
    for name, make in makers.items():
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the CAD prior's known box inconsistencies (calibration_panda_real)
            models[name] = make()
        seconds[name] = time.perf_counter() - t0
    return models, seconds


def score_truth(name: str, effects, cfg: dict) -> dict:
    """Train the three models on one truth and score them on its unseen test motions."""
    from hybrid_felan.models.metrics import nmse_per_joint
    from hybrid_felan.robots import RobotModel
    from hybrid_felan.sim.joint_effects import JointEffects
    from hybrid_felan.sim.true_robot import make_true_robot

    panda = RobotModel.from_name(cfg["robot"])
    true = make_true_robot(panda, seed=cfg["true_seed"], armature=cfg["armature"], coulomb=cfg["coulomb"],
                           viscous=cfg["viscous"], effects=None if effects is None else JointEffects(**effects))
    train, test = data_sets(true, cfg)
    models, seconds = fit_models(panda, train, cfg)
    true_mass = true.robot.inertial_parameters()[:, 0]
    row = {"truth": name, "effects": effects, "train_samples": len(train), "test_samples": len(test),
           "train_coverage": coverage(panda, train), "test_coverage": coverage(panda, test),
           # what no model can beat: the test torques' own noise (the noiseless truth scored like a model)
           "noise_floor_nmse": float(np.mean(nmse_per_joint(test.tau, test.extras["tau_noiseless"]))), "models": {}}
    for label, model in models.items():
        if label == "identification":
            pred, mass = model.predict(panda, test.q, test.v, test.a), model.parameters[:, 0]
        else:
            pred, mass = model.predict(test.q, test.v, test.a), model.corrected_robot().inertial_parameters()[:, 0]
        e = nmse_per_joint(test.tau, pred)
        ratio = mass / true_mass
        entry = {"nmse_mean": float(np.mean(e)), "nmse_per_joint": e.tolist(), "fit_seconds": seconds[label],
                 "mass_ratio_to_truth": ratio.tolist(), "max_mass_factor": float(np.max(np.maximum(ratio, 1 / ratio)))}
        if label != "identification":
            entry["kept_terms"] = list(model.kept_terms())
            entry["selection"] = model.selection_
        row["models"][label] = entry
    m = row["models"]
    hybrid = m["hybrid"]["nmse_mean"]
    row["ratio_to_identification"] = hybrid / m["identification"]["nmse_mean"]
    row["ratio_to_residual_off"] = hybrid / m["residual-off"]["nmse_mean"]
    if effects is None:
        row["target"] = f"hybrid <= {TARGETS['in_class_ratio']}x residual-off"
        row["target_met"] = bool(row["ratio_to_residual_off"] <= TARGETS["in_class_ratio"])
    else:
        row["target"] = f"hybrid <= {TARGETS['out_of_class_ratio']}x identification and residual-off"
        row["target_met"] = bool(max(row["ratio_to_identification"], row["ratio_to_residual_off"])
                                 <= TARGETS["out_of_class_ratio"])
    row["masses_within_factor"] = bool(m["hybrid"]["max_mass_factor"] <= TARGETS["mass_factor"])
    print(f"{name:30s} hybrid {hybrid:10.3g}  residual-off {m['residual-off']['nmse_mean']:10.3g}  identification "
          f"{m['identification']['nmse_mean']:10.3g}  kept {','.join(m['hybrid']['kept_terms']) or '-'}  mass x"
          f"{m['hybrid']['max_mass_factor']:.2f}  target {'met' if row['target_met'] else 'MISSED'}  fit s "
          + " / ".join(f"{s:.0f}" for s in seconds.values()), flush=True)
    return row


def markdown(rows: list[dict], cfg: dict, quick: bool) -> str:
    """The results as a Markdown table (mean test nMSE per truth per model)."""
    lines = [f"# Out-of-class truths, 7-DOF Panda{' (quick run)' if quick else ''}", "",
             "Test nMSE (mean over the 7 joints of MSE_j / Var(τ_j)) on unseen motions (other periods and "
             "amplitudes); `python tools/benchmarks/out_of_class.py`.", "",
             "| truth | hybrid | residual-off | identification | noise floor | hybrid / ident. | hybrid / res.-off "
             "| kept by the selection | hybrid mass factor | target | fit s (hybrid / res.-off / ident.) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        m = r["models"]
        lines.append(
            f"| {r['truth']} | {m['hybrid']['nmse_mean']:.3g} | {m['residual-off']['nmse_mean']:.3g} | "
            f"{m['identification']['nmse_mean']:.3g} | {r['noise_floor_nmse']:.2g} | "
            f"{r['ratio_to_identification']:.3g} | "
            f"{r['ratio_to_residual_off']:.3g} | {', '.join(m['hybrid']['kept_terms']) or '—'} | "
            f"{m['hybrid']['max_mass_factor']:.2f} | {'met' if r['target_met'] else 'missed'} | "
            + " / ".join(f"{m[k]['fit_seconds']:.0f}" for k in ("hybrid", "residual-off", "identification")) + " |")
    lines += ["", f"Targets: out of class, hybrid ≤ {TARGETS['out_of_class_ratio']}× "
              f"both baselines; in class ≤ {TARGETS['in_class_ratio']}× residual-off; hybrid body masses within "
              f"{TARGETS['mass_factor']}× of the truth's (mass factor = max over bodies of max(r, 1/r)).", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="two truths, small data, 2 epochs (smoke test)")
    parser.add_argument("--truths", nargs="+", metavar="NAME", help=f"a subset of: {', '.join(TRUTHS)}")
    parser.add_argument("--output", type=Path, default=None,
                        help="results JSON (default tools/benchmarks/results/out_of_class[_quick].json); the "
                             "Markdown table is written beside it (.md)")
    args = parser.parse_args(argv)
    cfg = QUICK if args.quick else FULL
    if args.truths:
        unknown = sorted(set(args.truths) - set(TRUTHS))
        if unknown:
            parser.error(f"unknown truths {unknown}; truths: {', '.join(TRUTHS)}")
        cfg = dict(cfg, truths={k: TRUTHS[k] for k in args.truths})
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    rows = [score_truth(name, effects, cfg) for name, effects in cfg["truths"].items()]
    out = {"benchmark": "out_of_class", "quick": args.quick, "commit": commit(), "config": cfg, "targets": TARGETS,
           "metric": "nMSE_j = MSE_j / Var(tau_j) on the test set (unseen motions), mean over the 7 joints",
           "rows": rows, "all_targets_met": all(r["target_met"] and r["masses_within_factor"] for r in rows),
           "wall_time_s": time.perf_counter() - t0, "machine": machine_notes()}
    path = save_results("out_of_class", out, quick=args.quick, output=args.output)
    from hybrid_felan.io import atomic_write_text

    atomic_write_text(path.with_suffix(".md"), markdown(rows, cfg, args.quick))
    print(f"wrote {path.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
