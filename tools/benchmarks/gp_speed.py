"""GIP speed beside DeLaN, side by side in one run: the 7-DOF GIP fit, and one-sample prediction of both exports
and both torch models.

(a) Fit: ``GIPModel(panda, GIPSettings())`` (all 7 joints, hyperparameters by L-BFGS on the exact marginal
likelihood, then ``α``) on ``simulate_excitation(make_true_robot(panda, seed=0), ExcitationConfig(n_samples=500))``;
wall-clock and process-CPU seconds. Target (issue 12): under 60 s on 2 cores.

(b) One-sample inverse dynamics, µs per call: the GIP's NumPy export (``model.export()``, a ``GIPEvaluator``), the
exported DeLaN (``DeLaN(panda, DeLaNSettings(friction=True)).fit(same data).export()``, a ``DeLaNEvaluator``; a short
training: the cost does not depend on the weights) and the ``predict`` of both torch models, on the same held-out
samples (another excitation seed). Short timed blocks are interleaved path by path (the machine is shared); the
figures are the medians over the blocks (and the best block), ratios of medians. Target: the GIP export no slower
than the DeLaN export. When it is slower, cProfile of the GIP evaluator's one-sample path says where the time goes.
The exported GIP is checked against the torch GIP ``predict`` on the timed samples (max difference, N·m).

Usage: ``python tools/benchmarks/gp_speed.py [--quick] [--output PATH] [--seed S]``; writes
``results/gp_speed[_quick].json`` and a Markdown table beside it (``.md``).
"""

from __future__ import annotations

import argparse
import os
import sys

# one BLAS / torch thread: the machine is shared
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
import cProfile  # noqa: E402
import io  # noqa: E402
import pstats  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from hybrid_felan.tools.benchmarks._common import commit, machine_notes, save_results, time_block  # noqa: E402

FULL = {"n_samples": 500, "gip_iterations": 50, "delan_training": {"epochs": 50, "lr": 3e-3}, "timed_samples": 50,
        "repeats": 60, "calls": 20, "torch_calls": 3, "profile_calls": 2000}
"""``gip_iterations`` is ``GIPSettings``' default; ``delan_training`` a short ``TrainingConfig`` (timing only)."""
QUICK = dict(FULL, n_samples=100, gip_iterations=5, delan_training={"epochs": 3, "lr": 3e-3}, timed_samples=10,
             repeats=8, calls=10, torch_calls=2, profile_calls=200)
"""``--quick`` (< 40 s): 100 training samples, 5 L-BFGS iterations, few blocks."""
TARGET_FIT_S = 60.0
TARGET_EXPORT_RATIO = 1.0
PATHS = ("gip export", "delan export", "gip torch predict", "delan torch predict")


def fit_models(panda, cfg: dict, seed: int):
    """The fitted GIP and DeLaN on the same excitation data, the GIP fit's wall and CPU seconds, the test samples."""
    import torch

    from hybrid_felan.models import DeLaN, DeLaNSettings, GIPModel, GIPSettings
    from hybrid_felan.models.training import TrainingConfig
    from hybrid_felan.sim.excitation import ExcitationConfig, simulate_excitation
    from hybrid_felan.sim.true_robot import make_true_robot

    true = make_true_robot(panda, seed=seed)
    train = simulate_excitation(true, ExcitationConfig(n_samples=cfg["n_samples"]))
    test = simulate_excitation(true, ExcitationConfig(n_samples=cfg["timed_samples"], seed=1000 + seed, noise_std=0.0))
    c0, t0 = time.process_time(), time.perf_counter()
    gip = GIPModel(panda, GIPSettings(iterations=cfg["gip_iterations"])).fit(train)
    fit = {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}
    torch.manual_seed(seed)
    delan = DeLaN(panda, DeLaNSettings(friction=True, seed=seed),
                  training=TrainingConfig(**cfg["delan_training"], seed=seed)).fit(train)
    return gip, delan, fit, test




