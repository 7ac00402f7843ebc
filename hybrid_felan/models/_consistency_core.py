"""NumPy core of the chain-consistency projection (no torch import; usable by the exported evaluator).

The projection of one sample is the strictly convex QP

.. math::

    \\min_x \\tfrac12 (x - \\hat x)^T W (x - \\hat x)
    \\quad\\text{s.t.}\\quad
    \\mathbf 1^T m = M - m_{base} \\;(\\text{if } M \\text{ given}),\\qquad
    G x \\ge b

with ``x = [m_1..m_K, h_1x, h_1y, h_1z, ..., h_Kz]`` (n = 4K), ``W`` diagonal and positive, and the
inequality rows (all of the form ``G_i x ≥ b_i``)

* mass rows ``m_k ≥ m_min_k`` (K rows),
* lower CoM rows ``h_kj − lo_kj·m_k ≥ 0`` (3K rows, present when ``lo`` is given),
* upper CoM rows ``hi_kj·m_k − h_kj ≥ 0`` (3K rows, present when ``hi`` is given).

A row whose bound is infinite is kept with zero coefficients and ``b = −∞`` (never active), so every
sample of a batch has the same row layout. Two degenerate cases would make the active rows linearly
dependent (multipliers not unique, so the sign test of an active-set method is meaningless); they are
turned into *equality rows* (always active, multiplier of free sign): a pinned CoM coordinate
``lo_kj = hi_kj`` keeps its lower row as ``h_kj − lo_kj·m_k = 0`` and drops the upper one, and
``Σ m_min + m_base = M`` makes every mass row ``m_k = m_min_k``. With these, the active rows at the
optimum are always linearly independent (both CoM rows of one coordinate cannot be active when
``lo < hi`` and ``m > 0``; all K mass rows with the total mass only in the pinned-mass case).

Solution strategy: proxsuite (through :mod:`hybrid_felan.qp`) solves each infeasible sample to ``eps``; its active set
is then *polished*: the equality-constrained KKT system at that active set is solved exactly (batched
``numpy.linalg.solve``) and the active set corrected by primal-dual active-set steps until the KKT
conditions hold to rounding (primal slack ≥ −tol, multipliers ≥ −tol). The polished point satisfies
the active constraints to machine precision and is the point at which the exact derivative (implicit
differentiation of the same KKT system) is taken. Samples that are already feasible are returned
unchanged. ``method="active_set"`` starts the active-set steps from the rows violated by the raw
input and calls proxsuite only for the samples on which they do not converge.

Test hook: :func:`polish_active_set` is looked up at call time, so a test may replace it (``monkeypatch``)
to exercise the fallback to proxsuite's own solution.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError, HybridFelanError
from ..qp import DenseQP, QPSettings

__all__ = [
    "ConsistencyError",
    "ProjectionSpec",
    "ConstraintRows",
    "ProjectionSolution",
    "METHODS",
    "build_rows",
    "solve_projection",
    "projection_vjp",
    "project_numpy",
    "polish_active_set",
]

METHODS = ("proxsuite", "active_set")


class ConsistencyError(HybridFelanError, ValueError):
    """An input of the consistency projection is malformed, or the solver failed on a sample."""


@dataclass(frozen=True)
class ProjectionSpec:
    """Fixed part of the projection (validated).

    Attributes
    ----------
    chain_names : tuple of str, length K
    m_min : (K,) kg, positive lower mass bounds
    total_mass : float or None, kg (robot total, base included)
    base_mass : float, kg (subtracted from ``total_mass``; not a variable)
    weights : (K, 4) positive, ``[w_m, w_hx, w_hy, w_hz]`` per chain (1/kg², 1/(kg·m)²), from a scalar, a
        (K,) array (one weight per chain), a (1, 4) or (K, 4) array, or a dict chain -> scalar or (4,)
    eps : float, proxsuite absolute tolerance
    max_iter : int, proxsuite outer iterations
    max_iter_in : int, proxsuite inner iterations
    max_refine : int, active-set polishing steps
    method : str, one of ``METHODS``
    """

    chain_names: tuple
    m_min: np.ndarray
    total_mass: float | None
    base_mass: float
    weights: np.ndarray
    eps: float
    max_iter: int
    max_iter_in: int
    max_refine: int
    method: str

    @property
    def n_chains(self) -> int:
        return len(self.chain_names)

    @property
    def n_vars(self) -> int:
        return 4 * self.n_chains

    @property
    def n_eq(self) -> int:
        return 0 if self.total_mass is None else 1

    @property
    def masses_pinned(self) -> bool:
        """True when ``Σ m_min + base_mass = total_mass`` (to 1e-12 relative): every mass is ``m_min``."""
        if self.total_mass is None:
            return False
        gap = self.total_mass - self.base_mass - float(self.m_min.sum())
        return gap <= 1e-12 * max(1.0, abs(self.total_mass))

    @property
    def w_diag(self) -> np.ndarray:
        """(n,) diagonal of W in the variable order ``[m (K), h (K·3)]``."""
        return np.concatenate([self.weights[:, 0], self.weights[:, 1:].reshape(-1)])

    @classmethod
    def create(cls, chain_names, m_min, *, total_mass, base_mass, weights, eps, max_iter, max_iter_in,
               max_refine, method) -> "ProjectionSpec":
        names = tuple(str(c) for c in chain_names)
        if not names:
            raise ConfigError("chain_names is empty: the projection needs at least one chain")
        if len(set(names)) != len(names):
            raise ConfigError(f"chain_names has duplicates: {names}")
        k = len(names)
        m_min = _per_chain(m_min, names, "m_min", (k,))
        for name, value in zip(names, m_min):
            if not (np.isfinite(value) and value > 0.0):
                raise ConfigError(f"m_min of chain {name!r} is {value}: it must be a positive finite mass (kg)")
        base_mass = float(base_mass)
        if not (np.isfinite(base_mass) and base_mass >= 0.0):
            raise ConfigError(f"base_mass is {base_mass}: it must be a finite non-negative mass (kg)")
        if total_mass is not None:
            total_mass = float(total_mass)
            if not np.isfinite(total_mass):
                raise ConfigError(f"total_mass is {total_mass}: it must be finite")
            need = float(m_min.sum()) + base_mass
            if need > total_mass:
                raise ConfigError(
                    f"infeasible mass specification: sum of m_min ({m_min.sum():.6g} kg) + base_mass "
                    f"({base_mass:.6g} kg) = {need:.6g} kg exceeds total_mass ({total_mass:.6g} kg)"
                )
        if weights is None:
            weights = np.ones((k, 4))
        else:
            if not isinstance(weights, dict) and np.ndim(weights) == 1:
                if np.shape(weights)[0] != k:
                    raise ConfigError(f"weights of shape {np.shape(weights)}: a 1-D weights array has one entry "
                                      f"per chain ({k}); use (1, 4) for one [w_m, w_hx, w_hy, w_hz] for all")
                weights = np.asarray(weights, dtype=float)[:, None]  # one weight per chain
            weights = _per_chain(weights, names, "weights", (k, 4))
        if not (np.all(np.isfinite(weights)) and np.all(weights > 0.0)):
            bad = [names[i] for i in range(k) if not np.all(np.isfinite(weights[i]) & (weights[i] > 0))]
            raise ConfigError(f"weights must be positive and finite; bad chain(s): {bad}")
        if not (np.isfinite(eps) and 0.0 < eps < 1e-3):
            raise ConfigError(f"eps is {eps}: it must be in (0, 1e-3)")
        for key, value in (("max_iter", max_iter), ("max_iter_in", max_iter_in), ("max_refine", max_refine)):
            if int(value) != value or value < 1:
                raise ConfigError(f"{key} is {value}: it must be a positive integer")
        if method not in METHODS:
            raise ConfigError(f"unknown method {method!r}; valid methods: {', '.join(METHODS)}")
        return cls(names, m_min, total_mass, base_mass, weights, float(eps), int(max_iter), int(max_iter_in),
                   int(max_refine), method)


def _per_chain(value, names, field, shape) -> np.ndarray:
    """A scalar, a sequence / array broadcastable to ``shape``, or a dict chain -> value."""
    if isinstance(value, dict):
        unknown = set(value) - set(names)
        if unknown:
            raise ConfigError(f"{field} names unknown chain(s) {sorted(unknown)}; chains: {', '.join(names)}")
        missing = [n for n in names if n not in value]
        if missing:
            raise ConfigError(f"{field} has no value for chain(s) {missing}")
        value = [np.broadcast_to(np.asarray(value[n], dtype=float), shape[1:]) for n in names]
    try:
        return np.array(np.broadcast_to(np.asarray(value, dtype=float), shape))
    except ValueError as err:
        raise ConfigError(f"{field} must broadcast to shape {shape}, got shape {np.shape(value)}") from err


@dataclass(frozen=True)
class ConstraintRows:
    """Inequality rows ``G x ≥ b`` of a batch and what each row is.

    Attributes
    ----------
    G : (B, r, n)
    b : (B, r), ``-inf`` for absent bounds
    kind : (r,) int, 0 mass, 1 lower CoM, 2 upper CoM
    chain : (r,) int
    axis : (r,) int (−1 for mass rows)
    equality : (B, r) bool, rows held as equalities ``G_i x = b_i`` (pinned CoM coordinate, pinned masses)
    """

    G: np.ndarray
    b: np.ndarray
    kind: np.ndarray
    chain: np.ndarray
    axis: np.ndarray
    equality: np.ndarray

    @property
    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Indices (lower rows, upper rows) of the CoM coordinates that have both rows."""
        lower = {(c, j): i for i, (kd, c, j) in enumerate(zip(self.kind, self.chain, self.axis)) if kd == 1}
        pairs = [(lower[(c, j)], i) for i, (kd, c, j) in enumerate(zip(self.kind, self.chain, self.axis))
                 if kd == 2 and (c, j) in lower]
        if not pairs:
            return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
        arr = np.array(pairs)
        return arr[:, 0], arr[:, 1]


