"""DeLaN training step: forward-mode JVP + one reverse pass against the full ∂H/∂q Jacobian formulation.

One training step (forward, backward, Adam) of a DeLaN (``H = LLᵀ + εI``, softplus diagonal, potential
energy head; batch 512, width 64, depth 2) at 7, 18 and 24 DOF, computed two ways on the same network with
the same weights:

* ``full_jacobian`` — as the DeLaN reference implementation does: the per-layer analytic Jacobians of the
  network give ``∂L/∂q`` as an (N, n, n, n) tensor, then ``∂H/∂q = ∂L/∂q Lᵀ + L ∂Lᵀ/∂q``,
  ``Ḣq̇ = Σ_k ∂H/∂q_k q̇_k q̇`` and ``∂(q̇ᵀHq̇)/∂q_k = q̇ᵀ ∂H/∂q_k q̇``;
* ``jvp`` — the tangent ``L̇ = (∂L/∂q)·q̇`` carried forward through the layers (forward-mode JVP, never the
  (N, n, n, n) tensor), ``Ḣq̇ = L̇(Lᵀq̇) + L(L̇ᵀq̇)``, and ``∂(½q̇ᵀHq̇ − V)/∂q`` by one reverse pass.

When the project's DeLaN (``hybrid_felan.models.delan``) is importable, its own training step at the same
sizes is timed too (column ``project``). Repeats are interleaved (A, B, A, B, …) and medians reported.

Run: ``python benchmarks/delan_training_step.py [--quick]``; writes ``benchmarks/results/delan_training_step.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

RESULTS = Path(__file__).resolve().parent / "results" / "delan_training_step.json"


def machine_notes() -> dict:
    import importlib.metadata as md

    versions = {}
    for pkg in ("torch", "numpy", "pin", "mujoco", "proxsuite"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            versions[pkg] = None
    return {"platform": platform.platform(), "python": platform.python_version(), "cpu_count": os.cpu_count(),
            "processor": platform.processor() or platform.machine(), "torch_threads": torch.get_num_threads(),
            "versions": versions}


class DelanNet(torch.nn.Module):
    """DeLaN network: shared softplus MLP on q, heads for the diagonal and strict lower part of L and for V."""

    def __init__(self, n: int, width: int = 64, depth: int = 2, eps: float = 1e-3, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.n, self.eps = n, eps
        sizes = [n] + [width] * depth
        self.layers = torch.nn.ModuleList(torch.nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.head_diag = torch.nn.Linear(width, n)
        self.head_off = torch.nn.Linear(width, n * (n - 1) // 2)
        self.head_v = torch.nn.Linear(width, 1)
        self.register_buffer("tril", torch.tril_indices(n, n, offset=-1), persistent=False)

    def _assemble(self, diag, off):
        """(N, n, n) lower-triangular L from a positive diagonal (N, n) and the strict lower part."""
        shape = diag.shape[:-1] + (self.n, self.n)
        L = diag.new_zeros(shape)
        L = L + torch.diag_embed(diag)
        L[..., self.tril[0], self.tril[1]] = off
        return L

    # ------------------------------------------------------------------------------------------- JVP
    def terms_jvp(self, q, qd, *, separate: bool = False):
        """(H, Ḣq̇, ∂(½q̇ᵀHq̇)/∂q, ∂V/∂q) — or H, Ḣq̇ and the combined ``∂(V − ½q̇ᵀHq̇)/∂q``."""
        if not q.requires_grad:
            q = q.requires_grad_(True)
        h, hd = q, qd
        for layer in self.layers:
            z, zd = layer(h), hd @ layer.weight.T
            h, hd = torch.nn.functional.softplus(z), torch.sigmoid(z) * zd
        zdiag = self.head_diag(h)
        diag = torch.nn.functional.softplus(zdiag)
        diag_d = torch.sigmoid(zdiag) * (hd @ self.head_diag.weight.T)
        L = self._assemble(diag, self.head_off(h))
        Ld = self._assemble(diag_d, hd @ self.head_off.weight.T)
        V = self.head_v(h)[..., 0]
        Ltqd = (L.transpose(-1, -2) @ qd[..., None])[..., 0]
        H = L @ L.transpose(-1, -2) + self.eps * torch.eye(self.n, dtype=q.dtype)
        Hdot_qd = (Ld @ Ltqd[..., None])[..., 0] + (L @ (Ld.transpose(-1, -2) @ qd[..., None]))[..., 0]
        T = 0.5 * (Ltqd ** 2).sum(-1)
        if separate:
            dT = torch.autograd.grad(T.sum(), q, create_graph=True)[0]
            dV = torch.autograd.grad(V.sum(), q, create_graph=True)[0]
            return H, Hdot_qd, dT, dV
        dVT = torch.autograd.grad((V - T).sum(), q, create_graph=True)[0]
        return H, Hdot_qd, dVT

    def loss_jvp(self, q, qd, qdd, tau):
        H, Hdot_qd, dVT = self.terms_jvp(q, qd)
        pred = (H @ qdd[..., None])[..., 0] + Hdot_qd + dVT
        return ((pred - tau) ** 2).mean()

    # ---------------------------------------------------------------------------------- full Jacobian
    def terms_full_jacobian(self, q, qd):
        """(H, Ḣq̇, ∂(½q̇ᵀHq̇)/∂q, ∂V/∂q) through the (N, n, n, n) tensor ∂H/∂q, as the DeLaN reference."""
        h = q
        dh = torch.eye(self.n, dtype=q.dtype).expand(q.shape[0], self.n, self.n)  # ∂h/∂q, (N, width, n)
        for layer in self.layers:
            z = layer(h)
            dh = torch.sigmoid(z)[..., None] * (layer.weight @ dh)
            h = torch.nn.functional.softplus(z)
        zdiag = self.head_diag(h)
        diag = torch.nn.functional.softplus(zdiag)
        ddiag = torch.sigmoid(zdiag)[..., None] * (self.head_diag.weight @ dh)  # (N, n, n_q)
        doff = self.head_off.weight @ dh  # (N, n(n-1)/2, n_q)
        L = self._assemble(diag, self.head_off(h))
        # ∂L/∂q_k for every k: (N, n_q, n, n)
        dL = self._assemble(ddiag.transpose(-1, -2), doff.transpose(-1, -2))
        dV = (self.head_v.weight @ dh)[:, 0, :]
        dH = dL @ L[:, None].transpose(-1, -2) + L[:, None] @ dL.transpose(-1, -2)  # (N, n_q, n, n)
        H = L @ L.transpose(-1, -2) + self.eps * torch.eye(self.n, dtype=q.dtype)
        Hdot = torch.einsum("nkij,nk->nij", dH, qd)
        Hdot_qd = (Hdot @ qd[..., None])[..., 0]
        dT = 0.5 * torch.einsum("ni,nkij,nj->nk", qd, dH, qd)
        return H, Hdot_qd, dT, dV

    def loss_full_jacobian(self, q, qd, qdd, tau):
        H, Hdot_qd, dT, dV = self.terms_full_jacobian(q, qd)
        pred = (H @ qdd[..., None])[..., 0] + Hdot_qd - dT + dV
        return ((pred - tau) ** 2).mean()


def make_batch(n: int, batch: int, seed: int, dtype) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randn(batch, n, generator=g, dtype=dtype) for _ in range(4))


def step_fn(net: DelanNet, opt, loss_name: str, batch):
    def step():
        opt.zero_grad(set_to_none=True)
        q = batch[0].clone()
        loss = getattr(net, loss_name)(q, *batch[1:])
        loss.backward()
        opt.step()
    return step


def project_step(n: int, width: int, depth: int, batch, seed: int):
    """The project's DeLaN training step, or None (with the reason) when it is not available."""
    try:
        from hybrid_felan.models import delan  # noqa: F401
    except ImportError as err:
        return None, f"hybrid_felan.models.delan not importable: {err}"
    factory = getattr(delan, "benchmark_training_step", None)
    if factory is None:
        return None, "hybrid_felan.models.delan has no benchmark_training_step(n, width, depth, batch, seed)"
    return factory(n=n, width=width, depth=depth, batch=batch, seed=seed), None


