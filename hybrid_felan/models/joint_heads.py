"""Per-joint residual heads: what real joints add beyond rigid bodies, as a learned term of the hybrid model.

Per actuated joint ``i`` (each head on its own joint only, so that no head can stand in for gravity, which couples
the joints), with ``H`` harmonics and ``s(q̇) = tanh(q̇ / v_c)`` (the project's Coulomb velocity scale):

- **potential** ``τ_i = k_i q_i + Σ_h (a_ih cos(h q_i) + b_ih sin(h q_i))``: a joint spring and a cable-like or
  cogging torque. It is conservative: ``τ_i = ∂V_i/∂q_i`` of
  ``V_i = ½ k_i q_i² + Σ_h (a_ih sin(h q_i) − b_ih cos(h q_i)) / h`` (:meth:`JointHeads.potential`);
- **offset** ``τ_i = c_i``: a torque-sensor or calibration offset (the potential ``c_i q_i``);
- **position-dependent friction** ``τ_i = s(q̇_i) Σ_h (α_ih cos(h q_i) + β_ih sin(h q_i))``: Coulomb friction that
  varies along the stroke (its mean is the rigid part's Coulomb term).

Every head is linear in its coefficients, which start at zero; :meth:`JointHeads.prior` is the vector whose
squared norm the hybrid's loss adds with its own weight, so a head stays at zero unless the torques need it.
One formula, :func:`~hybrid_felan.models.export.heads.joint_heads_torque` (torch-free), serves the model and its
exported evaluators.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError
from .export.heads import HEAD_NAMES, head_features, joint_heads_torque

__all__ = ["JointHeads", "HEAD_NAMES", "joint_heads_torque", "head_features"]


class JointHeads(nn.Module):
    """The learned per-joint heads of ``n`` actuated joints (see the module docstring).

    Parameters
    ----------
    n : number of actuated joints
    heads : the heads that are on, a subset of :data:`HEAD_NAMES`
    harmonics : ``H`` of the potential and the position-dependent friction, ≥ 1
    """

    def __init__(self, n: int, heads=HEAD_NAMES, *, harmonics: int = 3):
        super().__init__()
        heads = tuple(heads)
        unknown = sorted(set(heads) - set(HEAD_NAMES))
        if unknown:
            raise ConfigError(f"unknown joint heads {unknown}; heads: {', '.join(HEAD_NAMES)}")
        if not (isinstance(harmonics, int) and not isinstance(harmonics, bool) and harmonics >= 1):
            raise ConfigError(f"joint-head harmonics must be an integer >= 1, got {harmonics!r}")
        self.n, self.heads, self.harmonics = n, heads, harmonics
        zeros = lambda *shape: nn.Parameter(torch.zeros(*shape, dtype=torch.float64))  # noqa: E731
        if "potential" in heads:
            self.spring = zeros(n)
            self.potential_coef = zeros(n, 2 * harmonics)
        if "offset" in heads:
            self.offset = zeros(n)
        if "position_friction" in heads:
            self.position_friction_coef = zeros(n, 2 * harmonics)

    def coefficients(self) -> dict[str, torch.Tensor]:
        """The heads' coefficients by the names :func:`joint_heads_torque` takes."""
        out = {}
        if "potential" in self.heads:
            out.update(spring=self.spring, potential=self.potential_coef)
        if "offset" in self.heads:
            out["offset"] = self.offset
        if "position_friction" in self.heads:
            out["position_friction"] = self.position_friction_coef
        return out

    def flat(self) -> torch.Tensor:
        """Every coefficient in one vector (the order :meth:`unflatten` reads); empty when every head is off."""
        coefs = [c.reshape(-1) for c in self.coefficients().values()]
        return torch.cat(coefs) if coefs else torch.zeros(0, dtype=torch.float64)

    def unflatten(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        """Coefficients of this module's shapes (by :meth:`coefficients`' names) filled from ``flat``."""
        out, pos = {}, 0
        for name, c in self.coefficients().items():
            out[name] = flat[pos:pos + c.numel()].reshape(c.shape)
            pos += c.numel()
        return out

    def terms(self, q: torch.Tensor, v: torch.Tensor) -> dict[str, torch.Tensor]:
        """N·m, each head's torque (B, n) at joint positions ``q`` and velocities ``v`` (B, n)."""
        return joint_heads_torque(q, v, self.coefficients(), self.harmonics, lib=torch)

    def forward(self, q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """N·m (B, n): the sum of the heads."""
        terms = self.terms(q, v)
        return sum(terms.values()) if terms else torch.zeros_like(v)

    def potential(self, q: torch.Tensor) -> torch.Tensor:
        """J (B,): ``Σ_i V_i(q_i)`` of the potential and offset heads (zero without them)."""
        out = torch.zeros(q.shape[:-1], dtype=q.dtype)
        if "potential" in self.heads:
            h = torch.arange(1, self.harmonics + 1, dtype=q.dtype)
            a, b = self.potential_coef[:, :self.harmonics], self.potential_coef[:, self.harmonics:]
            phase = q[..., None] * h
            out = out + (0.5 * self.spring * q ** 2).sum(-1) + ((a * torch.sin(phase) - b * torch.cos(phase)) / h
                                                                 ).sum((-1, -2))
        if "offset" in self.heads:
            out = out + (self.offset * q).sum(-1)
        return out

    def prior(self) -> torch.Tensor:
        """Every coefficient over ``√count``: its squared norm is the mean squared coefficient (0 when off)."""
        flat = self.flat()
        return flat / float(np.sqrt(max(flat.numel(), 1)))
