"""Physical consistency of per-chain inertial quantities: a differentiable proxsuite projection.

The hybrid model corrects per-chain composite quantities (mass ``m_k``, first mass moment
``h_k = m_k c_k`` and rotational inertia, all in the base frame) with networks. This module keeps them
physically consistent, with exact gradients for training:

* :class:`ChainConsistencyProjection` — the weighted Euclidean projection of ``(m, h)`` onto

  .. math::

      \\{\\, m_k \\ge m_{min,k};\\;\\; \\textstyle\\sum_k m_k + m_{base} = M \\text{ (if } M \\text{ given)};\\;\\;
      lo_k \\odot m_k \\le h_k \\le hi_k \\odot m_k \\,\\}

  i.e. positive masses, the known total mass, and each chain's centre of mass ``c_k = h_k / m_k`` inside
  the box ``[lo_k, hi_k]`` (m, base frame). The QP is solved with proxsuite's dense ProxQP and polished
  at its active set to machine precision (see ``_consistency_core``); the backward pass is the exact
  derivative of the solution, by implicit differentiation of the KKT system at the active set.
* :func:`project_rotational_inertia` — for given ``(m, h)``, the nearest (Frobenius, in the second
  moment) rotational inertia that makes the pseudo-inertia ``J = [[Σ, h], [hᵀ, m]]`` positive
  semidefinite, by eigenvalue clipping of the second moment about the centre of mass, with its exact
  derivative (Daleckii–Krein divided differences; stable at repeated eigenvalues).

Both accept float32 and float64 tensors (solved in float64, returned in the input dtype; a float32
output meets the constraints to float32 rounding).

Why not ``proxsuite.torch.qplayer.QPFunction``: on the same QP its forward is less accurate, its backward
inexact (and in float32) and both passes slower; ``tools/benchmarks/consistency_qp.py`` runs the two side by side.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from ..errors import ConfigError
from ._consistency_core import (
    METHODS,
    ConsistencyError,
    ProjectionSolution,
    ProjectionSpec,
    build_rows,
    projection_vjp,
    solve_projection,
)

__all__ = [
    "ChainConsistencyProjection",
    "ConsistencyError",
    "ProjectionSolution",
    "METHODS",
    "project_rotational_inertia",
    "psd_clip",
]


class ChainConsistencyProjection(torch.nn.Module):
    """Differentiable projection of per-chain masses and first moments onto the consistent set.

    Solves, independently for every sample of a batch (coupled across chains only through the total
    mass),

    .. math::

        \\min_{m, h}\\; \\sum_k w_{m,k}(m_k - \\hat m_k)^2 + \\sum_{k,j} w_{h,kj}(h_{kj} - \\hat h_{kj})^2

    subject to ``m_k ≥ m_min_k``, ``Σ_k m_k + base_mass = total_mass`` (only when ``total_mass`` is
    given) and ``lo_kj·m_k ≤ h_kj ≤ hi_kj·m_k`` (only for the bounds given and finite). The set is a
    non-empty polyhedron whenever ``Σ m_min + base_mass ≤ total_mass`` (the CoM rows are homogeneous in
    ``m``), and the weighted objective is strictly convex, so the projection is unique and
    piecewise affine.

    Parameters
    ----------
    chain_names : sequence of str, length K
        Chain order of the ``K`` axis (used in error messages and for dict-valued settings).
    m_min : float, (K,) array or dict chain -> float
        Lower mass bound per chain, kg, positive.
    total_mass : float, optional
        Known total mass of the robot, kg, base included. ``None``: no equality.
    base_mass : float
        Mass of the base (trunk), kg, not a variable of the projection.
    weights : float, (K,), (1, 4), (K, 4) array or dict chain -> float or (4,), optional
        Positive weights ``[w_m, w_hx, w_hy, w_hz]`` per chain (1/kg² and 1/(kg·m)²); default all ones.
        A 1-D array is one weight per chain (mass and first moment alike), also when K = 4; a pattern
        shared by all chains is a (1, 4) array.
    eps : float
        proxsuite's absolute tolerance (the returned point is then polished to rounding).
    max_iter, max_iter_in : int
        proxsuite's outer and inner iteration caps (``max_iter`` alone counts outer iterations).
    max_refine : int
        Cap on the active-set polishing steps.
    method : {"proxsuite", "active_set"}
        ``"proxsuite"``: every infeasible sample is solved by proxsuite, then polished. ``"active_set"``:
        primal-dual active-set steps (batched, exact) from the violated rows; proxsuite only for the
        samples where they do not converge. Both return the same point (the unique optimum).

    Raises
    ------
    ConfigError
        Non-positive ``m_min``, weights, ``Σ m_min + base_mass > total_mass``, unknown chain in a dict,
        unknown method.

    Notes
    -----
    Call as ``proj(m, h, lo=None, hi=None) -> (m_proj, h_proj)`` with

    * ``m`` : (B, K) or (K,) kg, ``h`` : (B, K, 3) or (K, 3) kg·m, base frame;
    * ``lo``, ``hi`` : (K, 3) or (B, K, 3) m, CoM box per chain (optionally per sample) in the base
      frame, ``±inf`` entries for no bound, ``None`` for no bound on that side.

    Samples already feasible are returned bit-for-bit unchanged. Gradients flow to ``m``, ``h`` and
    (if they require grad) ``lo`` and ``hi``; they are the exact derivative of the projection at its
    active set (constraints with a zero multiplier count as inactive, i.e. the one-sided derivative
    from the interior at degenerate points). The last solve's bookkeeping is in ``last_solution``.
    """

    def __init__(
        self,
        chain_names: Sequence[str],
        m_min,
        *,
        total_mass: float | None = None,
        base_mass: float = 0.0,
        weights=None,
        eps: float = 1e-9,
        max_iter: int = 1000,
        max_iter_in: int = 200,
        max_refine: int = 25,
        method: str = "proxsuite",
    ):
        super().__init__()
        self.spec = ProjectionSpec.create(
            chain_names, m_min, total_mass=total_mass, base_mass=base_mass, weights=weights, eps=eps,
            max_iter=max_iter, max_iter_in=max_iter_in, max_refine=max_refine, method=method,
        )
        self.last_solution: ProjectionSolution | None = None

    @property
    def chain_names(self) -> tuple[str, ...]:
        return self.spec.chain_names

    @property
    def n_chains(self) -> int:
        return self.spec.n_chains

    def extra_repr(self) -> str:
        s = self.spec
        return (f"chains={list(s.chain_names)}, total_mass={s.total_mass}, base_mass={s.base_mass}, "
                f"method={s.method!r}")

    def forward(self, m: torch.Tensor, h: torch.Tensor, lo=None, hi=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Project ``(m, h)``; see the class docstring for shapes and semantics."""
        k = self.n_chains
        m = torch.as_tensor(m)
        h = torch.as_tensor(h)
        if not (m.is_floating_point() and h.is_floating_point()):
            raise ConsistencyError(f"m and h must be floating-point tensors, got {m.dtype} and {h.dtype}")
        if m.dtype != h.dtype:
            raise ConsistencyError(f"m and h have different dtypes ({m.dtype}, {h.dtype})")
        single = m.dim() == 1
        if single:
            m, h = m[None], h[None]
        if m.dim() != 2 or m.shape[1] != k:
            raise ConsistencyError(f"m must have shape (B, {k}) or ({k},) for chains {list(self.chain_names)}, "
                                   f"got {tuple(m.shape) if not single else tuple(m.shape[1:])}")
        if h.shape != (m.shape[0], k, 3):
            raise ConsistencyError(f"h must have shape ({m.shape[0]}, {k}, 3) to match m, got {tuple(h.shape)}"
                                   if not single else f"h must have shape ({k}, 3), got {tuple(h.shape[1:])}")
        bounds = [self._bound(v, name, m.shape[0], m.dtype) for v, name in ((lo, "lo"), (hi, "hi"))]
        self._check_finite(m, h)
        self._check_box(*bounds)
        m_out, h_out = _Projection.apply(m, h, bounds[0], bounds[1], self)
        if single:
            return m_out[0], h_out[0]
        return m_out, h_out

    # ------------------------------------------------------------------ checks
    def _bound(self, value, name, batch, dtype):
        if value is None:
            return None
        t = torch.as_tensor(value, dtype=dtype) if not isinstance(value, torch.Tensor) else value.to(dtype)
        k = self.n_chains
        if t.shape not in ((k, 3), (batch, k, 3)):
            raise ConsistencyError(f"{name} must have shape ({k}, 3) or ({batch}, {k}, 3), got {tuple(t.shape)}")
        if torch.isnan(t).any():
            raise ConsistencyError(f"{name} contains NaN")
        wrong_inf = torch.isposinf(t) if name == "lo" else torch.isneginf(t)
        if wrong_inf.any():
            where = torch.nonzero(wrong_inf)[0].tolist()
            raise ConsistencyError(f"{name} of chain {self.chain_names[where[-2]]!r}, axis {'xyz'[where[-1]]} is "
                                   f"{'+' if name == 'lo' else '-'}inf: the CoM box is empty")
        return t

    def _check_finite(self, m, h):
        bad = ~(torch.isfinite(m) & torch.isfinite(h).all(dim=-1))
        if bad.any():
            b, c = (int(i) for i in torch.nonzero(bad)[0])
            raise ConsistencyError(f"non-finite mass or first moment for chain {self.chain_names[c]!r} "
                                   f"(sample {b}): m={float(m[b, c])}, h={h[b, c].tolist()}")

    def _check_box(self, lo, hi):
        if lo is None or hi is None:
            return
        lo_, hi_ = torch.broadcast_tensors(lo.detach(), hi.detach())
        bad = lo_ > hi_
        if bad.any():
            where = torch.nonzero(bad)[0].tolist()
            c, j = where[-2], where[-1]
            sample = f" (sample {where[0]})" if lo_.dim() == 3 else ""
            raise ConsistencyError(f"empty CoM box for chain {self.chain_names[c]!r}, axis {'xyz'[j]}{sample}: "
                                   f"lo={float(lo_[tuple(where)])} > hi={float(hi_[tuple(where)])}")


