"""DeLaN training step: forward-mode JVP + one reverse pass against the full ∂H/∂q Jacobian formulation.

One training step (forward, backward, Adam) of a DeLaN (``H = LLᵀ + εI``, softplus diagonal, potential
energy head; batch 512, width 64, depth 2) at 7, 18 and 24 DOF, computed two ways on the same network with
the same weights:

* ``full_jacobian`` — as the DeLaN reference implementation does: the per-layer analytic Jacobians of the
  network give ``∂L/∂q`` as an (N, n, n, n) tensor, then ``∂H/∂q = ∂L/∂q Lᵀ + L ∂Lᵀ/∂q``,
  ``Ḣq̇ = Σ_k ∂H/∂q_k q̇_k q̇`` and ``∂(q̇ᵀHq̇)/∂q_k = q̇ᵀ ∂H/∂q_k q̇``;
* ``project_jvp`` — the project's ``hybrid_felan.models.delan.DeLaNNetwork.loss`` (``torch.func.jvp`` of
  ``q ↦ H(q)`` along ``q̇`` and reverse passes for ``∂(q̇ᵀHq̇)/∂q`` and ``∂V/∂q``); the full-Jacobian
  formulation then runs on an identical copy of that module (same weights, same function);
* ``own_jvp`` — the benchmark's own hand-written version: the tangent ``L̇ = (∂L/∂q)·q̇`` carried forward
  through the layers, ``Ḣq̇ = L̇(Lᵀq̇) + L(L̇ᵀq̇)``, and ``∂(V − ½q̇ᵀHq̇)/∂q`` by one reverse pass (used alone
  when the project's DeLaN is missing).

Repeats are interleaved (A, B, C, A, B, C, …) and medians reported; the JVP terms are checked against the
full-Jacobian ones in float64.

Run: ``python tools/benchmarks/delan_training_step.py [--quick]``; writes ``tools/benchmarks/results/delan_training_step.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from hybrid_felan.tools.benchmarks._common import machine_notes  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "delan_training_step.json"


def _assemble(diag, off, n, tril):
    """(..., n, n) lower-triangular L from a diagonal (..., n) and the strict lower part (row by row)."""
    L = torch.diag_embed(diag)
    if n > 1:
        L = L.clone()
        L[..., tril[0], tril[1]] = off
    return L


class DelanNet(torch.nn.Module):
    """The benchmark's own DeLaN network (same layout as ``hybrid_felan.models.delan.DeLaNNetwork``): a
    softplus MLP on q whose linear output layer gives ``[l_diag (n), l_off (n(n-1)/2), V]``."""

    def __init__(self, n: int, width: int = 64, depth: int = 2, eps: float = 1e-3, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.n, self.eps = n, eps
        dims = [n] + [width] * depth + [n * (n + 1) // 2 + 1]
        self.layers = torch.nn.ModuleList(torch.nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        with torch.no_grad():
            for layer in self.layers:
                bound = float(np.sqrt(6.0 / (layer.in_features + layer.out_features)))
                layer.weight.copy_(torch.rand(layer.weight.shape, generator=g) * 2 * bound - bound)
                layer.bias.zero_()

    def terms_jvp(self, q, qd, *, separate: bool = False):
        """Hand-written forward-mode tangent through the layers + one reverse pass (no ∂H/∂q tensor).

        Returns ``(H, Ḣq̇, ∂(½q̇ᵀHq̇)/∂q, ∂V/∂q)``, or ``(H, Ḣq̇, ∂(V − ½q̇ᵀHq̇)/∂q)`` (one reverse pass).
        """
        n, tril = self.n, torch.tril_indices(self.n, self.n, offset=-1)
        q = q.detach().requires_grad_(True)
        h, hd = q, qd
        for layer in self.layers[:-1]:
            z, zd = layer(h), hd @ layer.weight.T
            h, hd = torch.nn.functional.softplus(z), torch.sigmoid(z) * zd
        out, outd = self.layers[-1](h), hd @ self.layers[-1].weight.T
        diag = torch.nn.functional.softplus(out[..., :n])
        diag_d = torch.sigmoid(out[..., :n]) * outd[..., :n]
        L = _assemble(diag, out[..., n:-1], n, tril)
        Ld = _assemble(diag_d, outd[..., n:-1], n, tril)
        V = out[..., -1]
        Ltqd = (L.transpose(-1, -2) @ qd[..., None])[..., 0]
        H = L @ L.transpose(-1, -2) + self.eps * torch.eye(n, dtype=q.dtype)
        Hdot_qd = (Ld @ Ltqd[..., None])[..., 0] + (L @ (Ld.transpose(-1, -2) @ qd[..., None]))[..., 0]
        T = 0.5 * (Ltqd ** 2).sum(-1)
        if separate:
            dT = torch.autograd.grad(T.sum(), q, create_graph=True)[0]
            dV = torch.autograd.grad(V.sum(), q, create_graph=True)[0]
            return H, Hdot_qd, dT, dV
        return H, Hdot_qd, torch.autograd.grad((V - T).sum(), q, create_graph=True)[0]

    def loss_jvp(self, q, qd, qdd, tau):
        H, Hdot_qd, dVT = self.terms_jvp(q, qd)
        pred = (H @ qdd[..., None])[..., 0] + Hdot_qd + dVT
        return ((pred - tau) ** 2).mean()


def terms_full_jacobian(layers, n: int, eps: float, q, qd):
    """``(H, Ḣq̇, ∂(½q̇ᵀHq̇)/∂q, ∂V/∂q)`` through the (N, n, n, n) tensor ∂H/∂q, as the DeLaN reference.

    ``layers``: the hidden ``nn.Linear`` layers (softplus) and the output layer ``[l_diag, l_off, V]`` — the
    benchmark's own network or the project's ``DeLaNNetwork.net.layers`` (same weights, same function).
    """
    tril = torch.tril_indices(n, n, offset=-1)
    h = q
    dh = torch.eye(n, dtype=q.dtype).expand(q.shape[0], n, n)  # ∂h/∂q, (N, width, n)
    for layer in layers[:-1]:
        z = layer(h)
        dh = torch.sigmoid(z)[..., None] * (layer.weight @ dh)
        h = torch.nn.functional.softplus(z)
    out = layers[-1](h)
    dout = layers[-1].weight @ dh  # (N, n_out, n)
    diag = torch.nn.functional.softplus(out[..., :n])
    ddiag = torch.sigmoid(out[..., :n])[..., None] * dout[:, :n]  # (N, n, n_q)
    L = _assemble(diag, out[..., n:-1], n, tril)
    dL = _assemble(ddiag.transpose(-1, -2), dout[:, n:-1].transpose(-1, -2), n, tril)  # (N, n_q, n, n)
    dV = dout[:, -1, :]
    dH = dL @ L[:, None].transpose(-1, -2) + L[:, None] @ dL.transpose(-1, -2)  # (N, n_q, n, n): ∂H/∂q_k
    H = L @ L.transpose(-1, -2) + eps * torch.eye(n, dtype=q.dtype)
    Hdot = torch.einsum("nkij,nk->nij", dH, qd)
    Hdot_qd = (Hdot @ qd[..., None])[..., 0]
    dT = 0.5 * torch.einsum("ni,nkij,nj->nk", qd, dH, qd)
    return H, Hdot_qd, dT, dV


def loss_full_jacobian(layers, n, eps, q, qd, qdd, tau, scale=None):
    H, Hdot_qd, dT, dV = terms_full_jacobian(layers, n, eps, q, qd)
    pred = (H @ qdd[..., None])[..., 0] + Hdot_qd - dT + dV
    err = pred - tau if scale is None else (pred - tau) / scale
    return (err ** 2).mean()


def make_batch(n: int, batch: int, seed: int, dtype) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randn(batch, n, generator=g, dtype=torch.float64).to(dtype) for _ in range(4))


def _step(params, loss):
    opt = torch.optim.Adam(params, lr=1e-3, foreach=False)

    def step():
        opt.zero_grad(set_to_none=True)
        loss().backward()
        opt.step()
    return step


def project_network(n: int, width: int, depth: int, seed: int):
    """The project's ``DeLaNNetwork`` (softplus), or (None, reason)."""
    try:
        from hybrid_felan.models.delan import DeLaNNetwork, DeLaNSettings
    except ImportError as err:
        return None, f"hybrid_felan.models.delan not importable: {err}"
    # the bare network (no input scaling, potential scale 1, no heads): the form the reference implementations compute
    net = DeLaNNetwork(n, DeLaNSettings(width=width, depth=depth, activation="softplus", seed=seed, input_scaling="none",
                                        potential_scale=1.0, joint_heads=()))
    x = torch.zeros(2, n, dtype=torch.float64)
    try:  # the project's module must answer the calls the benchmark makes
        net.loss({"q": x, "v": x, "a": x, "tau": x})
        net.terms(x, x, x)
    except Exception as err:  # noqa: BLE001 - report why, fall back to the benchmark's own JVP
        return None, f"hybrid_felan.models.delan.DeLaNNetwork failed: {type(err).__name__}: {err}"
    return net, None


