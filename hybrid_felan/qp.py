"""The one proxsuite back-end: dense convex QPs with every pitfall handled once.

Problem (``n`` variables, ``n_eq`` equalities, ``n_in`` two-sided inequalities, optional box)::

    min_x ½ xᵀHx + gᵀx   s.t.   A x = b,   l ≤ C x ≤ u,   l_box ≤ x ≤ u_box

What proxsuite 0.8 needs, and this module does (see DESIGN.md, "Pitfalls"): box bounds are passed by keyword
(positional ones can bind the wrong overload); repeated solves warm start with
``WARM_START_WITH_PREVIOUS_RESULT`` and ``update()``, never an explicit ``solve(x, y, z)`` (which corrupted the
heap together with box constraints); ``max_iter_in`` is capped as well as ``max_iter`` (which counts outer
iterations only); the infeasibility tolerances are 1e-9 (the defaults reported feasible problems as
infeasible); an infeasible answer is retried once on a fresh solver with a larger proximal parameter and
tighter infeasibility tolerances. Infinite bounds become proxsuite's ``±1e20``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import proxsuite

from .config import Config
from .errors import ConfigError, HybridFelanError

__all__ = ["QPSettings", "QPResult", "QPError", "DenseQP", "solve_qp", "QP_STATUSES", "INFINITY"]

INFINITY = 1e20
"""proxsuite's "no bound": larger magnitudes (and ±inf) are clipped to it."""

_STATUS = {
    proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED: "solved",
    proxsuite.proxqp.QPSolverOutput.PROXQP_MAX_ITER_REACHED: "max_iter_reached",
    proxsuite.proxqp.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE: "primal_infeasible",
    proxsuite.proxqp.QPSolverOutput.PROXQP_DUAL_INFEASIBLE: "dual_infeasible",
    proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: "solved_closest_primal_feasible",
    proxsuite.proxqp.QPSolverOutput.PROXQP_NOT_RUN: "not_run",
}
QP_STATUSES = tuple(_STATUS.values())
"""Status strings of :class:`QPResult` (``"solved"`` is the only converged one)."""

_INITIAL_GUESSES = {
    "none": proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS,
    "equality_constrained": proxsuite.proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS,
}


class QPError(HybridFelanError, ValueError):
    """A QP is malformed (shapes, non-finite data) or used against its fixed shape."""


@dataclass(frozen=True)
class QPSettings(Config):
    """Settings of :class:`DenseQP` (proxsuite's dense ProxQP).

    Attributes
    ----------
    eps_abs, eps_rel : float
        Absolute and relative stopping tolerances on the primal and dual residuals.
    rho : float
        Proximal parameter of the first attempt (proxsuite's default 1e-6).
    max_iter, max_iter_in : int
        Outer and inner iteration caps (``max_iter`` alone does not bound the work).
    eps_infeasible : float
        Primal and dual infeasibility tolerance (1e-9: the defaults misreported feasible QPs).
    retry_infeasible : bool
        Retry an infeasible answer once on a fresh solver with ``retry_rho`` and ``eps_infeasible / 10``.
    retry_rho : float
    initial_guess : {"equality_constrained", "none"}
        Initial guess of a cold solve; warm solves start from the previous result.
    """

    config_name = "qp"

    eps_abs: float = 1e-9
    eps_rel: float = 0.0
    rho: float = 1e-6
    max_iter: int = 1000
    max_iter_in: int = 500
    eps_infeasible: float = 1e-9
    retry_infeasible: bool = True
    retry_rho: float = 1e-5
    initial_guess: str = "equality_constrained"

    def __post_init__(self):
        for name in ("eps_abs", "rho", "eps_infeasible", "retry_rho"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"QPSettings.{name} must be a finite number > 0, got {value!r}")
        if not (isinstance(self.eps_rel, (int, float)) and math.isfinite(self.eps_rel) and self.eps_rel >= 0):
            raise ConfigError(f"QPSettings.eps_rel must be a finite number >= 0, got {self.eps_rel!r}")
        for name in ("max_iter", "max_iter_in"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"QPSettings.{name} must be an integer >= 1, got {value!r}")
        if self.initial_guess not in _INITIAL_GUESSES:
            raise ConfigError(f"unknown QPSettings.initial_guess {self.initial_guess!r}; valid: "
                              f"{', '.join(_INITIAL_GUESSES)}")