def _expand_bound(t: torch.Tensor | None, batch: int) -> np.ndarray | None:
    if t is None:
        return None
    arr = t.detach().to(torch.float64).cpu().numpy()
    return np.broadcast_to(arr, (batch,) + arr.shape[-2:]) if arr.ndim == 2 else arr


class _Projection(torch.autograd.Function):
    """Forward: proxsuite + polishing (``solve_projection``). Backward: ``projection_vjp``."""

    @staticmethod
    def forward(ctx, m, h, lo, hi, module):
        spec = module.spec
        batch, k = m.shape
        xhat = torch.cat([m, h.reshape(batch, 3 * k)], dim=1).detach().to(torch.float64).cpu().numpy()
        rows = build_rows(spec, batch, _expand_bound(lo, batch), _expand_bound(hi, batch))
        sol = solve_projection(spec, xhat, rows)
        module.last_solution = sol
        ctx.spec, ctx.rows, ctx.sol = spec, rows, sol
        ctx.lo_shape = None if lo is None else tuple(lo.shape)
        ctx.hi_shape = None if hi is None else tuple(hi.shape)
        ctx.dtype, ctx.device = m.dtype, m.device
        x = torch.from_numpy(sol.x).to(dtype=m.dtype, device=m.device)
        # feasible samples: the input itself, bit for bit (also in float32)
        keep = torch.from_numpy(sol.feasible_input).to(m.device)
        m_out = torch.where(keep[:, None], m.detach(), x[:, :k])
        h_out = torch.where(keep[:, None, None], h.detach(), x[:, k:].reshape(batch, k, 3))
        return m_out, h_out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_m, grad_h):
        spec, rows, sol = ctx.spec, ctx.rows, ctx.sol
        batch, k = grad_m.shape
        gx = torch.cat([grad_m, grad_h.reshape(batch, 3 * k)], dim=1).to(torch.float64).cpu().numpy()
        need_lo = ctx.lo_shape is not None and ctx.needs_input_grad[2]
        need_hi = ctx.hi_shape is not None and ctx.needs_input_grad[3]
        g_xhat, g_rows = projection_vjp(spec, rows, sol, gx, want_rows=need_lo or need_hi)

        def back(a):
            return torch.from_numpy(np.ascontiguousarray(a)).to(dtype=ctx.dtype, device=ctx.device)

        gm = back(g_xhat[:, :k]) if ctx.needs_input_grad[0] else None
        gh = back(g_xhat[:, k:].reshape(batch, k, 3)) if ctx.needs_input_grad[1] else None
        glo = ghi = None
        if need_lo or need_hi:
            # G[row, m_k] = −lo on lower rows, +hi on upper rows; a pinned coordinate (lo = hi) has only
            # its lower row, whose gradient is shared equally by lo and hi (their sum is the derivative
            # along lo = hi, the only direction that keeps the box non-empty)
            grads = {}
            for kind in (1, 2):
                sel = np.flatnonzero(rows.kind == kind)
                grads[kind] = (g_rows[:, sel, rows.chain[sel]].reshape(batch, k, 3) if sel.size
                               else np.zeros((batch, k, 3)))
                if kind == 1:
                    pinned = rows.equality[:, sel].reshape(batch, k, 3) if sel.size else np.zeros((batch, k, 3), bool)
            g_lo = -grads[1]
            g_hi = grads[2] + np.where(pinned, 0.5 * g_lo, 0.0)
            g_lo = np.where(pinned, 0.5 * g_lo, g_lo)
            if need_lo:
                glo = back(g_lo.sum(axis=0) if len(ctx.lo_shape) == 2 else g_lo)
            if need_hi:
                ghi = back(g_hi.sum(axis=0) if len(ctx.hi_shape) == 2 else g_hi)
        return gm, gh, glo, ghi, None


