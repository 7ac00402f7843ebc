"""Out-of-class truths on the 7-DOF Panda and b1_z1: the hybrid against its own rigid part and the consistent
identification.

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

The b1_z1 (B1 quadruped + Z1 arm, 18 actuated joints) runs the same excitation with its base held at the identity
pose by the excitation's fixture, whose wrench is recorded as ``contact_forces['root_joint']``: the generalised-force
target (``hybrid_felan.data.generalized_force_target``, ``Sᵀτ + Jᵀw``) is then known on every row, which both the
hybrid and ``calibration.identify`` read, and costs no contact simulation. Its truths: in class, springs (thighs,
arm shoulder and elbow) + cable, Stribeck + position friction, all combined (with the 5 ms delay); 250 samples per
trajectory and 10 Levenberg-Marquardt Jacobians in the hybrid's warm start (``FULL["b1_z1"]``).

Sensor delay: on every truth the delay is estimated from the training data and the CAD model
(``hybrid_felan.data.delay.estimate_sensor_delay``: the states advanced on a grid of candidate delays, the
rigid-body regressor with friction, offsets, armature and the hybrid heads' basis fitted by least squares, the
least residual refined). Where the estimate is at least ``min_delay`` (1 ms) the truth gets a second row, "delay
estimated": all three models fitted on the training data with the states advanced by it
(``advance_states``), and scored on the test data advanced by the same delay. Every model gets the same data in
each row; the "as recorded" row is the same run without the correction.

Models per truth, trained on the same data:

- ``hybrid``: ``HybridModel`` with the per-joint heads (potential, offset, position-dependent friction), the residual
  networks and the term selection on the held-out quarter of the training trajectories (all defaults but
  ``HYBRID``);
- ``residual-off``: the same settings with ``residual=False`` and ``joint_heads=()`` (its rigid part alone);
- ``identification``: ``calibration.identify(panda, train, parse_free(panda, "all"))`` with friction and offsets
  (the settings of ``calibration_panda_real``).

Metric: on the test set, nMSE_j = MSE_j / Var(τ_j) per actuated joint of the generalised-force target, the mean
over the joints (7 or 18). Body masses are reported as the ratio of each model's masses to the true robot's.

Usage: ``python tools/benchmarks/out_of_class.py [--quick] [--robots panda b1_z1] [--truths NAME ...] [--workers N]
[--output PATH]`` (results JSON and a Markdown table beside it).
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
"""Joint effects of each Panda truth (``JointEffects`` keyword arguments; None: inside the rigid-body class)."""

# b1_z1 (18 actuated joints: FL, FR, RL, RR hip / thigh / calf, then the arm's joint1..6): springs on the thighs
# (5 N·m/rad) and on the arm's shoulder and elbow (15, 8 N·m/rad), rest positions inside the joints' ranges
B1Z1_SPRING = {"spring": (0.0, 5.0, 0.0) * 4 + (0.0, 15.0, 8.0, 0.0, 0.0, 0.0),
               "spring_rest": (0.0, 0.8, 0.0) * 4 + (0.0, 1.5, -1.5, 0.0, 0.0, 0.0),
               "cable": 1.0, "cable_harmonics": 3}
B1Z1_TRUTHS = {
    "in class": None,
    "spring + cable": dict(B1Z1_SPRING, seed=13),
    "Stribeck + position friction": dict(FRICTION, seed=14),
    "all combined": dict(B1Z1_SPRING, **FRICTION, **RIPPLE, **DELAY, seed=16),
}
"""Joint effects of each b1_z1 truth (base held by the excitation's fixture, its wrench recorded)."""

HYBRID = {"joint_heads": ("potential", "offset", "position_friction"), "head_harmonics": 6, "parameter_prior": 0.1,
          "sensor_delay": "estimate"}
"""Hybrid settings beside the defaults (the residual-off model: ``residual`` off, no heads, ``sensor_delay``
"none"). ``sensor_delay`` "estimate": the hybrid's own delay term, kept where it lowers the holdout's nMSE.
``head_harmonics`` 6 reaches the ripple's 6 periods per revolution;
``parameter_prior`` 0.1 (default 1e-3) keeps the bodies the torques cannot place at CAD: on the spring truth, 1e-3
(1e-2) left link 3's mass at 0.19× (0.32×) the truth's and the residual-off model's link 2 at 10.8× (6.1×)."""

DELAY_ESTIMATE = {"max_delay": 0.02, "step": 0.002, "harmonics": 6, "min_delay": 0.001}
""":func:`estimate_sensor_delay` settings (grid 0–20 ms by 2 ms, refined by a parabola; the hybrid heads' basis with
6 harmonics beside the rigid bodies, so springs and ripple do not bias it); an estimate below ``min_delay`` (s) is
taken as no delay (no "delay estimated" row)."""

FULL = {
    "robot": "panda", "true_seed": 1, "armature": 0.01, "coulomb": 0.3, "viscous": 0.05,
    "train": [{"period_s": 30.0, "limit_scale": 0.9, "n_trajectories": 8, "seed": 0}],
    "test": [{"period_s": 12.0, "limit_scale": 0.7, "n_trajectories": 2, "seed": 100},
             {"period_s": 20.0, "limit_scale": 0.5, "n_trajectories": 2, "seed": 101}],
    "n_samples": 500, "n_sinusoids": 8, "noise_std": 0.01, "coefficient_bound": "per_draw",
    "hybrid": HYBRID, "training": {"epochs": 20, "batch_size": 512, "lr": 1e-3, "seed": 0},
    "identification": {"free": "all", "weights": "auto", "box_margin": 0.02, "regularization": 1e-4},
    "truths": TRUTHS, "delay_estimate": DELAY_ESTIMATE,
    # the floating-base suite: its settings beside the Panda's (fewer samples: 19 bodies, 24 rows)
    # (fewer samples, and 10 Levenberg-Marquardt Jacobians on 2048 samples: the warm start's Jacobian over ~550 columns
    # dominates the fit; with 6 on 1024 samples the rigid part stopped short, the residual-off model at 0.29 on the
    # in-class truth against the identification's 3.8e-4, the hybrid at 0.39 on spring + cable)
    "b1_z1": {"robot": "b1_z1", "truths": B1Z1_TRUTHS, "n_samples": 250,
              "hybrid": dict(HYBRID, lm_iterations=10, lm_samples=2048),
              "delay_estimate": dict(DELAY_ESTIMATE, step=0.004)},
}
QUICK = dict(FULL, n_samples=120, training=dict(FULL["training"], epochs=2),
             hybrid=dict(HYBRID, lm_iterations=10),
             train=[dict(FULL["train"][0], n_trajectories=4)],
             test=[dict(t, n_trajectories=1) for t in FULL["test"]],
             truths={k: TRUTHS[k] for k in ("in class", "spring + cable")}, b1_z1=None)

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
    """Per actuated joint, the fraction of its position range the data visit (max − min over the range)."""
    qs = slice(robot.nq - robot.n_actuated, robot.nq)
    lo, hi = robot.model.lowerPositionLimit[qs], robot.model.upperPositionLimit[qs]
    return ((data.q[:, qs].max(0) - data.q[:, qs].min(0)) / (hi - lo)).tolist()


def fit_models(cad, train, cfg: dict):
    """The three fitted models of one truth and their wall times (s)."""
    from hybrid_felan.calibration import SolverSettings, identify, parse_free
    from hybrid_felan.models import HybridModel, HybridSettings
    from hybrid_felan.models.training import TrainingConfig

    training = TrainingConfig(**cfg["training"])
    hybrid = HybridSettings(**cfg["hybrid"])
    ident = cfg["identification"]
    makers = {
        "hybrid": lambda: HybridModel(cad, hybrid, training=training).fit(train),
        "residual-off": lambda: HybridModel(cad, hybrid.replace(residual=False, joint_heads=(), sensor_delay="none"),
                                            training=training).fit(train),
        "identification": lambda: identify(cad, train, parse_free(cad, ident["free"]), weights=ident["weights"],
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


def score_models(cad, true, train, test, cfg: dict) -> dict:
    """Fit the three models on ``train`` and score them on ``test``: nMSE on the actuated rows of the generalised-force
    target (:func:`generalized_force_target`; the joint torques on a fixed base), body masses against the truth's."""
    from hybrid_felan.data import generalized_force_target
    from hybrid_felan.models.metrics import nmse_per_joint

    act = cad.actuated_v_slice
    target = generalized_force_target(test, cad).values[:, act]
    models, seconds = fit_models(cad, train, cfg)
    true_mass = true.robot.inertial_parameters()[:, 0]
    out = {}
    for label, model in models.items():
        if label == "identification":
            pred, mass = model.predict(cad, test.q, test.v, test.a), model.parameters[:, 0]
        else:
            pred, mass = model.predict(test.q, test.v, test.a), model.corrected_robot().inertial_parameters()[:, 0]
        e = nmse_per_joint(target, pred[:, act])
        ratio = mass / true_mass
        entry = {"nmse_mean": float(np.mean(e)), "nmse_per_joint": e.tolist(), "fit_seconds": seconds[label],
                 "mass_ratio_to_truth": ratio.tolist(), "max_mass_factor": float(np.max(np.maximum(ratio, 1 / ratio)))}
        if label != "identification":
            entry["kept_terms"] = list(model.kept_terms())
            entry["selection"] = model.selection_
            entry["sensor_delay_s"] = model.sensor_delay_
        out[label] = entry
    return out


def row_in_class(effects: dict | None, data: str) -> bool:
    """True where the data lie inside the rigid-body class: no joint effect, or only a sensor delay and the states
    advanced by its estimate (``data == "delay estimated"``)."""
    if effects is None:
        return True
    return data == "delay estimated" and not set(effects) - {"delay", "seed"}


def judge(row: dict, in_class: bool) -> dict:
    """The ratios and the issue's targets of one row (in place; returned)."""
    m = row["models"]
    hybrid = m["hybrid"]["nmse_mean"]
    row["ratio_to_identification"] = hybrid / m["identification"]["nmse_mean"]
    row["ratio_to_residual_off"] = hybrid / m["residual-off"]["nmse_mean"]
    if in_class:
        row["target"] = f"hybrid <= {TARGETS['in_class_ratio']}x residual-off"
        row["target_met"] = bool(row["ratio_to_residual_off"] <= TARGETS["in_class_ratio"])
    else:
        row["target"] = f"hybrid <= {TARGETS['out_of_class_ratio']}x identification and residual-off"
        row["target_met"] = bool(max(row["ratio_to_identification"], row["ratio_to_residual_off"])
                                 <= TARGETS["out_of_class_ratio"])
    row["masses_within_factor"] = bool(m["hybrid"]["max_mass_factor"] <= TARGETS["mass_factor"])
    return row


def _print_row(row: dict) -> None:
    m = row["models"]
    print(f"{row['robot']:6s} {row['truth'] + (' [delay est.]' if row['data'] != 'as recorded' else ''):42s} "
          f"hybrid {m['hybrid']['nmse_mean']:10.3g}  residual-off {m['residual-off']['nmse_mean']:10.3g}  "
          f"identification {m['identification']['nmse_mean']:10.3g}  kept "
          f"{','.join(m['hybrid']['kept_terms']) or '-'}  mass x{m['hybrid']['max_mass_factor']:.2f}  target "
          f"{'met' if row['target_met'] else 'MISSED'}  fit s "
          + " / ".join(f"{m[k]['fit_seconds']:.0f}" for k in ("hybrid", "residual-off", "identification")),
          flush=True)


def score_truth(name: str, effects, cfg: dict) -> list[dict]:
    """Train the three models on one truth and score them on its unseen test motions.

    The sensor delay is estimated from the training data and the CAD model (:func:`estimate_sensor_delay`);
    where it is at least ``min_delay``, the three models are also fitted on the training data with the states
    advanced by it and scored on the test data advanced by the same delay (a second row, ``data`` "delay
    estimated"): every model gets the same data in each row.
    """
    from hybrid_felan.data.delay import advance_states, estimate_sensor_delay
    from hybrid_felan.robots import RobotModel
    from hybrid_felan.sim.joint_effects import JointEffects
    from hybrid_felan.sim.true_robot import make_true_robot

    cad = RobotModel.from_name(cfg["robot"])
    true = make_true_robot(cad, seed=cfg["true_seed"], armature=cfg["armature"], coulomb=cfg["coulomb"],
                           viscous=cfg["viscous"], effects=None if effects is None else JointEffects(**effects))
    train, test = data_sets(true, cfg)
    settings = cfg["delay_estimate"]
    t0 = time.perf_counter()
    estimate = estimate_sensor_delay(train, cad, max_delay=settings["max_delay"], step=settings["step"],
                                     harmonics=settings["harmonics"])
    delay_seconds = time.perf_counter() - t0
    true_delay = 0.0 if effects is None else float(effects.get("delay", 0.0))
    act = cad.actuated_v_slice
    variants = [("as recorded", train, test)]
    if estimate.delay >= settings["min_delay"]:
        variants.append(("delay estimated", *(advance_states(d, estimate.delay, floating_base=cad.floating_base)
                                              for d in (train, test))))
    shift_error = taylor_shift_error(cad, test, estimate.delay) if estimate.delay >= settings["min_delay"] else None
    rows = []
    for label, tr, te in variants:
        noise = nmse_per_joint_mean(te.tau[:, act], te.extras["tau_noiseless"][:, act])
        row = {"robot": cfg["robot"], "truth": name, "data": label, "effects": effects,
               "train_samples": len(tr), "test_samples": len(te),
               "train_coverage": coverage(cad, tr), "test_coverage": coverage(cad, te),
               "true_delay_s": true_delay, "estimated_delay_s": estimate.delay,
               "delay_estimate": dict(estimate.to_dict(), seconds=delay_seconds),
               # what no model can beat: the test torques' own noise (the noiseless truth scored like a model)
               "noise_floor_nmse": noise, "models": score_models(cad, true, tr, te, cfg)}
        if shift_error is not None and label == "as recorded":
            row["taylor_shift_error"] = shift_error
        rows.append(judge(row, row_in_class(effects, label)))
        _print_row(row)
    if len(rows) == 2:  # the hybrid on corrected data against the baselines as recorded
        base, corrected = rows[0]["models"], rows[1]
        corrected["hybrid_vs_recorded_baselines"] = {
            k: corrected["models"]["hybrid"]["nmse_mean"] / base[k]["nmse_mean"]
            for k in ("identification", "residual-off")}
    print(f"       {name}: sensor delay estimated {estimate.delay * 1e3:.3f} ms (truth {true_delay * 1e3:g} ms) in "
          f"{delay_seconds:.0f} s", flush=True)
    return rows


def taylor_shift_error(cad, test, delay: float) -> dict:
    """The hybrid's instantaneous shift (:func:`shift_states`) against the interpolated one
    (:func:`advance_states`) on the test data: per state the largest error and its RMS over the RMS of the shift
    itself, and the nMSE between the CAD model's torques at the two (mean over the actuated joints)."""
    from hybrid_felan.data.delay import advance_states
    from hybrid_felan.models.export.hybrid import shift_states

    exact = advance_states(test, delay, floating_base=cad.floating_base)
    keep = np.zeros(len(test), dtype=bool)  # the samples advance_states keeps (t + delay within the trajectory)
    for k in test.trajectories:
        idx = np.flatnonzero(test.trajectory == k)
        keep[idx] = test.t[idx] + delay <= test.t[idx][-1]
    q, v, a = (x[keep] for x in (test.q, test.v, test.a))
    taylor = shift_states(cad, q, v, a, delay)
    out = {"delay_s": delay, "samples": int(keep.sum())}
    for name, x, xt, xe in zip(("q", "v", "a"), (q, v, a), taylor, (exact.q, exact.v, exact.a)):
        err, moved = xt - xe, xe - x
        out[f"{name}_max_abs"] = float(np.max(np.abs(err)))
        out[f"{name}_rms_over_shift_rms"] = float(np.sqrt(np.mean(err ** 2) / np.mean(moved ** 2)))
    act = cad.actuated_v_slice
    out["cad_torque_nmse"] = nmse_per_joint_mean(cad.rnea(exact.q, exact.v, exact.a)[:, act],
                                                 cad.rnea(*taylor)[:, act])
    return out


def _score_task(task: tuple) -> list[dict]:
    """:func:`score_truth` of one ``(name, effects, suite config)`` (a worker process's entry point)."""
    torch.set_num_threads(1)
    return score_truth(*task)


def nmse_per_joint_mean(tau: np.ndarray, pred: np.ndarray) -> float:
    """Mean over the joints of :func:`nmse_per_joint`."""
    from hybrid_felan.models.metrics import nmse_per_joint

    return float(np.mean(nmse_per_joint(tau, pred)))


def suites(cfg: dict) -> list[dict]:
    """The per-robot configurations of a run: the Panda's, then the floating base's (its settings over the
    Panda's)."""
    base = {k: v for k, v in cfg.items() if k != "b1_z1"}
    out = [base] if base["truths"] else []
    if cfg.get("b1_z1") and cfg["b1_z1"]["truths"]:
        out.append(dict(base, **cfg["b1_z1"]))
    return out


def markdown(rows: list[dict], cfg: dict, quick: bool) -> str:
    """The results as a Markdown table (mean test nMSE per truth per model)."""
    lines = [f"# Out-of-class truths, 7-DOF Panda and b1_z1{' (quick run)' if quick else ''}", "",
             "Test nMSE (mean over the actuated joints of MSE_j / Var(τ_j), the generalised-force target's joint "
             "rows) "
             "on unseen motions (other periods and amplitudes); `python tools/benchmarks/out_of_class.py`. "
             "Data \"delay estimated\": the three models fitted and scored with the states advanced by the sensor "
             "delay estimated from the training data (`hybrid_felan.data.delay.estimate_sensor_delay`).", "",
             "Target: met when the nMSE target and the mass check both hold (see below).", "",
             "| robot | truth | data | delay est. ms (truth) | hybrid delay kept ms | hybrid | residual-off | identification | noise floor "
             "| hybrid / ident. | hybrid / res.-off | kept by the selection | hybrid mass factor | target "
             "| fit s (hybrid / res.-off / ident.) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        m = r["models"]
        lines.append(
            f"| {r['robot']} | {r['truth']} | {r['data']} | {r['estimated_delay_s'] * 1e3:.2f} "
            f"({r['true_delay_s'] * 1e3:g}) | {m['hybrid'].get('sensor_delay_s', 0.0) * 1e3:.2f} | "
            f"{m['hybrid']['nmse_mean']:.3g} | {m['residual-off']['nmse_mean']:.3g} | "
            f"{m['identification']['nmse_mean']:.3g} | {r['noise_floor_nmse']:.2g} | "
            f"{r['ratio_to_identification']:.3g} | "
            f"{r['ratio_to_residual_off']:.3g} | {', '.join(m['hybrid']['kept_terms']) or '—'} | "
            f"{m['hybrid']['max_mass_factor']:.2f} | "
            f"{'met' if r['target_met'] and r['masses_within_factor'] else 'missed'} | "
            + " / ".join(f"{m[k]['fit_seconds']:.0f}" for k in ("hybrid", "residual-off", "identification")) + " |")
    cross = [r for r in rows if "hybrid_vs_recorded_baselines" in r]
    if cross:
        lines += ["", "The hybrid on the delay-corrected data against the baselines as recorded (hybrid / baseline):",
                  "", "| robot | truth | hybrid / ident. as recorded | hybrid / res.-off as recorded |",
                  "|---|---|---|---|"]
        lines += [f"| {r['robot']} | {r['truth']} | {r['hybrid_vs_recorded_baselines']['identification']:.3g} | "
                  f"{r['hybrid_vs_recorded_baselines']['residual-off']:.3g} |" for r in cross]
    shifts = [r for r in rows if "taylor_shift_error" in r]
    if shifts:
        lines += ["", "The hybrid's instantaneous shift (`shift_states`: q + d q̇ + d²/2 q̈, q̇ + d q̈, q̈) against the "
                  "interpolated one (`advance_states`) on the test data: largest error, its RMS over the shift's own "
                  "RMS, and the nMSE between the CAD torques at the two:", "",
                  "| robot | truth | d ms | q max | q rel. | q̇ max | q̇ rel. | q̈ max | q̈ rel. | CAD torque nMSE |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        lines += [f"| {r['robot']} | {r['truth']} | {e['delay_s'] * 1e3:.2f} | " + " | ".join(
            f"{e[f'{x}_max_abs']:.2g} | {e[f'{x}_rms_over_shift_rms']:.2g}" for x in ("q", "v", "a"))
            + f" | {e['cad_torque_nmse']:.2g} |" for r in shifts for e in [r["taylor_shift_error"]]]
    lines += ["", f"Targets: out of class, hybrid ≤ {TARGETS['out_of_class_ratio']}× "
              f"both baselines; in class ≤ {TARGETS['in_class_ratio']}× residual-off; hybrid body masses within "
              f"{TARGETS['mass_factor']}× of the truth's (mass factor = max over bodies of max(r, 1/r)).", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="two Panda truths, small data, 2 epochs (smoke test)")
    all_truths = list(dict.fromkeys([*TRUTHS, *B1Z1_TRUTHS]))
    parser.add_argument("--truths", nargs="+", metavar="NAME", help=f"a subset of: {', '.join(all_truths)}")
    parser.add_argument("--robots", nargs="+", choices=("panda", "b1_z1"), default=None,
                        help="the suites to run (default both; --quick: the Panda's)")
    parser.add_argument("--workers", type=int, default=1, help="truths scored in parallel processes (default 1)")
    parser.add_argument("--output", type=Path, default=None,
                        help="results JSON (default tools/benchmarks/results/out_of_class[_quick].json); the "
                             "Markdown table is written beside it (.md)")
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    cfg = QUICK if args.quick else FULL
    if args.robots and "b1_z1" in args.robots and not cfg["b1_z1"]:
        cfg = dict(cfg, b1_z1=dict(FULL["b1_z1"]))
    if args.robots and "panda" not in args.robots:
        cfg = dict(cfg, truths={})
    if args.robots and "b1_z1" not in args.robots:
        cfg = dict(cfg, b1_z1=None)
    if args.truths:
        unknown = sorted(set(args.truths) - set(all_truths))
        if unknown:
            parser.error(f"unknown truths {unknown}; truths: {', '.join(all_truths)}")
        cfg = dict(cfg, truths={k: v for k, v in cfg["truths"].items() if k in args.truths})
        if cfg["b1_z1"]:
            cfg["b1_z1"] = dict(cfg["b1_z1"], truths={k: v for k, v in cfg["b1_z1"]["truths"].items()
                                                       if k in args.truths})
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    tasks = [(name, effects, suite) for suite in suites(cfg) for name, effects in suite["truths"].items()]
    if args.workers > 1:  # one truth per process (spawned: a clean torch in each), rows in the tasks' order
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        first = sorted(range(len(tasks)), key=lambda i: tasks[i][2]["robot"] != "b1_z1")  # the slowest first
        with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {i: pool.submit(_score_task, tasks[i]) for i in first}
            results = [futures[i].result() for i in range(len(tasks))]
    else:
        results = [_score_task(task) for task in tasks]
    rows = [row for result in results for row in result]
    out = {"benchmark": "out_of_class", "quick": args.quick, "commit": commit(), "config": cfg, "targets": TARGETS,
           "metric": "nMSE_j = MSE_j / Var(tau_j) on the test set (unseen motions), mean over the actuated joints",
           "rows": rows, "all_targets_met": all(r["target_met"] and r["masses_within_factor"] for r in rows),
           "wall_time_s": time.perf_counter() - t0, "machine": machine_notes()}
    path = save_results("out_of_class", out, quick=args.quick, output=args.output)
    from hybrid_felan.io import atomic_write_text

    atomic_write_text(path.with_suffix(".md"), markdown(rows, cfg, args.quick))
    print(f"wrote {path.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
