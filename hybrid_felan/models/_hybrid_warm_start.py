"""Levenberg–Marquardt warm start of the hybrid's rigid-body corrections (``correction="parameters"``).

Before the networks are trained, the rigid-body part of the hybrid — the body coordinates ``θ`` (through
the consistency projection), the learned armature and the joint friction — is fitted by a few damped
Gauss-Newton steps on the training loss with the residual networks held at their initial output::

    min_x  Σ ‖(rnea_CAD + Y(π̂(θ) − π_CAD) + Δa·q̈ + f(q̇) + r_res − τ) / σ‖² / count + ρ · mean θ²

The prior term is linear in ``π̂``, so the Jacobian is ``Y ∂π̂/∂θ`` (``∂π̂/∂θ`` by reverse-mode through the
QP, a few hundred backward passes of a small graph) plus closed forms for the armature and friction.
Starting from CAD (``θ = 0``) with the ridge, directions the data do not excite stay at CAD — unlike
Adam, whose sign-like early steps move every coordinate and leave the unidentified ones wherever they land.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.autograd.functional import jacobian

from ..robots.true_robot import COULOMB_VELOCITY_SCALE

__all__ = ["warm_start_rigid"]


def _sigmoid(x: torch.Tensor) -> torch.Tensor:
    return torch.sigmoid(x)


def warm_start_rigid(module, data: dict, *, iterations: int = 25, max_samples: int = 4096, seed: int = 0) -> dict:
    """Fit ``θ``, armature and friction of a parameter-correcting :class:`HybridNetwork` in place.

    Parameters
    ----------
    module : HybridNetwork (``correction="parameters"``), its ``tau_scale`` already set
    data : training tensors of ``HybridModel.tensors`` (``q, v, a, tau, cad_rnea, Y, robot``)
    iterations : int
        Levenberg–Marquardt iterations.
    max_samples : int
        Rows used (a seeded random subset when there are more).
    seed : int

    Returns
    -------
    dict with ``loss`` (list, per accepted iteration, starting with the initial loss) and ``n_samples``.
    """
    n = data["q"].shape[0]
    gen = torch.Generator().manual_seed(seed)
    idx = torch.randperm(n, generator=gen)[:max_samples] if n > max_samples else torch.arange(n)
    batch = {k: (x[idx] if isinstance(x, torch.Tensor) and x.shape[:1] == (n,) else x) for k, x in data.items()}
    robot_idx = batch.get("robot")
    # the global parameter vector: shared θ, per-robot θ, then per robot armature / friction
    blocks: list[tuple[str, torch.nn.Parameter]] = []
    for k, t in module.body_theta.items():
        if t.requires_grad:
            blocks.append((f"shared:{k}", t))
    for name, p in module.robots.items():
        for k, t in p.own_theta.items():
            if t.requires_grad:
                blocks.append((f"{name}:{k}", t))
    n_theta = sum(t.numel() for _, t in blocks)
    for name, p in module.robots.items():
        if p.armature_raw is not None and p.armature_raw.requires_grad:
            blocks.append((f"{name}:armature", p.armature_raw))
        if p.friction is not None:
            for attr in ("raw_coulomb", "raw_viscous"):
                t = getattr(p.friction, attr)
                if t.requires_grad:
                    blocks.append((f"{name}:{attr}", t))
    offsets = {}
    start = 0
    for key, t in blocks:
        offsets[key] = (start, start + t.numel())
        start += t.numel()
    n_x = start
    if n_x == 0:
        return {"loss": [], "n_samples": int(idx.numel())}

    # the residual networks' current forces, held fixed
    fixed = {}
    with torch.no_grad():
        for r, name in enumerate(module.robot_names):
            p = module.robots[name]
            rows = slice(None) if robot_idx is None else (robot_idx == r)
            q = batch["q"][rows][..., :p.nq]
            v = batch["v"][rows][..., :p.nv]
            a = batch["a"][rows][..., :p.nv]
            res = module.residual_terms(name, q, v, a, create_graph=False)
            fixed[name] = (rows, q, v, a, (res["inertial"] + res["coriolis"]).detach())
    count = sum(f[1].shape[0] * module.robots[name].nv for name, f in fixed.items())

    def residual_and_jacobian(with_jacobian: bool):
        rs, Js = [], []
        for name, (rows, q, v, a, res) in fixed.items():
            p = module.robots[name]
            nb, nv = p.n_base, p.nv
            scale = p.tau_scale
            Y = batch["Y"][rows][:, :nv, :10 * len(p.bodies)].to(torch.float64)
            with torch.no_grad():
                pred = module.rigid_parameter_forces(name, batch["cad_rnea"][rows][..., :nv], Y, a)
                pred = pred + module.joint_friction(name, v) + res
                r = ((pred - batch["tau"][rows][..., :nv]) / scale).reshape(-1)
            rs.append(r)
            if not with_jacobian:
                continue
            B = q.shape[0]
            J = torch.zeros(B, nv, n_x, dtype=torch.float64)
            theta = module.body_theta_of(name).detach()
            keys = [f"shared:{b['name'].replace('.', '_')}" if b["shared"] else f"{name}:{b['name'].replace('.', '_')}"
                    for b in p.bodies]

            def pi_of(th):
                return module.corrected_parameters(name, theta=th)[0].reshape(-1)

            dpi = jacobian(pi_of, theta)  # (10 n_b, n_b, 10)
            dpi = dpi.reshape(dpi.shape[0], -1)
            YJ = torch.einsum("bnp,pk->bnk", Y, dpi)  # (B, nv, 10 n_b)
            for b, key in enumerate(keys):
                if key in offsets:
                    s0, s1 = offsets[key]
                    J[:, :, s0:s1] += YJ[:, :, 10 * b:10 * b + 10]
            if f"{name}:armature" in offsets:
                s0, s1 = offsets[f"{name}:armature"]
                d = _sigmoid(p.armature_raw.detach())
                J[:, nb:, s0:s1] += torch.diag_embed(a[:, nb:] * d)
            if p.friction is not None:
                vj = v[:, nb:]
                for attr, basis in (("raw_coulomb", torch.tanh(vj / COULOMB_VELOCITY_SCALE)), ("raw_viscous", vj)):
                    if f"{name}:{attr}" in offsets:
                        s0, s1 = offsets[f"{name}:{attr}"]
                        d = _sigmoid(getattr(p.friction, attr).detach())
                        J[:, nb:, s0:s1] += torch.diag_embed(basis * d)
            Js.append((J / scale[None, :, None]).reshape(B * nv, n_x))
        # the group-mass prior as extra residual rows: sqrt(w·count/G)·(m̂_k − m_k^CAD)/m_k^CAD
        w = module.chain_mass_prior
        if w > 0:
            for name in fixed:
                p = module.robots[name]
                G = len(p.groups)
                c = (w * count / G) ** 0.5
                theta = module.body_theta_of(name).detach()
                with torch.no_grad():
                    m_hat = module.corrected_parameters(name)[1]
                rs.append(c * (m_hat - p.m_cad) / p.m_cad)
                if with_jacobian:
                    dm = jacobian(lambda th: module.corrected_parameters(name, theta=th)[1], theta).reshape(G, -1)
                    Jm = torch.zeros(G, n_x, dtype=torch.float64)
                    for b, bd in enumerate(p.bodies):
                        key = (f"shared:{bd['name'].replace('.', '_')}" if bd["shared"]
                               else f"{name}:{bd['name'].replace('.', '_')}")
                        if key in offsets:
                            s0, s1 = offsets[key]
                            Jm[:, s0:s1] += dm[:, 10 * b:10 * b + 10]
                    Js.append(c * Jm / p.m_cad[:, None])
        r = torch.cat(rs)
        return r, (torch.cat(Js) if with_jacobian else None)

    def get_x():
        return torch.cat([t.detach().reshape(-1) for _, t in blocks])

    def set_x(x):
        with torch.no_grad():
            for key, t in blocks:
                s0, s1 = offsets[key]
                t.copy_(x[s0:s1].reshape(t.shape))

    rho = module.parameter_prior / max(n_theta, 1)
    ridge = torch.zeros(n_x, dtype=torch.float64)
    ridge[:n_theta] = rho

    def objective(r, x):
        return float((r @ r) / count + (ridge * x * x).sum())

    x = get_x()
    r, J = residual_and_jacobian(True)
    losses = [objective(r, x)]
    lam = 1e-3
    for _ in range(iterations):
        A = J.T @ J / count + torch.diag(ridge)
        g = J.T @ r / count + ridge * x
        diag = torch.clamp(torch.diagonal(A), min=1e-12)
        accepted = False
        for _ in range(8):
            step = torch.linalg.solve(A + lam * torch.diag(diag), -g)
            x_new = x + step
            set_x(x_new)
            r_new, _ = residual_and_jacobian(False)
            f_new = objective(r_new, x_new)
            if np.isfinite(f_new) and f_new < losses[-1]:
                accepted = True
                lam = max(lam / 10, 1e-9)
                break
            lam *= 10
        if not accepted:
            set_x(x)
            break
        x = x_new
        losses.append(f_new)
        if losses[-2] - losses[-1] < 1e-6 * losses[-2]:
            break
        r, J = residual_and_jacobian(True)
    return {"loss": losses, "n_samples": int(idx.numel())}