# ---------------------------------------------------------------------- rotational part
class _PSDClip(torch.autograd.Function):
    """``S ↦ V max(Λ, floor) Vᵀ`` for symmetric ``S`` with the exact (Daleckii–Krein) derivative."""

    @staticmethod
    def forward(ctx, sym, floor):
        s64 = sym.detach().to(torch.float64)
        s64 = 0.5 * (s64 + s64.transpose(-1, -2))
        lam, vec = torch.linalg.eigh(s64)
        clipped = torch.clamp(lam, min=floor)
        out = (vec * clipped[..., None, :]) @ vec.transpose(-1, -2)
        keep = (lam >= floor).all(dim=-1)
        out = torch.where(keep[..., None, None], s64, out)
        ctx.save_for_backward(lam, vec, keep)
        ctx.floor = floor
        ctx.dtype = sym.dtype
        return out.to(sym.dtype)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        lam, vec, keep = ctx.saved_tensors
        floor = ctx.floor
        g = grad.to(torch.float64)
        g = 0.5 * (g + g.transpose(-1, -2))
        f = torch.clamp(lam, min=floor)
        df = (lam > floor).to(torch.float64)
        li, lj = lam[..., :, None], lam[..., None, :]
        diff = li - lj
        close = diff.abs() <= 1e-12 * (1.0 + lam.abs().amax(dim=-1, keepdim=True)[..., None])
        safe = torch.where(close, torch.ones_like(diff), diff)
        divided = torch.where(close, 0.5 * (df[..., :, None] + df[..., None, :]),
                              (f[..., :, None] - f[..., None, :]) / safe)
        inner = vec.transpose(-1, -2) @ g @ vec
        out = vec @ (divided * inner) @ vec.transpose(-1, -2)
        out = torch.where(keep[..., None, None], g, out)
        return out.to(ctx.dtype), None


