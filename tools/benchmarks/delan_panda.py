"""DeLaN on the 7-DOF Panda: test nMSE of CAD, CAD + friction and DeLaN, from the template of the previous
session to today's (``hybrid-felan train --template delan``: ``DeLaNSettings()`` defaults with friction and
``TEMPLATE_TRAINING["delan"]``), one change at a time.

(a) The in-class simulated Panda, the second seed's protocol: a true robot ``make_true_robot(panda, seed=s,
coulomb=0.3, viscous=0.05)`` (CAD bodies perturbed ±10 % mass / 1 cm CoM / ±10 % inertia), one 500-sample training
trajectory of ``ExcitationConfig(seed=s, dt=dt)`` (50 sinusoids, 0.01 N·m torque noise) and ``TEST_TRAJECTORIES``
noiseless test trajectories drawn with another seed. Two sampling periods (the seed gives none):
``full_period`` samples the 500 points over one fundamental period ``2π/ω_f`` (``dt = 2π/(ω_f · 500)`` = 0.628 s),
so that every trajectory, training or test, covers its whole periodic excitation; ``dt_0.1`` is
``ExcitationConfig``'s default 0.1 s, where one trajectory covers 1/6 of the period and the test configurations
lie outside the training patch (an extrapolation test).
(b) The real Panda (Gaz et al. 2019, ``load_panda_gaz2019``, every 5th sample, ``split_by_time(0.6)``), as
``calibration_panda_real`` does.

nMSE_j = MSE_j / Var(τ_j) on the test set, mean over the 7 joints. CAD + friction is
``calibration.identify(panda, train, parse_free(panda, "friction"))`` (friction and offsets only). ``lstsq`` is a
diagnostic: per joint, least squares on ``[1, q − q̄, tanh(q̇/v_s), q̇]``, the best a locally linear model does.
The DeLaN rows (:data:`VARIANTS`): ``template before`` (joint-limit scaling, potential ×10, offsets; 600
full-batch Adam steps at 3e-3), ``+ converged training`` (the template's training: a cosine schedule from 1e-2),
``+ trig inputs`` (revolute joints read as ``(cos q, sin q)``: today's template). Every fit from scratch starts the
offsets at the training torques' mean (``DeLaNNetwork.start_offsets``).
The cases (protocol × seed, the real Panda) run in ``--workers`` processes (default 2, one torch thread each).

Usage: ``python tools/benchmarks/delan_panda.py [--quick] [--seeds 0 1 2] [--workers 2] [--output PATH] [--folder PATH]``.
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
from hybrid_felan.calibration import identify, parse_free  # noqa: E402
from hybrid_felan.models import DeLaN, DeLaNSettings  # noqa: E402
from hybrid_felan.models.training import TrainingConfig  # noqa: E402
from hybrid_felan.robots import RobotModel  # noqa: E402
from hybrid_felan.sim.excitation import ExcitationConfig, simulate_excitation  # noqa: E402
from hybrid_felan.sim.true_robot import make_true_robot  # noqa: E402
from hybrid_felan.conventions import COULOMB_VELOCITY_SCALE  # noqa: E402

DEFAULT_FOLDER = Path(__file__).resolve().parents[3] / "shared" / "data" / "panda_gaz2019"
TRUE_ROBOT = {"coulomb": 0.3, "viscous": 0.05}
TEST_TRAJECTORIES = 5
#: the previous session's template: joint-limit scaling, potential x10, offsets, 600 full-batch Adam steps at 3e-3
BEFORE = {"settings": {"friction": True, "input_scaling": "joint_limits", "potential_scale": 10.0,
                       "joint_heads": ["offset"]},
          "training": {"epochs": 600, "lr": 3e-3}}


def _template() -> dict:
    """Today's ``hybrid-felan train --template delan`` with friction (read at run time)."""
    from hybrid_felan.tools.commands.train import TEMPLATE_TRAINING

    settings = {k: v for k, v in DeLaNSettings(friction=True).to_dict().items() if k in BEFORE["settings"]}
    return {"settings": settings, "training": dict(TEMPLATE_TRAINING["delan"])}