def time_paths(paths: dict, samples: list, cfg: dict) -> dict:
    """Per path: median and best wall-clock µs per call and the median process-CPU µs (less sensitive to the other
    processes of a shared machine) over ``repeats`` blocks, interleaved path by path."""
    calls = {k: cfg["torch_calls"] if "torch" in k else cfg["calls"] for k in paths}
    for k, fn in paths.items():
        time_block(fn, samples, 2)  # warm up
    times = {k: [] for k in paths}
    for _ in range(cfg["repeats"]):
        for k, fn in paths.items():
            times[k].append(time_block(fn, samples, calls[k]))
    out = {}
    for k, t in times.items():
        wall, cpu = zip(*t)
        out[k] = {"median_us": statistics.median(wall) * 1e6, "best_us": min(wall) * 1e6,
                  "cpu_median_us": statistics.median(cpu) * 1e6, "blocks": len(t), "calls_per_block": calls[k]}
    return out


def profile(fn, samples, calls: int, top: int = 12) -> dict:
    """cProfile of ``calls`` one-sample calls: total µs per call and the ``top`` functions by own time."""
    prof = cProfile.Profile(time.process_time)  # CPU time: the other processes' pre-emptions left out
    prof.enable()
    time_block(fn, samples, calls)
    prof.disable()
    stats = pstats.Stats(prof, stream=io.StringIO())
    rows = []
    for (file, line, name), (cc, nc, tt, ct, _) in stats.stats.items():
        rows.append({"function": f"{Path(file).name}:{line}({name})", "calls_per_sample": nc / calls,
                     "own_us_per_sample": tt / calls * 1e6, "cumulative_us_per_sample": ct / calls * 1e6})
    rows.sort(key=lambda r: -r["own_us_per_sample"])
    return {"calls": calls, "total_us_per_sample": stats.total_tt / calls * 1e6, "top_own_time": rows[:top]}


def run(cfg: dict, seed: int) -> dict:
    import torch

    from hybrid_felan.robots import RobotModel

    torch.set_num_threads(1)
    panda = RobotModel.from_name("panda")
    gip, delan, fit, test = fit_models(panda, cfg, seed)
    gip_ev, delan_ev = gip.export(), delan.export()
    samples = list(zip(test.q, test.v, test.a))
    # the exported GIP against the torch GIP on the timed samples (one sample per call, as timed)
    ref = np.array([gip.predict(*s) for s in samples])
    got = np.array([gip_ev.inverse_dynamics(*s) for s in samples])
    diff = float(np.abs(got - ref).max())
    delan_diff = float(np.abs(np.array([delan_ev.inverse_dynamics(*s) for s in samples])
                              - np.array([delan.predict(*s) for s in samples])).max())
    paths = {"gip export": gip_ev.inverse_dynamics, "delan export": delan_ev.inverse_dynamics,
             "gip torch predict": gip.predict, "delan torch predict": delan.predict}
    timing = time_paths(paths, samples, cfg)
    med = {k: v["median_us"] for k, v in timing.items()}
    ratios = {"gip_export_over_delan_export": med["gip export"] / med["delan export"],
              "gip_torch_over_delan_torch": med["gip torch predict"] / med["delan torch predict"],
              "gip_torch_over_gip_export": med["gip torch predict"] / med["gip export"],
              "delan_torch_over_delan_export": med["delan torch predict"] / med["delan export"],
              "gip_export_over_delan_export_best": timing["gip export"]["best_us"] / timing["delan export"]["best_us"],
              "gip_export_over_delan_export_cpu": timing["gip export"]["cpu_median_us"]
              / timing["delan export"]["cpu_median_us"]}
    slower = ratios["gip_export_over_delan_export"] > TARGET_EXPORT_RATIO
    prof = {"gip export": profile(gip_ev.inverse_dynamics, samples, cfg["profile_calls"])} if slower else {}
    if slower:  # the reference the GIP profile compares with
        prof["delan export"] = profile(delan_ev.inverse_dynamics, samples, cfg["profile_calls"])
    return {
        "config": {**cfg, "seed": seed, "robot": "panda", "torch_threads": 1,
                   "train": f"simulate_excitation(make_true_robot(panda, seed={seed}), "
                            f"ExcitationConfig(n_samples={cfg['n_samples']}))",
                   "timed": f"ExcitationConfig(n_samples={cfg['timed_samples']}, seed={1000 + seed}, noise_std=0)",
                   "gip": gip.settings.to_dict(), "delan": delan.settings.to_dict(),
                   "n_training_samples_in_gip_export": int(gip_ev.x_train.shape[0])},
        "fit": {**fit, "target_s": TARGET_FIT_S, "met": bool(fit["wall_s"] < TARGET_FIT_S),
                "mll_per_sample": gip.mll_.tolist(), "gp_search": gip.optimiser_,
                "converged_joints": sum(bool(r["converged"]) for r in gip.optimiser_)},
        "prediction": timing, "ratios": ratios,
        "targets": {"fit_under_60_s": bool(fit["wall_s"] < TARGET_FIT_S),
                    "gip_export_no_slower_than_delan_export": not slower},
        "gip_export_vs_torch_max_abs_nm": diff, "delan_export_vs_torch_max_abs_nm": delan_diff,
        "torque_max_abs_nm": float(np.abs(ref).max()), "profile": prof,
    }


