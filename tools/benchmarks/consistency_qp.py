"""Consistency QP layer: forward + backward per batch, this project's projection vs proxsuite.torch's QPFunction.

The same QP — weighted projection of per-chain masses and first moments of ``b1_z1`` (K = 5 chains: four
legs and the arm) onto ``{m_k ≥ m_min_k, Σ m_k + m_base = M, lo_k m_k ≤ h_k ≤ hi_k m_k}`` — is solved and
differentiated, side by side in one process, by

* ``proj/proxsuite`` — :class:`hybrid_felan.models.consistency.ChainConsistencyProjection`, method
  ``"proxsuite"`` (proxsuite dense ProxQP per infeasible sample, active-set polishing, exact implicit
  KKT backward);
* ``proj/active_set`` — the same class, method ``"active_set"`` (batched exact active-set steps,
  proxsuite only where they do not converge);
* ``QPFunction`` — ``proxsuite.torch.qplayer.QPFunction`` (proxsuite 0.8's QP layer, its own forward and
  backward, ``eps=1e-9``), with ``Q = W``, ``p = −W x̂`` built by torch ops so its gradient reaches ``x̂``.

Scenarios (batch B of raw network-like outputs, float64):

* ``cad_noise`` — CAD chain quantities at random configurations plus noise (σ 10 % of the mass,
  0.02 kg·m on h): the total-mass equality is active on every sample, a few CoM rows too;
* ``far`` — raw values far from consistent (masses down to −1 kg): many active rows per sample;
* ``feasible`` — consistent inputs, no total mass: the layer returns them unchanged.

Reported: median forward and backward wall time per batch (repeats interleaved), the worst constraint violation, the
distance of each output to ``proj/proxsuite``'s, and the error of each gradient against central finite
differences of the (exact) projection along random directions (a few samples).

Run: ``python tools/benchmarks/consistency_qp.py [--quick] [--output PATH]``; writes
``tools/benchmarks/results/consistency_qp.json``.
"""

from __future__ import annotations

import argparse
import gc
import statistics
import time
import warnings
from pathlib import Path

import numpy as np

from hybrid_felan.tools.benchmarks._common import machine_notes, write_results  # noqa: E402
import torch

RESULTS = Path(__file__).resolve().parent / "results" / "consistency_qp.json"


def cad_problem(robot_name: str, rng: np.random.Generator, batch: int):
    """CAD chain masses, first moments (B, K, ·) at random q, CoM boxes (K, 3), base and total mass."""
    from hybrid_felan.robots import RobotModel

    robot = RobotModel.from_name(robot_name)
    names = [c.name for c in robot.chains]
    q = robot.random_configurations(max(batch, 64), rng)
    ci = robot.chain_inertia(q)
    m = np.stack([ci[n].mass for n in names], axis=1)[:batch]
    h = np.stack([ci[n].first_moment for n in names], axis=1)
    com = h / np.stack([ci[n].mass for n in names], axis=1)[..., None]
    lo, hi = com.min(axis=0) - 0.05, com.max(axis=0) + 0.05
    base = float(ci["base"].mass[0])
    return names, m, h[:batch], lo, hi, base, base + float(m[0].sum())


def make_inputs(scenario, rng, m, h, lo, hi):
    batch, k = m.shape
    if scenario == "cad_noise":
        return m * (1.0 + 0.1 * rng.normal(size=m.shape)), h + 0.02 * rng.normal(size=h.shape)
    if scenario == "far":
        mm = m * rng.uniform(-0.3, 1.6, size=m.shape)
        return mm, h * rng.uniform(-1.0, 3.0, size=h.shape) + 0.3 * rng.normal(size=h.shape)
    if scenario == "feasible":
        return m, h
    raise ValueError(scenario)


