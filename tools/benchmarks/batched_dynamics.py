"""Batched nominal dynamics of ``RobotModel`` against a bare loop of Pinocchio calls (throughput, samples/s).

For each quantity (RNEA, CRBA, joint-torque regressor, and ABA used by the free-floating simulator) the same
preallocated inputs ``q (N, nq)``, ``v, a (N, nv)`` go through

- **bare**: ``for i in range(N): out[i] = pin.rnea(model, data, q[i], v[i], a[i])`` into a preallocated
  ``out`` (one ``pin.Data``, nothing else);
- **batched**: ``robot.rnea(q, v, a)`` (input checks, per-thread data, output allocation included);
- **bare, fresh output** (diagnostic): the bare loop writing into an output allocated at each call, as the
  batched API does; the gap between "bare" and "bare, fresh output" is the cost of first-touching a new
  output array (page faults), which dominates for the regressor (N × nv × 10·n_bodies doubles);
- **batched, out=** (only if ``RobotModel`` methods accept an ``out`` array): the API filling a
  preallocated output.

Repeats are interleaved (bare, batched, bare, batched, ... with the order alternating) so that machine load
hits both alike; the figure is the median over repeats. Target: batched keeps at least 70 % of the bare
loop's throughput.

Clock: the machines are shared (6 processes on 2 cores): a call of a few milliseconds is often preempted,
so wall-clock times are bimodal (measured: 8.6 µs/sample when not preempted, 29-49 µs when preempted, same
code). The primary figure is therefore the calling thread's CPU time (``time.thread_time``, user + system,
so page faults of a fresh output count); the wall-clock medians are recorded beside it.

Run: ``python tools/benchmarks/batched_dynamics.py [--quick]``; writes ``tools/benchmarks/results/batched_dynamics.json``.
"""

from __future__ import annotations

import argparse
import inspect
import sys
import time
from pathlib import Path

import numpy as np

from hybrid_felan.tools.benchmarks._common import machine_notes, write_results  # noqa: E402
import pinocchio as pin

from hybrid_felan.robots import RobotModel

RESULTS = Path(__file__).resolve().parent / "results" / "batched_dynamics.json"
TARGET = 0.70


