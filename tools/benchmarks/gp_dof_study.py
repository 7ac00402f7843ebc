"""The second seed's simulated Panda DOF study (its Fig. 2): test nMSE of GIP, RBF-GP, DeLaN, DNN, the GP residual on
the CAD prior and the hybrid against the number of active joints, and the torque decomposition at 6 DOF.

Protocol (the seed's sec. 6.1, eq. 12). For k in ``--dofs`` the k-DOF Panda is the catalogue Panda with its fingers
and ``panda_joint{k+1..7}`` locked at neutral (Pinocchio's ``buildReducedModel``). Monte-Carlo run ``r``: the true
robot ``make_true_robot(panda_k, seed=r)`` (CAD bodies perturbed, no friction, as the seed's simulator), one training
trajectory ``ExcitationConfig(n_samples=500, dt=dt, seed=r)`` (50 sinusoids, 0.01 N·m torque noise: the config's
defaults) and ``--test-trajectories`` noiseless test trajectories (``seed=10_000 + r``). ``dt = 2π/(ω_f · 500)``
by default: the 500 samples span one fundamental period of the excitation, training and test alike (``--dt``
overrides; with ``ExcitationConfig``'s 0.1 s a trajectory covers a sixth of the period and the test trajectories
reach configurations training never saw).

Metric (the seed's convention): per joint ``nMSE_j = MSE_j / Var(τ_j)`` over the test set, mean over joints, one
value per run; per DOF the median and spread over runs. The decomposition MSE (N·m)² of a term is the mean over
test samples and joints of the squared error of the model's ``decompose`` against the simulator's term.
:func:`findings` checks the seed's claims on these numbers.

Usage: ``python tools/benchmarks/gp_dof_study.py [--runs 10] [--dofs 3 4 5 6 7] [--test-trajectories 10]
[--workers 2] [--dt S] [--quick] [--output PATH]`` (``--runs 50``: the seed's Monte Carlo). The table (``.md``) and
the box plot (``.png``) are written beside the JSON.
"""

from __future__ import annotations

import argparse
import os
import sys

# one BLAS / torch thread per process: the machine is shared
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
import time  # noqa: E402
import warnings  # noqa: E402
from dataclasses import asdict  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from hybrid_felan.tools.benchmarks._common import RESULTS_DIR, commit, machine_notes, save_results  # noqa: E402

__all__ = ["MODELS", "DECOMPOSITION_TERMS", "QUICK", "panda_dof", "build_model", "run_case", "summarise",
           "findings", "markdown", "box_plot", "main"]

#: rows of the study, in table order (``cad``: the CAD model itself, the reference)
MODELS = ("cad", "gip", "rbf_gp", "delan", "dnn", "gip_prior", "hybrid")
LABELS = {"cad": "CAD", "gip": "GIP", "rbf_gp": "RBF-GP", "delan": "DeLaN", "dnn": "DNN",
          "gip_prior": "GP residual on CAD", "hybrid": "hybrid"}
#: terms of the decomposition MSE (the true robot has no friction)
DECOMPOSITION_TERMS = ("inertial", "coriolis", "gravity")
#: the DOF at which the decomposition is reported and GIP is compared with DeLaN (the seed's Fig. 2a-b)
DECOMPOSITION_DOF = 6
TRAIN_SAMPLES = 500
TEST_SEED_OFFSET = 10_000
#: ``--quick``: reduced optimiser budgets (GP marginal-likelihood iterations, epochs of the trained models)
QUICK = {"gp_iterations": 15, "epochs": 40}
#: DeLaN's training here: the template's (``TEMPLATE_TRAINING["delan"]``) with 5000 steps in float32. On this
#: frictionless truth the template's 2000 float64 steps stop short (7 DOF, run 0: training nMSE 0.062, test 0.204
#: against CAD's 0.203); 5000 float32 steps reach training 0.021, test 0.122 in 63 s, as fast as the 2000 float64
#: steps (a step: 11.0 ms in float32, 23.5 ms in float64).
DELAN_OVERRIDES = {"epochs": 5000, "dtype": "float32"}


