"""Hybrid corrections side by side: CAD / parameter hybrid (three variants) / modular FeLaN, same data.

The data: random states (q, ν, ν̇) of ``b1_z1``, generalised forces (base rows included) of a true robot
that differs from CAD by body masses (±10 %), centres of mass (±1 cm per axis), rotational inertias
(±10 %), armature (0.01 kg·m²) and joint friction. Every model trains on the same set with the same
training settings and is scored on the same held-out states: nMSE (mean over the rows of
``mean((τ − τ̂)²)/var(τ)``, %), total-mass error (%) and per-chain mass errors (kg) against the true robot.

Run: ``python tools/benchmarks/hybrid_parameters.py [--quick] [--output PATH]``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from hybrid_felan.tools.benchmarks._common import machine_notes, write_results  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "hybrid_parameters.json"
FULL = {"robot": "b1_z1", "n_train": 4096, "n_test": 2048, "n_traj": 8, "v_scale": 0.5, "epochs": 80,
        "batch_size": 256, "lr": 1e-2, "true_seed": 101, "data_seed": 0,
        "bounds": {"mass": 0.1, "com": 0.01, "inertia": 0.1}, "armature": 0.01, "coulomb": 0.3, "viscous": 0.05}
QUICK = dict(FULL, n_train=256, n_test=128, epochs=2)


def random_states(robot, truth, n, rng, *, n_traj, v_scale, friction):
    """``n`` random states of ``robot`` and the true robot's generalised forces (+ joint friction)."""
    from hybrid_felan.data import CONTACT_FREE_KEY, TrajectoryDataset

    q = robot.random_configurations(n, rng)
    v = v_scale * rng.standard_normal((n, robot.nv))
    a = rng.standard_normal((n, robot.nv))
    tau = truth.rnea(q, v, a)
    tau[:, robot.actuated_v_slice] += friction(v[:, robot.actuated_v_slice])
    traj = np.repeat(np.arange(n_traj), int(np.ceil(n / n_traj)))[:n]
    t = np.zeros(n)
    for k in range(n_traj):
        t[traj == k] = 0.01 * np.arange(int((traj == k).sum()))
    return TrajectoryDataset(t=t, q=q, v=v, a=a, tau=tau, robot=robot.name, trajectory=traj,
                             metadata={CONTACT_FREE_KEY: True})


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small run (smoke test, < 1 min)")
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    cfg = QUICK if args.quick else FULL
    torch.set_num_threads(1)

    from hybrid_felan.models import HybridModel, ModularFeLaN, ModularFeLaNSettings
    from hybrid_felan.models.hybrid import HybridSettings
    from hybrid_felan.models.metrics import nmse_per_joint
    from hybrid_felan.models.training import TrainingConfig
    from hybrid_felan.robots import RobotModel
    from hybrid_felan.conventions import friction_torque
    from hybrid_felan.sim.true_robot import PerturbationBounds, make_true_robot

    cad = RobotModel.from_name(cfg["robot"])
    true = make_true_robot(cad, seed=cfg["true_seed"], bounds=PerturbationBounds(**cfg["bounds"]),
                           armature=cfg["armature"], coulomb=cfg["coulomb"], viscous=cfg["viscous"])
    fr = lambda vj: friction_torque(vj, true.coulomb, true.viscous)  # noqa: E731
    rng = np.random.default_rng(cfg["data_seed"])
    kw = dict(n_traj=cfg["n_traj"], v_scale=cfg["v_scale"], friction=fr)
    train = random_states(cad, true.robot, cfg["n_train"], rng, **kw)
    test = random_states(cad, true.robot, cfg["n_test"], rng, **kw)
    true_chain = {k: float(v.mass) for k, v in true.robot.chain_inertia(true.robot.neutral()).items()}
    cad_chain = {k: float(v.mass) for k, v in cad.chain_inertia(cad.neutral()).items()}
    total = sum(true_chain.values())
    training = TrainingConfig(epochs=cfg["epochs"], batch_size=cfg["batch_size"], lr=cfg["lr"], seed=0)

    net = {"total_mass_guess": total}
    models = {
        "parameter hybrid": lambda: HybridModel(cad, HybridSettings(), training=training),
        "parameter hybrid, total mass given": lambda: HybridModel(cad, HybridSettings(total_mass=total),
                                                                  training=training),
        "parameter hybrid, Adam only": lambda: HybridModel(
            cad, HybridSettings(levenberg_marquardt=False, chain_mass_prior=0.0), training=training),
        "modular FeLaN": lambda: ModularFeLaN(cad, ModularFeLaNSettings(**net), training=training),
    }
    rows = []

    def add(label, pred, masses, fit_s, extra=None):
        err = {k: masses[k] - true_chain[k] for k in masses}
        row = {"model": label, "test_nmse_pct": 100 * float(np.nanmean(nmse_per_joint(test.tau, pred))),
               "total_mass_error_pct": 100 * (sum(masses.values()) - total) / total,
               "chain_mass_error_kg": err, "fit_seconds": fit_s}
        row.update(extra or {})
        rows.append(row)
        print(f"{label:36s} nMSE {row['test_nmse_pct']:9.5f} %  |Δm| total {row['total_mass_error_pct']:+7.3f} %  "
              f"fit {fit_s:6.1f} s  " + " ".join(f"{k} {v:+.3f}" for k, v in err.items()), flush=True)

    add("CAD", cad.rnea(test.q, test.v, test.a), cad_chain, 0.0)
    for label, make in models.items():
        t0 = time.perf_counter()
        model = make().fit(train)
        fit_s = time.perf_counter() - t0
        pred = model.predict(test.q, test.v, test.a)
        ci = model.chain_inertia(cad.neutral())  # one contract: every family reports its chain masses so
        masses = {k: float(np.ravel(v.mass)[0]) for k, v in ci.items()}
        extra = {}
        if isinstance(model, HybridModel):
            extra["learned_armature_mean"] = float(model.corrected_robot().armature.mean())
            if model.warm_start_ is not None:
                extra["warm_start_losses"] = list(model.warm_start_.losses)
        add(label, pred, masses, fit_s, extra)
    write_results(args.output, {"benchmark": "hybrid_parameters", "quick": args.quick, "config": cfg,
                                "true_armature": cfg["armature"], "rows": rows, "machine": machine_notes()})
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