@dataclass(frozen=True)
class QPResult:
    """The answer of one solve.

    Attributes
    ----------
    x : (n,) primal solution
    y : (n_eq,) multipliers of ``A x = b``
    z : (n_in [+ n],) multipliers of ``l ≤ C x ≤ u`` (then of the box), negative where a lower bound is active
    status : str, one of :data:`QP_STATUSES`
    converged : bool
        ``status == "solved"``: the residuals are within the tolerances. A solve stopped by its iteration
        limit is not converged.
    iterations : int
        Outer iterations, summed over the attempts.
    primal_residual, dual_residual : float
        proxsuite's infinity-norm residuals of the returned point.
    solve_time : float, s
        Wall time of set-up (or update) plus solve, summed over the attempts.
    retried : bool
        The first attempt was infeasible and the answer is the retry's.
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    status: str
    converged: bool
    iterations: int
    primal_residual: float
    dual_residual: float
    solve_time: float
    retried: bool = False

    @property
    def infeasible(self) -> bool:
        return self.status in ("primal_infeasible", "dual_infeasible")


def _matrix(value, shape, what: str) -> np.ndarray | None:
    if value is None:
        return None
    arr = np.ascontiguousarray(value, dtype=float)
    if arr.shape != shape:
        raise QPError(f"QP {what} must have shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise QPError(f"QP {what} has non-finite entries")
    return arr


def _bound(value, size: int, sign: float, what: str) -> np.ndarray:
    """(size,) bound with ±inf (and beyond) clipped to ±INFINITY; a scalar applies to every row."""
    if value is None:
        return np.full(size, sign * INFINITY)
    arr = np.array(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    elif arr.shape != (size,):
        raise QPError(f"QP {what} must have shape ({size},), got {arr.shape}")
    if np.isnan(arr).any():
        raise QPError(f"QP {what} has NaN entries")
    np.minimum(arr, INFINITY, out=arr)
    np.maximum(arr, -INFINITY, out=arr)
    return arr


class DenseQP:
    """A reusable proxsuite dense QP of one shape: repeated solves update it and warm start.

    Parameters
    ----------
    n, n_eq, n_in : int
        Variables, equality rows, inequality rows.
    box : bool
        Whether the problem has box bounds ``l_box ≤ x ≤ u_box``.
    settings : QPSettings, optional
    """

    def __init__(self, n: int, n_eq: int = 0, n_in: int = 0, *, box: bool = False,
                 settings: QPSettings | None = None):
        if n < 1 or n_eq < 0 or n_in < 0:
            raise QPError(f"QP shape must have n >= 1, n_eq >= 0, n_in >= 0; got ({n}, {n_eq}, {n_in})")
        self.n, self.n_eq, self.n_in, self.box = int(n), int(n_eq), int(n_in), bool(box)
        self.settings = settings or QPSettings()
        self._qp = None

    def _check(self, H, g, A, b, C, l, u, l_box, u_box) -> dict:
        n, n_eq, n_in = self.n, self.n_eq, self.n_in
        H = _matrix(H, (n, n), "H")
        if H is None:
            raise QPError("QP H is required")
        data = {"H": H, "g": _matrix(np.zeros(n) if g is None else g, (n,), "g")}
        if n_eq:
            if A is None or b is None:
                raise QPError(f"this QP has {n_eq} equality rows: give A and b")
            data.update(A=_matrix(A, (n_eq, n), "A"), b=_matrix(b, (n_eq,), "b"))
        elif A is not None:
            raise QPError("this QP was made with n_eq=0: A is not accepted")
        if n_in:
            if C is None:
                raise QPError(f"this QP has {n_in} inequality rows: give C")
            data.update(C=_matrix(C, (n_in, n), "C"), l=_bound(l, n_in, -1.0, "l"), u=_bound(u, n_in, 1.0, "u"))
        elif C is not None:
            raise QPError("this QP was made with n_in=0: C is not accepted")
        if self.box:
            data.update(l_box=_bound(l_box, n, -1.0, "l_box"), u_box=_bound(u_box, n, 1.0, "u_box"))
        elif l_box is not None or u_box is not None:
            raise QPError("this QP was made with box=False: l_box / u_box are not accepted")
        return data

    def _new_solver(self, data: dict, rho: float, eps_infeasible: float):
        s = self.settings
        qp = proxsuite.proxqp.dense.QP(self.n, self.n_eq, self.n_in, self.box)
        qs = qp.settings
        qs.eps_abs = s.eps_abs
        qs.eps_rel = s.eps_rel
        qs.max_iter = s.max_iter
        qs.max_iter_in = s.max_iter_in
        qs.eps_primal_inf = eps_infeasible
        qs.eps_dual_inf = eps_infeasible
        qs.verbose = False
        qs.initial_guess = _INITIAL_GUESSES[s.initial_guess]
        qp.init(H=data["H"], g=data["g"], A=data.get("A"), b=data.get("b"), C=data.get("C"), l=data.get("l"),
                u=data.get("u"), rho=rho, **self._box_kwargs(data))
        return qp

    @staticmethod
    def _box_kwargs(data: dict) -> dict:
        # by keyword only: positional box bounds can bind the wrong overload and crash
        return {"l_box": data["l_box"], "u_box": data["u_box"]} if "l_box" in data else {}

    def solve(self, H, g=None, *, A=None, b=None, C=None, l=None, u=None, l_box=None, u_box=None,
              warm_start: bool = True) -> QPResult:
        """Solve one problem of this shape (see the module docstring for the form).

        Parameters
        ----------
        H : (n, n) symmetric positive semidefinite;  g : (n,), default 0
        A : (n_eq, n), b : (n_eq,);  C : (n_in, n), l, u : (n_in,) (None: unbounded side)
        l_box, u_box : (n,) (None: unbounded side)
        warm_start : bool
            Start from the previous solve's result (``update()`` + ``WARM_START_WITH_PREVIOUS_RESULT``);
            False, or the first solve, starts cold.

        Raises
        ------
        QPError
            Wrong shapes, non-finite data, or a matrix given that this shape does not have.
        """
        data = self._check(H, g, A, b, C, l, u, l_box, u_box)
        s = self.settings
        start = time.perf_counter()
        if self._qp is None or not warm_start:
            self._qp = self._new_solver(data, s.rho, s.eps_infeasible)
        else:
            self._qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            self._qp.update(H=data["H"], g=data["g"], A=data.get("A"), b=data.get("b"), C=data.get("C"),
                            l=data.get("l"), u=data.get("u"), **self._box_kwargs(data))
        self._qp.solve()
        first = self._result(self._qp, time.perf_counter() - start)
        if not (first.infeasible and s.retry_infeasible):
            return first
        start = time.perf_counter()
        retry = self._new_solver(data, s.retry_rho, 0.1 * s.eps_infeasible)
        retry.solve()
        second = self._result(retry, time.perf_counter() - start, retried=True)
        self._qp = retry
        return QPResult(
            x=second.x, y=second.y, z=second.z, status=second.status, converged=second.converged,
            iterations=first.iterations + second.iterations, primal_residual=second.primal_residual,
            dual_residual=second.dual_residual, solve_time=first.solve_time + second.solve_time, retried=True,
        )

    @staticmethod
    def _result(qp, seconds: float, *, retried: bool = False) -> QPResult:
        info = qp.results.info
        status = _STATUS.get(info.status, str(info.status).rpartition(".")[2].lower())
        return QPResult(
            x=np.array(qp.results.x), y=np.array(qp.results.y), z=np.array(qp.results.z), status=status,
            converged=status == "solved", iterations=int(info.iter), primal_residual=float(info.pri_res),
            dual_residual=float(info.dua_res), solve_time=seconds, retried=retried,
        )


def solve_qp(H, g=None, *, A=None, b=None, C=None, l=None, u=None, l_box=None, u_box=None,
             settings: QPSettings | None = None) -> QPResult:
    """One cold solve of ``min ½xᵀHx + gᵀx  s.t.  Ax = b, l ≤ Cx ≤ u, l_box ≤ x ≤ u_box``.

    Shapes and meaning as in :meth:`DenseQP.solve`; the QP's shape is read from the arrays given.
    """
    H = np.asarray(H, dtype=float)
    if H.ndim != 2 or H.shape[0] != H.shape[1]:
        raise QPError(f"QP H must be square, got shape {H.shape}")
    n_eq = 0 if A is None else int(np.shape(A)[0])
    n_in = 0 if C is None else int(np.shape(C)[0])
    if A is not None and n_eq == 0:
        A = b = None
    if C is not None and n_in == 0:
        C = l = u = None
    qp = DenseQP(H.shape[0], n_eq, n_in, box=l_box is not None or u_box is not None, settings=settings)
    return qp.solve(H, g, A=A, b=b, C=C, l=l, u=u, l_box=l_box, u_box=u_box, warm_start=False)
