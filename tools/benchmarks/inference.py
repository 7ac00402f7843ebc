"""One-sample inverse dynamics of every exported NumPy evaluator against Pinocchio ``rnea`` and the torch models.

Side by side in one process, on the same random samples (many short timed blocks, interleaved path by path;
median and best µs per call over the blocks):

* ``pinocchio rnea`` on the robot of each family (``panda`` for DeLaN, ``b1_z1`` for the others);
* the evaluators' ``inverse_dynamics(q, v, a)``: DeLaN (7 DOF), FeLaN, modular FeLaN (a module of ``b1`` and
  ``b1_z1``, exported for ``b1_z1``) and the hybrid model (corrected Pinocchio model + residual networks);
* the torch modules' own one-sample prediction (``terms(...)`` summed, float64, one thread), for the record;
* the reference DeLaN's 0.96 ms per sample (2-DOF robot; issue 8, measured earlier, not run here) as a constant.

Wall-clock medians and minima over the blocks, and the median process-CPU time (less sensitive to the other
processes of a shared machine), all in µs per call; ratios are of wall-clock medians (and minima).

Networks have the families' default sizes (DeLaN 2 × 64, FeLaN / hybrid 2 × 16), seeded and then perturbed
(the cost does not depend on the weights). Each evaluator is checked against its torch module (max relative
difference of the predicted generalised forces). Targets (issue 8): DeLaN at 7 DOF <= 50 µs; every family on
b1_z1 <= 10 × Pinocchio ``rnea``.

Run: ``python tools/benchmarks/inference.py [--quick] [--output PATH]``; writes
``tools/benchmarks/results/inference.json`` by default.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

from hybrid_felan.tools.benchmarks._common import commit, machine_notes, save_results, time_block

RESULTS = Path(__file__).resolve().parent / "results" / "inference.json"
REFERENCE_DELAN_US = 960.0  # the reference DeLaN, 2-DOF robot, one sample (issue 8)
TARGET_DELAN_US = 50.0
TARGET_RATIO = 10.0




def _perturb(module, seed: int, scale: float = 0.3):
    from hybrid_felan.models.lagrangian import perturb_parameters

    return perturb_parameters(module, seed=seed, scale=scale)


def hybrid_pair(robot, width: int, depth: int, seed: int):
    """A hybrid evaluator of the Table I size (corrected body parameters, residual networks, base factor,
    friction; seeded random weights) and the torch ``HybridNetwork`` holding the same residual weights.

    Returns ``(evaluator, network, note)``; ``network`` is None (and ``note`` says why) when the torch module
    cannot be built.
    """
    import torch

    from hybrid_felan.models.export import HybridEvaluator

    rng = np.random.default_rng(seed)
    nets = {}
    for c in robot.chains:
        n = c.nv
        dims = [n] + [width] * depth + [n * (n + 1) // 2 + (3 * n if robot.floating_base else 0)]
        nets[c.name] = [(0.3 * rng.standard_normal((o, i)), 0.1 * rng.standard_normal(o))
                        for i, o in zip(dims[:-1], dims[1:])]
    params = robot.inertial_parameters() * (1 + 0.05 * rng.uniform(-1, 1, (robot.model.nbodies - 1, 1)))
    base_factor = 0.1 * rng.standard_normal(6) if robot.floating_base else None
    ev = HybridEvaluator(robot, inertial_parameters=params, networks=nets, activation="softplus",
                         base_factor=base_factor, coulomb=rng.uniform(0, 1, robot.n_actuated),
                         viscous=rng.uniform(0, 1, robot.n_actuated))
    try:
        from hybrid_felan.models.hybrid import HybridNetwork, HybridSettings

        net = HybridNetwork([robot], HybridSettings(width=width, depth=depth))
        with torch.no_grad():
            for name, layers in nets.items():
                for layer, (W, b) in zip(net.nets[name].layers, layers):
                    layer.weight.copy_(torch.as_tensor(W))
                    layer.bias.copy_(torch.as_tensor(b))
            if base_factor is not None:
                net.part(robot.name).base_factor.copy_(torch.as_tensor(base_factor))
    except Exception as err:  # the torch module is someone else's and may change: report, do not fail
        return ev, None, f"{type(err).__name__}: {err}"
    return ev, net, None


def hybrid_torch_terms(ev, net, q: np.ndarray, v: np.ndarray, a: np.ndarray, *, mass_matrix: bool = False):
    """The torch hybrid's inverse dynamics (N, nv) of a batch — Pinocchio on the corrected robot plus
    ``HybridNetwork.residual_terms`` and the friction — and, with ``mass_matrix``, ``H`` (N, nv, nv) too."""
    import torch

    name = ev.robot.name
    t = lambda x: torch.as_tensor(np.atleast_2d(x))  # noqa: E731
    res = net.residual_terms(name, t(q), t(v), t(a), create_graph=False)
    tau = ev.robot.rnea(q, v, a) + (res["inertial"] + res["coriolis"]).detach().numpy() + ev.friction(v)
    if not mass_matrix:
        return tau
    with torch.no_grad():
        dH = net.residual_mass_matrix(name, t(q)[:, 7 if ev.floating else 0:]).numpy()
    return tau, ev.robot.mass_matrix(q) + dH


def _torch_predict(module, robot_name=None):
    import torch

    def predict(q, v, a):
        t = lambda x: torch.as_tensor(x[None])  # noqa: E731
        args = (t(q), t(v), t(a)) if robot_name is None else (robot_name, t(q), t(v), t(a))
        out = module.terms(*args)
        return (out["inertial"] + out["coriolis"] + out["gravity"] + out["friction"])[0].detach().numpy()

    return predict


def run(quick: bool, seed: int) -> dict:
    import pinocchio as pin
    import torch

    from hybrid_felan.models.delan import DeLaNNetwork, DeLaNSettings
    from hybrid_felan.models.export import export_delan, export_felan
    from hybrid_felan.models.felan import FeLaNNetwork, FeLaNSettings, ModularFeLaNSettings, robot_layout
    from hybrid_felan.robots import RobotModel

    torch.set_num_threads(1)
    robots = {n: RobotModel.from_name(n) for n in ("panda", "b1", "b1_z1")}
    delan_settings, felan_settings = DeLaNSettings(seed=seed), FeLaNSettings(seed=seed)
    modular_settings = ModularFeLaNSettings(seed=seed)
    delan = _perturb(DeLaNNetwork(robots["panda"].nv, delan_settings), seed + 1)
    felan = _perturb(FeLaNNetwork([robot_layout(robots["b1_z1"])], felan_settings), seed + 2)
    modular = _perturb(FeLaNNetwork([robot_layout(robots["b1"]), robot_layout(robots["b1_z1"])], modular_settings),
                       seed + 3)
    hybrid, hybrid_net, hybrid_note = hybrid_pair(robots["b1_z1"], felan_settings.width, felan_settings.depth, seed)
    evaluators = {"delan": export_delan(delan), "felan": export_felan(felan, "b1_z1"),
                  "modular_felan": export_felan(modular, "b1_z1"), "hybrid": hybrid}
    robot_of = {"delan": "panda", "felan": "b1_z1", "modular_felan": "b1_z1", "hybrid": "b1_z1"}
    torch_paths = {"delan": _torch_predict(delan), "felan": _torch_predict(felan, "b1_z1"),
                   "modular_felan": _torch_predict(modular, "b1_z1")}
    if hybrid_net is not None:
        torch_paths["hybrid"] = lambda q, v, a: hybrid_torch_terms(hybrid, hybrid_net, q, v, a)[0]

    rng = np.random.default_rng(seed)
    n_samples = 20 if quick else 200
    samples = {}
    for name in ("panda", "b1_z1"):
        r = robots[name]
        q = r.random_configurations(n_samples, rng)
        samples[name] = list(zip(q, rng.standard_normal((n_samples, r.nv)), rng.standard_normal((n_samples, r.nv))))

    # correctness of each evaluator against its torch path (same samples)
    differences = {}
    for fam, fn in torch_paths.items():
        s = samples[robot_of[fam]][:5]
        ref = np.array([fn(*x) for x in s])
        got = np.array([evaluators[fam].inverse_dynamics(*x) for x in s])
        differences[fam] = float(np.abs(got - ref).max() / max(1.0, np.abs(ref).max()))

    paths = {}
    for name in ("panda", "b1_z1"):
        r = robots[name]
        model, data = r.model, r.new_data()
        paths[f"pinocchio rnea ({name})"] = (name, lambda q, v, a, m=model, d=data: pin.rnea(m, d, q, v, a))
    for fam, ev in evaluators.items():
        paths[f"{fam} evaluator ({robot_of[fam]})"] = (robot_of[fam], ev.inverse_dynamics)
    fast = dict(paths)
    for fam, fn in torch_paths.items():
        paths[f"{fam} torch ({robot_of[fam]})"] = (robot_of[fam], fn)

    repeats, calls, torch_calls = (15, 20, 3) if quick else (200, 50, 10)
    times = {k: [] for k in paths}
    cpu = {k: [] for k in paths}
    for key, (rob, fn) in paths.items():
        time_block(fn, samples[rob], 5)  # warm up
    # short blocks interleaved path by path: on a shared machine a long block is often pre-empted
    for r in range(repeats):
        for key, (rob, fn) in paths.items():
            if key in fast or not quick or r < 3:
                wall, proc = time_block(fn, samples[rob], calls if key in fast else torch_calls)
                times[key].append(wall)
                cpu[key].append(proc)
    med = {k: statistics.median(t) * 1e6 for k, t in times.items()}
    best = {k: min(t) * 1e6 for k, t in times.items()}
    cpu_med = {k: statistics.median(t) * 1e6 for k, t in cpu.items()}
    rows = []
    for key, (rob, _) in paths.items():
        pk = f"pinocchio rnea ({rob})"
        rows.append({"path": key, "robot": rob, "median_us": med[key], "best_us": best[key],
                     "cpu_median_us": cpu_med[key], "ratio_to_pinocchio_median": med[key] / med[pk],
                     "ratio_to_pinocchio_best": best[key] / best[pk], "blocks": len(times[key])})
    rows.append({"path": "reference DeLaN (2-DOF; issue 8, measured earlier, constant)", "robot": None,
                 "median_us": REFERENCE_DELAN_US, "best_us": None, "cpu_median_us": None,
                 "ratio_to_pinocchio_median": None, "ratio_to_pinocchio_best": None, "blocks": 0})
    targets = {"delan_7dof_us": {"target": TARGET_DELAN_US, "median_us": med["delan evaluator (panda)"],
                                 "met": bool(med["delan evaluator (panda)"] <= TARGET_DELAN_US)}}
    for fam in ("felan", "modular_felan", "hybrid"):
        ratio = med[f"{fam} evaluator (b1_z1)"] / med["pinocchio rnea (b1_z1)"]
        targets[f"{fam}_b1_z1_ratio"] = {"target": TARGET_RATIO, "ratio_median": ratio,
                                         "met": bool(ratio <= TARGET_RATIO)}
    return {
        "quick": quick,
        "config": {"seed": seed, "samples": n_samples, "repeats": repeats, "calls_per_block": calls,
                   "torch_calls_per_block": torch_calls, "torch_threads": 1,
                   "delan": {"robot": "panda", "nv": robots["panda"].nv, **delan_settings.to_dict()},
                   "felan": {"robot": "b1_z1", "nv": robots["b1_z1"].nv, **felan_settings.to_dict()},
                   "modular_felan": {"robots": ["b1", "b1_z1"], "exported": "b1_z1", **modular_settings.to_dict()},
                   "hybrid": {"robot": "b1_z1", "width": felan_settings.width, "depth": felan_settings.depth,
                              "weights": "random (seeded), body parameters perturbed by 5 %",
                              "torch_path": "Pinocchio rnea + HybridNetwork.residual_terms"
                              if hybrid_note is None else f"unavailable ({hybrid_note})"}},
        "rows": rows,
        "targets": targets,
        "max_relative_difference_vs_torch": differences,
        "reference_delan_us": REFERENCE_DELAN_US,
        "commit": commit(),
        "machine": machine_notes(),
    }


def print_table(result: dict) -> None:
    print("one-sample inverse dynamics (µs per call; ratios to Pinocchio rnea on the same robot)")
    print(f"{'path':<62}{'median µs':>11}{'best µs':>10}{'CPU µs':>9}{'× rnea':>9}")
    for r in result["rows"]:
        best = "" if r["best_us"] is None else f"{r['best_us']:.1f}"
        cpu = "" if r["cpu_median_us"] is None else f"{r['cpu_median_us']:.1f}"
        ratio = "" if r["ratio_to_pinocchio_median"] is None else f"{r['ratio_to_pinocchio_median']:.1f}"
        print(f"{r['path']:<62}{r['median_us']:>11.1f}{best:>10}{cpu:>9}{ratio:>9}")
    t = result["targets"]
    d = t["delan_7dof_us"]
    print(f"DeLaN 7 DOF: {d['median_us']:.1f} µs (target <= {d['target']:.0f} µs: {'met' if d['met'] else 'NOT met'})")
    for fam in ("felan", "modular_felan", "hybrid"):
        x = t[f"{fam}_b1_z1_ratio"]
        print(f"{fam} on b1_z1: {x['ratio_median']:.1f}x rnea (target <= {x['target']:.0f}x: "
              f"{'met' if x['met'] else 'NOT met'})")
    diffs = ", ".join(f"{k} {v:.1e}" for k, v in result["max_relative_difference_vs_torch"].items())
    print(f"max relative difference evaluator vs torch: {diffs}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small run (< 1 min) for the smoke test")
    parser.add_argument("--output", type=Path, default=None,
                        help=f"results JSON (default results/{RESULTS.stem}[_quick].json)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    result = run(args.quick, args.seed)
    print_table(result)
    save_results("inference", result, quick=args.quick, output=args.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
