"""Calibration on simulated data: Panda payload, b1_z1 arm on a quadruped, all of b1_z1; LMI vs log-Cholesky.

Data are exact: Fourier excitation (analytic q, v, a), ``TrueRobot.generalized_forces`` plus Gaussian noise.
On b1_z1 the base rows are the wrench of the prescribed base motion (a real robot gets it from measured contact
forces). Usage: ``python tools/benchmarks/calibration_sim.py [--quick]``.
"""

from __future__ import annotations

import argparse
import os
import sys

# one BLAS thread: on this shared 2-core machine multi-threaded BLAS was ~5x slower under load
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
import time
from pathlib import Path

import numpy as np


from hybrid_felan.tools.benchmarks._common import machine_notes, save_results  # noqa: E402
from hybrid_felan.calibration import (  # noqa: E402
    SolverSettings, design_excitation, identify, parse_free, sample_dataset,
)
from hybrid_felan.calibration.identifiability import analyse  # noqa: E402
from hybrid_felan.calibration.regressor import build_regressor  # noqa: E402
from hybrid_felan.conventions import mass_com_inertia_from_parameters  # noqa: E402
from hybrid_felan.data import generalized_force_target  # noqa: E402
from hybrid_felan.robots import RobotModel  # noqa: E402
from hybrid_felan.sim.true_robot import Payload, PerturbationBounds, make_true_robot  # noqa: E402

METHODS = ("lmi", "log_cholesky")


def panda_payload(quick: bool, seed: int) -> dict:
    panda = RobotModel.from_name("panda")
    payload = Payload("panda_link8", 1.5, (0.03, -0.02, 0.05), ((3e-3, 0, 0), (0, 4e-3, 0), (0, 0, 2.5e-3)))
    true = make_true_robot(panda, seed=seed, bounds=PerturbationBounds(0, 0, 0), payload=payload, coulomb=0.3,
                           viscous=0.1)
    free = parse_free(panda, "payload", payload_frame="panda_link8")
    traj, cond = design_excitation(panda, free, seed=seed, n_candidates=8 if quick else 32,
                                   max_evaluations=0 if quick else 300)
    noise = 0.01
    data = sample_dataset(true, traj, duration=10.0 if quick else 30.0, rate=100.0, noise=noise, seed=seed)
    rows = {}
    for method in METHODS:
        res = identify(panda, data, free, settings=SolverSettings(method=method))
        m, c, _ = mass_com_inertia_from_parameters(res.payload)
        rows[method] = {
            "mass": m, "mass_error_percent": 100 * abs(m - payload.mass) / payload.mass,
            "com": c.tolist(), "com_error_mm": 1e3 * float(np.linalg.norm(c - np.asarray(payload.com))),
            "consistent": res.certificate.consistent, "certified": res.certificate.certified, "min_eigenvalue": res.certificate.min_eigenvalue,
            "status": res.certificate.status, "time_s": res.timings["total"], "objective": res.certificate.objective,
            "identified_payload_mass": res.flag("payload.mass").identified,
        }
    return {"robot": "panda", "payload": {"mass": payload.mass, "com": list(payload.com)}, "noise_Nm": noise,
            "samples": len(data), "excitation_condition": cond, "methods": rows}


def other_payloads(quick: bool, seed: int) -> dict:
    """The payload job on the Z1 gripper and on the B1 trunk (floating base: base-wrench rows included)."""
    rows = {}
    cases = (("z1", "gripperStator", Payload("gripperStator", 0.8, (0.05, 0.0, 0.02))),
             ("b1", "trunk", Payload("trunk", 5.0, (-0.05, 0.02, 0.12), ((0.02, 0, 0), (0, 0.03, 0), (0, 0, 0.04)))))
    for name, frame, payload in cases:
        robot = RobotModel.from_name(name)
        true = make_true_robot(robot, seed=seed, bounds=PerturbationBounds(0, 0, 0), payload=payload, coulomb=0.2,
                               viscous=0.05)
        free = parse_free(robot, "payload", payload_frame=frame)
        traj, cond = design_excitation(robot, free, seed=seed, n_candidates=4 if quick else 16, base_frequency=0.2)
        noise = np.r_[np.full(3, 0.5), np.full(3, 0.1), np.full(robot.n_actuated, 0.01)] if robot.floating_base \
            else 0.01
        data = sample_dataset(true, traj, duration=6.0 if quick else 30.0, rate=50.0, noise=noise, seed=seed)
        res = identify(robot, data, free, weights=1.0 / np.broadcast_to(noise, (robot.nv,)))
        m, c, _ = mass_com_inertia_from_parameters(res.payload)
        rows[name] = {"frame": frame, "mass": m, "mass_error_percent": 100 * abs(m - payload.mass) / payload.mass,
                      "com_error_mm": 1e3 * float(np.linalg.norm(c - np.asarray(payload.com))),
                      "consistent": res.certificate.consistent, "certified": res.certificate.certified, "samples": len(data), "time_s": res.timings["total"],
                      "payload_mass_identified": res.flag("payload.mass").identified}
    return rows