def qpfunction_solver(k, weights, m_min, total, base, lo, hi):
    """proxsuite.torch's QPFunction on the same QP; returns ``f(m, h) -> (m, h)`` differentiable."""
    from proxsuite.torch.qplayer import QPFunction

    n = 4 * k
    w = torch.tensor(np.concatenate([weights[:, 0], weights[:, 1:].ravel()]))
    rows, lower = [], []
    for c in range(k):
        e = np.zeros(n)
        e[c] = 1.0
        rows.append(e), lower.append(m_min[c])
    for c in range(k):
        for j in range(3):
            e = np.zeros(n)
            e[k + 3 * c + j], e[c] = 1.0, -lo[c, j]
            rows.append(e), lower.append(0.0)
            e = np.zeros(n)
            e[k + 3 * c + j], e[c] = -1.0, hi[c, j]
            rows.append(e), lower.append(0.0)
    G = torch.tensor(np.array(rows))
    lower = torch.tensor(lower)
    upper = torch.full_like(lower, 1e20)
    A = torch.zeros(1, n, dtype=torch.float64)
    A[0, :k] = 1.0
    b = torch.tensor([total - base])
    layer = QPFunction(eps=1e-9, maxIter=1000)
    Q = torch.diag(w)

    def solve(m, h):
        batch = m.shape[0]
        xhat = torch.cat([m, h.reshape(batch, 3 * k)], dim=1)
        z, _, _ = layer(Q, -w * xhat, A, b, G, lower, upper)
        return z[:, :k], z[:, k:].reshape(batch, k, 3)

    return solve


def violation(m, h, m_min, total, base, lo, hi):
    m, h = m.detach().double().numpy(), h.detach().double().numpy()
    worst = [np.max(np.maximum(m_min - m, 0)), np.max(np.maximum(lo * m[..., None] - h, 0)),
             np.max(np.maximum(h - hi * m[..., None], 0))]
    if total is not None:
        worst.append(np.max(np.abs(m.sum(-1) + base - total)))
    return float(max(worst))


def run_once(solve, m0, h0, gm, gh):
    """One forward + backward; returns (forward s, backward s, (m, h, ∂L/∂m, ∂L/∂h))."""
    m = m0.clone().requires_grad_()
    h = h0.clone().requires_grad_()
    gc.collect()  # the previous method's graph and solver objects are freed outside the timed region
    t0 = time.perf_counter()
    mp, hp = solve(m, h)
    t1 = time.perf_counter()
    ((mp * gm).sum() + (hp * gh).sum()).backward()
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1, (mp.detach(), hp.detach(), m.grad.detach().clone(), h.grad.detach().clone())