def build_steps(n: int, width: int, depth: int, seed: int, data, dtype) -> tuple[dict, str | None]:
    """Training steps of the same network three ways (project DeLaN, full Jacobian of its weights, the
    benchmark's hand-written JVP)."""
    q, qd, qdd, tau = data
    steps = {}
    proj, why = project_network(n, width, depth, seed)
    if proj is not None:
        proj = proj.to(dtype)
        batch = {"q": q, "v": qd, "a": qdd, "tau": tau}
        steps["project_jvp"] = _step(proj.parameters(), lambda: proj.loss(batch)[0])
        full = project_network(n, width, depth, seed)[0].to(dtype)  # an identical copy, trained separately
        layers, eps = full.net.layers, full.diag_eps
        scale = full.tau_scale.to(dtype)
        steps["full_jacobian"] = _step(full.parameters(),
                                       lambda: loss_full_jacobian(layers, n, eps, q, qd, qdd, tau, scale))
    own = DelanNet(n, width, depth, seed=seed).to(dtype)
    steps["own_jvp"] = _step(own.parameters(), lambda: own.loss_jvp(q, qd, qdd, tau))
    if proj is None:
        ref = DelanNet(n, width, depth, seed=seed).to(dtype)
        steps["full_jacobian"] = _step(ref.parameters(),
                                       lambda: loss_full_jacobian(ref.layers, n, ref.eps, q, qd, qdd, tau))
    return steps, why


