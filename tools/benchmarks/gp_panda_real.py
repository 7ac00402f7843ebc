"""Real Panda (Gaz et al. 2019): every model of issue 12 on one train / test split, test nMSE per joint and fit time.

The split is ``calibration_panda_real``'s and ``delan_panda``'s: ``load_panda_gaz2019``, every ``step``-th sample
(5 of 1 kHz; ``--quick`` 20), ``split_by_time(0.6)`` (the later 40 % is the test part). Models, on that split:

- ``training mean``: the training torques' mean, the reference a learned model must beat;
- ``cad``: ``panda.rnea`` of the CAD model;
- ``cad+friction``: ``calibration.identify(panda, train, parse_free(panda, "friction"))`` (friction, offsets);
- ``identified (lmi)``: the consistent identification of all body parameters, friction and offsets, with
  ``calibration_panda_real``'s "identified (lmi)" settings (collision boxes grown 2 cm, ``weights="auto"``,
  mass bounds ``DEFAULT_MASS_BOUNDS``, ridge 1e-4 towards CAD);
- ``gip (friction)``: ``GIPModel(panda, GIPSettings(friction=True))``;
- ``gip residual on cad (friction)``: ``GIPSettings(prior=True, friction=True)``, the GPs on ``τ − rnea_CAD``;
- ``rbf-gp``: ``RBFGPModel`` (ARD RBF kernel on ``[q, q̇, q̈]``);
- ``dnn``: ``DNN`` (2 × 512, sigmoid), ``TrainingConfig()``;
- ``delan``: ``DeLaN(panda, DeLaNSettings(friction=True))`` with ``TEMPLATE_TRAINING["delan"]`` of
  ``hybrid-felan train`` (read at run time);
- ``hybrid``: ``HybridModel(panda, HybridSettings(friction=True))`` (its defaults), ``TrainingConfig()``.

The exact GPs train on every ``gp_train_step``-th sample of the same training part (504 of 2520: the seed's
500-sample size; at 2520 samples one marginal-likelihood evaluation of one joint took ~9 s on this shared machine,
three L-BFGS iterations of the 7 GPs 190 s) and are scored on the whole test part, as every other model.
nMSE_j = MSE_j / Var(τ_j) on the test part, mean over the 7 joints; fit times are wall-clock seconds.

Usage: ``python tools/benchmarks/gp_panda_real.py [--quick] [--folder PATH] [--output PATH] [--models NAME ...]``;
writes ``results/gp_panda_real[_quick].json`` and a Markdown table beside it (``.md``). A full run of a
``--models`` subset replaces those rows of the results it finds at the output path and keeps the others, each row
with the commit of the run that made it.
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

from hybrid_felan.tools.benchmarks._common import commit, machine_notes, save_results  # noqa: E402

DEFAULT_FOLDER = Path(__file__).resolve().parents[3] / "shared" / "data" / "panda_gaz2019"
FULL = {"step": 5, "train_fraction": 0.6, "gp_train_step": 5, "gp_iterations": 50, "training": {},
        "delan_training": None, "box_margin": 0.02, "regularization": 1e-4}
"""``training``: the DNN's and the hybrid's ``TrainingConfig`` beside its defaults; ``delan_training`` None:
``TEMPLATE_TRAINING["delan"]``."""
QUICK = dict(FULL, step=20, gp_train_step=5, gp_iterations=5, training={"epochs": 3},
             delan_training={"epochs": 30, "lr": 3e-3})
"""``--quick`` (< 40 s): every 20th sample, GPs on 126 samples with 5 L-BFGS iterations, short trainings."""
MODELS = ("training mean", "cad", "cad+friction", "identified (lmi)", "gip (friction)",
          "gip residual on cad (friction)", "rbf-gp", "dnn", "delan", "hybrid")


def load_split(folder: Path, step: int, train_fraction: float):
    """The real Panda log, every ``step``-th sample, split by time: ``(train, test)`` TrajectoryDatasets."""
    from hybrid_felan.data.loaders import load_panda_gaz2019

    data = load_panda_gaz2019(folder)
    data = data.select(np.arange(0, len(data), step))
    return data.split_by_time(train_fraction)


def makers(panda, train, cfg: dict) -> dict:
    """Model name -> ``fit()`` returning ``(predict(q, v, a) -> (N, 7) N·m, training samples used)``."""
    from hybrid_felan.calibration import SolverSettings, collision_boxes, identify, parse_free
    from hybrid_felan.calibration.identification import DEFAULT_MASS_BOUNDS
    from hybrid_felan.models import (DNN, DeLaN, DeLaNSettings, GIPModel, GIPSettings, HybridModel, HybridSettings,
                                     RBFGPModel, RBFGPSettings)
    from hybrid_felan.models.training import TrainingConfig

    n = len(train)
    gp_train = train.select(np.arange(0, n, cfg["gp_train_step"]))
    iters = cfg["gp_iterations"]
    training = TrainingConfig(**cfg["training"])
    delan_training = cfg["delan_training"]
    if delan_training is None:
        from hybrid_felan.tools.commands.train import TEMPLATE_TRAINING  # the lead changes DeLaN: read it now

        delan_training = TEMPLATE_TRAINING["delan"]
    boxes = collision_boxes(panda, margin=cfg["box_margin"])

    def identified(free, **kw):
        res = identify(panda, train, parse_free(panda, free), boxes=boxes, **kw)
        return (lambda q, v, a: res.predict(panda, q, v, a)), n

    def model(m, data):
        m.fit(data)
        return (m.predict, len(data), m, data) if hasattr(m, "optimiser_") else (m.predict, len(data))

    mean = train.tau.mean(0)
    return {
        "training mean": lambda: ((lambda q, v, a: np.broadcast_to(mean, q.shape).copy()), n),
        "cad": lambda: (panda.rnea, 0),
        "cad+friction": lambda: identified("friction"),
        "identified (lmi)": lambda: identified(
            "all", weights="auto", mass_bounds=DEFAULT_MASS_BOUNDS,
            settings=SolverSettings(method="lmi", regularization=cfg["regularization"])),
        "gip (friction)": lambda: model(GIPModel(panda, GIPSettings(friction=True, iterations=iters)), gp_train),
        "gip residual on cad (friction)": lambda: model(
            GIPModel(panda, GIPSettings(prior=True, friction=True, iterations=iters)), gp_train),
        "rbf-gp": lambda: model(RBFGPModel(panda, RBFGPSettings(iterations=iters)), gp_train),
        "dnn": lambda: model(DNN(panda, training=training), train),
        "delan": lambda: model(DeLaN(panda, DeLaNSettings(friction=True),
                                     training=TrainingConfig(**delan_training)), train),
        "hybrid": lambda: model(HybridModel(panda, HybridSettings(friction=True), training=training), train),
    }, delan_training


#: multiples of a joint's median training posterior std above which :func:`posterior_check` flags a test sample
FLAG_FACTORS = (5, 10, 20, 50)


def posterior_check(model, panda, train, test) -> dict:
    """Does the GP's posterior std say where it is wrong? Per joint on the test part: the correlation of |error|
    with the posterior std, the fraction of errors within 2 std, and, for each factor k of :data:`FLAG_FACTORS`,
    the fraction of samples whose std exceeds k × the joint's median std on the GP's training samples and the
    test nMSE when those samples take the CAD torque instead (the prior alone: for the GP residual on CAD a
    fallback to its prior; an analysis, no model here does it). ``train``: the GP's training samples."""
    from hybrid_felan.models.metrics import nmse_per_joint

    post = model.posterior(test.q, test.v, test.a)
    std = post.std
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gpytorch: "the input matches the stored training data"
        train_std = np.median(model.posterior(train.q, train.v, train.a).std, axis=0)
    err = post.mean - test.tau
    cad = panda.rnea(test.q, test.v, test.a)
    out = {"corr_abs_error_std": [float(np.corrcoef(np.abs(err[:, j]), std[:, j])[0, 1]) for j in range(7)],
           "within_2_std": np.mean(np.abs(err) < 2 * std, axis=0).tolist(),
           "median_train_std_nm": train_std.tolist(), "median_test_std_nm": np.median(std, axis=0).tolist(),
           "flagged": {}}
    for k in FLAG_FACTORS:
        flag = std > k * train_std
        e = nmse_per_joint(test.tau, np.where(flag, cad, post.mean))
        out["flagged"][str(k)] = {"fraction": flag.mean(0).tolist(), "nmse_per_joint_cad_where_flagged": e.tolist(),
                                  "nmse_mean_cad_where_flagged": float(e.mean())}
    return out