#: row name -> DeLaN spec; each row changes one thing of the row before
VARIANTS = {
    "template before": BEFORE,
    "+ converged training": {"settings": BEFORE["settings"], "training": _template()["training"]},
    "+ trig inputs": _template(),
}
#: the rows of ``--quick``
QUICK_VARIANTS = ("+ trig inputs",)


def nmse(pred: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """(n,) MSE_j / Var(τ_j)."""
    return np.mean((pred - tau) ** 2, axis=0) / np.var(tau, axis=0)


def lstsq_baseline(train, test) -> np.ndarray:
    """Per-joint least squares on ``[1, q − q̄, tanh(q̇/v_s), q̇]`` (q̄ the training mean): test predictions."""
    mu = train.q.mean(0)

    def feats(d):
        return np.hstack([np.ones((len(d), 1)), d.q - mu, np.tanh(d.v / COULOMB_VELOCITY_SCALE), d.v])

    return feats(test) @ np.linalg.lstsq(feats(train), train.tau, rcond=None)[0]


def fit_delan(panda, train, spec: dict, *, seed: int, epochs_cap: int | None):
    training = dict(spec["training"], seed=seed)
    if epochs_cap is not None:
        training["epochs"] = min(training.get("epochs", TrainingConfig().epochs), epochs_cap)
    t0 = time.perf_counter()
    model = DeLaN(panda, DeLaNSettings(**spec["settings"], seed=seed),
                  training=TrainingConfig(**training)).fit(train)
    return model, time.perf_counter() - t0


def score_all(panda, train, test, *, seed: int, epochs_cap: int | None, variants=tuple(VARIANTS)) -> dict:
    """Rows of one train / test pair: nMSE per joint and mean, wall time of the DeLaN fits."""
    rows = {"cad": {"pred": panda.rnea(test.q, test.v, test.a)}}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the CAD prior's inconsistency warning: calibration_panda_real reports it
        fr = identify(panda, train, parse_free(panda, "friction"))
    rows["cad+friction"] = {"pred": fr.predict(panda, test.q, test.v, test.a)}
    rows["lstsq (diagnostic)"] = {"pred": lstsq_baseline(train, test)}
    for name in variants:
        model, wall = fit_delan(panda, train, VARIANTS[name], seed=seed, epochs_cap=epochs_cap)
        rows[name] = {"pred": model.predict(test.q, test.v, test.a), "fit_s": wall,
                      "train_nmse_mean": float(nmse(model.predict(train.q, train.v, train.a), train.tau).mean())}
    out = {}
    for name, r in rows.items():
        e = nmse(r.pop("pred"), test.tau)
        out[name] = {"nmse_per_joint": e.tolist(), "nmse_mean": float(e.mean()), **r}
    return out


#: protocol name -> sampling period, s
PROTOCOLS = {"full_period": 2 * np.pi / (ExcitationConfig().omega_f * 500), "dt_0.1": 0.1}


def simulated(panda, seed: int, protocol: str, n_test: int, epochs_cap, variants=tuple(VARIANTS)) -> dict:
    dt = PROTOCOLS[protocol]
    true = make_true_robot(panda, seed=seed, **TRUE_ROBOT)
    train = simulate_excitation(true, ExcitationConfig(n_samples=500, dt=dt, seed=seed))
    test = simulate_excitation(true, ExcitationConfig(n_samples=500, dt=dt, seed=1000 + seed, noise_std=0.0,
                                                      n_trajectories=n_test))
    out = score_all(panda, train, test, seed=seed, epochs_cap=epochs_cap, variants=variants)
    return {"dt_s": dt, "train_q_range_rad": np.ptp(train.q, 0).tolist(), "test_q_range_rad": np.ptp(test.q, 0).tolist(),
            "models": out}


def real(panda, folder: Path, step: int, epochs_cap, variants=tuple(VARIANTS)) -> dict | None:
    from hybrid_felan.data.loaders import load_panda_gaz2019

    if not folder.is_dir():
        return None
    data = load_panda_gaz2019(folder)
    data = data.select(np.arange(0, len(data), step))
    train, test = data.split_by_time(0.6)
    return {"step": step, "train_samples": len(train), "test_samples": len(test),
            "models": score_all(panda, train, test, seed=0, epochs_cap=epochs_cap, variants=variants)}


def _run_case(case: tuple):
    """One case in a worker process: ``("simulated", protocol, seed, n_test, variants)`` or ``("real", folder,
    variants)``."""
    torch.set_num_threads(1)
    panda = RobotModel.from_name("panda")
    if case[0] == "real":
        return real(panda, case[1], 5, None, case[2])
    _, protocol, seed, n_test, variants = case
    return simulated(panda, seed, protocol, n_test, None, variants)


def _print_table(title: str, models: dict) -> None:
    print(title)
    print(f"  {'model':<26} " + " ".join(f"{'j' + str(k + 1):>7}" for k in range(7)) + f" {'mean':>8}")
    for name, r in models.items():
        print(f"  {name:<26} " + " ".join(f"{v:>7.4f}" for v in r["nmse_per_joint"]) + f" {r['nmse_mean']:>8.4f}"
              + (f"   (fit {r['fit_s']:.0f} s, train nMSE {r['train_nmse_mean']:.4f})" if "fit_s" in r else ""))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one seed, 2 test trajectories, the full-period "
                        "protocol and today's template only, no real Panda")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--workers", type=int, default=2, help="processes running the cases (1: in this one)")
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument("--folder", type=Path, default=DEFAULT_FOLDER, help="the panda_gaz2019 folder")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    seeds = args.seeds[:1] if args.quick else args.seeds
    cap = None
    n_test = 2 if args.quick else TEST_TRAJECTORIES
    protocols = ("full_period",) if args.quick else tuple(PROTOCOLS)
    variants = QUICK_VARIANTS if args.quick else tuple(VARIANTS)
    cases = [] if args.quick or not args.folder.is_dir() else [("real", args.folder, variants)]  # longest first
    cases += [("simulated", p, s, n_test, variants) for p in protocols for s in seeds]
    if args.workers > 1 and len(cases) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(args.workers, len(cases))) as pool:
            results = list(pool.map(_run_case, cases))
    else:
        results = [_run_case(c) for c in cases]
    real_out = results.pop(0) if cases and cases[0][0] == "real" else None
    sim = {p: {} for p in protocols}
    for case, r in zip(cases[1 if real_out is not None else 0:], results):
        sim[case[1]][str(case[2])] = r
    summary = {}
    for p, by_seed in sim.items():
        names = next(iter(by_seed.values()))["models"]
        summary[p] = {n: float(np.mean([r["models"][n]["nmse_mean"] for r in by_seed.values()])) for n in names}
        for s, r in by_seed.items():
            _print_table(f"simulated Panda, protocol {p}, seed {s} (dt {r['dt_s']:.3f} s): test nMSE", r["models"])
    if real_out is not None:
        _print_table(f"real Panda (every 5th sample, train {real_out['train_samples']} / test "
                     f"{real_out['test_samples']}): test nMSE", real_out["models"])
        summary["real"] = {n: r["nmse_mean"] for n, r in real_out["models"].items()}
    print("mean test nMSE over seeds: " + "; ".join(
        f"{p}: " + ", ".join(f"{n} {v:.4f}" for n, v in s.items()) for p, s in summary.items()))
    out = {"quick": args.quick, "commit": commit(),
           "config": {"seeds": seeds, "true_robot": {**TRUE_ROBOT, "bounds": "PerturbationBounds() defaults"},
                      "train": "ExcitationConfig(n_samples=500, seed=s, dt=dt)", "test_trajectories": n_test,
                      "test": "ExcitationConfig(n_samples=500, seed=1000+s, noise_std=0, n_trajectories=T, dt=dt)",
                      "dt_s": {p: PROTOCOLS[p] for p in protocols},
                      "protocols": list(protocols), "delan_variants": {k: VARIANTS[k] for k in variants},
                      "workers": args.workers,
                      "epochs_cap": cap,
                      "metric": "nMSE_j = MSE_j / Var(tau_j) on the test set, mean over the 7 joints"},
           "simulated": sim, "real": real_out, "summary": summary, "machine": machine_notes(),
           "wall_time_s": time.perf_counter() - t0}
    save_results("delan_panda", out, quick=args.quick, output=args.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
