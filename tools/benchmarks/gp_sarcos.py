"""SARCOS (real 7-DOF arm, no URDF): robot-free GIP-GP, RBF-GP and DNN on a split by time; the SGPR scale study.

Data: ``hybrid_felan.data.load_sarcos`` on ``../shared/data/sarcos`` (the GPML test split, 4449 samples, one
trajectory), split by time with ``split_by_time(0.6)``: the first 60 % of the samples train, the last 40 % test.

Models, robot-free (SARCOS has no URDF, so no CAD prior):

- ``gip``: ``GIPModel(None, GIPSettings(joint_kinds=("revolute",) * 7, friction=True))`` — with the seed's
  friction kernel (sec. 6.2, real data) — on the SGPR approximation with 500 inducing points and
  ``GIPSettings``' 50 L-BFGS iterations. The exact GIP on the 2669 training samples costs about 27 s per L-BFGS
  iteration for the 7 joints (measured at commit abb6e7b: 945 s for 5 iterations, test nMSE 0.634 against the
  SGPR's 0.195 at the same 5 iterations), so its 50-iteration search does not fit the budget;
- ``rbf_gp``: ``RBFGPModel(None, RBFGPSettings(n_dof=7))`` (ARD squared-exponential on ``[q, q̇, q̈]``), exact,
  50 iterations; ``rbf_gp_sgpr_<m>``: the same on m inducing points (SGPR beside SGPR);
- ``dnn``: the seed's 2 × 512 sigmoid DNN (``hybrid_felan.models.DNN``);
- ``mean``: the training mean of each joint torque (the floor every model must beat).

Metric: on the test split, nMSE_j = MSE_j / Var(τ_j) (Var the test torques' population variance) per joint, and
its mean over the 7 joints; fit times in seconds (one thread); for each GP the joints whose L-BFGS search
converged (``optimiser_``).

``--scale`` adds the inducing-point study (without it a full run keeps the scale block of the results it replaces,
with that block's commit) on a simulated Panda (``RobotModel.from_name("panda")``, uniform random
configurations, standard-normal velocities and accelerations, 0.01 N·m torque noise on the training set, 1000
noiseless test states): the exact GIP on 1500 samples against SGPR with m = 250 / 500 on the same training set,
and SGPR (m = 500) at 20 000 samples. Every GP there takes 5 L-BFGS iterations (the exact 7-DOF GIP's time and
memory grow as N³ and N²: the exact 5000-sample fit does not fit the 2-core budget).

``--posterior-scale`` adds the approximation's cost at the exact GP's limit, free of the hyperparameter search: the
hyperparameters of a 50-iteration exact search on 500 samples of that simulated Panda (seed 1), then, with those
hyperparameters fixed, the exact posterior on 5000 samples against SGPR with m = 250 / 500 / 1000 on the same
5000 (a warm-started refit with 0 iterations), 1000 noiseless test states; without the flag a full run keeps the
block of the results it replaces.

``--quick``: every 10th sample of each split (267 / 178 samples), GIP 6 and RBF 10 L-BFGS iterations, DNN 80
epochs: < 40 s.

Usage: ``python tools/benchmarks/gp_sarcos.py [--quick] [--scale] [--posterior-scale] [--models NAME ...]
[--data FOLDER] [--output PATH]`` (results JSON and a Markdown table beside it).
"""

from __future__ import annotations

import argparse
import os
import sys

# one BLAS / torch thread: the machine is shared
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from hybrid_felan.tools.benchmarks._common import commit, machine_notes, save_results  # noqa: E402

DEFAULT_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "sarcos"
N_DOF = 7
TRAIN_FRACTION = 0.6
FULL = {"stride": 1, "gp_iterations": {"gip": 50, "rbf_gp": 50}, "gip_inducing": 500, "dnn_epochs": 300,
        "rbf_sgpr_m": (500,)}
QUICK = {"stride": 10, "gp_iterations": {"gip": 6, "rbf_gp": 10}, "gip_inducing": None, "dnn_epochs": 80,
         "rbf_sgpr_m": ()}