def build_rows(spec: ProjectionSpec, batch: int, lo: np.ndarray | None, hi: np.ndarray | None) -> ConstraintRows:
    """Inequality rows for a batch; ``lo`` / ``hi`` are (B, K, 3) m (±inf allowed) or None."""
    k, n = spec.n_chains, spec.n_vars
    kinds, chains, axes = [], [], []
    blocks_g, blocks_b = [], []
    # mass rows
    g_mass = np.zeros((k, n))
    g_mass[np.arange(k), np.arange(k)] = 1.0
    blocks_g.append(np.broadcast_to(g_mass, (batch, k, n)))
    blocks_b.append(np.broadcast_to(spec.m_min, (batch, k)))
    kinds += [0] * k
    chains += list(range(k))
    axes += [-1] * k
    equality = [np.full((batch, k), spec.masses_pinned)]
    h_index = k + 3 * np.arange(k)[:, None] + np.arange(3)[None, :]  # (K, 3)
    m_index = np.repeat(np.arange(k)[:, None], 3, axis=1)
    rows = np.arange(3 * k)
    pinned = np.zeros((batch, 3 * k), dtype=bool)
    if lo is not None and hi is not None:
        pinned = (np.isfinite(lo) & (lo == hi)).reshape(batch, 3 * k)
    for kind, bound, sign in ((1, lo, 1.0), (2, hi, -1.0)):
        if bound is None:
            continue
        finite = np.isfinite(bound).reshape(batch, 3 * k)
        if kind == 2:
            finite = finite & ~pinned  # the lower row carries a pinned coordinate
        equality.append(pinned if kind == 1 else np.zeros_like(pinned))
        g = np.zeros((batch, 3 * k, n))
        # lower: h − lo·m ≥ 0 ; upper: hi·m − h ≥ 0  →  sign·h − sign·bound·m ≥ 0
        g[:, rows, h_index.reshape(-1)] = sign
        g[:, rows, m_index.reshape(-1)] = -sign * np.where(np.isfinite(bound), bound, 0.0).reshape(batch, 3 * k)
        g *= finite[..., None]
        blocks_g.append(g)
        blocks_b.append(np.where(finite, 0.0, -np.inf))
        kinds += [kind] * (3 * k)
        chains += list(np.repeat(np.arange(k), 3))
        axes += list(np.tile(np.arange(3), k))
    return ConstraintRows(
        G=np.concatenate(blocks_g, axis=1),
        b=np.concatenate(blocks_b, axis=1),
        kind=np.asarray(kinds),
        chain=np.asarray(chains),
        axis=np.asarray(axes),
        equality=np.concatenate(equality, axis=1),
    )


