"""Physically consistent least squares with proxsuite.

Problem (x the free columns of θ, see ``regressor``)::

    min_x  ½‖A x − b‖² + ½ Σ_i ρ_i (x_i − x_prior,i)²,   ρ_i = λ·max((AᵀA)_ii, 1e-6·mean)  (ridge towards CAD)
    s.t.   c_k · π_block ≤ d_k         (mass, CoM in box, mass in box: ``constraints``)
           Σ masses = M                (optional known total mass)
           a_k · x ≤ e_k               (rows across blocks: a total mass within a tolerance)
           f_c, f_v ≥ 0                (friction)
           J(π_block) ⪰ 0              (every freed body / payload)

The semidefinite constraint is carried by QPs in one of two ways (``method``):

``"lmi"`` (default)
    Inner linear approximation re-centred: with ``L Lᵀ = J_c`` the current centre, require
    ``M = L⁻¹ J(π) L⁻ᵀ`` diagonally dominant (``M_ii ≥ Σ_j |M_ij|``, 32 linear rows per body without extra
    variables). DD ⊂ PSD, so every iterate is consistent; the DD cone around the last solution contains it,
    so re-centring does not increase the objective. The rows are added only to blocks that are not PSD at
    a solution (the first QP has the linear constraints only), then re-centred at each solution until the
    objective changes by less than ``tolerance`` (relative).
``"log_cholesky"``
    Gauss-Newton on log-Cholesky parameters θ (``J = U Uᵀ``, consistent by construction; Pinocchio's
    ``LogCholeskyParameters``), started from the unconstrained solution with its pseudo-inertias clipped and
    its linear constraints restored: each step a box QP in Δθ (the trust region), linear constraints
    linearised; a step is accepted when it decreases the objective and keeps the linear constraints within
    ``feasibility_tolerance`` (after a projection onto them when needed).

Both finish with a polish: a block left slightly outside ``J ⪰ 0`` by the QP tolerance is moved towards its
strictly consistent centre by the smallest step that makes it PSD. On the benchmarks (see
``tools/benchmarks/calibration_sim.py``) the two agree when the constraints are inactive; with active constraints
the LMI method reaches an equal or lower objective several times faster, so it is the default.

Every QP goes through :mod:`hybrid_felan.qp` (the one proxsuite back-end) with ``rho = 1e-7``. A QP stopped by
its iteration limit is not converged: the outcome is then marked so (``Certificate.converged``) and is not
certified (``Certificate.certified``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from hybrid_felan.config import Config
from hybrid_felan.conventions import (
    N_INERTIAL, log_cholesky_from_parameters, log_cholesky_jacobian, parameters_from_log_cholesky, pseudo_inertia,
    pseudo_inertia_to_parameters,
)
from hybrid_felan.errors import ConfigError, HybridFelanError
from hybrid_felan.qp import QPResult, QPSettings, solve_qp

from .constraints import LinearConstraint, pseudo_inertia_basis

__all__ = ["SolverSettings", "Block", "ConsistentLeastSquares", "Certificate", "PSD_METHODS", "IdentificationError",
           "diagonally_dominant_rows"]

PSD_METHODS = ("lmi", "log_cholesky")
_LOG = logging.getLogger(__name__)


class IdentificationError(HybridFelanError, RuntimeError):
    """The identification QP failed (infeasible constraints, solver failure)."""


@dataclass(frozen=True)
class SolverSettings(Config):
    """Settings of the consistent least-squares solver.

    Attributes
    ----------
    method : {"lmi", "log_cholesky"}
    regularization : float
        λ of the ridge towards the prior, relative to each column's ``(AᵀA)_ii``.
    recentre_iterations : int
        Maximum re-centrings of the LMI inner approximation.
    gn_iterations : int
        Maximum Gauss-Newton steps of the log-Cholesky method.
    tolerance : float
        Relative objective change that stops either outer loop.
    feasibility_tolerance : float
        Largest accepted residual of a linear constraint (scaled units, see ``Certificate``).
    eps_abs, rho, max_iter, max_iter_in : settings of every QP (:class:`hybrid_felan.qp.QPSettings`). A QP that
        converges takes tens of outer iterations here; one that does not can take ``max_iter × max_iter_in`` inner
        ones: at 2000 a re-centred LMI QP on slow b1_z1 fixture data ran 835k inner iterations (91 s), at 300 the
        same result in 4.3 s (the real Panda: the same 13927 iterations either way).
    """

    config_name = "solver settings"

    method: str = "lmi"
    regularization: float = 1e-6
    recentre_iterations: int = 12
    gn_iterations: int = 60
    tolerance: float = 1e-5
    feasibility_tolerance: float = 1e-8
    eps_abs: float = 1e-8
    rho: float = 1e-7
    max_iter: int = 300
    max_iter_in: int = 500

    def __post_init__(self):
        if self.method not in PSD_METHODS:
            raise ConfigError(f"unknown PSD method {self.method!r}; valid: {', '.join(PSD_METHODS)}")
        if not self.regularization >= 0:
            raise ConfigError("regularization must be >= 0")
        self.qp_settings()  # validates the QP settings

    def qp_settings(self) -> QPSettings:
        """Settings of the identification QPs."""
        return QPSettings(eps_abs=self.eps_abs, rho=self.rho, max_iter=self.max_iter, max_iter_in=self.max_iter_in,
                          initial_guess="equality_constrained")


@dataclass(frozen=True)
class Block:
    """A group of 10 free variables that are the inertial parameters of one body or payload.

    Attributes
    ----------
    label : str
    indices : (10,) int, positions in the free vector x
    constraints : tuple of LinearConstraint on the block's π
    centre : (10,) parameters with a positive-definite pseudo-inertia, strictly inside the constraints
        (start of the LMI re-centring and of Gauss-Newton).
    """

    label: str
    indices: np.ndarray
    constraints: tuple[LinearConstraint, ...]
    centre: np.ndarray


@dataclass(frozen=True)
class Certificate:
    """Evidence that a solution is physically consistent.

    Attributes
    ----------
    min_eigenvalues : dict label -> float
        Smallest eigenvalue of each freed block's pseudo-inertia (≥ 0 consistent).
    constraint_residuals : dict name -> float
        Violation of every linear constraint (0 when satisfied), in its own units (kg, kg·m, kg·m²).
    status : str
        Status of the last QP and the outer loop's outcome.
    iterations : int
        Outer iterations (re-centrings or Gauss-Newton steps).
    qp_iterations : int
        proxsuite iterations summed over all QPs.
    objective : float
        ½‖Ax − b‖² + ridge at the solution.
    method : str
    feasibility_tolerance : float
    converged : bool
        Every QP that produced the solution converged (none stopped at its iteration limit).
    refined : bool
        The outer loop (re-centrings, Gauss-Newton steps) met its tolerance; False: it stopped at its limit
        with a consistent solution whose objective may still improve (reported, not a failure).
    """

    min_eigenvalues: dict
    constraint_residuals: dict
    status: str
    iterations: int
    qp_iterations: int
    objective: float
    method: str
    feasibility_tolerance: float = 1e-8
    converged: bool = True
    refined: bool = True

    @property
    def max_residual(self) -> float:
        return max(self.constraint_residuals.values(), default=0.0)

    @property
    def min_eigenvalue(self) -> float:
        return min(self.min_eigenvalues.values(), default=np.inf)

    @property
    def consistent(self) -> bool:
        """Every pseudo-inertia PSD (to -1e-12) and every residual within the feasibility tolerance."""
        return self.min_eigenvalue >= -1e-12 and self.max_residual <= self.feasibility_tolerance

    @property
    def certified(self) -> bool:
        """Consistent and converged: only then does the certificate vouch for the solution."""
        return self.consistent and self.converged

    def to_dict(self) -> dict:
        return {
            "consistent": self.consistent, "converged": self.converged, "refined": self.refined,
            "certified": self.certified,
            "method": self.method, "status": self.status,
            "iterations": self.iterations, "qp_iterations": self.qp_iterations, "objective": self.objective,
            "min_eigenvalue": self.min_eigenvalue, "max_residual": self.max_residual,
            "feasibility_tolerance": self.feasibility_tolerance,
            "min_eigenvalues": dict(self.min_eigenvalues), "constraint_residuals": dict(self.constraint_residuals),
        }


def diagonally_dominant_rows(centre_pi: np.ndarray) -> np.ndarray:
    """(32, 10) rows ``r`` with ``r·π ≤ 0`` ⇔ ``L⁻¹J(π)L⁻ᵀ`` diagonally dominant, ``LLᵀ = J(centre)``."""
    jc = pseudo_inertia(centre_pi)
    w = np.linalg.eigvalsh(jc)
    jc = jc + max(1e-9 * w.max(), -w.min() + 1e-12 * w.max(), 0.0) * np.eye(4)
    L = np.linalg.cholesky(jc)
    linv = np.linalg.inv(L)
    mk = np.einsum("ab,kbc,dc->kad", linv, pseudo_inertia_basis(), linv)  # (10, 4, 4)
    rows = []
    for i in range(4):
        others = [j for j in range(4) if j != i]
        for signs in np.ndindex(2, 2, 2):
            s = 1.0 - 2.0 * np.array(signs)
            coeff = mk[:, i, i] - sum(s[k] * mk[:, i, others[k]] for k in range(3))
            rows.append(-coeff)
    rows = np.array(rows)
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


@dataclass
class _Outcome:  # mutable on purpose: solve() polishes x
    x: np.ndarray
    status: str
    iterations: int
    qp_iterations: int
    converged: bool = True
    refined: bool = True
    history: list = field(default_factory=list)


class ConsistentLeastSquares:
    """The consistent identification problem on the free vector x (see the module docstring).

    Parameters
    ----------
    ata : (n, n) ``AᵀA`` of the weighted regressor of the free columns
    atb : (n,) ``Aᵀb``
    bb : float ``bᵀb``
    prior : (n,) prior of the free columns (CAD or an earlier calibration)
    blocks : sequence of Block
    nonnegative : (k,) int indices of x bounded below by 0 (friction)
    equalities : sequence of (coefficients (n,), value) on x (known total mass)
    inequalities : sequence of LinearConstraint with (n,) coefficients on x
        Rows that span several blocks (a total mass within a tolerance); reported by name in the certificate.
    settings : SolverSettings
    """

    def __init__(self, ata, atb, bb, prior, blocks, *, nonnegative=(), equalities=(), inequalities=(),
                 settings: SolverSettings = SolverSettings()):
        self.settings = settings
        ata = np.asarray(ata, float)
        atb = np.asarray(atb, float)
        self.n = ata.shape[0]
        diag = np.diag(ata).copy()
        floor = 1e-6 * max(diag.mean(), 1e-300)  # unexcited columns are still pulled towards the prior
        self.rho = settings.regularization * np.maximum(diag, floor)
        self.prior = np.asarray(prior, float)
        self.H = ata + np.diag(self.rho)
        self.g = -(atb + self.rho * self.prior)
        self.const = 0.5 * float(bb) + 0.5 * float(self.rho @ self.prior ** 2)
        self.ata, self.atb, self.bb = ata, atb, float(bb)
        d = np.diag(self.H)
        # Jacobi scaling, floored: unexcited columns must not get huge coefficients (proxsuite's tolerances
        # are absolute in the scaled rows, a 1e6 scale let the DD rows be violated by 0.1 in x units)
        self.scale = 1.0 / np.sqrt(np.maximum(d, 1e-4 * max(d.max(), 1e-300)))
        self.blocks = tuple(blocks)
        self.nonnegative = np.asarray(nonnegative, dtype=np.int64)
        self.equalities = tuple(equalities)
        rows, bounds, names = [], [], []
        for blk in self.blocks:
            for c in blk.constraints:
                r = np.zeros(self.n)
                r[blk.indices] = c.coefficients
                rows.append(r)
                bounds.append(c.bound)
                names.append(c.name)
        for i in self.nonnegative:
            r = np.zeros(self.n)
            r[i] = -1.0
            rows.append(r)
            bounds.append(0.0)
            names.append(f"x{i}>=0")
        for c in inequalities:
            coeff = np.asarray(c.coefficients, dtype=float)
            if coeff.shape != (self.n,):
                raise ConfigError(f"inequality {c.name!r} has {coeff.shape} coefficients, expected ({self.n},)")
            rows.append(coeff)
            bounds.append(float(c.bound))
            names.append(c.name)
        self.C = np.array(rows).reshape(-1, self.n)
        self.d = np.array(bounds, dtype=float)
        self.constraint_names = tuple(names)

    # ------------------------------------------------------------------ helpers
    def objective(self, x: np.ndarray) -> float:
        return float(0.5 * x @ self.H @ x + self.g @ x + self.const)

    def data_residual(self, x: np.ndarray) -> float:
        """‖Ax − b‖² (weighted)."""
        return float(max(x @ self.ata @ x - 2.0 * self.atb @ x + self.bb, 0.0))

    def residuals(self, x: np.ndarray) -> dict:
        out = {}
        if self.C.size:
            viol = np.maximum(self.C @ x - self.d, 0.0)
            out.update(zip(self.constraint_names, viol.tolist()))
        for k, (coeff, value) in enumerate(self.equalities):
            out[f"equality{k}"] = abs(float(coeff @ x - value))
        return out

    def min_eigenvalues(self, x: np.ndarray) -> dict:
        return {blk.label: float(np.linalg.eigvalsh(pseudo_inertia(x[blk.indices])).min()) for blk in self.blocks}

    def _scaled_constraints(self, extra_rows=None):
        """Inequalities and equalities in the scaled variable z = x / scale, rows normalised."""
        rows, bounds = [self.C], [self.d]
        if extra_rows is not None:
            rows.append(extra_rows)
            bounds.append(np.zeros(extra_rows.shape[0]))
        C = np.concatenate(rows) * self.scale[None, :]
        u = np.concatenate(bounds)
        if C.shape[0] == 0:
            return None, None, *self._scaled_eq()
        norm = np.linalg.norm(C, axis=1)
        norm[norm == 0] = 1.0
        return C / norm[:, None], u / norm, *self._scaled_eq()

    def _scaled_eq(self):
        if not self.equalities:
            return None, None
        E = np.array([c for c, _ in self.equalities]) * self.scale[None, :]
        f = np.array([v for _, v in self.equalities], dtype=float)
        norm = np.linalg.norm(E, axis=1)
        return E / norm[:, None], f / norm

    def centre(self) -> np.ndarray:
        x = self.prior.copy()
        for blk in self.blocks:
            x[blk.indices] = blk.centre
        if self.nonnegative.size:
            x[self.nonnegative] = np.maximum(x[self.nonnegative], 0.0)
        return x

    # ------------------------------------------------------------------ methods
    def unconstrained(self) -> np.ndarray:
        """Ridge solution without any constraint."""
        return np.linalg.solve(self.H, -self.g)

    def solve(self) -> tuple[np.ndarray, Certificate]:
        """Solve with ``settings.method``; return x and its certificate.

        Raises
        ------
        IdentificationError
            The constraints are infeasible or proxsuite fails on the first QP.
        """
        run = self._solve_lmi if self.settings.method == "lmi" else self._solve_log_cholesky
        out = run()
        if not np.all(np.isfinite(out.x)):  # a QP stopped at its limit can hand back NaN
            raise IdentificationError(f"identification QP diverged ({out.status}): no finite solution; a larger "
                                      "prior weight (regularization) or row weights 'auto' condition it better")
        out.x = self._polish(out.x)
        cert = Certificate(
            min_eigenvalues=self.min_eigenvalues(out.x), constraint_residuals=self.residuals(out.x),
            status=out.status, iterations=out.iterations, qp_iterations=out.qp_iterations,
            objective=self.objective(out.x), method=self.settings.method,
            feasibility_tolerance=self.settings.feasibility_tolerance, converged=out.converged,
            refined=out.refined,
        )
        return out.x, cert

    def _qp(self, H, g, *, C=None, u=None, E=None, f=None, l_box=None, u_box=None) -> QPResult:
        """One identification QP: ``Cx ≤ u``, ``Ex = f``, box."""
        return solve_qp(H, g, A=E, b=f, C=C, u=u, l_box=l_box, u_box=u_box, settings=self.settings.qp_settings())

    def _solve_lmi(self) -> _Outcome:
        """Re-centred DD inner approximation, added only on the blocks that need it.

        The first QP carries the linear constraints only; a block whose pseudo-inertia is not PSD at a solution
        gets the DD rows (centred at its strictly consistent centre, then at each solution), so blocks that are
        consistent anyway cost nothing. Every block with DD rows is consistent by construction, the others
        are checked at each solution.
        """
        S = self.scale
        Hz = S[:, None] * self.H * S[None, :]
        gz = S * self.g
        centres = {k: blk.centre.copy() for k, blk in enumerate(self.blocks)}
        active: list[int] = []
        best, best_f, qp_iters, status, it, best_converged = None, np.inf, 0, "not run", 0, False
        max_it = self.settings.recentre_iterations + len(self.blocks)
        while it < max_it:
            it += 1
            extra = None
            if active:
                extra = np.zeros((32 * len(active), self.n))
                for r, k in enumerate(active):
                    extra[32 * r: 32 * (r + 1), self.blocks[k].indices] = diagonally_dominant_rows(centres[k])
            C, u, E, f = self._scaled_constraints(extra)
            sol = self._qp(Hz, gz, C=C, u=u, E=E, f=f)
            qp_iters += sol.iterations
            status = sol.status
            if not sol.converged:
                if best is None and sol.infeasible:
                    raise IdentificationError(
                        f"identification QP not solved ({sol.status}): the constraints may be infeasible "
                        f"(check the boxes, the known total mass and the frozen parameters)"
                    )
                if best is None:  # stopped at its iteration limit: returned, but not certified
                    return _Outcome(S * sol.x, f"{status} after {sol.iterations} iterations; {it} QPs", it,
                                    qp_iters, converged=False)
                break
            x = S * sol.x
            fx = self.objective(x)
            _LOG.debug("LMI %d: f %.10g %s %d it, DD on %d blocks", it, fx, sol.status, sol.iterations, len(active))
            newly = [k for k, blk in enumerate(self.blocks) if k not in active
                     and np.linalg.eigvalsh(pseudo_inertia(x[blk.indices])).min() < 0.0]
            if newly:
                active.extend(newly)  # their centres stay the strictly consistent ones for the first pass
                best, best_f = None, np.inf  # x is not consistent: not a candidate
                continue
            done = best is not None and best_f - fx <= self.settings.tolerance * max(abs(best_f), 1e-300)
            if fx < best_f:
                best, best_f = x, fx
            if done or not active:
                best_converged = True
                break
            for k in active:
                centres[k] = x[self.blocks[k].indices]
        if best is None:
            raise IdentificationError(f"no consistent solution after {it} QPs ({status})")
        return _Outcome(best, f"{status}; {it} QPs, DD on {len(active)} of {len(self.blocks)} blocks", it, qp_iters,
                        refined=best_converged)

    def _blockwise_towards_centres(self, x: np.ndarray, tol: float) -> np.ndarray:
        """Move each block that violates ``J ⪰ 0`` or one of its linear constraints (beyond ``tol``) towards its
        strictly consistent centre by the smallest step that fixes it (bisection on the convex combination:
        both sets are convex and the centre is strictly inside them); friction clipped at zero."""
        x = x.copy()
        for blk in self.blocks:
            pi, c = x[blk.indices].copy(), blk.centre

            def ok(t):
                p = (1 - t) * pi + t * c
                if np.linalg.eigvalsh(pseudo_inertia(p)).min() < 0.0:
                    return False
                return all(con.coefficients @ p - con.bound <= tol for con in blk.constraints)

            if ok(0.0):
                continue
            lo, hi = 0.0, 1.0
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                lo, hi = (lo, mid) if ok(mid) else (mid, hi)
            x[blk.indices] = (1 - hi) * pi + hi * c
        if self.nonnegative.size:
            x[self.nonnegative] = np.maximum(x[self.nonnegative], 0.0)
        return x

    def _polish(self, x: np.ndarray) -> np.ndarray:
        """Remove QP-tolerance violations of ``J ⪰ 0`` (and of a block's linear constraints beyond half the
        feasibility tolerance) by the smallest move of the block towards its centre."""
        return self._blockwise_towards_centres(x, 0.5 * self.settings.feasibility_tolerance)

    def _gn_start(self) -> np.ndarray:
        """Start of Gauss-Newton: the unconstrained solution with each block's pseudo-inertia clipped to be
        positive definite and projected onto the linear constraints; the centre if that fails."""
        x = self.unconstrained()
        for blk in self.blocks:
            w, u = np.linalg.eigh(pseudo_inertia(x[blk.indices]))
            floor = 1e-6 * max(w.max(), 1e-12)
            x[blk.indices] = pseudo_inertia_to_parameters((u * np.maximum(w, floor)) @ u.T)
        if self.nonnegative.size:
            x[self.nonnegative] = np.maximum(x[self.nonnegative], 0.0)
        if max(self.residuals(x).values(), default=0.0) <= self.settings.feasibility_tolerance:
            return x
        projected = self._project(x)
        if projected is not None:
            return projected
        # shortest common move towards the strictly feasible centre that satisfies every linear constraint
        # (convex; measured: a better start than moving each violating block on its own)
        centre = self.centre()
        lo, hi = 0.0, 1.0
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            trial = (1 - mid) * x + mid * centre
            lo, hi = (lo, mid) if max(self.residuals(trial).values(), default=0.0) <= 0.0 else (mid, hi)
        return (1 - hi) * x + hi * centre

    def _project(self, x0: np.ndarray) -> np.ndarray | None:
        """H-metric projection of x0 onto the linear constraints; None unless every block stays J ≻ 0."""
        S = self.scale
        Hz = S[:, None] * self.H * S[None, :]
        z0 = x0 / S
        C, u, E, f = self._scaled_constraints()
        sol = self._qp(Hz, -Hz @ z0, C=C, u=u, E=E, f=f)
        if not sol.converged:
            return None
        x = S * sol.x
        for blk in self.blocks:
            w = np.linalg.eigvalsh(pseudo_inertia(x[blk.indices]))
            if w.min() <= 1e-10 * max(w.max(), 1e-300):
                return None
        return x

    def _solve_log_cholesky(self) -> _Outcome:
        S = self.scale
        x = self._gn_start()
        in_block = np.zeros(self.n, dtype=bool)
        for blk in self.blocks:
            in_block[blk.indices] = True
        free_lin = np.flatnonzero(~in_block)
        thetas = [log_cholesky_from_parameters(x[blk.indices]) for blk in self.blocks]
        # initial linear variables: optimal given the blocks at their centres would need a QP; start at prior
        z_lin = x[free_lin] / S[free_lin]

        def assemble(thetas_, z_lin_):
            out = np.empty(self.n)
            out[free_lin] = S[free_lin] * z_lin_
            for blk, th in zip(self.blocks, thetas_):
                out[blk.indices] = parameters_from_log_cholesky(th)
            return out

        def jacobian(thetas_):
            G = np.zeros((self.n, self.n))
            G[free_lin, free_lin] = S[free_lin]
            for blk, th in zip(self.blocks, thetas_):
                G[np.ix_(blk.indices, blk.indices)] = log_cholesky_jacobian(th)
            return G

        # variable order: y = [θ_block0 … θ_blockK, z_lin]; map y-index -> x position
        order = np.concatenate([blk.indices for blk in self.blocks] + [free_lin]).astype(np.int64)
        radius = np.where(in_block[order], 0.5, 1e6)
        x = assemble(thetas, z_lin)
        fx = self.objective(x)
        qp_iters, status, it, accepted = 0, "not run", 0, 0
        # iterates may violate the (curved in θ) linear constraints slightly; the final polish removes it
        tol_feas = self.settings.feasibility_tolerance
        mu = 0.0
        finished = False
        for it in range(1, self.settings.gn_iterations + 1):
            G = jacobian(thetas)[:, order]
            Hy = G.T @ self.H @ G
            Hy = 0.5 * (Hy + Hy.T) + mu * np.eye(self.n)
            gy = G.T @ (self.H @ x + self.g)
            # linearised inequalities C(x + GΔ) ≤ d, equalities E(x + GΔ) = f
            C = u = E = f = None
            if self.C.size:
                C = self.C @ G
                u = np.maximum(self.d - self.C @ x, 0.0)  # iterates are feasible to tolerance
                norm = np.linalg.norm(C, axis=1)
                norm[norm == 0] = 1.0
                C, u = C / norm[:, None], u / norm
            if self.equalities:
                Ex = np.array([c for c, _ in self.equalities])
                E = Ex @ G
                f = np.array([v for _, v in self.equalities]) - Ex @ x
            # box QP: the trust region (bounds by keyword); as inequality rows it was measured no better
            sol = self._qp(Hy, gy, C=C, u=u, E=E, f=f, l_box=-radius, u_box=radius)
            qp_iters += sol.iterations
            status = sol.status
            if not sol.converged:
                _LOG.debug("GN %d: QP %s", it, sol.status)
                radius = np.where(in_block[order], radius * 0.25, radius)
                if radius[in_block[order]].max(initial=0.0) < 1e-12:
                    break
                continue
            delta = sol.x
            predicted = -(gy @ delta + 0.5 * delta @ Hy @ delta)
            new_thetas = [th + delta[k * N_INERTIAL:(k + 1) * N_INERTIAL] for k, th in enumerate(thetas)]
            new_z = z_lin + delta[len(self.blocks) * N_INERTIAL:]
            x_new = assemble(new_thetas, new_z)
            viol = max(self.residuals(x_new).values(), default=0.0)
            if viol > tol_feas:
                # restoration: project onto the linear constraints (H-metric); keep it if J stays positive definite
                projected = self._project(x_new)
                if projected is not None:
                    x_new = projected
                    new_thetas = [log_cholesky_from_parameters(x_new[blk.indices]) for blk in self.blocks]
                    new_z = x_new[free_lin] / S[free_lin]
                    viol = max(self.residuals(x_new).values(), default=0.0)
            f_new = self.objective(x_new)
            ratio = (fx - f_new) / predicted if predicted > 0 else -1.0
            _LOG.debug("GN %d: f %.6g -> %.6g predicted %.3g viol %.3g radius %.3g", it, fx, f_new, predicted, viol,
                       radius[in_block[order]].max(initial=0))
            in_region = bool(np.all(np.abs(delta[: len(self.blocks) * N_INERTIAL]) < 0.99 * radius[: len(self.blocks) * N_INERTIAL]))
            small = predicted <= self.settings.tolerance * max(abs(fx), 1e-300)
            if f_new <= fx and viol <= tol_feas:
                thetas, z_lin, x, fx = new_thetas, new_z, x_new, f_new
                accepted += 1
                if ratio > 0.75 and not in_region:
                    radius = np.where(in_block[order], np.minimum(radius * 2.0, 8.0), radius)
                elif ratio < 0.25:
                    radius = np.where(in_block[order], radius * 0.5, radius)
                if small and in_region:
                    finished = True
                    break
            else:
                if small and in_region:
                    finished = True
                    break
                radius = np.where(in_block[order], radius * 0.25, radius)
                if radius[in_block[order]].max(initial=0.0) < 1e-12:
                    break
        return _Outcome(x, f"{status}; {it} Gauss-Newton steps ({accepted} accepted)", it, qp_iters,
                        refined=finished)