def psd_clip(sym: torch.Tensor, floor: float = 0.0) -> torch.Tensor:
    """Nearest (Frobenius) symmetric matrix with eigenvalues ≥ ``floor``; exact derivative.

    Parameters
    ----------
    sym : (..., d, d) symmetric (its symmetric part is used)
    floor : float

    Returns
    -------
    (..., d, d), equal to the input (bit for bit) where all eigenvalues are already ≥ ``floor``.
    """
    return _PSDClip.apply(sym, float(floor))


def project_rotational_inertia(m: torch.Tensor, h: torch.Tensor, inertia: torch.Tensor, *,
                               min_eigenvalue: float = 0.0) -> torch.Tensor:
    """Make each chain's pseudo-inertia PSD by correcting its rotational inertia only.

    With ``Σ = ½tr(I)·1 − I`` (second moment about the base origin) and ``m > 0``,
    ``J = [[Σ, h], [hᵀ, m]] ⪰ 0`` exactly when the second moment about the centre of mass
    ``Σ_c = Σ − h hᵀ / m`` is PSD (Schur complement). ``Σ_c`` is replaced by its eigenvalue clipping at
    ``min_eigenvalue`` (the nearest admissible ``Σ`` in the Frobenius norm for these ``m, h``), and the
    inertia rebuilt as ``I = tr(Σ)·1 − Σ``. Apply it after :class:`ChainConsistencyProjection` (which
    guarantees ``m > 0``). Gradients flow to ``m``, ``h`` and ``inertia``.

    Parameters
    ----------
    m : (..., K) kg, positive
    h : (..., K, 3) kg·m, base frame
    inertia : (..., K, 3, 3) kg·m², about the base-frame origin, base frame
    min_eigenvalue : float, kg·m²
        Floor on the eigenvalues of ``Σ_c`` (0: PSD; > 0: pseudo-inertia positive definite).

    Returns
    -------
    (..., K, 3, 3) kg·m², the corrected rotational inertia (the input itself, bit for bit, where ``J``
    is already consistent with margin ``min_eigenvalue``).

    Raises
    ------
    ConsistencyError
        If some mass is not positive or the shapes do not match.
    """
    if h.shape != m.shape + (3,) or inertia.shape != m.shape + (3, 3):
        raise ConsistencyError(f"shapes do not match: m {tuple(m.shape)}, h {tuple(h.shape)} (want m.shape+(3,)), "
                               f"inertia {tuple(inertia.shape)} (want m.shape+(3, 3))")
    if not bool((m > 0).all()):
        raise ConsistencyError("project_rotational_inertia needs positive masses (project (m, h) first)")
    if min_eigenvalue < 0:
        raise ConfigError(f"min_eigenvalue is {min_eigenvalue}: it must be ≥ 0")
    eye = torch.eye(3, dtype=inertia.dtype, device=inertia.device)
    trace = inertia.diagonal(dim1=-2, dim2=-1).sum(-1)
    sigma = 0.5 * trace[..., None, None] * eye - inertia
    outer = h[..., :, None] * h[..., None, :] / m[..., None, None]
    sigma_about_com = sigma - outer
    sigma_new = psd_clip(sigma_about_com, min_eigenvalue) + outer
    rebuilt = sigma_new.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None] * eye - sigma_new
    # consistent inputs come back bit for bit (and with an identity Jacobian)
    sym = 0.5 * (sigma_about_com + sigma_about_com.transpose(-1, -2)).detach().to(torch.float64)
    keep = torch.linalg.eigvalsh(sym).amin(dim=-1) >= min_eigenvalue
    return torch.where(keep[..., None, None], inertia, rebuilt)