def make_ops(robot: RobotModel, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> dict:
    """name -> (bare loop callable, batched callable), both returning the (N, ...) result."""
    model, data = robot.model, robot.new_data()
    n, nv = q.shape[0], robot.nv
    out_vec = np.empty((n, nv))
    out_mat = np.empty((n, nv, nv))
    out_reg = np.empty((n, nv, 10 * robot.n_bodies))
    tau = robot.rnea(q, v, a)

    def bare_rnea(out=None):
        out = out_vec if out is None else out
        for i in range(n):
            out[i] = pin.rnea(model, data, q[i], v[i], a[i])
        return out

    def bare_crba(out=None):
        out = out_mat if out is None else out
        for i in range(n):
            out[i] = pin.crba(model, data, q[i])
        return out

    def bare_regressor(out=None):
        out = out_reg if out is None else out
        for i in range(n):
            out[i] = pin.computeJointTorqueRegressor(model, data, q[i], v[i], a[i])
        return out

    def bare_aba(out=None):
        out = out_vec if out is None else out
        for i in range(n):
            out[i] = pin.aba(model, data, q[i], v[i], tau[i])
        return out

    specs = {
        "rnea": (bare_rnea, robot.rnea, (q, v, a), out_vec),
        "crba": (bare_crba, robot.mass_matrix, (q,), out_mat),
        "regressor": (bare_regressor, robot.regressor, (q, v, a), out_reg),
        "aba": (bare_aba, robot.aba, (q, v, tau), out_vec),
    }
    ops = {}
    for name, (bare, method, inputs, buffer) in specs.items():
        shape = buffer.shape
        variants = {
            "bare": bare,
            "batched": lambda method=method, inputs=inputs: method(*inputs),
            "bare_fresh": lambda bare=bare, shape=shape: bare(np.empty(shape)),
        }
        if "out" in inspect.signature(method).parameters:
            own = np.empty(shape)
            variants["batched_out"] = lambda method=method, inputs=inputs, own=own: method(*inputs, out=own)
        ops[name] = variants
    return ops


def _time(fn) -> tuple[float, float]:
    """(thread CPU time, wall time) of one call, s."""
    cpu, wall = time.thread_time(), time.perf_counter()
    fn()
    return time.thread_time() - cpu, time.perf_counter() - wall


def run(robot_name: str, n: int, repeats: int, warmup: int, seed: int) -> dict:
    robot = RobotModel.from_name(robot_name)
    rng = np.random.default_rng(seed)
    q = robot.random_configurations(n, rng)
    v = rng.standard_normal((n, robot.nv))
    a = rng.standard_normal((n, robot.nv))
    ops = make_ops(robot, q, v, a)
    rows = []
    for name, variants in ops.items():
        # same numbers from every path (the benchmark compares equal work)
        ref = np.array(variants["bare"](), copy=True)
        gap = max(float(np.abs(fn() - ref).max()) for fn in variants.values())
        for _ in range(warmup):
            for fn in variants.values():
                fn()
        times = {key: [] for key in variants}
        walls = {key: [] for key in variants}
        order = list(variants)
        for r in range(repeats):
            for key in (order if r % 2 == 0 else order[::-1]):
                cpu, wall = _time(variants[key])
                times[key].append(cpu)
                walls[key].append(wall)
        med = {key: float(np.median(ts)) for key, ts in times.items()}
        med_wall = {key: float(np.median(ts)) for key, ts in walls.items()}
        ratio = med["bare"] / med["batched"]
        row = {
            "quantity": name, "samples": n,
            "bare_samples_per_s": n / med["bare"], "batched_samples_per_s": n / med["batched"],
            "bare_us_per_sample": 1e6 * med["bare"] / n, "batched_us_per_sample": 1e6 * med["batched"] / n,
            "ratio_batched_over_bare": ratio, "target": TARGET, "pass": bool(ratio >= TARGET),
            "bare_fresh_output_samples_per_s": n / med["bare_fresh"],
            "ratio_batched_over_bare_fresh_output": med["bare_fresh"] / med["batched"],
            "wall_bare_samples_per_s": n / med_wall["bare"], "wall_batched_samples_per_s": n / med_wall["batched"],
            "wall_ratio_batched_over_bare": med_wall["bare"] / med_wall["batched"],
            "max_abs_difference": gap, "cpu_times_s": times, "wall_times_s": walls,
        }
        if "batched_out" in med:
            row["batched_out_samples_per_s"] = n / med["batched_out"]
            row["ratio_batched_out_over_bare"] = med["bare"] / med["batched_out"]
        rows.append(row)
        extra = f"  (with out=: {med['bare'] / med['batched_out']:.3f})" if "batched_out" in med else ""
        print(f"{name:<10} {n / med['bare']:>12.0f} {n / med['batched']:>12.0f} {n / med['bare_fresh']:>12.0f} "
              f"{1e6 * med['bare'] / n:>9.2f} {1e6 * med['batched'] / n:>9.2f} {ratio:>7.3f}  "
              f"{'PASS' if ratio >= TARGET else 'FAIL'}{extra}", flush=True)
    return {"robot": robot_name, "nq": robot.nq, "nv": robot.nv, "n_bodies": robot.n_bodies, "rows": rows}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small version (< 1 min) for the smoke test")
    parser.add_argument("--robot", default="b1_z1")
    parser.add_argument("--samples", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=41)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    config = {"robot": args.robot, "samples": args.samples, "repeats": args.repeats, "warmup": 2, "seed": args.seed,
              "target_ratio": TARGET, "statistic": "median over interleaved repeats",
              "clock": "time.thread_time (thread CPU time); wall-clock medians recorded as wall_*"}
    if args.quick:
        config.update(samples=200, repeats=3, warmup=1)
    print(f"Batched RobotModel dynamics vs a bare pin loop on {config['robot']}, {config['samples']} samples, "
          f"{config['repeats']} interleaved repeats (medians of thread CPU time)")
    print(f"{'quantity':<10} {'bare /s':>12} {'batched /s':>12} {'fresh out /s':>12} {'bare µs':>9} "
          f"{'batch µs':>9} {'ratio':>7}  target >= {TARGET:.2f}")
    result = run(config["robot"], config["samples"], config["repeats"], config["warmup"], args.seed)
    out = {"benchmark": "batched_dynamics", "quick": args.quick, "config": config, "machine": machine_notes(),
           "note": "ratio = batched throughput / bare-loop throughput; random configurations, v, a ~ N(0, 1)",
           **result}
    write_results(args.output, out)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