def run(panda, train, test, cfg: dict, names=MODELS) -> tuple[dict, dict]:
    """Fit and score ``names`` on one split: rows ``{name: {nmse_per_joint, nmse_mean, fit_s, train_samples}}``."""
    from hybrid_felan.models.metrics import nmse_per_joint

    make, delan_training = makers(panda, train, cfg)
    rows = {}
    for name in names:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the CAD prior's inconsistency warning: calibration_panda_real reports it
            predict, used, *gp = make[name]()
        fit_s = time.perf_counter() - t0
        e = nmse_per_joint(test.tau, predict(test.q, test.v, test.a))
        rows[name] = {"nmse_per_joint": e.tolist(), "nmse_mean": float(e.mean()), "fit_s": fit_s,
                      "train_samples": used, "commit": commit()}
        if gp:  # a GP: each joint's marginal-likelihood search, and what its posterior variance says
            search = gp[0].optimiser_
            rows[name].update(gp_search=search, converged_joints=sum(bool(r["converged"]) for r in search),
                              posterior_check=posterior_check(gp[0], panda, gp[1], test))
        print(f"  {name:<32} " + " ".join(f"{v:>8.4f}" for v in e) + f" {e.mean():>8.4f}  fit {fit_s:7.1f} s",
              flush=True)
    return rows, delan_training