def delan_training() -> dict:
    """DeLaN's training settings of the study: the template's with :data:`DELAN_OVERRIDES`."""
    from hybrid_felan.tools.commands.train import TEMPLATE_TRAINING

    return {**TEMPLATE_TRAINING["delan"], **DELAN_OVERRIDES}


def panda_dof(k: int):
    """The k-DOF Panda: the catalogue's locked joints (fingers) and ``panda_joint{k+1..7}`` locked at neutral."""
    from hybrid_felan.robots import RobotModel
    from hybrid_felan.robots.catalog import robot_spec

    locked = tuple(robot_spec("panda").locked_joints) + tuple(f"panda_joint{j}" for j in range(k + 1, 8))
    return RobotModel.from_name("panda", locked_joints=locked)


def default_dt() -> float:
    """s, ``2π/(ω_f · 500)``: 500 samples over one fundamental period of ``ExcitationConfig``'s excitation."""
    from hybrid_felan.sim.excitation import ExcitationConfig

    return 2 * np.pi / (ExcitationConfig().omega_f * TRAIN_SAMPLES)


def build_model(name: str, robot, seed: int, *, quick: bool = False):
    """An unfitted model of row ``name`` (:data:`MODELS`) for ``robot``, seeded with the run's ``seed``.

    DeLaN trains with ``hybrid-felan train``'s template training (``TEMPLATE_TRAINING["delan"]``, read here so
    its changes flow in) with :data:`DELAN_OVERRIDES`; the DNN and the hybrid with their defaults. ``quick`` caps
    the GP iterations and the epochs at :data:`QUICK`.
    """
    from hybrid_felan.models import DNN, DeLaN, DeLaNSettings, DNNSettings, GIPModel, GIPSettings, HybridModel
    from hybrid_felan.models import HybridSettings, NominalModel, RBFGPModel, RBFGPSettings
    from hybrid_felan.models.training import TrainingConfig

    def training(**over):
        if quick:
            over["epochs"] = min(over.get("epochs", TrainingConfig().epochs), QUICK["epochs"])
        return TrainingConfig(**over, seed=seed)

    gp = {"iterations": QUICK["gp_iterations"]} if quick else {}
    if name == "cad":
        return NominalModel(robot)
    if name == "gip":
        return GIPModel(robot, GIPSettings(**gp))
    if name == "gip_prior":
        return GIPModel(robot, GIPSettings(prior=True, **gp))
    if name == "rbf_gp":
        return RBFGPModel(robot, RBFGPSettings(**gp))
    if name == "delan":
        return DeLaN(robot, DeLaNSettings(seed=seed), training=training(**delan_training()))
    if name == "dnn":
        return DNN(robot, DNNSettings(seed=seed), training=training() if quick else None)
    if name == "hybrid":
        return HybridModel(robot, HybridSettings(seed=seed), training=training() if quick else None)
    from hybrid_felan.errors import ConfigError, unknown_name_error

    raise unknown_name_error("model", name, MODELS, cls=ConfigError)


def _datasets(robot, seed: int, dt: float, n_test: int):
    from hybrid_felan.sim.excitation import ExcitationConfig, simulate_excitation
    from hybrid_felan.sim.true_robot import make_true_robot

    true = make_true_robot(robot, seed=seed)  # no friction, no armature: the seed's rigid-body truth
    train = simulate_excitation(true, ExcitationConfig(n_samples=TRAIN_SAMPLES, dt=dt, seed=seed))
    test = simulate_excitation(true, ExcitationConfig(n_samples=TRAIN_SAMPLES, dt=dt, noise_std=0.0,
                                                      n_trajectories=n_test, seed=TEST_SEED_OFFSET + seed))
    return train, test