def check_agreement(n: int, width: int, depth: int, seed: int) -> dict:
    """Max abs difference of the Lagrangian terms of the two formulations in float64."""
    net = DelanNet(n, width, depth, seed=seed).double()
    q, qd, _, _ = make_batch(n, 64, seed + 1, torch.float64)
    H1, c1, dT1, dV1 = net.terms_jvp(q.clone(), qd, separate=True)
    H2, c2, dT2, dV2 = net.terms_full_jacobian(q, qd)
    def gap(a, b):
        return float((a - b).detach().abs().max())

    return {"H": gap(H1, H2), "Hdot_qd": gap(c1, c2), "dT_dq": gap(dT1, dT2), "dV_dq": gap(dV1, dV2),
            "coriolis": gap(c1 - dT1, c2 - dT2)}


def run(dofs, *, batch: int, width: int, depth: int, repeats: int, warmup: int, seed: int, dtype) -> dict:
    rows = []
    for n in dofs:
        data = make_batch(n, batch, seed, dtype)
        nets, opts, steps = {}, {}, {}
        for name, loss in (("jvp", "loss_jvp"), ("full_jacobian", "loss_full_jacobian")):
            nets[name] = DelanNet(n, width, depth, seed=seed).to(dtype)
            opts[name] = torch.optim.Adam(nets[name].parameters(), lr=1e-3, foreach=False)
            steps[name] = step_fn(nets[name], opts[name], loss, data)
        proj, why = project_step(n, width, depth, data, seed)
        if proj is not None:
            steps["project"] = proj
        times = {k: [] for k in steps}
        for _ in range(warmup):
            for s in steps.values():
                s()
        for _ in range(repeats):  # interleaved: every formulation sees the same machine state
            for k, s in steps.items():
                t0 = time.perf_counter()
                s()
                times[k].append(time.perf_counter() - t0)
        med = {k: statistics.median(v) for k, v in times.items()}
        row = {"dof": n, "median_s": med, "all_s": times,
               "speedup_jvp": med["full_jacobian"] / med["jvp"],
               "agreement_float64": check_agreement(n, width, depth, seed)}
        if "project" in med:
            row["speedup_project"] = med["full_jacobian"] / med["project"]
        else:
            row["project_missing"] = why
        rows.append(row)
        proj_txt = f"{med['project'] * 1e3:9.2f} ms" if "project" in med else "        n/a"
        print(f"{n:>4} DOF  full-Jacobian {med['full_jacobian'] * 1e3:9.2f} ms   JVP {med['jvp'] * 1e3:9.2f} ms   "
              f"speed-up {row['speedup_jvp']:6.1f}x   project DeLaN {proj_txt}   "
              f"max|Δ coriolis| {row['agreement_float64']['coriolis']:.1e}", flush=True)
    return {"rows": rows}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small version (< 1 min) for the smoke test")
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    dtype = torch.float32 if args.dtype == "float32" else torch.float64
    config = {"batch": 512, "width": 64, "depth": 2, "dofs": [7, 18, 24], "repeats": args.repeats, "warmup": 2,
              "seed": args.seed, "dtype": args.dtype, "optimizer": "Adam(lr=1e-3)", "activation": "softplus"}
    if args.quick:
        config.update(batch=64, dofs=[7, 24], repeats=3, warmup=1)
    print(f"DeLaN training step, batch {config['batch']}, width {config['width']}, depth {config['depth']}, "
          f"{args.dtype}, {config['repeats']} interleaved repeats (medians), 1 torch thread")
    result = run(config["dofs"], batch=config["batch"], width=config["width"], depth=config["depth"],
                 repeats=config["repeats"], warmup=config["warmup"], seed=args.seed, dtype=dtype)
    out = {"benchmark": "delan_training_step", "quick": args.quick, "config": config,
           "robots": {"7": "panda (7 DOF)", "18": "b1 (18 DOF)", "24": "b1_z1 (24 DOF)"},
           "note": "random inputs of the robots' sizes: the cost of a step does not depend on the values",
           "machine": machine_notes(), **result}
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(out, indent=2))
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
