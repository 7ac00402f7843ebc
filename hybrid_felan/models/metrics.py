"""Scores of inverse-dynamics models: nMSE, torque MSE, decomposition errors, chain-mass errors.

nMSE follows the seeds' definition, per generalised-force row ``j``:
``nMSE_j = mean_n((τ_nj − τ̂_nj)²) / var_n(τ_nj)`` (population variance over the test samples).
On a floating base in contact, the target is the full generalised force ``Sᵀτ + Σ_c J_cᵀ f_c`` (what the
models predict), see :func:`hybrid_felan.data.generalized_force_target`.

A metric that cannot be computed (the nMSE of a row whose target does not vary, as on motionless data; any
score of a prediction that is not finite) is never written as ``null`` or ``Infinity``:
:meth:`EvaluationReport.to_dict` writes ``{"not_computable": REASON}`` in its place and lists every such
metric with its reason under ``"not_computable"``, so the JSON is strict (``allow_nan=False``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from ..data import generalized_force_target
from ..errors import DatasetError

__all__ = [
    "nmse_per_joint",
    "torque_mse",
    "truth_decomposition",
    "decomposition_errors",
    "chain_groups",
    "ChainMassErrors",
    "chain_mass_errors",
    "model_parameter_count",
    "EvaluationReport",
    "evaluate_model",
    "model_robot",
    "DECOMPOSITION_TERMS",
    "TRUTH_KEY_PATTERNS",
    "NOT_COMPUTABLE",
    "MIN_VARIANCE",
    "is_worse_than_mean",
]

DECOMPOSITION_TERMS = ("inertial", "coriolis", "gravity", "friction")
#: extras names searched (in order) for the true torque of a term
TRUTH_KEY_PATTERNS = ("{term}", "tau_{term}", "true_{term}", "{term}_torque", "tau_{term}_true")
#: the JSON key that stands in for a metric that cannot be computed (its value: the reason)
NOT_COMPUTABLE = "not_computable"
#: target variance, (N·m)² or N², at or below which a row's nMSE is not computable
MIN_VARIANCE = 1e-12


def is_worse_than_mean(nmse_mean) -> bool:
    """Whether a mean nMSE says the model predicts worse than the mean target (nMSE ≥ 1: the constant mean
    torque has nMSE 1); False for a score that is None or not finite (not computable)."""
    return nmse_mean is not None and bool(np.isfinite(nmse_mean)) and float(nmse_mean) >= 1.0


def _pair(tau, tau_hat) -> tuple[np.ndarray, np.ndarray]:
    tau = np.asarray(tau, dtype=float)
    tau_hat = np.asarray(tau_hat, dtype=float)
    if tau.ndim == 1 and tau_hat.ndim == 1:
        tau, tau_hat = tau[:, None], tau_hat[:, None]
    if tau.shape != tau_hat.shape or tau.ndim != 2 or tau.shape[0] == 0:
        raise DatasetError(f"target and prediction must have the same shape (N, n), got {tau.shape} and {tau_hat.shape}")
    return tau, tau_hat


def nmse_per_joint(tau: np.ndarray, tau_hat: np.ndarray, *, min_variance: float = MIN_VARIANCE) -> np.ndarray:
    """Per-row nMSE ``mean((τ − τ̂)²) / var(τ)``, (n,).

    Parameters
    ----------
    tau, tau_hat : (N, n) target and prediction (N·m / N)
    min_variance : float
        Rows whose target variance is at most this (e.g. the unactuated base rows without contact) get NaN.
    """
    tau, tau_hat = _pair(tau, tau_hat)
    mse = np.mean((tau - tau_hat) ** 2, axis=0)
    var = np.var(tau, axis=0)
    out = np.full(mse.shape, np.nan)
    ok = var > min_variance
    out[ok] = mse[ok] / var[ok]
    return out


def torque_mse(tau: np.ndarray, tau_hat: np.ndarray, *, per_joint: bool = False):
    """Mean squared torque error over samples and rows (float), or per row ((n,) with ``per_joint``)."""
    tau, tau_hat = _pair(tau, tau_hat)
    sq = (tau - tau_hat) ** 2
    return sq.mean(axis=0) if per_joint else float(sq.mean())


def truth_decomposition(dataset, keys: Mapping[str, str] | None = None) -> dict[str, np.ndarray]:
    """The true per-term torques stored in ``dataset.extras`` (only the terms present).

    Parameters
    ----------
    keys : mapping term -> extras name, optional
        Explicit names; otherwise each term of :data:`DECOMPOSITION_TERMS` is looked up with the patterns of
        :data:`TRUTH_KEY_PATTERNS` (``"gravity"``, ``"tau_gravity"``, ...).
    """
    out = {}
    for term in DECOMPOSITION_TERMS:
        names = [keys[term]] if keys is not None and term in keys else (
            [] if keys is not None else [p.format(term=term) for p in TRUTH_KEY_PATTERNS])
        for name in names:
            if name in dataset.extras:
                x = np.asarray(dataset.extras[name], dtype=float)
                if x.shape != dataset.tau.shape:
                    raise DatasetError(f"extras[{name!r}] has shape {x.shape}, expected {dataset.tau.shape}")
                out[term] = x
                break
    return out


def decomposition_errors(decomposition, truth: Mapping[str, np.ndarray]) -> dict[str, dict]:
    """Errors of a model's TorqueDecomposition against true terms.

    Returns
    -------
    dict term -> {"mse": float (N·m)², "nmse_per_joint": list (NaN where the true term does not vary),
    "relative_rms": ‖τ̂ − τ‖ / ‖τ‖ over all samples and rows (NaN for a true term that is zero)}
    """
    out = {}
    for term, true in truth.items():
        est = getattr(decomposition, term)
        err = np.asarray(est) - true
        norm = float(np.linalg.norm(true))
        out[term] = {
            "mse": torque_mse(true, est),
            "nmse_per_joint": nmse_per_joint(true, est).tolist(),
            "relative_rms": float(np.linalg.norm(err) / norm) if norm > 0 else float("nan"),
        }
    return out


def chain_groups(robot) -> dict[str, tuple[str, ...]]:
    """Chain names grouped as Table I's columns: ``base``, ``legs`` (chains carrying a contact frame),
    ``arm`` (the other chains)."""
    model = robot.model
    contact_joints = {model.frames[robot.frame_id(f)].parentJoint for f in robot.contact_frames}
    legs, arm = [], []
    for chain in robot.chains:
        (legs if contact_joints & set(chain.joint_ids) else arm).append(chain.name)
    return {"base": ("base",) if robot.base is not None else (), "legs": tuple(legs), "arm": tuple(arm)}


@dataclass(frozen=True)
class ChainMassErrors:
    """Mass estimates against the true robot, kg.

    Attributes
    ----------
    estimated, true : dict chain name -> kg (the base included on a floating base)
    total : float
        ``|Σ m̂ − Σ m|``.
    base, arm, legs : float or None
        ``|Δm|`` of the base, summed ``|Δm_k|`` over arm chains and over leg chains (None when absent).
    """

    estimated: Mapping[str, float]
    true: Mapping[str, float]
    total: float
    base: float | None
    arm: float | None
    legs: float | None

    @property
    def per_chain(self) -> dict[str, float]:
        return {k: abs(self.estimated[k] - self.true[k]) for k in self.true}

    def to_dict(self) -> dict:
        return {"estimated": dict(self.estimated), "true": dict(self.true), "per_chain": self.per_chain,
                "total": self.total, "base": self.base, "arm": self.arm, "legs": self.legs}


def chain_mass_errors(estimated: Mapping[str, float], true_robot) -> ChainMassErrors:
    """Per-chain mass errors of estimated chain masses against a true robot.

    Parameters
    ----------
    estimated : mapping chain name -> kg
        E.g. ``{k: float(ci.mass) for k, ci in model.chain_inertia(q).items()}`` (masses do not depend on q);
        ``{"total": m}`` for a model that estimates only the total mass.
    true_robot : TrueRobot or RobotModel

    Raises
    ------
    DatasetError
        The estimate misses a chain of the true robot or names an unknown one.
    """
    robot = getattr(true_robot, "robot", true_robot)
    truth = {k: float(np.ravel(ci.mass)[0]) for k, ci in robot.chain_inertia(robot.neutral()).items()}
    est = {k: float(np.ravel(v)[0]) for k, v in estimated.items()}
    if set(est) == {"total"}:  # a model without chain structure (FeLaN) estimates the total mass only
        return ChainMassErrors(estimated=est, true={"total": sum(truth.values())},
                               total=abs(est["total"] - sum(truth.values())), base=None, arm=None, legs=None)
    if set(est) != set(truth):
        raise DatasetError(f"estimated chains {sorted(est)} differ from the true robot's {sorted(truth)}")
    groups = chain_groups(robot)

    def group_error(names):
        return float(sum(abs(est[k] - truth[k]) for k in names)) if names else None

    return ChainMassErrors(
        estimated=est, true=truth, total=abs(sum(est.values()) - sum(truth.values())),
        base=group_error(groups["base"]), arm=group_error(groups["arm"]), legs=group_error(groups["legs"]),
    )


def model_parameter_count(model) -> int | None:
    """Trainable parameters of a model: its ``parameter_count()`` if it has one, else the sum over the torch
    modules among its learned attributes (names ending in ``_``); None for a model without any."""
    counter = getattr(model, "parameter_count", None)
    if callable(counter):
        return int(counter())
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency
        return None
    total, found = 0, False
    for name, value in vars(model).items():
        if name.endswith("_") and isinstance(value, torch.nn.Module):
            found = True
            total += sum(p.numel() for p in value.parameters() if p.requires_grad)
    return total if found else None


@dataclass(frozen=True)
class EvaluationReport:
    """Scores of one model on one test set (see :func:`evaluate_model`); ``to_dict`` gives strict JSON.

    ``not_computable`` maps the path of every metric that cannot be computed (``"nmse_mean"``,
    ``"nmse_per_joint.<row>"``, ``"torque_mse"``, ``"decomposition.<term>.<metric>[.<row>]"``) to the reason;
    those metrics are NaN here. ``degenerate`` lists the headline ones among them (the mean nMSE, the torque
    MSE, the nMSE of an actuated joint): a score without them says nothing about the model.
    """

    robot: str
    n_samples: int
    row_names: tuple[str, ...]
    nmse_per_joint: tuple[float, ...]
    nmse_mean: float
    torque_mse: float
    torque_mse_per_joint: tuple[float, ...]
    decomposition: Mapping[str, Any] = field(default_factory=dict)
    chain_mass: ChainMassErrors | None = None
    parameter_count: int | None = None
    not_computable: Mapping[str, str] = field(default_factory=dict)
    actuated_rows: tuple[str, ...] = ()

    @property
    def degenerate(self) -> tuple[str, ...]:
        """The headline metrics that are not computable (empty for a usable score)."""
        headline = {"nmse_mean", "torque_mse", *(f"nmse_per_joint.{r}" for r in self.actuated_rows)}
        return tuple(k for k in self.not_computable if k in headline)

    @property
    def worse_than_mean(self) -> bool:
        """The mean nMSE is at least 1 (see :func:`is_worse_than_mean`)."""
        return is_worse_than_mean(self.nmse_mean)

    def to_dict(self) -> dict:
        """JSON-able dict without NaN or infinity: a metric that is not computable is
        ``{"not_computable": reason}``, and ``"not_computable"`` lists them all."""
        reasons = self.not_computable

        def clean(x, key):
            if isinstance(x, (float, np.floating)) and not np.isfinite(x):
                return {NOT_COMPUTABLE: reasons.get(key, f"not a finite number ({x})")}
            return x

        def per_row(values, key):
            return [clean(float(x), f"{key}.{name}") for x, name in zip(values, self.row_names)]

        decomposition = {}
        for term, metrics in self.decomposition.items():
            decomposition[term] = {k: per_row(v, f"decomposition.{term}.{k}") if isinstance(v, list)
                                   else clean(v, f"decomposition.{term}.{k}") for k, v in metrics.items()}
        return {
            "robot": self.robot, "n_samples": self.n_samples, "row_names": list(self.row_names),
            "nmse_per_joint": per_row(self.nmse_per_joint, "nmse_per_joint"),
            "nmse_mean": clean(self.nmse_mean, "nmse_mean"),
            "torque_mse": clean(self.torque_mse, "torque_mse"),
            "torque_mse_per_joint": per_row(self.torque_mse_per_joint, "torque_mse_per_joint"),
            "decomposition": decomposition,
            "chain_mass": None if self.chain_mass is None else self.chain_mass.to_dict(),
            "parameter_count": self.parameter_count,
            "worse_than_mean": self.worse_than_mean,
            NOT_COMPUTABLE: dict(reasons),
        }


def _row_reasons(key: str, target: np.ndarray, pred: np.ndarray, values, names, what: str) -> dict[str, str]:
    """Why each non-finite per-row metric of ``target`` / ``pred`` (N, n) is not computable."""
    out = {}
    n = target.shape[0]
    var = np.var(target, axis=0)
    finite_pred = np.isfinite(pred).all(axis=0)
    for j, (x, name) in enumerate(zip(values, names)):
        if np.isfinite(x):
            continue
        if not finite_pred[j]:
            out[f"{key}.{name}"] = f"the model's {what} of row {name} is not finite"
        else:
            out[f"{key}.{name}"] = (f"the true {what} of row {name} does not vary over the {n} samples (variance "
                                    f"{var[j]:.3g} <= {MIN_VARIANCE:g}): the nMSE divides by it")
    return out


def _row_names(robot, nv: int) -> tuple[str, ...]:
    if robot is None:
        return tuple(f"row{i}" for i in range(nv))
    base = ("base_vx", "base_vy", "base_vz", "base_wx", "base_wy", "base_wz") if robot.floating_base else ()
    names = base + tuple(robot.joint_names)
    return names if len(names) == nv else tuple(f"row{i}" for i in range(nv))


def model_robot(model, name: str):
    """The RobotModel a model holds for robot ``name`` (the one robot of a single-robot model), or None."""
    robots = tuple(getattr(model, "robots", None) or ())
    for r in robots:
        if r.name == name:
            return r
    robot = getattr(model, "robot", None)
    return robot if hasattr(robot, "nv") else None


def evaluate_model(model, dataset, *, robot=None, true_robot=None, truth_keys=None,
                   actuated_only: bool = True) -> EvaluationReport:
    """Score a fitted model on a test data set.

    Parameters
    ----------
    model : InverseDynamicsModel (a multi-robot one answers through ``for_robot(dataset.robot)``), or any
        object with ``decompose`` and ``chain_inertia`` (an exported evaluator)
    dataset : TrajectoryDataset
    robot : RobotModel, optional
        Needed when the data carry contact forces (the target includes ``Σ J_cᵀ f_c``); defaults to the
        model's robot of the data set's name.
    true_robot : TrueRobot or RobotModel, optional
        Chain-mass errors are computed when given and the model reports composite inertias.
    truth_keys : mapping term -> extras name, optional (see :func:`truth_decomposition`)
    actuated_only : bool
        ``nmse_mean`` averages the actuated joints only (the base rows are reported per row either way).
    """
    robot = robot if robot is not None else model_robot(model, dataset.robot)
    target = generalized_force_target(dataset, robot).values
    view = model.for_robot(dataset.robot) if getattr(model, "multi_robot", False) else model
    dec = view.decompose(dataset.q, dataset.v, dataset.a)
    pred = dec.total
    names = _row_names(robot, dataset.nv)
    nmse = nmse_per_joint(target, pred)
    rows = slice(None)
    if actuated_only and robot is not None:
        rows = robot.actuated_v_slice
    mean_rows = nmse[rows]
    nmse_mean = float(np.nanmean(mean_rows)) if np.isfinite(mean_rows).any() else float("nan")
    reasons = _row_reasons("nmse_per_joint", target, pred, nmse, names, "generalised force")
    if not np.isfinite(nmse_mean):
        reasons["nmse_mean"] = (f"no {'actuated ' if actuated_only and robot is not None else ''}row has a "
                                f"computable nMSE (the targets do not vary over the {len(dataset)} samples, as on "
                                "motionless data, or the prediction is not finite)")
    mse = torque_mse(target[:, rows], pred[:, rows])
    mse_rows = torque_mse(target, pred, per_joint=True)
    if not np.isfinite(mse):
        reasons["torque_mse"] = "the model's prediction is not finite"
    for j in np.flatnonzero(~np.isfinite(mse_rows)):
        reasons[f"torque_mse_per_joint.{names[j]}"] = f"the model's prediction of row {names[j]} is not finite"
    truth = truth_decomposition(dataset, truth_keys)
    decomposition = decomposition_errors(dec, truth)
    for term, true in truth.items():
        est = np.asarray(getattr(dec, term), dtype=float)
        reasons.update(_row_reasons(f"decomposition.{term}.nmse_per_joint", true, est,
                                    decomposition[term]["nmse_per_joint"], names, f"{term} term"))
        if not np.isfinite(decomposition[term]["relative_rms"]):
            reasons[f"decomposition.{term}.relative_rms"] = (f"the true {term} term is zero on every sample"
                                                             if np.isfinite(est).all() else
                                                             f"the model's {term} term is not finite")
        if not np.isfinite(decomposition[term]["mse"]):
            reasons[f"decomposition.{term}.mse"] = f"the model's {term} term is not finite"
    chain_mass = None
    if true_robot is not None:
        q0 = robot.neutral() if robot is not None else dataset.q[0]
        ci = view.chain_inertia(q0)
        if ci:  # empty for a model without composite inertias (DeLaN)
            chain_mass = chain_mass_errors({k: float(np.ravel(v.mass)[0]) for k, v in ci.items()}, true_robot)
    return EvaluationReport(
        robot=dataset.robot, n_samples=len(dataset), row_names=names,
        nmse_per_joint=tuple(float(x) for x in nmse), nmse_mean=nmse_mean,
        torque_mse=mse, torque_mse_per_joint=tuple(float(x) for x in mse_rows),
        decomposition=decomposition, chain_mass=chain_mass,
        parameter_count=model_parameter_count(model), not_computable=reasons,
        actuated_rows=tuple(names[rows]),
    )