def check_agreement(n: int, width: int, depth: int, seed: int) -> dict:
    """Max abs differences, float64, of the JVP terms against the full-Jacobian terms on the same weights."""
    def gap(a, b):
        return float((a - b).detach().abs().max())

    q, qd, qdd, _ = make_batch(n, 64, seed + 1, torch.float64)
    own = DelanNet(n, width, depth, seed=seed).double()
    H1, c1, dT1, dV1 = own.terms_jvp(q, qd, separate=True)
    H2, c2, dT2, dV2 = terms_full_jacobian(own.layers, n, own.eps, q, qd)
    out = {"own_jvp": {"H": gap(H1, H2), "Hdot_qd": gap(c1, c2), "dT_dq": gap(dT1, dT2), "dV_dq": gap(dV1, dV2),
                       "coriolis": gap(c1 - dT1, c2 - dT2)}}
    proj, _ = project_network(n, width, depth, seed)
    if proj is not None:
        t = proj.terms(q, qd, qdd)
        H, c, dT, dV = terms_full_jacobian(proj.net.layers, n, proj.diag_eps, q, qd)
        out["project_jvp"] = {"H": gap(proj.mass_matrix(q), H), "inertial": gap(t["inertial"], (H @ qdd[..., None])[..., 0]),
                              "coriolis": gap(t["coriolis"], c - dT), "gravity": gap(t["gravity"], dV)}
    return out


def run(dofs, *, batch: int, width: int, depth: int, repeats: int, warmup: int, seed: int, dtype) -> dict:
    rows = []
    for n in dofs:
        data = make_batch(n, batch, seed, dtype)
        steps, why = build_steps(n, width, depth, seed, data, dtype)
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
        agree = check_agreement(n, width, depth, seed)
        row = {"dof": n, "median_s": med, "all_s": times, "agreement_float64": agree,
               "speedup_own_jvp": med["full_jacobian"] / med["own_jvp"]}
        if "project_jvp" in med:
            row["speedup_project_jvp"] = med["full_jacobian"] / med["project_jvp"]
        else:
            row["project_missing"] = why
        rows.append(row)
        proj = (f"project DeLaN {med['project_jvp'] * 1e3:8.2f} ms ({row['speedup_project_jvp']:5.1f}x)   "
                if "project_jvp" in med else "project DeLaN n/a   ")
        worst = max(max(v.values()) for v in agree.values())
        print(f"{n:>4} DOF  full-Jacobian {med['full_jacobian'] * 1e3:8.2f} ms   {proj}"
              f"own JVP {med['own_jvp'] * 1e3:8.2f} ms ({row['speedup_own_jvp']:5.1f}x)   "
              f"max |JVP − full| float64 {worst:.1e}", flush=True)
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
