"""Levenberg–Marquardt warm start of the hybrid's rigid-body corrections (θ, armature, friction, joint heads).

Before the networks train, ``scipy.optimize.least_squares`` minimises the model's own training residuals
(:meth:`HybridNetwork.residuals`, whose squared norm is the loss) over the rigid-body variables, with the
residual networks' forces held at their initial values. Its Jacobian comes from torch by the chain rule
through :class:`RigidCorrection`: reverse mode through the consistency QP for the few corrected quantities
(``∂c/∂x``), then one batched forward-mode pass of the residuals along those columns. Starting from CAD
(``θ = 0``) with the ridge, directions the data do not excite stay at CAD.

It reports what it does on the ``logging`` logger of this module at INFO level (one line when it starts,
one per Jacobian evaluation with the loss, one when it ends); the command line shows these on stderr.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import least_squares
from torch.autograd.functional import jacobian

__all__ = ["WarmStartResult", "warm_start_rigid"]

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class WarmStartResult:
    """What the warm start did.

    Attributes
    ----------
    losses : loss ``|r|²`` at each Jacobian evaluation (the accepted iterates) and at the solution
    n_samples : rows used
    n_variables : rigid-body variables fitted
    nfev, njev : residual and Jacobian evaluations
    status, message : ``scipy.optimize.least_squares``'s
    """

    losses: tuple[float, ...]
    n_samples: int
    n_variables: int
    nfev: int
    njev: int
    status: int
    message: str


def _subset(data: dict, max_samples: int, seed: int) -> dict:
    """A seeded random subset of ``max_samples`` rows (all rows when there are fewer)."""
    n = data["q"].shape[0]
    if n <= max_samples:
        return dict(data)
    idx = torch.randperm(n, generator=torch.Generator().manual_seed(seed))[:max_samples]
    return {k: (x[idx] if isinstance(x, torch.Tensor) and x.shape[:1] == (n,) else x) for k, x in data.items()}


def _variables(module) -> dict[str, torch.nn.Parameter]:
    """The trainable rigid-body parameters by state-dict name: θ of every body, armature, friction."""
    params = dict(module.named_parameters())
    names = list(module.theta_names())
    for name, p in module.robots.items():
        if p.armature_raw is not None:
            names.append(f"robots.{name}.armature_raw")
        if p.friction is not None:
            names += [f"robots.{name}.friction.raw_coulomb", f"robots.{name}.friction.raw_viscous"]
        if p.heads is not None:
            names += [f"robots.{name}.heads.{n}" for n, _ in p.heads.named_parameters()]
    return {n: params[n] for n in names if params[n].requires_grad}


class _RigidProblem:
    """The least-squares problem ``min_x |r(x)|²`` of the rigid-body variables ``x`` (flattened)."""

    def __init__(self, module, batch: dict, variables: dict, iterations: int = 0):
        self.module, self.batch, self.variables = module, batch, variables
        self.iterations, self.start = iterations, time.perf_counter()
        self.shapes = [(n, p.shape, p.numel()) for n, p in variables.items()]
        with torch.no_grad():
            self.fixed = module.network_forces(batch, create_graph=False)
        self.losses: list[float] = []
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self.jac_x: np.ndarray | None = None

    def x0(self) -> np.ndarray:
        return torch.cat([p.detach().reshape(-1) for p in self.variables.values()]).numpy().copy()

    def values(self, x: torch.Tensor) -> dict:
        out, pos = {}, 0
        for name, shape, size in self.shapes:
            out[name] = x[pos:pos + size].reshape(shape)
            pos += size
        return out

    def write(self, x: np.ndarray) -> None:
        """Put ``x`` into the module's parameters."""
        with torch.no_grad():
            for name, t in self.values(torch.as_tensor(x)).items():
                self.variables[name].copy_(t)

    def _theta_selection(self, template, x: torch.Tensor) -> torch.Tensor:
        """(n_θ entries, n_x) derivative of the correction's θ block (in its order) with respect to x."""
        offsets, pos = {}, 0
        for name, _, size in self.shapes:
            offsets[name] = pos
            pos += size
        blocks = []
        for name, t in template.theta.items():
            block = torch.zeros(t.numel(), x.numel(), dtype=x.dtype)
            if name in offsets:
                block[:, offsets[name]:offsets[name] + t.numel()] = torch.eye(t.numel(), dtype=x.dtype)
            blocks.append(block)
        return torch.cat(blocks)

    def _residuals(self, correction) -> torch.Tensor:
        return self.module.residuals(self.batch, correction=correction, network_forces=self.fixed)

    def fun(self, x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            r = self._residuals(self.module.rigid_correction(self.values(torch.as_tensor(x)))).numpy()
        self._last = (x.copy(), r)
        return r

    def jac(self, x: np.ndarray) -> np.ndarray:
        xt = torch.as_tensor(x)
        with torch.no_grad():
            template = self.module.rigid_correction(self.values(xt))
        c0 = template.flatten()
        # reverse mode through the QP for the physical quantities; θ itself is a selection of x
        J_phys = jacobian(lambda y: self.module.rigid_correction(self.values(y)).flatten(theta=False), xt)
        Jc = torch.cat([J_phys, self._theta_selection(template, xt)])  # (n_c, n_x)

        def along(t):  # forward-mode derivative of the residuals along the corrected quantities' column t
            return torch.func.jvp(lambda c: self._residuals(template.unflatten(c)), (c0,), (t,))[1]

        J = torch.func.vmap(along)(Jc.T.contiguous()).T
        r = self._last[1] if self._last is not None and np.array_equal(self._last[0], x) else self.fun(x)
        self.losses.append(float(r @ r))
        self.jac_x = x.copy()
        _log.info("warm start: Jacobian %d/%d, loss %.4g, %.1f s", len(self.losses), self.iterations,
                  self.losses[-1], time.perf_counter() - self.start)
        return J.numpy()


def warm_start_rigid(module, data: dict, *, iterations: int = 25, max_samples: int = 4096,
                     seed: int = 0) -> WarmStartResult:
    """Fit θ, armature and friction of a :class:`HybridNetwork` in place (its ``tau_scale`` already set).

    Parameters
    ----------
    module : HybridNetwork
    data : training tensors of ``HybridModel.tensors``
    iterations : Jacobian evaluations at most
    max_samples : rows used (a seeded random subset when there are more)
    seed : int
    """
    batch = _subset(data, max_samples, seed)
    n = int(batch["q"].shape[0])
    variables = _variables(module)
    if not variables:
        return WarmStartResult((), n, 0, 0, 0, 0, "no trainable rigid-body variable")
    n_x = sum(p.numel() for p in variables.values())
    _log.info("warm start: Levenberg-Marquardt fit of %d rigid-body variables on %d samples "
              "(at most %d Jacobian evaluations)", n_x, n, iterations)
    problem = _RigidProblem(module, batch, variables, iterations)
    x0 = problem.x0()
    sol = least_squares(problem.fun, x0, jac=problem.jac, method="trf", tr_solver="exact", x_scale="jac",
                        ftol=1e-8, xtol=1e-10, gtol=1e-10, max_nfev=iterations)
    problem.write(sol.x)
    losses = list(problem.losses)
    if problem.jac_x is None or not np.array_equal(problem.jac_x, sol.x):
        r = problem.fun(sol.x)
        losses.append(float(r @ r))
    _log.info("warm start: done in %.1f s, loss %.4g -> %.4g (%s)", time.perf_counter() - problem.start,
              losses[0] if losses else float("nan"), losses[-1] if losses else float("nan"), sol.message)
    return WarmStartResult(tuple(losses), n, int(sol.x.size), int(sol.nfev), int(sol.njev), int(sol.status),
                           str(sol.message))