@dataclass(frozen=True)
class ProjectionSolution:
    """Result of :func:`solve_projection` for a batch.

    Attributes
    ----------
    x : (B, n) projected variables
    nu : (B, r) inequality multipliers (≥ 0; zero on inactive rows; any sign on equality rows)
    mu : (B, n_eq) equality multiplier
    active : (B, r) bool, strictly active rows (ν > tol) and equality rows, used by the derivative
    feasible_input : (B,) bool, samples returned unchanged
    n_qp : int, samples sent to proxsuite
    n_refine : int, active-set polishing steps taken
    """

    x: np.ndarray
    nu: np.ndarray
    mu: np.ndarray
    active: np.ndarray
    feasible_input: np.ndarray
    n_qp: int
    n_refine: int


def _tolerances(spec: ProjectionSpec, xhat: np.ndarray):
    scale = np.maximum(1.0, np.abs(xhat).max(axis=1))
    if spec.total_mass is not None:
        scale = np.maximum(scale, abs(spec.total_mass))
    tol_p = 1e-12 * scale
    tol_d = 1e-12 * scale * spec.w_diag.max()
    return tol_p, tol_d


def _kkt_solve(spec: ProjectionSpec, G: np.ndarray, act: np.ndarray, r_top: np.ndarray, r_eq: float,
               b: np.ndarray | None):
    """Solve the KKT system at an active set, batched, by the Schur complement of the diagonal ``W``.

    ``W x + Aᵀ y_eq + G_aᵀ y_a = r_top``, ``A x = r_eq``, ``G_a x = b_a`` (``b = None``: zero), and
    ``y = 0`` on inactive rows. Only the active rows enter (padded to the largest active count of the
    batch), so the dense systems are ``(n_eq + max_active)²``. Rank-deficient systems (dependent active
    rows, e.g. ``lo = hi``) are solved by least squares (minimum-norm multipliers; ``x`` is unique).

    Returns
    -------
    x : (B, n), y_eq : (B, n_eq), y_in : (B, r) (zero on inactive rows)
    """
    batch, r, n = G.shape
    neq, k = spec.n_eq, spec.n_chains
    winv = 1.0 / spec.w_diag
    n_act = act.sum(axis=1)
    p_a = int(n_act.max()) if batch else 0
    order = np.argsort(~act, axis=1, kind="stable")[:, :p_a]
    valid = np.take_along_axis(act, order, axis=1)
    ga = np.take_along_axis(G, order[..., None], axis=1) * valid[..., None]
    blocks = [ga]
    if neq:
        a = np.zeros((batch, 1, n))
        a[:, 0, :k] = 1.0
        blocks.insert(0, a)
    C = np.concatenate(blocks, axis=1)  # (B, p, n)
    rhs2 = np.zeros((batch, neq + p_a))
    if neq:
        rhs2[:, 0] = r_eq
    if b is not None and p_a:
        rhs2[:, neq:] = np.where(valid, np.take_along_axis(b, order, axis=1), 0.0)
    cw = C * winv
    S = cw @ np.swapaxes(C, 1, 2)
    pad = np.concatenate([np.zeros((batch, neq), dtype=bool), ~valid], axis=1)
    idx = np.arange(neq + p_a)
    S[:, idx, idx] += pad
    rhs = np.einsum("bpn,bn->bp", cw, r_top) - rhs2
    y = _solve_sym(S, rhs)
    x = winv * (r_top - np.einsum("bpn,bp->bn", C, y))
    y_in = np.zeros((batch, r))
    if p_a:
        np.put_along_axis(y_in, order, np.where(valid, y[:, neq:], 0.0), axis=1)
    return x, y[:, :neq], y_in


