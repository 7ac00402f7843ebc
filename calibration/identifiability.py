"""What the data determine: base parameters of the stacked regressor and per-quantity flags.

With ``A`` the weighted regressor of the free columns and ``D`` its column scaling (unit column norms), the
numerical rank ``r`` of ``A·D`` (singular values above ``rtol·σ_max``) is the number of base parameters. QR
with column pivoting picks ``r`` independent columns ``B``; the others ``Dp`` regroup into them::

    β = x_B + K x_Dp,   K = D_B R₁₁⁻¹ R₁₂ D_Dp⁻¹

A linear quantity ``cᵀx`` (a body mass, a chain mass, a first moment, a friction coefficient) is determined
by the data exactly when ``c`` lies in the row space of ``A`` — in scaled coordinates when ``D c`` is
orthogonal to the right null space of ``A·D``. Otherwise the value reported comes (partly) from the prior and
is flagged so. On a floating base with the base-wrench rows the total mass is identifiable but the split
between the trunk and a chain's first body is not (mass moved to the joint origin changes no force).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

__all__ = ["BaseParameters", "Identifiability", "IdentifiabilityReport", "QuantityFlag", "analyse", "flag_quantity"]


@dataclass(frozen=True)
class BaseParameters:
    """Base parameters of a stacked regressor.

    Attributes
    ----------
    rank : int
    names : tuple of str
        Names of the independent (pivot) columns, one per base parameter.
    independent : (r,) int
        Their positions in the free vector.
    matrix : (r, n) array
        ``β = matrix @ x``.
    singular_values : (n,) of the column-scaled regressor
    condition_number : float
        ``σ_max / σ_r`` of the column-scaled regressor (identifiable part).
    """

    rank: int
    names: tuple[str, ...]
    independent: np.ndarray
    matrix: np.ndarray
    singular_values: np.ndarray
    condition_number: float

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """(r,) base parameters of a free vector x (n,)."""
        return self.matrix @ np.asarray(x, dtype=float)


@dataclass(frozen=True)
class QuantityFlag:
    """Whether the data or the prior determine one reported quantity.

    Attributes
    ----------
    name : str
    identified : bool
        True when every linear functional it depends on is in the regressor's row space.
    source : {"data", "prior"}
    unidentified_fraction : float
        ‖null-space part‖ / ‖functional‖ in scaled coordinates (max over the functionals; 0 = determined).
    std : float or None
        Standard deviation from the noise (σ̂²·cᵀ(AᵀA)⁺c)^½ for linear identified quantities, same unit.
    """

    name: str
    identified: bool
    unidentified_fraction: float
    std: float | None = None

    @property
    def source(self) -> str:
        return "data" if self.identified else "prior"

    def to_dict(self) -> dict:
        return {"name": self.name, "identified": self.identified, "source": self.source,
                "unidentified_fraction": self.unidentified_fraction, "std": self.std}

    @classmethod
    def from_dict(cls, d: dict) -> "QuantityFlag":
        """Inverse of :meth:`to_dict` (``source`` is derived, so it is ignored)."""
        return cls(str(d["name"]), bool(d["identified"]), float(d["unidentified_fraction"]),
                   None if d.get("std") is None else float(d["std"]))


@dataclass(frozen=True)
class IdentifiabilityReport:
    """What one identification's data determined, as saved with a calibration result.

    Attributes
    ----------
    n_free : int
        Free parameters.
    rank : int
        Base parameters (numerical rank of the column-scaled regressor).
    condition_number : float
        ``σ_max / σ_rank`` of the column-scaled regressor.
    base_parameters : tuple of str
        Names of the independent columns, one per base parameter.
    unidentifiable_directions : int
        ``n_free − rank``.
    residual_std : float
        σ̂ of the weighted equations (NaN when not computed).
    rtol, ntol : float
        Rank and null-space tolerances used.
    quantities : tuple of QuantityFlag
    """

    n_free: int
    rank: int
    condition_number: float
    base_parameters: tuple[str, ...]
    unidentifiable_directions: int
    residual_std: float
    rtol: float
    ntol: float
    quantities: tuple[QuantityFlag, ...] = ()

    def flag(self, name: str) -> QuantityFlag:
        """The flag of quantity ``name`` (``body.mass``, ``chain:arm.mass``, ``payload.com``, ...).

        Raises
        ------
        KeyError
            No such quantity (the message lists the flagged ones).
        """
        for f in self.quantities:
            if f.name == name:
                return f
        raise KeyError(f"no identifiability flag {name!r}; flags: {', '.join(f.name for f in self.quantities)}")

    @property
    def unidentified(self) -> tuple[str, ...]:
        """Names of the quantities whose reported value (partly) comes from the prior."""
        return tuple(f.name for f in self.quantities if not f.identified)

    def to_dict(self) -> dict:
        return {
            "n_free": self.n_free, "rank": self.rank, "condition_number": self.condition_number,
            "base_parameters": list(self.base_parameters), "unidentifiable_directions": self.unidentifiable_directions,
            "residual_std": self.residual_std, "rtol": self.rtol, "ntol": self.ntol,
            "quantities": [f.to_dict() for f in self.quantities],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "IdentifiabilityReport":
        """Inverse of :meth:`to_dict`."""
        return cls(
            n_free=int(d["n_free"]), rank=int(d["rank"]), condition_number=float(d["condition_number"]),
            base_parameters=tuple(d["base_parameters"]), unidentifiable_directions=int(d["unidentifiable_directions"]),
            residual_std=float("nan") if d.get("residual_std") is None else float(d["residual_std"]),
            rtol=float(d["rtol"]), ntol=float(d["ntol"]),
            quantities=tuple(QuantityFlag.from_dict(q) for q in d["quantities"]),
        )


@dataclass(frozen=True, eq=False)
class Identifiability:
    """Base parameters and null space of one identification.

    Attributes
    ----------
    base : BaseParameters
    null_space : (n, n − r) orthonormal basis in scaled coordinates
    column_scale : (n,) D
    vr_s : (n, r) ``V_r S_r⁻¹`` in scaled coordinates (for standard deviations)
    sigma : float
        Residual standard deviation of the weighted equations (σ̂).
    names : tuple of str
    flags : tuple of QuantityFlag
    rtol, ntol : float
    """

    base: BaseParameters
    null_space: np.ndarray
    column_scale: np.ndarray
    vr_s: np.ndarray
    sigma: float
    names: tuple[str, ...]
    flags: tuple[QuantityFlag, ...] = ()
    rtol: float = 1e-7
    ntol: float = 1e-6

    def with_flags(self, flags) -> "Identifiability":
        return Identifiability(self.base, self.null_space, self.column_scale, self.vr_s, self.sigma, self.names,
                               tuple(flags), self.rtol, self.ntol)

    def flag(self, name: str) -> QuantityFlag:
        return self.report().flag(name)

    def report(self) -> IdentifiabilityReport:
        """The JSON-able summary (no arrays) kept in a calibration result."""
        return IdentifiabilityReport(
            n_free=len(self.names), rank=self.base.rank, condition_number=float(self.base.condition_number),
            base_parameters=tuple(self.base.names), unidentifiable_directions=int(self.null_space.shape[1]),
            residual_std=float(self.sigma), rtol=self.rtol, ntol=self.ntol, quantities=self.flags,
        )

    def to_dict(self) -> dict:
        return self.report().to_dict()


def analyse(A: np.ndarray, names, *, rss: float | None = None, n_rows: int | None = None, rtol: float = 1e-7,
            ntol: float = 1e-6) -> Identifiability:
    """Rank, base parameters, null space of the weighted free regressor.

    Parameters
    ----------
    A : (rows, n)
        The regressor, or its triangular QR factor R (same singular values, null space and pivoting).
    rss, n_rows : optional residual sum of squares and number of equations, for the residual σ̂
    names : n column names
    rtol : float
        Singular values below ``rtol·σ_max`` of the column-scaled regressor count as zero.
    ntol : float
        Null-space fraction above which a quantity is flagged as not identified.
    """
    A = np.asarray(A, dtype=float)
    n = A.shape[1]
    if A.shape[0] > n:
        A = np.linalg.qr(A, mode="r")  # same singular values, null space and pivoting, (n, n)
    norms = np.linalg.norm(A, axis=0)
    scale = np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 0.0)
    As = A * scale[None, :]
    _, s, vt = np.linalg.svd(As, full_matrices=As.shape[0] < n)  # V complete; U never larger than (n, n)
    s_full = np.zeros(n)
    s_full[: s.size] = s
    smax = s_full.max(initial=0.0)
    r = int(np.count_nonzero(s_full > rtol * smax)) if smax > 0 else 0
    v = vt.T
    null = v[:, r:]
    vr_s = v[:, :r] / s_full[:r][None, :] if r else np.zeros((n, 0))
    _, R, piv = scipy.linalg.qr(As, mode="economic", pivoting=True)
    ind, dep = piv[:r], piv[r:]
    K = scipy.linalg.solve_triangular(R[:r, :r], R[:r, r:]) if r and dep.size else np.zeros((r, dep.size))
    matrix = np.zeros((r, n))
    # in scaled z = x / scale: β_z = z_B + K z_D; in x_B units β = x_B + scale_B·K·x_D / scale_D
    matrix[np.arange(r), ind] = 1.0
    if dep.size:
        sd = np.where(scale[dep] > 0, scale[dep], np.inf)
        matrix[:, dep] = scale[ind][:, None] * K / sd[None, :]
    cond = float(smax / s_full[r - 1]) if r else np.inf
    base = BaseParameters(r, tuple(names[i] for i in ind), ind, matrix, s_full, cond)
    sigma = np.nan
    if rss is not None and n_rows is not None and n_rows > r:
        sigma = float(np.sqrt(rss / (n_rows - r)))
    return Identifiability(base, null, scale, vr_s, sigma, tuple(names), (), rtol, ntol)


def flag_quantity(ident: Identifiability, name: str, functionals) -> QuantityFlag:
    """Flag a quantity that depends on the linear functionals ``functionals`` (each (n,) on x).

    Functionals that are all zero (the quantity depends only on frozen columns) are identified trivially
    — they are fixed by the prior; such quantities should not be flagged at all.
    """
    fracs, stds = [], []
    for c in functionals:
        c = np.asarray(c, dtype=float)
        # a functional c·x = (c / scale)·z; unscaled columns that are zero never enter the data
        dead = ident.column_scale == 0
        if np.any(c[dead] != 0):
            fracs.append(1.0)
            continue
        cz = c * ident.column_scale  # c·x = (c ⊙ scale)·z
        norm = np.linalg.norm(cz)
        if norm == 0:
            fracs.append(0.0)
            stds.append(0.0)
            continue
        fracs.append(float(np.linalg.norm(ident.null_space.T @ cz) / norm))
        stds.append(float(ident.sigma * np.linalg.norm(ident.vr_s.T @ cz)) if np.isfinite(ident.sigma) else np.nan)
    frac = max(fracs, default=0.0)
    identified = frac <= ident.ntol
    std = stds[0] if identified and len(functionals) == 1 and stds else None
    return QuantityFlag(name, bool(identified), frac, std)