def run_case(case: tuple) -> dict:
    """One Monte-Carlo case ``(k, r, n_test, dt, models, quick)`` (in a worker process): per model the test nMSE per
    joint and its mean, the decomposition MSE per term (N·m)², the fit and prediction wall times (s)."""
    import torch

    from hybrid_felan.errors import HybridFelanError
    from hybrid_felan.models.metrics import decomposition_errors, nmse_per_joint, truth_decomposition

    torch.set_num_threads(1)
    k, r, n_test, dt, models, quick = case
    robot = panda_dof(k)
    train, test = _datasets(robot, r, dt, n_test)
    truth = {t: v for t, v in truth_decomposition(test).items() if t in DECOMPOSITION_TERMS}
    out = {"dof": k, "run": r, "train_q_range_rad": np.ptp(train.q, 0).tolist(),
           "test_q_range_rad": np.ptp(test.q, 0).tolist(), "test_tau_std": test.tau.std(0).tolist(), "models": {}}
    for name in models:
        model = build_model(name, robot, r, quick=quick)
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # training / GP jitter warnings: the scores below say what matters
                model.fit(train)
        except HybridFelanError as err:  # one failed fit (e.g. a GP whose hyperparameters diverge) is a result
            out["models"][name] = {"error": str(err), "nmse_per_joint": [None] * k, "nmse_mean": None,
                                   "fit_s": time.perf_counter() - t0, "predict_s": None,
                                   "decomposition_mse": {t: None for t in DECOMPOSITION_TERMS}}
            print(f"  k={k} run={r} {name:<10} FAILED: {err}", flush=True)
            continue
        fit_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        d = model.decompose(test.q, test.v, test.a)
        predict_s = time.perf_counter() - t0
        e = nmse_per_joint(test.tau, d.total)
        errors = decomposition_errors(d, truth)
        out["models"][name] = {"nmse_per_joint": e.tolist(), "nmse_mean": float(np.mean(e)), "fit_s": fit_s,
                               "predict_s": predict_s,
                               "decomposition_mse": {t: errors[t]["mse"] for t in DECOMPOSITION_TERMS}}
        if hasattr(model, "optimiser_"):  # the GPs' hyperparameter searches: converged or at their limit
            out["models"][name]["gp_search"] = model.optimiser_
        print(f"  k={k} run={r} {name:<10} nMSE {np.mean(e):.3e}  fit {fit_s:6.1f} s", flush=True)
    return out


def _spread(values) -> dict:
    """Median, quartiles, min, max over the runs that gave a value (``None``: a failed fit, counted in
    ``failed``); all None when every run failed."""
    v = np.asarray([x for x in values if x is not None], dtype=float)
    failed = len(values) - v.size
    if v.size == 0:
        return {"median": None, "q1": None, "q3": None, "min": None, "max": None, "n": 0, "failed": failed}
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3), "min": float(v.min()), "max": float(v.max()),
            "n": int(v.size), "failed": failed}


def summarise(cases: list[dict]) -> dict:
    """Per DOF and model the spread (median, quartiles, min, max over runs) of the mean test nMSE, the fit time and
    the decomposition MSE per term; keys are the DOF as text (JSON)."""
    out = {}
    for k in sorted({c["dof"] for c in cases}):
        runs = [c for c in cases if c["dof"] == k]
        names = list(runs[0]["models"])
        out[str(k)] = {n: {"nmse_mean": _spread([c["models"][n]["nmse_mean"] for c in runs]),
                           "fit_s": _spread([c["models"][n]["fit_s"] for c in runs]),
                           "decomposition_mse": {t: _spread([c["models"][n]["decomposition_mse"][t] for c in runs])
                                                 for t in DECOMPOSITION_TERMS}} for n in names}
        for n in names:
            searches = [r for c in runs for r in c["models"][n].get("gp_search") or ()]
            if searches:
                out[str(k)][n]["gp_search"] = {
                    "joints": len(searches), "converged": sum(bool(r["converged"]) for r in searches),
                    "median_iterations": float(np.median([r["iterations"] for r in searches]))}
    return out


def _median(summary: dict, k, model: str, term: str | None = None) -> float:
    row = summary[str(k)][model]
    return (row["nmse_mean"] if term is None else row["decomposition_mse"][term])["median"]


def _growth(summary: dict, model: str) -> float:
    """Slope of log10(median nMSE) against the DOF (decades per joint), least squares over the DOFs run."""
    ks = sorted(int(k) for k in summary)
    return float(np.polyfit(ks, [np.log10(_median(summary, k, model)) for k in ks], 1)[0])