def b1_z1_arm(quick: bool, seed: int) -> dict:
    robot = RobotModel.from_name("b1_z1")
    arm = robot.chain("arm").joint_names
    # legs unperturbed: they stand for the earlier b1 calibration held fixed (= truth); trunk + arm perturbed
    true = make_true_robot(robot, seed=seed, perturb_bodies=("root_joint",) + arm, coulomb=0.2, viscous=0.05)
    free = parse_free(robot, ["chain:arm", "bodies:root_joint"])
    traj, cond = design_excitation(robot, free, seed=seed, n_candidates=4 if quick else 16, base_frequency=0.2,
                                   max_evaluations=0 if quick else 150)
    noise = np.r_[np.full(3, 0.5), np.full(3, 0.1), np.full(18, 0.01)]
    duration = 5.0 if quick else 20.0
    data = sample_dataset(true, traj, duration=duration, rate=100.0, noise=noise, seed=seed)
    val = sample_dataset(true, traj, duration=5.0, rate=100.0, noise=noise, seed=seed + 1, t0=duration + 1.234)
    rows = {}
    for method in METHODS:
        res = identify(robot, data, free, weights=1.0 / noise, settings=SolverSettings(method=method))
        reg = build_regressor(robot, data, free, res.prior, weights=1.0 / noise)
        ident = analyse(reg.A, reg.names)
        theta_true = res.layout.full_vector(true.true_parameters(), None, true.coulomb, true.viscous)
        beta_t = ident.base(theta_true[res.free_indices])
        beta_i = ident.base(res.theta[res.free_indices])
        inertial = np.array([not (n.startswith("coulomb") or n.startswith("viscous") or n.startswith("offset"))
                             for n in ident.base.names])
        rel = np.abs(beta_i - beta_t)[inertial] / np.maximum(np.abs(beta_t[inertial]), 1e-12)
        ab = reg.A[:, ident.base.independent]
        sd = np.sqrt(np.diag(np.linalg.inv(ab.T @ ab)))[inertial]
        z = (beta_i - beta_t)[inertial] / sd
        sd_rel = sd / np.maximum(np.abs(beta_t[inertial]), 1e-12)
        pred = res.predict(robot, val.q, val.v, val.a)
        rmse = np.sqrt(np.mean((pred - generalized_force_target(val, robot).values) ** 2, axis=0))
        ratio = rmse / noise
        rows[method] = {
            "base_parameters": int(inertial.sum()), "base_rel_error_norm": float(
                np.linalg.norm((beta_i - beta_t)[inertial]) / np.linalg.norm(beta_t[inertial])),
            "base_rel_error_median": float(np.median(rel)), "base_rel_error_max": float(rel.max()),
            "base_within_1pct_fraction": float(np.mean(rel <= 0.01)),
            # errors in units of each base parameter's standard deviation from the noise (base regressor)
            "base_error_z_max": float(np.abs(z).max()), "base_error_z_rms": float(np.sqrt(np.mean(z ** 2))),
            "base_within_1pct_where_sd_below_0.3pct": float(np.mean((rel <= 0.01)[sd_rel < 3e-3])),
            # per base parameter, error relative to the largest base parameter of its body (scale-aware)
            "base_error_over_body_scale_max": float(_body_scaled_max(ident.base.names, beta_i, beta_t, inertial)),
            "validation_rmse_over_noise_max": float(ratio.max()), "validation_rmse_over_noise_mean": float(ratio.mean()),
            "consistent": res.certificate.consistent, "certified": res.certificate.certified, "status": res.certificate.status,
            "time_s": res.timings["total"], "objective": res.certificate.objective,
            "total_mass_identified": res.flag("total_mass").identified,
            "arm_mass_identified": res.flag("chain:arm.mass").identified,
            "trunk_mass_identified": res.flag("root_joint.mass").identified,
        }
    return {"robot": "b1_z1", "free": "chain:arm + trunk (mount)", "samples": len(data), "excitation_condition": cond,
            "methods": rows}


def _body_scaled_max(names, beta_i, beta_t, inertial) -> float:
    body = np.array([n.split(".")[0] for n in names])
    worst = 0.0
    for b in np.unique(body[inertial]):
        sel = inertial & (body == b)
        worst = max(worst, float(np.abs(beta_i - beta_t)[sel].max() / np.abs(beta_t[sel]).max()))
    return worst