def markdown(result: dict) -> str:
    f, r = result["fit"], result["ratios"]
    lines = [f"# GIP speed beside DeLaN{' (quick run)' if result['quick'] else ''}", "",
             f"Commit `{result['commit']}`, one thread, load average {result['machine']['load_average_1_5_15min']}.",
             "", f"**Fit** (7-DOF GIP, {result['config']['n_samples']} samples, hyperparameters included): "
             f"{f['wall_s']:.1f} s wall, {f['cpu_s']:.1f} s CPU (target < {f['target_s']:.0f} s: "
             f"{'met' if f['met'] else 'NOT met'}). L-BFGS converged on {f.get('converged_joints', 'n/a')} of 7 "
             f"joints within {result['config']['gip_iterations']} iterations; the others stopped at the limit "
             "(their hyperparameters are the best reached, not a maximum).", "",
             "| one-sample path | median µs | best µs | CPU median µs | blocks × calls |", "|---|---|---|---|---|"]
    for k, t in result["prediction"].items():
        lines.append(f"| {k} | {t['median_us']:.1f} | {t['best_us']:.1f} | {t['cpu_median_us']:.1f} | "
                     f"{t['blocks']} × {t['calls_per_block']} |")
    lines += ["", f"GIP export / DeLaN export: **{r['gip_export_over_delan_export']:.2f}** (best blocks "
              f"{r['gip_export_over_delan_export_best']:.2f}, CPU {r['gip_export_over_delan_export_cpu']:.2f}); "
              f"GIP torch / DeLaN torch {r['gip_torch_over_delan_torch']:.2f}; "
              f"torch / export: GIP {r['gip_torch_over_gip_export']:.1f}, "
              f"DeLaN {r['delan_torch_over_delan_export']:.1f}.",
              "Exported GIP vs torch GIP on the timed samples: max |Δτ| "
              f"{result['gip_export_vs_torch_max_abs_nm']:.2e} N·m "
              f"(torques up to {result['torque_max_abs_nm']:.1f} N·m)."]
    for name, p in result["profile"].items():
        lines += ["", f"cProfile, {name}, one sample ({p['total_us_per_sample']:.1f} µs per sample under the "
                  "profiler):", "", "| function | calls / sample | own µs | cumulative µs |", "|---|---|---|---|"]
        lines += [f"| `{x['function']}` | {x['calls_per_sample']:.0f} | {x['own_us_per_sample']:.1f} | "
                  f"{x['cumulative_us_per_sample']:.1f} |" for x in p["top_own_time"]]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="100 samples, short fits, few blocks (< 40 s)")
    parser.add_argument("--output", type=Path, default=None,
                        help="results JSON (default results/gp_speed[_quick].json); the .md beside it")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    result = {"quick": args.quick, "commit": commit(), **run(QUICK if args.quick else FULL, args.seed),
              "machine": None}
    result["machine"] = machine_notes()
    result["wall_time_s"] = time.perf_counter() - t0
    text = markdown(result)
    print(text)
    path = save_results("gp_speed", result, quick=args.quick, output=args.output)
    from hybrid_felan.io import atomic_write_text

    atomic_write_text(path.with_suffix(".md"), text)
    print(f"wrote {path.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
