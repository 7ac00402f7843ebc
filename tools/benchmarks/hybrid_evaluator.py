"""One-sample cost of the exported hybrid evaluator against Pinocchio's ``crba + nonLinearEffects`` (b1_z1).

Side by side in one process, on the same configurations (many short blocks of 50 calls, interleaved
path by path; medians and minima over the blocks reported):

* ``pinocchio`` — ``pin.crba`` + ``pin.nonLinearEffects`` on the CAD model (the cost the online EKF would
  pay with the nominal model);
* ``evaluator`` — :meth:`HybridEvaluator.evaluate`: ``H(q)`` and ``nle(q, ν)`` of the hybrid model
  (crba + nle of the corrected model, then the residual: one forward pass of the stacked chain networks
  with one tangent and one reverse pass, the factor ``ΔL``, ``ΔH = ΔLᵀΔL``, ``ΔḢν − ½∂(νᵀΔHν)/∂q`` and
  the base term);
* ``evaluator_residual`` — the residual part alone (:meth:`HybridEvaluator.residual_terms`, profile).

The residual networks have width ``--width`` and depth ``--depth`` (default 2 × 16, the Table I size) on every
chain, seeded random weights (the cost does not depend on them), as built by
``tools/benchmarks/inference.py``'s ``hybrid_pair``. The evaluator's output is checked against the torch
module holding the same weights (``HybridNetwork``; max abs difference, float64).

Target (issue 3): evaluator ≤ 10× Pinocchio.

Run: ``python tools/benchmarks/hybrid_evaluator.py [--quick] [--output PATH]``; writes
``tools/benchmarks/results/hybrid_evaluator.json`` by default.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

from hybrid_felan.tools.benchmarks._common import machine_notes, save_results, time_block
from hybrid_felan.tools.benchmarks.inference import hybrid_pair, hybrid_torch_terms

RESULTS = Path(__file__).resolve().parent / "results" / "hybrid_evaluator.json"
TARGET_RATIO = 10.0




def run(quick: bool, robot_name: str, width: int, depth: int, seed: int) -> dict:
    import pinocchio as pin
    import torch

    from hybrid_felan.robots import RobotModel

    torch.set_num_threads(1)
    cad = RobotModel.from_name(robot_name)
    ev, net, note = hybrid_pair(cad, width, depth, seed)
    rng = np.random.default_rng(seed)
    n_samples = 20 if quick else 200
    q = cad.random_configurations(n_samples, rng)
    v = rng.standard_normal((n_samples, cad.nv))
    samples = list(zip(q, v))

    # correctness against the torch module (same samples): H and nle = inverse dynamics at a = 0 − friction
    err = {"H": None, "nle": None}
    if net is not None:
        zero = np.zeros((10, cad.nv))
        tau_t, H_t = hybrid_torch_terms(ev, net, q[:10], v[:10], zero, mass_matrix=True)
        nle_t = tau_t - ev.friction(v[:10])
        out = [ev.evaluate(q[i], v[i]) for i in range(10)]
        err = {"H": max(float(np.abs(o[0] - H_t[i]).max()) for i, o in enumerate(out)),
               "nle": max(float(np.abs(o[1] - nle_t[i]).max()) for i, o in enumerate(out))}

    model_cad, data_cad = cad.model, cad.new_data()

    def pinocchio(qi, vi):
        pin.crba(model_cad, data_cad, qi)
        pin.nonLinearEffects(model_cad, data_cad, qi, vi)

    paths = {"pinocchio": pinocchio, "evaluator": ev.evaluate, "evaluator_residual": ev.residual_terms}
    # many short interleaved blocks: on a shared machine a long block is often pre-empted, and the
    # longer path (the evaluator) more often than Pinocchio; short blocks treat both alike
    repeats, calls = (40, 50) if quick else (400, 50)
    times = {k: [] for k in paths}
    for fn in paths.values():
        time_block(fn, samples, 50)  # warm up
    for _ in range(repeats):
        for name, fn in paths.items():
            times[name].append(time_block(fn, samples, calls)[0])
    med = {k: statistics.median(t) for k, t in times.items()}
    best = {k: min(t) for k, t in times.items()}
    ratio = med["evaluator"] / med["pinocchio"]
    rows = [{"path": k, "median_us": 1e6 * med[k], "best_us": 1e6 * best[k],
             "ratio_to_pinocchio_median": med[k] / med["pinocchio"],
             "ratio_to_pinocchio_best": best[k] / best["pinocchio"]} for k in paths]
    return {
        "quick": quick,
        "config": {"robot": robot_name, "nv": cad.nv, "chains": [c.name for c in cad.chains], "width": width,
                   "depth": depth, "activation": ev.activation, "seed": seed, "samples": n_samples,
                   "repeats": repeats, "calls_per_repeat": calls, "torch_threads": 1,
                   "torch_check": "HybridNetwork with the same weights" if note is None else f"unavailable ({note})"},
        "rows": rows,
        "ratio_evaluator_to_pinocchio": ratio,
        "ratio_best_to_best": best["evaluator"] / best["pinocchio"],
        "target_ratio": TARGET_RATIO,
        "meets_target": bool(ratio <= TARGET_RATIO),
        "max_abs_difference_vs_torch": err,
        "machine": machine_notes(),
    }


def print_table(result: dict) -> None:
    c = result["config"]
    print(f"hybrid evaluator vs Pinocchio on {c['robot']} (nv={c['nv']}, chains {', '.join(c['chains'])}; "
          f"residual nets {c['depth']}x{c['width']} {c['activation']})")
    print(f"{'path':<22}{'median µs':>12}{'best µs':>12}{'× Pinocchio (median)':>24}")
    for r in result["rows"]:
        print(f"{r['path']:<22}{r['median_us']:>12.2f}{r['best_us']:>12.2f}{r['ratio_to_pinocchio_median']:>24.2f}")
    d = result["max_abs_difference_vs_torch"]
    diff = "unavailable" if d["H"] is None else f"H {d['H']:.1e}, nle {d['nle']:.1e}"
    print(f"evaluator / Pinocchio = {result['ratio_evaluator_to_pinocchio']:.2f}x (target <= "
          f"{result['target_ratio']:.0f}x: {'met' if result['meets_target'] else 'NOT met'}); "
          f"max |Δ| vs torch model: {diff}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small run (< 1 min) for the smoke test")
    parser.add_argument("--output", type=Path, default=None,
                        help=f"results JSON (default results/{RESULTS.stem}[_quick].json)")
    parser.add_argument("--robot", default="b1_z1")
    parser.add_argument("--width", type=int, default=16)
    parser.add_argument("--depth", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    result = run(args.quick, args.robot, args.width, args.depth, args.seed)
    print_table(result)
    save_results("hybrid_evaluator", result, quick=args.quick, output=args.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