def b1_z1_all(quick: bool, seed: int) -> dict:
    robot = RobotModel.from_name("b1_z1")
    true = make_true_robot(robot, seed=seed, coulomb=0.2, viscous=0.05)
    free = parse_free(robot, "all")
    traj, cond = design_excitation(robot, free, seed=seed, n_candidates=2, base_frequency=0.2)
    noise = np.r_[np.full(3, 0.5), np.full(3, 0.1), np.full(18, 0.01)]
    data = sample_dataset(true, traj, duration=3.0 if quick else 10.0, rate=100.0, noise=noise, seed=seed)
    rows = {}
    for method in (("lmi",) if quick else METHODS):  # log-Cholesky takes ~10 s here: full run only
        t0 = time.perf_counter()
        res = identify(robot, data, free, weights=1.0 / noise, settings=SolverSettings(method=method))
        rows[method] = {"time_s": time.perf_counter() - t0, "timings": res.timings,
                        "consistent": res.certificate.consistent, "certified": res.certificate.certified, "status": res.certificate.status,
                        "objective": res.certificate.objective, "n_free": int(res.free_indices.size),
                        "rank": res.identifiability.rank}
    return {"robot": "b1_z1", "free": "all bodies + friction + offsets", "samples": len(data), "methods": rows}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--output", type=Path, default=None,
                        help="results JSON (default tools/benchmarks/results/calibration_sim[_quick].json)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    out = {"config": {"quick": args.quick, "seed": args.seed}, "machine": machine_notes()}
    out["panda_payload"] = p = panda_payload(args.quick, args.seed)
    print(f"(1) Panda payload {p['payload']['mass']} kg, noise {p['noise_Nm']} Nm, {p['samples']} samples")
    print(f"    {'method':<13} {'mass err %':>10} {'CoM err mm':>10} {'consistent':>10} {'certified':>9} {'time s':>7} "
          f"{'objective':>12}")
    for m, r in p["methods"].items():
        print(f"    {m:<13} {r['mass_error_percent']:>10.4f} {r['com_error_mm']:>10.4f} {str(r['consistent']):>10} "
              f"{str(r['certified']):>9} "
              f"{r['time_s']:>7.3f} {r['objective']:>12.6g}")
    out["other_payloads"] = o = other_payloads(args.quick, args.seed)
    for name, r in o.items():
        print(f"    {name:<6} payload on {r['frame']:<14} mass err {r['mass_error_percent']:.4f} %  CoM err "
              f"{r['com_error_mm']:.4f} mm  consistent {r['consistent']} certified {r['certified']}  ({r['samples']} samples, {r['time_s']:.3f} s)")
    out["b1_z1_arm"] = a = b1_z1_arm(args.quick, args.seed)
    print(f"(2) b1_z1 arm + mount, {a['samples']} samples")
    print(f"    {'method':<13} {'#base':>5} {'base err norm':>13} {'median':>9} {'max':>9} {'<=1%':>6} {'body-scaled':>11} "
          f"{'val RMSE/noise max':>18} {'mean':>6} {'consistent':>10} {'time s':>7}")
    for m, r in a["methods"].items():
        print(f"    {m:<13} {r['base_parameters']:>5} {r['base_rel_error_norm']:>13.2e} {r['base_rel_error_median']:>9.2e} "
              f"{r['base_rel_error_max']:>9.2e} {r['base_within_1pct_fraction']:>6.2f} "
              f"{r['base_error_over_body_scale_max']:>11.2e} {r['validation_rmse_over_noise_max']:>18.3f} "
              f"{r['validation_rmse_over_noise_mean']:>6.3f} {str(r['consistent']):>10} {r['time_s']:>7.3f}")
    for m, r in a["methods"].items():
        print(f"    {m:<13} base errors / their noise std: max |z| {r['base_error_z_max']:.2f}, rms "
              f"{r['base_error_z_rms']:.2f}; within 1% where the std is below 0.3%: "
              f"{r['base_within_1pct_where_sd_below_0.3pct']:.2f}")
    r = a["methods"]["lmi"]
    print(f"    flags: total mass identified {r['total_mass_identified']}, arm chain mass {r['arm_mass_identified']}, "
          f"trunk mass {r['trunk_mass_identified']}")
    out["b1_z1_all"] = b = b1_z1_all(args.quick, args.seed)
    print(f"(3) all of b1_z1: {b['methods']['lmi']['n_free']} free parameters, {b['samples']} samples")
    for m, r in b["methods"].items():
        print(f"    {m:<13} time {r['time_s']:.3f} s (solve {r['timings']['solve']:.3f} s) consistent {r['consistent']} "
              f"certified {r['certified']} objective {r['objective']:.8g} rank {r['rank']}  [{r['status']}]")
    out["wall_time_s"] = time.perf_counter() - t0
    save_results("calibration_sim", out, quick=args.quick, output=args.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