def fd_gradient_error(exact, grads, m0, h0, gm, gh, samples, rng, step=1e-6):
    """max |⟨∇, d⟩ − FD directional derivative| over ``samples`` and 3 random directions each."""
    worst = 0.0
    for i in samples:
        for _ in range(3):
            dm = torch.tensor(rng.normal(size=m0.shape[1:]))
            dh = torch.tensor(rng.normal(size=h0.shape[1:]))

            def loss(s):
                mp, hp = exact(m0[i:i + 1] + s * dm, h0[i:i + 1] + s * dh)
                return float((mp[0] * gm[i]).sum() + (hp[0] * gh[i]).sum())

            fd = (loss(step) - loss(-step)) / (2 * step)
            an = float((grads[0][i] * dm).sum() + (grads[1][i] * dh).sum())
            worst = max(worst, abs(fd - an))
    return worst


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small batch, one repeat (smoke test, < 1 min)")
    parser.add_argument("--batch", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--robot", default="b1_z1")
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    if args.quick:
        args.batch, args.repeats = 64, 1
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", message=".*leaked.*")

    from hybrid_felan.models.consistency import ChainConsistencyProjection

    rng = np.random.default_rng(args.seed)
    names, m_cad, h_cad, lo, hi, base, total = cad_problem(args.robot, rng, args.batch)
    k = len(names)
    m_min = 0.2 * m_cad[0]
    weights = np.ones((k, 4))
    weights[:, 1:] = 10.0  # first moments in kg·m weigh more than masses in kg
    lo_t, hi_t = torch.tensor(lo), torch.tensor(hi)
    scenarios = ("cad_noise", "far", "feasible")
    results = []
    for scenario in scenarios:
        t = None if scenario == "feasible" else total
        mr, hr = make_inputs(scenario, rng, m_cad, h_cad, lo, hi)
        m0, h0 = torch.tensor(mr), torch.tensor(hr)
        gm = torch.tensor(rng.normal(size=m0.shape))
        gh = torch.tensor(rng.normal(size=h0.shape))
        projs = {
            "proj/proxsuite": ChainConsistencyProjection(names, m_min, total_mass=t, base_mass=base, weights=weights,
                                                         method="proxsuite"),
            "proj/active_set": ChainConsistencyProjection(names, m_min, total_mass=t, base_mass=base,
                                                          weights=weights, method="active_set"),
        }
        solvers = {name: (lambda a, b, p=p: p(a, b, lo_t, hi_t)) for name, p in projs.items()}
        if t is not None:
            solvers["QPFunction"] = qpfunction_solver(k, weights, m_min, t, base, lo, hi)
        exact = solvers["proj/proxsuite"]
        fd_samples = list(range(min(4, args.batch)))
        # repeats interleaved (A, B, C, A, B, C, ...) so that load changes hit every method alike
        times = {name: ([], []) for name in solvers}
        outs = {}
        for _ in range(args.repeats):
            for name, solve in solvers.items():
                fwd, bwd, outs[name] = run_once(solve, m0, h0, gm, gh)
                times[name][0].append(fwd)
                times[name][1].append(bwd)
        ref = outs["proj/proxsuite"]
        for name in solvers:
            fwd, bwd = (statistics.median(v) for v in times[name])
            out = outs[name]
            sol = projs[name].last_solution if name in projs else None
            row = {
                "scenario": scenario,
                "method": name,
                "batch": args.batch,
                "forward_ms": 1e3 * fwd,
                "backward_ms": 1e3 * bwd,
                "total_ms": 1e3 * (fwd + bwd),
                "max_violation": violation(out[0], out[1], m_min, t, base, lo, hi),
                "max_dist_to_proj": float(max((out[0] - ref[0]).abs().max(), (out[1] - ref[1]).abs().max())),
                "max_grad_diff_to_proj": float(max((out[2] - ref[2]).abs().max(), (out[3] - ref[3]).abs().max())),
                "grad_fd_error": fd_gradient_error(exact, (out[2], out[3]), m0, h0, gm, gh, fd_samples, rng),
                "grad_dtype": str(out[2].dtype),
                "samples_changed": None if sol is None else int((~sol.feasible_input).sum()),
                "proxsuite_solves": None if sol is None else int(sol.n_qp),
                "mean_active_rows": None if sol is None else float(sol.active.sum(1).mean()),
            }
            results.append(row)

    header = (f"{'scenario':<10} {'method':<16} {'fwd ms':>8} {'bwd ms':>8} {'total ms':>9} {'max viol':>9} "
              f"{'|x-proj|':>9} {'|g-proj|':>9} {'g-FD err':>9} {'QPs':>5} {'act':>5}")
    print(f"consistency QP, robot {args.robot}, K={k} chains {names}, batch {args.batch}, "
          f"median of {args.repeats}, torch threads 1")
    print(header)
    print("-" * len(header))
    for r in results:
        qps = "-" if r["proxsuite_solves"] is None else str(r["proxsuite_solves"])
        act = "-" if r["mean_active_rows"] is None else f"{r['mean_active_rows']:.1f}"
        print(f"{r['scenario']:<10} {r['method']:<16} {r['forward_ms']:8.2f} {r['backward_ms']:8.2f} "
              f"{r['total_ms']:9.2f} {r['max_violation']:9.1e} {r['max_dist_to_proj']:9.1e} "
              f"{r['max_grad_diff_to_proj']:9.1e} {r['grad_fd_error']:9.1e} {qps:>5} {act:>5}")
    payload = {
        "benchmark": "consistency_qp",
        "config": {"quick": args.quick, "batch": args.batch, "repeats": args.repeats, "seed": args.seed,
                   "robot": args.robot, "chains": names, "m_min": m_min.tolist(), "total_mass": total,
                   "base_mass": base, "weights": weights.tolist(), "com_lo": lo.tolist(), "com_hi": hi.tolist(),
                   "qpfunction": {"eps": 1e-9, "maxIter": 1000}, "dtype": "float64"},
        "results": results,
        "machine": machine_notes(),
    }
    write_results(args.output, payload)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