POSTERIOR_SCALE = {"n_search": 500, "search_iterations": 50, "n": 5000, "m": (250, 500, 1000), "n_test": 1000,
                   "noise_std": 0.01, "seed": 1}
SCALE = {"iterations": 5, "n_exact": 1500, "m": (250, 500), "n_large": 20000, "m_large": 500, "n_test": 1000,
         "noise_std": 0.01, "seed": 0}


def nmse(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(n,) MSE_j / Var(τ_j) over the samples (population variance of the truth)."""
    return ((pred - truth) ** 2).mean(0) / truth.var(0)


def _models(cfg: dict):
    from hybrid_felan.models import DNN, DNNSettings
    from hybrid_felan.models.gp import GIPModel, GIPSettings, RBFGPModel, RBFGPSettings
    from hybrid_felan.models.training import TrainingConfig

    kinds = ("revolute",) * N_DOF
    it = cfg["gp_iterations"]
    gip = GIPSettings(joint_kinds=kinds, friction=True, iterations=it["gip"])
    if cfg["gip_inducing"]:
        gip = gip.replace(approximation="inducing", n_inducing=cfg["gip_inducing"])
    rbf = RBFGPSettings(n_dof=N_DOF, iterations=it["rbf_gp"])
    out = {"gip": lambda: GIPModel(None, gip), "rbf_gp": lambda: RBFGPModel(None, rbf)}
    for m in cfg["rbf_sgpr_m"]:
        out[f"rbf_gp_sgpr_{m}"] = lambda m=m: RBFGPModel(None, rbf.replace(approximation="inducing", n_inducing=m))
    out["dnn"] = lambda: DNN(None, DNNSettings(n_dof=N_DOF, seed=0),
                             training=TrainingConfig(epochs=cfg["dnn_epochs"], batch_size=256, lr=1e-3, seed=0))
    return out


def _score(pred, test) -> dict:
    e = nmse(pred, test.tau)
    return {"nmse_per_joint": e.tolist(), "nmse_mean": float(e.mean())}


def run_sarcos(data_folder: Path, quick: bool, names=None) -> dict:
    """Fit every model (or those in ``names``) on the time split of SARCOS; test nMSE per joint and fit times."""
    import warnings

    from hybrid_felan.data import load_sarcos

    cfg = QUICK if quick else FULL
    data = load_sarcos(data_folder)
    train, test = data.split_by_time(TRAIN_FRACTION)
    if cfg["stride"] > 1:
        train, test = (d.select(np.arange(0, len(d), cfg["stride"])) for d in (train, test))
    rows = {"mean": _score(np.broadcast_to(train.tau.mean(0), test.tau.shape), test)}
    for name, make in _models(cfg).items():
        if names is not None and name not in names:
            continue
        model = make()
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            model.fit(train)
        fit_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        pred = model.predict(test.q, test.v, test.a)
        row = {**_score(pred, test), "fit_s": fit_s, "predict_s": time.perf_counter() - t0,
               "train_nmse_mean": float(nmse(model.predict(train.q, train.v, train.a), train.tau).mean())}
        if hasattr(model, "approximation_"):
            row["approximation"] = model.approximation_
            row["support_points"] = int(model.x_train_.shape[0])
            row["gp_search"] = model.optimiser_
            row["converged_joints"] = sum(bool(r["converged"]) for r in model.optimiser_)
        row["warnings"] = sorted({str(w.message).splitlines()[0] for w in caught
                                  if issubclass(w.category, UserWarning)})
        row["commit"] = commit()
        rows[name] = row
        print(f"  {name:<14} test nMSE {row['nmse_mean']:.4f}  (fit {fit_s:.1f} s)", flush=True)
    return {"train_samples": len(train), "test_samples": len(test), "models": rows}


def simulated_panda(seed: int):
    """The catalogue Panda and ``states(n, noise)``: n uniform random configurations, standard-normal velocities
    and accelerations, the Panda's torques plus ``noise`` N·m Gaussian noise (one seeded stream, in call order)."""
    from hybrid_felan.data.dataset import TrajectoryDataset
    from hybrid_felan.robots import RobotModel

    panda = RobotModel.from_name("panda")
    rng = np.random.default_rng(seed)

    def states(n, noise):
        q = panda.random_configurations(n, rng)
        v, a = rng.standard_normal((n, N_DOF)), rng.standard_normal((n, N_DOF))
        tau = panda.rnea(q, v, a)
        return TrajectoryDataset(t=np.arange(n) * 0.01, q=q, v=v, a=a,
                                 tau=tau + noise * rng.standard_normal(tau.shape), robot="panda")

    return panda, states


def run_scale() -> dict:
    """Exact GIP vs SGPR on a simulated Panda (module docstring)."""
    import resource

    from hybrid_felan.models.gp import GIPModel, GIPSettings

    s = SCALE
    panda, states = simulated_panda(s["seed"])
    test = states(s["n_test"], 0.0)
    large = states(s["n_large"], s["noise_std"])
    train = large.select(np.arange(s["n_exact"]))
    cases = [("exact", train, None)] + [(f"sgpr_{m}", train, m) for m in s["m"]]
    cases.append((f"sgpr_{s['m_large']}_at_{s['n_large']}", large, s["m_large"]))
    rows = {}
    for name, data, m in cases:
        settings = GIPSettings(iterations=s["iterations"], approximation="exact" if m is None else "inducing",
                               n_inducing=m or 1)
        t0 = time.perf_counter()
        model = GIPModel(panda, settings).fit(data)
        fit_s = time.perf_counter() - t0
        rows[name] = {**_score(model.predict(test.q, test.v, test.a), test), "fit_s": fit_s,
                      "train_samples": len(data), "n_inducing": m,
                      "max_rss_gb_so_far": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6}
        print(f"  {name:<18} test nMSE {rows[name]['nmse_mean']:.4f}  (fit {fit_s:.1f} s)", flush=True)
    exact = rows["exact"]["nmse_mean"]
    for r in rows.values():
        r["nmse_ratio_to_exact"] = r["nmse_mean"] / exact
    return {"config": dict(s), "models": rows}


def run_posterior_scale() -> dict:
    """The exact GIP against SGPR at ``n`` samples with the same hyperparameters (module docstring)."""
    import resource

    from hybrid_felan.models.gp import GIPModel, GIPSettings

    s = POSTERIOR_SCALE
    panda, states = simulated_panda(s["seed"])
    test, data = states(s["n_test"], 0.0), states(s["n"], s["noise_std"])
    model = GIPModel(panda, GIPSettings(iterations=s["search_iterations"], approximation="exact"), warm_start=True)
    t0 = time.perf_counter()
    model.fit(data.select(np.arange(s["n_search"])))
    search = {"samples": s["n_search"], "fit_s": time.perf_counter() - t0, "gp_search": model.optimiser_,
              **_score(model.predict(test.q, test.v, test.a), test)}  # the exact GP on the search's samples
    print(f"  hyperparameters from {s['n_search']} samples in {search['fit_s']:.1f} s", flush=True)
    rows, exact = {}, None
    for name, m in [("exact", None)] + [(f"sgpr_{m}", m) for m in s["m"]]:
        # a warm-started refit with 0 iterations: the searched hyperparameters on all n samples
        model.settings = model.settings.replace(iterations=0, approximation="exact" if m is None else "inducing",
                                                n_inducing=m or 1)
        t0 = time.perf_counter()
        model.fit(data)
        fit_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        pred = model.predict(test.q, test.v, test.a)
        exact = pred if exact is None else exact
        rows[name] = {**_score(pred, test), "fit_s": fit_s, "predict_s": time.perf_counter() - t0,
                      "train_samples": s["n"], "n_inducing": m,
                      "mean_gap_to_exact": float(np.abs(pred - exact).max() / np.abs(exact).max()),
                      "max_rss_gb_so_far": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6}
        print(f"  {name:<10} test nMSE {rows[name]['nmse_mean']:.5f}  (fit {fit_s:.1f} s)", flush=True)
    for r in rows.values():
        r["nmse_ratio_to_exact"] = r["nmse_mean"] / rows["exact"]["nmse_mean"]
    return {"config": dict(s), "search": search, "models": rows}


def markdown(result: dict) -> str:
    """The tables of the results JSON."""
    s = result["sarcos"]
    head = "| model | " + " | ".join(f"j{k + 1}" for k in range(N_DOF)) + " | mean | fit (s) | notes |"
    lines = [f"# SARCOS, split by time {TRAIN_FRACTION:g} / {1 - TRAIN_FRACTION:g} "
             f"({s['train_samples']} train / {s['test_samples']} test samples{', quick' if result['quick'] else ''})",
             "", f"Commit {result['commit']}. Test nMSE_j = MSE_j / Var(tau_j), mean over the 7 joints.", "",
             head, "|" + "---|" * (N_DOF + 4)]
    for name, r in s["models"].items():
        note = r.get("approximation", "")
        if "support_points" in r:
            note += f", {r['support_points']} support points"
        if "converged_joints" in r:
            note += f", L-BFGS converged on {r['converged_joints']} / {N_DOF} joints"
        lines.append(f"| {name} | " + " | ".join(f"{v:.4f}" for v in r["nmse_per_joint"])
                     + f" | {r['nmse_mean']:.4f} | {r.get('fit_s', 0.0):.1f} | {note} |")
    older = {r.get("commit") for r in s["models"].values()} - {None, result["commit"]}
    for c in sorted(older):
        lines += ["", f"Rows kept from commit {c} (a `--models` run): "
                  + ", ".join(n for n, r in s["models"].items() if r.get("commit") == c) + "."]
    if result.get("scale"):
        c = result["scale"]["config"]
        kept = result.get("scale_commit") not in (None, result["commit"])
        lines += ["", f"## Exact GIP vs SGPR, simulated Panda ({c['iterations']} L-BFGS iterations, "
                  f"{c['n_test']} test states)", ""]
        if kept:
            lines += [f"From commit {result['scale_commit']} (not re-run here: `--scale` re-runs it, about 15 min).",
                      ""]
        lines += [ "| model | train samples | m | test nMSE | ratio to exact | "
                  "fit (s) |", "|---|---|---|---|---|---|"]
        for name, r in result["scale"]["models"].items():
            lines.append(f"| {name} | {r['train_samples']} | {r['n_inducing'] or '-'} | {r['nmse_mean']:.4f} | "
                         f"{r['nmse_ratio_to_exact']:.2f} | {r['fit_s']:.1f} |")
    p = result.get("posterior_scale")
    if p:
        c = p["config"]
        lines += ["", f"## Exact GIP vs SGPR at {c['n']} samples, the same hyperparameters", "",
                  f"Simulated Panda (as above, seed {c['seed']}); hyperparameters of a "
                  f"{c['search_iterations']}-iteration exact search on the first {c['n_search']} samples ({p['search']['fit_s']:.0f} s), then each "
                  f"approximation's posterior on all {c['n']} (a warm-started refit with 0 iterations); "
                  f"{c['n_test']} noiseless test states"
                  + (f"; from commit {result['posterior_scale_commit']}" if result.get("posterior_scale_commit")
                     not in (None, result["commit"]) else "") + ".", "",
                  f"The exact GP on the {c['n_search']} search samples alone: test nMSE "
                  f"{p['search']['nmse_mean']:.5f}.",
                  "", "| model | m | test nMSE | ratio to exact | max abs(mean − exact mean) / max abs(exact mean) | "
                  "fit (s) | peak RSS (GB) |", "|---|---|---|---|---|---|---|"]
        for name, r in p["models"].items():
            lines.append(f"| {name} | {r['n_inducing'] or '-'} | {r['nmse_mean']:.5f} | {r['nmse_ratio_to_exact']:.2f} "
                         f"| {r['mean_gap_to_exact']:.2e} | {r['fit_s']:.1f} | {r['max_rss_gb_so_far']:.2f} |")
    return "\n".join(lines) + "\n"


def previous_block(output: Path | None, key: str = "scale") -> tuple[dict | None, str | None]:
    """The ``key`` block and its commit of the full results a run without its flag replaces (None, None when
    there are none)."""
    import json

    from hybrid_felan.tools.benchmarks._common import RESULTS_DIR

    path = Path(output) if output is not None else RESULTS_DIR / "gp_sarcos.json"
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return None, None
    if not old.get(key):
        return None, None
    return old[key], old.get(f"{key}_commit") or old.get("commit")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="every 10th sample, fewer iterations (< 40 s)")
    parser.add_argument("--scale", action="store_true", help="add the exact-vs-SGPR study on a simulated Panda")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the sarcos folder (or its .mat file)")
    parser.add_argument("--posterior-scale", action="store_true",
                        help="add the exact-vs-SGPR posterior study at 5000 samples (same hyperparameters)")
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument("--models", nargs="+", default=None, metavar="NAME",
                        help="fit only these rows (of a full run: the others are kept from the results at --output, "
                             "each with its commit)")
    args = parser.parse_args(argv)
    import torch

    from hybrid_felan.errors import HybridFelanError
    from hybrid_felan.io import atomic_write_text

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    cfg = QUICK if args.quick else FULL
    rows = ["mean", *_models(cfg)]
    unknown = sorted(set(args.models or ()) - set(rows))
    if unknown:
        print(f"gp_sarcos: error: unknown model(s) {', '.join(unknown)}; rows: {', '.join(rows)}", file=sys.stderr)
        return 2
    try:
        sarcos = run_sarcos(args.data, args.quick, args.models)
    except HybridFelanError as err:
        print(f"gp_sarcos: error: {err}", file=sys.stderr)
        return 2
    if args.models is not None and not args.quick:
        from hybrid_felan.tools.benchmarks._common import RESULTS_DIR, merge_rows

        path = args.output if args.output is not None else RESULTS_DIR / "gp_sarcos.json"
        sarcos["models"] = merge_rows(path, sarcos["models"], rows, lambda old: old["sarcos"]["models"],
                                      lambda old: (old["sarcos"]["train_samples"], old["sarcos"]["test_samples"])
                                      == (sarcos["train_samples"], sarcos["test_samples"]))
    out = {"quick": args.quick, "commit": commit(),
           "config": {"data": str(args.data), "split": f"split_by_time({TRAIN_FRACTION})", "stride": cfg["stride"],
                      "gp_iterations": cfg["gp_iterations"], "gp_optimizer": "lbfgs", "gip_friction": True,
                      "dnn": {"width": 512, "depth": 2, "activation": "sigmoid", "epochs": cfg["dnn_epochs"],
                              "batch_size": 256, "lr": 1e-3},
                      "gip_inducing": cfg["gip_inducing"], "rbf_sgpr_m": list(cfg["rbf_sgpr_m"]),
                      "metric": "nMSE_j = MSE_j / Var(tau_j) on the test split (population variance), mean over "
                                "the 7 joints"},
           "sarcos": sarcos, "scale": None, "scale_commit": None, "posterior_scale": None,
           "posterior_scale_commit": None, "machine": machine_notes(), "wall_time_s": None}
    for key, flag, run in (("scale", args.scale, run_scale), ("posterior_scale", args.posterior_scale,
                                                               run_posterior_scale)):
        if flag:
            out[key], out[f"{key}_commit"] = run(), out["commit"]
        elif not args.quick:
            out[key], out[f"{key}_commit"] = previous_block(args.output, key)
    out["wall_time_s"] = time.perf_counter() - t0
    path = save_results("gp_sarcos", out, quick=args.quick, output=args.output)
    atomic_write_text(path.with_suffix(".md"), markdown(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