def markdown(result: dict) -> str:
    """The results table (test nMSE per joint, mean, fit time, training samples) in Markdown."""
    head = ["model"] + [f"j{k + 1}" for k in range(7)] + ["mean", "fit s", "train samples"]
    cfg = result["config"]
    lines = [f"# Real Panda (Gaz 2019): test nMSE{' (quick run)' if result['quick'] else ''}", "",
             f"Every {cfg['step']}th sample of 1 kHz, `split_by_time({cfg['train_fraction']})`: train "
             f"{result['train_samples']}, test {result['test_samples']} samples; the GPs train on every "
             f"{cfg['gp_train_step']}th training sample. nMSE_j = MSE_j / Var(τ_j) on the test part. "
             f"Commit `{result['commit']}`.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in result["results"].items():
        lines.append(f"| {name} | " + " | ".join(f"{v:.4f}" for v in r["nmse_per_joint"])
                     + f" | **{r['nmse_mean']:.4f}** | {r['fit_s']:.1f} | {r['train_samples']} |")
    searches = [f"{name} {r['converged_joints']} / 7" for name, r in result["results"].items() if "gp_search" in r]
    if searches:
        lines += ["", f"GP marginal-likelihood searches ({cfg['gp_iterations']} L-BFGS iterations): joints converged "
                  f"{'; '.join(searches)} (the others stopped at the limit: best reached, not a maximum)."]
    checks = {name: r["posterior_check"] for name, r in result["results"].items() if "posterior_check" in r}
    if checks:
        lines += ["", "## Does the GP's posterior std say where it is wrong? (test part, per joint)", "",
                  "corr = correlation of |error| with the posterior std; in 2σ = fraction of errors within 2 std; "
                  "std train / test = median posterior std (N·m) on the GP's training samples / on the test part. "
                  "Flagged at k: samples whose std exceeds k × the training median, scored with the CAD torque "
                  "there (an analysis of a fallback to the prior, not a model).", "",
                  "| GP | quantity | " + " | ".join(f"j{j + 1}" for j in range(7)) + " | mean |",
                  "|" + "---|" * 10]
        for name, c in checks.items():
            for label, key in (("corr", "corr_abs_error_std"), ("in 2σ", "within_2_std"),
                               ("std train", "median_train_std_nm"), ("std test", "median_test_std_nm")):
                lines.append(f"| {name} | {label} | " + " | ".join(f"{v:.3f}" for v in c[key]) + " | |")
            for k, f in c["flagged"].items():
                lines.append(f"| {name} | flagged at {k}: fraction | " + " | ".join(f"{v:.3f}" for v in f["fraction"])
                             + " | |")
                lines.append(f"| {name} | flagged at {k}: nMSE, CAD there | " + " | ".join(
                    f"{v:.4f}" for v in f["nmse_per_joint_cad_where_flagged"])
                    + f" | **{f['nmse_mean_cad_where_flagged']:.4f}** |")
    commits = sorted({r.get("commit") or result["commit"] for r in result["results"].values()} - {result["commit"]})
    if commits:
        lines += ["", "Rows from earlier runs (kept by a `--models` run): "
                  + "; ".join(f"{', '.join(n for n, r in result['results'].items() if r.get('commit') == c)} at "
                              f"`{c}`" for c in commits) + "."]
    return "\n".join(lines) + "\n"


def kept_rows(output: Path | None, rows: dict, n_train: int, n_test: int) -> dict:
    """``rows`` merged into the rows of the full results at ``output`` (default ``results/gp_panda_real.json``) made
    on the same split, in :data:`MODELS` order; each kept row carries its run's commit."""
    from hybrid_felan.tools.benchmarks._common import RESULTS_DIR, merge_rows

    path = Path(output) if output is not None else RESULTS_DIR / "gp_panda_real.json"
    return merge_rows(path, rows, MODELS, lambda old: old.get("results", {}),
                      lambda old: (old.get("train_samples"), old.get("test_samples")) == (n_train, n_test))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="every 20th sample, short fits (< 40 s)")
    parser.add_argument("--folder", type=Path, default=DEFAULT_FOLDER, help="the panda_gaz2019 folder")
    parser.add_argument("--output", type=Path, default=None,
                        help="results JSON (default results/gp_panda_real[_quick].json); the .md beside it")
    parser.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS), metavar="NAME",
                        help=f"a subset of: {', '.join(MODELS)}")
    args = parser.parse_args(argv)
    if not args.folder.is_dir():
        print(f"data folder {args.folder} not found: nothing to do")
        return 0
    import torch

    from hybrid_felan.robots import RobotModel

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    cfg = QUICK if args.quick else FULL
    panda = RobotModel.from_name("panda")
    train, test = load_split(args.folder, cfg["step"], cfg["train_fraction"])
    print(f"real Panda: train {len(train)} / test {len(test)} samples (every {cfg['step']}th of 1 kHz); test nMSE")
    print(f"  {'model':<32} " + " ".join(f"{'j' + str(k + 1):>8}" for k in range(7)) + f" {'mean':>8}")
    rows, delan_training = run(panda, train, test, cfg, [m for m in MODELS if m in args.models])
    if not args.quick and set(rows) != set(MODELS):
        rows = kept_rows(args.output, rows, len(train), len(test))
    result = {"quick": args.quick, "commit": commit(),
              "config": {**cfg, "delan_training": delan_training, "folder": str(args.folder),
                         "metric": "nMSE_j = MSE_j / Var(tau_j) on the test part (split_by_time, later part), "
                                   "mean over the 7 joints"},
              "train_samples": len(train), "test_samples": len(test), "results": rows,
              "machine": machine_notes(), "wall_time_s": time.perf_counter() - t0}
    path = save_results("gp_panda_real", result, quick=args.quick, output=args.output)
    from hybrid_felan.io import atomic_write_text

    atomic_write_text(path.with_suffix(".md"), markdown(result))
    print(f"wrote {path.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