def findings(summary: dict, decomposition_dof: int = DECOMPOSITION_DOF) -> list[dict]:
    """The seed's claims (and the residual's) checked on the medians of :func:`summarise`'s table.

    Returns
    -------
    list of ``{"claim": str, "holds": bool or None, "figures": str}``; ``holds`` is None where the runs do not
    contain what the claim needs (a model or DOF not run, fewer than two DOFs for a growth rate).
    """
    ks = sorted(int(k) for k in summary)
    have = {n for n in set.intersection(*(set(summary[str(k)]) for k in ks))  # models with a score at every DOF
            if all(summary[str(k)][n]["nmse_mean"]["median"] is not None for k in ks)}

    def every_dof(a: str, b: str) -> tuple[bool | None, str]:
        if not {a, b} <= have:
            return None, f"{a} or {b} not run (or no fit)"
        pairs = [(k, _median(summary, k, a), _median(summary, k, b)) for k in ks]
        return all(x < y for _, x, y in pairs), "; ".join(f"{k} DOF: {x:.3g} vs {y:.3g}" for k, x, y in pairs)

    rows = []
    for claim, (a, b) in (("GIP < RBF-GP at every DOF", ("gip", "rbf_gp")),
                          ("DeLaN < DNN at every DOF", ("delan", "dnn"))):
        rows.append((claim, *every_dof(a, b)))
    kd = decomposition_dof
    if {"gip", "delan"} <= have and kd in ks:
        x, y = _median(summary, kd, "gip"), _median(summary, kd, "delan")
        rows.append((f"GIP < DeLaN at {kd} DOF", x < y, f"{x:.3g} vs {y:.3g}"))
    else:
        rows.append((f"GIP < DeLaN at {kd} DOF", None, f"{kd} DOF, GIP or DeLaN not run (or no fit)"))
    if {"gip", "delan"} <= have and len(ks) >= 2:
        x, y = _growth(summary, "gip"), _growth(summary, "delan")
        rows.append(("GIP's nMSE grows slower with DOF than DeLaN's", x < y,
                     f"slope of log10 median nMSE per DOF: {x:+.3f} vs {y:+.3f}"))
    else:
        rows.append(("GIP's nMSE grows slower with DOF than DeLaN's", None, "needs GIP, DeLaN and two DOFs"))
    if {"gip", "delan"} <= have and kd in ks:
        pairs = [(t, _median(summary, kd, "gip", t), _median(summary, kd, "delan", t)) for t in DECOMPOSITION_TERMS]
        rows.append((f"GIP decomposition errors < DeLaN's ({kd} DOF, every term)", all(x < y for _, x, y in pairs),
                     "; ".join(f"{t}: {x:.3g} vs {y:.3g}" for t, x, y in pairs)))
    else:
        rows.append((f"GIP decomposition errors < DeLaN's ({kd} DOF, every term)", None,
                     f"{kd} DOF, GIP or DeLaN not run (or no fit)"))
    rows.append(("GP residual on the prior < plain GIP at every DOF", *every_dof("gip_prior", "gip")))
    return [{"claim": c, "holds": h, "figures": f} for c, h, f in rows]


def _cell(spread: dict, full: bool = True) -> str:
    """``median [q1, q3] (min, max)`` (or ``median [q1, q3]``), with the failed fits counted."""
    if spread["median"] is None:
        return f"all {spread['failed']} fits failed"
    text = ("{median:.3g} [{q1:.3g}, {q3:.3g}] ({min:.3g}, {max:.3g})" if full else
            "{median:.3g} [{q1:.3g}, {q3:.3g}]").format(**spread)
    return text + (f", {spread['failed']} failed" if spread.get("failed") else "")