def _solve_sym(S: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Batched ``S y = rhs`` for PSD ``S``; singular systems by least squares (minimum norm)."""
    if S.shape[1] == 0:
        return np.zeros_like(rhs)
    try:
        y = np.linalg.solve(S, rhs[..., None])[..., 0]
        resid = np.abs(np.einsum("bij,bj->bi", S, y) - rhs).max(axis=1)
        bad = ~np.isfinite(y).all(axis=1) | (resid > 1e-10 * (1.0 + np.abs(rhs).max(axis=1)))
        # near-singular: huge multipliers from dependent rows
        bad |= np.abs(y).max(axis=1) > 1e12 * (1.0 + np.abs(rhs).max(axis=1))
    except np.linalg.LinAlgError:
        y = np.zeros_like(rhs)
        bad = np.ones(rhs.shape[0], dtype=bool)
    if bad.any():
        y[bad] = np.einsum("bij,bj->bi", np.linalg.pinv(S[bad], rcond=1e-12, hermitian=True), rhs[bad])
    return y


def _resolve_conflicts(spec, new, old, slack, nus, pairs):
    """Keep the proposed active set consistent (in place).

    Both rows of one CoM coordinate (``lo < hi``) cannot be active at ``m > 0``: the row newly violated
    replaces its previously active partner (the two-sided rule of primal-dual active-set methods); with
    a total mass (masses not pinned) at most K − 1 mass rows can be active: the least violated one of
    the newly proposed set is released (ties: the smallest multiplier).
    """
    low, up = pairs
    if low.size:
        both = new[:, low] & new[:, up]
        if both.any():
            keep_low = np.where(old[:, low] & ~old[:, up], False,
                                np.where(~old[:, low] & old[:, up], True, slack[:, low] <= slack[:, up]))
            new[:, low] &= ~both | keep_low
            new[:, up] &= ~both | ~keep_low
    k = spec.n_chains
    if spec.n_eq and not spec.masses_pinned:
        for i in np.flatnonzero(new[:, :k].all(axis=1)):
            order = np.lexsort((nus[i, :k], -slack[i, :k]))  # largest slack first, then smallest ν
            new[i, order[0]] = False


def polish_active_set(spec, xhat, G, b, act, tol_p, tol_d, equality, pairs):
    """Primal-dual active-set steps from ``act``; returns x, nu, mu, act, converged, steps.

    ``equality`` (B, r) rows are always active and their multipliers are not sign-tested; ``pairs``
    from :attr:`ConstraintRows.pairs`.
    """
    neq = spec.n_eq
    batch, r, _ = G.shape
    wx = spec.w_diag * xhat
    b_eq = None if spec.total_mass is None else spec.total_mass - spec.base_mass
    act = act | equality
    converged = np.zeros(batch, dtype=bool)
    x = np.empty_like(xhat)
    nu = np.zeros((batch, r))
    mu = np.zeros((batch, neq))
    todo = np.arange(batch)
    steps = 0
    for _ in range(spec.max_refine):
        steps += 1
        a = act[todo]
        xs, ys, yi = _kkt_solve(spec, G[todo], a, wx[todo], b_eq, b[todo])
        nus = np.where(a, -yi, 0.0)
        slack = np.einsum("brn,bn->br", G[todo], xs) - b[todo]
        new = np.where(a, nus > -tol_d[todo, None], slack < -tol_p[todo, None]) | equality[todo]
        _resolve_conflicts(spec, new, a, slack, nus, pairs)
        # an inconsistent active set (e.g. contradicting CoM rows) leaves active rows unsatisfied: give up
        consistent = (np.abs(np.where(a, slack, 0.0)) <= tol_p[todo, None]).all(axis=1)
        done = (new == a).all(axis=1) & consistent
        x[todo], nu[todo], mu[todo] = xs, nus, -ys
        act[todo] = new
        converged[todo[done]] = True
        todo = todo[~done & consistent]
        if todo.size == 0:
            break
    return x, nu, mu, act, converged, steps


def _proxsuite_solve(spec, xhat_b, G_b, b_b, eq_b):
    """One sample with proxsuite's dense ProxQP; returns (x, z) or raises ConsistencyError."""
    n, neq, r = spec.n_vars, spec.n_eq, G_b.shape[0]
    w = spec.w_diag
    eq = {}
    if neq:
        a = np.zeros((1, n))
        a[0, :spec.n_chains] = 1.0
        eq = dict(A=a, b=np.array([spec.total_mass - spec.base_mass]))
    settings = QPSettings(eps_abs=spec.eps, max_iter=spec.max_iter, max_iter_in=spec.max_iter_in)
    result = DenseQP(n, neq, r, settings=settings).solve(np.diag(w), -w * xhat_b, **eq, C=G_b, l=b_b,
                                                         u=np.where(eq_b, b_b, np.inf))
    if not result.converged:
        raise ConsistencyError(f"proxsuite did not solve the consistency QP ({result.status}) for raw input {xhat_b}")
    return result.x, result.z


def _heuristic_active_set(spec, xhat, G, b):
    """Rows active at a cheap feasible-ish guess: masses clipped to ``m_min``, then ``h`` clipped to its box.

    The total-mass equality is ignored here (the active-set steps add it); the lower and upper CoM rows of
    one coordinate are never both chosen unless ``lo = hi``.
    """
    k = spec.n_chains
    guess = xhat.copy()
    guess[:, :k] = np.maximum(xhat[:, :k], spec.m_min)
    slack = np.einsum("brn,bn->br", G, guess) - b
    act = slack < 0.0
    act[:, :k] = xhat[:, :k] < spec.m_min
    return act


def _snap_active_bounds(spec: ProjectionSpec, rows: ConstraintRows, x: np.ndarray, act: np.ndarray) -> None:
    """Set active bound rows exactly (``m_k = m_min_k``, then ``h_kj = lo_kj·m_k`` or ``hi_kj·m_k``), in place.

    The polished point meets them to rounding already; this removes the last ulp, so that active bounds
    hold exactly (only the total-mass equality is then met to rounding).
    """
    k = spec.n_chains
    for i in np.flatnonzero(rows.kind == 0):
        c = rows.chain[i]
        x[:, c] = np.where(act[:, i], rows.b[:, i], x[:, c])
    for i in np.flatnonzero(rows.kind != 0):
        c, j = rows.chain[i], rows.axis[i]
        bound = -rows.G[:, i, c] if rows.kind[i] == 1 else rows.G[:, i, c]
        col = k + 3 * c + j
        x[:, col] = np.where(act[:, i], bound * x[:, c], x[:, col])


def solve_projection(spec: ProjectionSpec, xhat: np.ndarray, rows: ConstraintRows) -> ProjectionSolution:
    """Project a batch ``xhat`` (B, n) float64 onto the consistent set (see the module docstring)."""
    batch, n = xhat.shape
    G, b, eq_rows = rows.G, rows.b, rows.equality
    pairs = rows.pairs
    r = G.shape[1]
    tol_p, tol_d = _tolerances(spec, xhat)
    x = xhat.copy()
    nu = np.zeros((batch, r))
    mu = np.zeros((batch, spec.n_eq))
    snap = np.zeros((batch, r), dtype=bool)
    slack0 = np.einsum("brn,bn->br", G, xhat) - b
    feasible = (slack0 >= 0.0).all(axis=1) & (np.where(eq_rows, np.abs(slack0), 0.0) <= tol_p[:, None]).all(axis=1)
    if spec.n_eq:
        feasible &= np.abs(xhat[:, :spec.n_chains].sum(axis=1) + spec.base_mass - spec.total_mass) <= tol_p
    idx = np.flatnonzero(~feasible)
    n_qp, n_refine = 0, 0
    if idx.size:
        if spec.method == "active_set":
            start = _heuristic_active_set(spec, xhat[idx], G[idx], b[idx])
            xs, nus, mus, act, conv, steps = polish_active_set(spec, xhat[idx], G[idx], b[idx], start, tol_p[idx], tol_d[idx],
                                                     eq_rows[idx], pairs)
            n_refine += steps
            redo = ~conv
            acts = act & conv[:, None]
        else:
            xs = np.empty((idx.size, n))
            nus = np.zeros((idx.size, r))
            mus = np.zeros((idx.size, spec.n_eq))
            redo = np.ones(idx.size, dtype=bool)
            acts = np.zeros((idx.size, r), dtype=bool)
        if redo.any():
            sub = idx[redo]
            starts, x_qp, nu_qp, failures = [], [], [], {}
            for i in sub:
                try:
                    xq, zq = _proxsuite_solve(spec, xhat[i], G[i], b[i], eq_rows[i])
                except ConsistencyError as err:  # the active-set steps may still solve it exactly
                    failures[i] = err
                    starts.append(_heuristic_active_set(spec, xhat[i:i + 1], G[i:i + 1], b[i:i + 1])[0])
                    x_qp.append(np.full(n, np.nan))
                    nu_qp.append(np.zeros(r))
                    continue
                # active by proxsuite's multipliers only: weakly active rows do not matter, and a slack
                # threshold would pick rows that are merely close (e.g. a mass 1e-6 kg above m_min)
                starts.append((zq[:r] < -max(tol_d[i], 10 * spec.eps)) | eq_rows[i])
                x_qp.append(xq)
                nu_qp.append(np.where(eq_rows[i], -zq[:r], np.maximum(-zq[:r], 0.0)))  # proxsuite: z < 0 at l
            n_qp += sub.size
            x2, nu2, mu2, act2, conv2, steps = polish_active_set(spec, xhat[sub], G[sub], b[sub], np.array(starts),
                                                       tol_p[sub], tol_d[sub], eq_rows[sub], pairs)
            n_refine += steps
            if not conv2.all():  # second chance: from the cheap heuristic start
                again = np.flatnonzero(~conv2)
                s3 = sub[again]
                x3, nu3, mu3, act3, conv3, steps = polish_active_set(
                    spec, xhat[s3], G[s3], b[s3], _heuristic_active_set(spec, xhat[s3], G[s3], b[s3]),
                    tol_p[s3], tol_d[s3], eq_rows[s3], pairs)
                n_refine += steps
                x2[again], nu2[again], mu2[again], act2[again], conv2[again] = x3, nu3, mu3, act3, conv3
            lost = [i for i, ok in zip(sub, conv2) if not ok and i in failures]
            if lost:
                raise failures[lost[0]]
            if not conv2.all():
                warnings.warn(
                    f"consistency projection: active-set polishing did not converge on {int((~conv2).sum())} "
                    f"sample(s); using proxsuite's solution (tolerance eps={spec.eps}) there",
                    RuntimeWarning, stacklevel=3,
                )
                x2[~conv2] = np.array(x_qp)[~conv2]
                nu2[~conv2] = np.array(nu_qp)[~conv2]  # the derivative then uses proxsuite's active set
            xs[redo], nus[redo], mus[redo] = x2, nu2, mu2
            acts[redo] = act2 & conv2[:, None]
        x[idx], nu[idx], mu[idx], snap[idx] = xs, nus, mus, acts
        _snap_active_bounds(spec, rows, x, snap)
    active = (nu > tol_d[:, None]) | eq_rows
    return ProjectionSolution(x=x, nu=nu, mu=mu, active=active, feasible_input=feasible, n_qp=n_qp, n_refine=n_refine)


def projection_vjp(spec: ProjectionSpec, rows: ConstraintRows, sol: ProjectionSolution, grad_x: np.ndarray,
                   want_rows: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Exact vector-Jacobian product of the projection at its strict active set.

    With ``z = [x; y_eq; y_in] = K⁻¹ [W x̂; b_eq; b_act]`` (``K`` the symmetric KKT matrix at the active
    set) and ``w = K⁻¹ [ḡ; 0; 0]``: ``∂L/∂x̂ = W w_x`` and ``∂L/∂G_i = −(w_i x + y_i w_x)`` on active rows
    (``y_i = −ν_i``); inactive rows get nothing.

    Returns
    -------
    grad_xhat : (B, n)
    grad_G : (B, r, n) or None
    """
    wx, _, wi = _kkt_solve(spec, rows.G, sol.active, grad_x, 0.0, None)
    grad_xhat = spec.w_diag * wx
    grad_g = None
    if want_rows:
        y_in = np.where(sol.active, -sol.nu, 0.0)
        grad_g = -(wi[..., None] * sol.x[:, None, :] + y_in[..., None] * wx[:, None, :])
    return grad_xhat, grad_g


def project_numpy(spec: ProjectionSpec, m: np.ndarray, h: np.ndarray, lo: np.ndarray | None = None,
                  hi: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The projection in NumPy (float64, no torch), for the exported evaluator.

    Parameters
    ----------
    spec : ProjectionSpec
        e.g. ``ChainConsistencyProjection(...).spec`` (a frozen, picklable dataclass).
    m : (B, K) or (K,) kg
    h : (B, K, 3) or (K, 3) kg·m, base frame
    lo, hi : (K, 3) or (B, K, 3) m, CoM box (±inf: no bound), or None

    Returns
    -------
    m_proj, h_proj with the shapes of ``m`` and ``h`` (feasible samples returned unchanged).
    """
    m = np.asarray(m, dtype=float)
    h = np.asarray(h, dtype=float)
    single = m.ndim == 1
    if single:
        m, h = m[None], h[None]
    k = spec.n_chains
    if m.ndim != 2 or m.shape[1] != k or h.shape != (m.shape[0], k, 3):
        raise ConsistencyError(f"m must be (B, {k}) and h (B, {k}, 3) for chains {list(spec.chain_names)}, "
                               f"got {np.shape(m)} and {np.shape(h)}")
    batch = m.shape[0]
    bounds = []
    for name, value in (("lo", lo), ("hi", hi)):
        if value is None:
            bounds.append(None)
            continue
        value = np.asarray(value, dtype=float)
        if value.shape not in ((k, 3), (batch, k, 3)) or np.isnan(value).any():
            raise ConsistencyError(f"{name} must be a NaN-free ({k}, 3) or ({batch}, {k}, 3) array, "
                                   f"got shape {value.shape}")
        if (value == (np.inf if name == "lo" else -np.inf)).any():
            raise ConsistencyError(f"{name} has a {'+' if name == 'lo' else '-'}inf entry: an empty CoM box")
        bounds.append(np.broadcast_to(value, (batch, k, 3)))
    if bounds[0] is not None and bounds[1] is not None and (bounds[0] > bounds[1]).any():
        b, c, j = np.argwhere(bounds[0] > bounds[1])[0]
        raise ConsistencyError(f"empty CoM box for chain {spec.chain_names[c]!r}, axis {'xyz'[j]}")
    if not (np.isfinite(m).all() and np.isfinite(h).all()):
        raise ConsistencyError("non-finite mass or first moment")
    xhat = np.concatenate([m, h.reshape(batch, 3 * k)], axis=1)
    sol = solve_projection(spec, xhat, build_rows(spec, batch, *bounds))
    x = np.where(sol.feasible_input[:, None], xhat, sol.x)
    m_out, h_out = x[:, :k], x[:, k:].reshape(batch, k, 3)
    return (m_out[0], h_out[0]) if single else (m_out, h_out)