def markdown(result: dict) -> str:
    """The results as Markdown: protocol, median nMSE table with spreads, decomposition at 6 DOF, fit times,
    findings."""
    cfg, summary = result["config"], result["summary"]
    ks = sorted(summary, key=int)
    names = [n for n in MODELS if n in summary[ks[0]]]
    q_cov = result.get("coverage", {})
    lines = [
        f"# Panda DOF study (second seed, Fig. 2){' — quick run' if result['quick'] else ''}",
        "",
        f"Commit `{result['commit']}`; {cfg['runs']} Monte-Carlo run(s) per DOF, {cfg['test_trajectories']} "
        f"noiseless test trajectories each; wall time {result['wall_time_s']:.0f} s with {cfg['workers']} "
        "worker(s) on a shared 2-core machine. Re-run: `python tools/benchmarks/gp_dof_study.py "
        f"--runs {cfg['runs']} --dofs {' '.join(ks)} --test-trajectories {cfg['test_trajectories']}`.",
        "",
        "**Protocol.** k-DOF Panda: fingers and `panda_joint{k+1..7}` locked at neutral. Run r: true robot "
        "`make_true_robot(panda_k, seed=r)` (CAD bodies perturbed, no friction); training "
        f"`ExcitationConfig(n_samples=500, dt={cfg['dt_s']:.4g}, seed=r)` (other fields at their defaults: "
        f"{cfg['excitation_defaults']}); test the same with `noise_std=0, n_trajectories=T, seed=10000+r`.",
        "",
        f"**Sampling period.** dt = {cfg['dt_s']:.4g} s"
        + (" = 2π/(ω_f · 500): the 500 samples span one fundamental period of the excitation. With "
           "`ExcitationConfig`'s default dt 0.1 s a trajectory covers about a sixth of the period, and test "
           "trajectories visit configurations training never saw (tools/benchmarks/results/delan_panda.json, 7 DOF: "
           "training position range 0.1-0.6 rad per joint against 0.5-1.6 rad in test); the learned models then "
           "extrapolate (DeLaN mean test nMSE 1.15 there against 0.47 over the full period)."
           if cfg["dt_is_full_period"] else " (set by `--dt`, not the full period).")
        + (f" Measured here: median training / test position range per joint "
           f"{q_cov['train_median_rad']:.2f} / {q_cov['test_median_rad']:.2f} rad." if q_cov else ""),
        "",
        f"**Training.** DeLaN: {cfg.get('delan_training', 'n/a')} (the template's training with "
        "`DELAN_OVERRIDES`); "
        "the GPs: `GPSettings`' 50 L-BFGS iterations per joint; DNN and hybrid: their defaults.",
        "",
        "**Metric** (the seed's convention): per joint nMSE_j = MSE_j / Var(τ_j) over the test set, averaged over "
        "the joints, one value per run; below the median over runs with [q1, q3] and (min, max). Decomposition: "
        "MSE (N·m)² of each term of `decompose(q, v, a)` against the simulator's term, averaged over samples and "
        "joints (the seed's Fig. 2b; no nMSE since the first joint's gravity torque is identically zero). "
        "Black boxes (RBF-GP, DNN) decompose by zeroed inputs (seed sec. 5).",
        "",
        "## Test nMSE (mean over joints), median over runs",
        "",
        "| model | " + " | ".join(f"{k} DOF" for k in ks) + " |",
        "|---|" + "---|" * len(ks),
    ]
    for n in names:
        lines.append(f"| {LABELS[n]} | " + " | ".join(_cell(summary[k][n]["nmse_mean"]) for k in ks) + " |")
    kd = str(cfg["decomposition_dof"])
    if kd in summary:
        per_joint = {n: np.median([c["models"][n]["nmse_per_joint"] for c in result["cases"]
                                   if str(c["dof"]) == kd and c["models"][n]["nmse_mean"] is not None], axis=0)
                     for n in names}
        lines += ["", f"## Test nMSE per joint at {kd} DOF, median over runs (the seed's Fig. 2a)", "",
                  "| model | " + " | ".join(f"joint {j + 1}" for j in range(int(kd))) + " |",
                  "|---|" + "---|" * int(kd)]
        lines += [f"| {LABELS[n]} | " + " | ".join(f"{x:.3g}" for x in per_joint[n]) + " |" for n in names]
        lines += ["", f"## Decomposition MSE (N·m)² at {kd} DOF, median [q1, q3] over runs", "",
                  "| model | " + " | ".join(DECOMPOSITION_TERMS) + " |", "|---|" + "---|" * len(DECOMPOSITION_TERMS)]
        for n in names:
            lines.append(f"| {LABELS[n]} | " + " | ".join(
                _cell(summary[kd][n]["decomposition_mse"][t], full=False) for t in DECOMPOSITION_TERMS) + " |")
    load = result.get("machine", {}).get("load_average_1_5_15min")
    lines += ["", "## Fit wall time (s), median over runs", "",
              f"{cfg['workers']} worker process(es), one thread each, on a machine shared with other jobs (load "
              f"average at the end {', '.join(f'{x:.1f}' for x in load) if load else 'n/a'}): compare the rows "
              "with each other, not with other runs.", "",
              "| model | " + " | ".join(f"{k} DOF" for k in ks) + " |", "|---|" + "---|" * len(ks)]
    for n in names:
        lines.append(f"| {LABELS[n]} | " + " | ".join(f"{summary[k][n]['fit_s']['median']:.1f}" for k in ks) + " |")
    gp_rows = [n for n in names if "gp_search" in summary[ks[0]][n]]
    if gp_rows:
        lines += ["", "## GP hyperparameter searches: joints whose L-BFGS converged / all joint fits (median "
                  "iterations)", "",
                  "The rest stopped at the iteration limit or at a failed line-search step: their hyperparameters "
                  "are the best reached, not a maximum of the marginal likelihood.", "",
                  "| model | " + " | ".join(f"{k} DOF" for k in ks) + " |", "|---|" + "---|" * len(ks)]
        for n in gp_rows:
            cells = [summary[k][n].get("gp_search") for k in ks]
            lines.append(f"| {LABELS[n]} | " + " | ".join(
                f"{c['converged']} / {c['joints']} ({c['median_iterations']:.0f})" if c else "-" for c in cells) + " |")
    lines += ["", "## Findings (computed from the medians above)", "", "| claim | holds? | figures |", "|---|---|---|"]
    for f in result["findings"]:
        holds = {True: "yes", False: "**no**", None: "not run"}[f["holds"]]
        lines.append(f"| {f['claim']} | {holds} | {f['figures']} |")
    small = sorted({(c["dof"], j + 1) for c in result["cases"] for j, x in enumerate(c.get("test_tau_std", ()))
                    if x < 2 * result["config"]["excitation_defaults"].get("noise_std", 0.0)})
    if small:
        lines += ["", "Note: test torque standard deviation below twice the training noise on (DOF, joint) "
                  f"{', '.join(map(str, small))} in some run: there the training torques are mostly noise, the "
                  "joint's nMSE is large for every learned model and dominates the mean over joints."]
    lines += ["", f"Box plot: `{Path(result['plot']).name}` (the seed's Fig. 2c)." if result.get("plot") else ""]
    return "\n".join(lines) + "\n"


def box_plot(cases: list[dict], path: Path, models=MODELS) -> Path:
    """The seed's Fig. 2c: per DOF one box per model of the runs' mean test nMSE (log axis), written to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hybrid_felan.io import atomic_file

    ks = sorted({c["dof"] for c in cases})
    names = [n for n in models if n in cases[0]["models"]]
    width = 0.8 / len(names)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(ks) + 3), 4.5))
    colours = plt.get_cmap("tab10")
    for i, n in enumerate(names):
        data = [[c["models"][n]["nmse_mean"] for c in cases if c["dof"] == k and c["models"][n]["nmse_mean"]
                 is not None] for k in ks]
        pos = [j + (i - (len(names) - 1) / 2) * width for j in range(len(ks))]
        bp = ax.boxplot(data, positions=pos, widths=width * 0.9, patch_artist=True, manage_ticks=False,
                        medianprops={"color": "black"}, showfliers=False)
        for box in bp["boxes"]:
            box.set(facecolor=colours(i), alpha=0.6)
        for x, d in zip(pos, data):  # the runs themselves (few runs make thin boxes)
            ax.plot([x] * len(d), d, ".", color=colours(i), markersize=4)
        ax.plot([], [], "s", color=colours(i), label=LABELS[n])
    ax.set_xticks(range(len(ks)), [str(k) for k in ks])
    ax.set_yscale("log")
    ax.set_xlabel("DOF (active joints)")
    ax.set_ylabel("test nMSE, mean over joints")
    ax.set_title(f"Simulated Panda, {len(cases) // len(ks)} run(s) per DOF")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    with atomic_file(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=120)
    plt.close(fig)
    return Path(path)


def main(argv=None) -> int:
    from hybrid_felan.io import atomic_write_text
    from hybrid_felan.sim.excitation import ExcitationConfig

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10, help="Monte-Carlo runs per DOF (the seed's: 50)")
    parser.add_argument("--dofs", type=int, nargs="+", default=[3, 4, 5, 6, 7], choices=range(1, 8),
                        metavar="K", help="active joints of the Panda (1..7)")
    parser.add_argument("--test-trajectories", type=int, default=10)
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    parser.add_argument("--dt", type=float, default=None, help="sampling period, s (default: 2π/(ω_f·500), "
                        "one fundamental period over the 500 samples)")
    parser.add_argument("--workers", type=int, default=2, help="processes running the cases (1: in this one)")
    parser.add_argument("--quick", action="store_true", help=f"1 run, 3 DOF, 2 test trajectories, {QUICK} (< 60 s)")
    parser.add_argument("--output", type=Path, default=None, help="results JSON (default results/gp_dof_study.json, "
                        "_quick.json for --quick); the .md and .png are written beside it")
    args = parser.parse_args(argv)
    if args.runs < 1 or args.test_trajectories < 1 or args.workers < 1:
        parser.error("--runs, --test-trajectories and --workers must be >= 1")
    if args.dt is not None and not (np.isfinite(args.dt) and args.dt > 0):
        parser.error(f"--dt must be finite and > 0 (s), got {args.dt}")
    if args.quick:
        args.runs, args.dofs, args.test_trajectories = 1, [3], 2
    dt = default_dt() if args.dt is None else args.dt
    t0 = time.perf_counter()
    dofs = sorted(set(args.dofs))
    # the longest cases first, so the pool's last minutes are not one 7-DOF case alone
    cases = [(k, r, args.test_trajectories, dt, tuple(args.models), args.quick)
             for k in sorted(dofs, reverse=True) for r in range(args.runs)]
    if args.workers > 1 and len(cases) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(args.workers, len(cases))) as pool:
            results = list(pool.map(run_case, cases))
    else:
        results = [run_case(c) for c in cases]
    results.sort(key=lambda c: (c["dof"], c["run"]))
    summary = summarise(results)
    defaults = {k: v for k, v in asdict(ExcitationConfig()).items() if k not in ("n_samples", "dt", "seed")}

    path = Path(args.output) if args.output is not None else \
        RESULTS_DIR / f"gp_dof_study{'_quick' if args.quick else ''}.json"
    out = {
        "quick": args.quick, "commit": commit(),
        "config": {"runs": args.runs, "dofs": dofs, "test_trajectories": args.test_trajectories,
                   "models": list(args.models), "dt_s": dt, "dt_is_full_period": args.dt is None,
                   "train_samples": TRAIN_SAMPLES, "test_seed_offset": TEST_SEED_OFFSET,
                   "excitation_defaults": defaults, "true_robot": "make_true_robot(panda_k, seed=r): "
                   "PerturbationBounds() defaults, no friction, no armature",
                   "delan_training": delan_training(), "quick_budgets": QUICK if args.quick else None,
                   "decomposition_dof": DECOMPOSITION_DOF, "workers": args.workers,
                   "metric": "nMSE_j = MSE_j / Var(tau_j) over the test set, mean over joints, per run; "
                             "decomposition MSE (N m)^2 over test samples and joints"},
        "coverage": {"train_median_rad": float(np.median(np.concatenate([c["train_q_range_rad"] for c in results]))),
                     "test_median_rad": float(np.median(np.concatenate([c["test_q_range_rad"] for c in results])))},
        "summary": summary, "findings": findings(summary), "cases": results,
        "plot": str(path.with_suffix(".png")), "machine": machine_notes(),
        "wall_time_s": time.perf_counter() - t0,
    }
    box_plot(results, path.with_suffix(".png"), models=args.models)
    save_results("gp_dof_study", out, quick=args.quick, output=path)
    atomic_write_text(path.with_suffix(".md"), markdown(out))
    print(f"wrote {path.with_suffix('.md')} and {path.with_suffix('.png')}")
    for f in out["findings"]:
        print(f"  {f['claim']}: {f['holds']} ({f['figures']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
