"""Physically consistent identification of a robot's free parameters from one data set.

:func:`identify` stacks the weighted regressor (``regressor``), builds the consistency constraints
(``constraints``), solves the QPs (``solver``), analyses identifiability (``identifiability``) and returns a
frozen :class:`CalibrationResult` with the certificate.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from hybrid_felan.conventions import N_INERTIAL, mass_com_inertia_from_parameters, parameters_from_mass_com_inertia, \
    pseudo_inertia
from hybrid_felan.errors import ConfigError
from hybrid_felan.robots import RobotModel

from .constraints import Box, body_constraints, check_parameters, collision_boxes
from .identifiability import Identifiability, analyse, flag_quantity
from .regressor import FreeSpec, ParameterLayout, build_regressor, payload_attachment, payload_map, predict_torque
from .solver import Block, Certificate, ConsistentLeastSquares, SolverSettings

__all__ = ["CalibrationResult", "identify", "DEFAULT_PAYLOAD_BOX", "RESULT_FORMAT", "InconsistentPriorWarning"]


class InconsistentPriorWarning(UserWarning):
    """The prior (CAD) has bodies whose inertia is not realisable inside their geometry (reported in the
    result's ``cad_consistency`` as well)."""

RESULT_FORMAT = "hybrid_felan.calibration/1"
DEFAULT_PAYLOAD_BOX = Box((-0.25, -0.25, -0.25), (0.25, 0.25, 0.25))
"""m, in the payload frame: where an unknown payload's mass may lie unless a box is given."""


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """Identified parameters of one robot, with their certificate and identifiability.

    Attributes
    ----------
    robot : str
    layout : ParameterLayout
    free : FreeSpec
    theta : (layout.size,) identified θ (frozen columns at the prior)
    prior : (layout.size,) prior θ
    free_indices : (n_free,) int
    certificate : Certificate
    identifiability : dict
        ``Identifiability.to_dict()``: rank, base parameters, per-quantity flags.
    base_parameters : dict name -> value (identified; the prior's value under ``prior_base_parameters``)
    cad_consistency : dict
        ``ConsistencyReport.to_dict()`` of the prior's bodies (CAD) against J ⪰ 0 and their boxes.
    boxes : dict body -> Box used
    fit_rmse : (nv,) training residual RMS per generalised-force component, N·m (N on base rows)
    timings : dict step -> s
    settings : SolverSettings
    payload_placement : (4, 4) or None, payload frame in its parent joint frame
    payload_body : int or None, row of the payload's parent body
    n_samples : int
    """

    robot: str
    layout: ParameterLayout
    free: FreeSpec
    theta: np.ndarray
    prior: np.ndarray
    free_indices: np.ndarray
    certificate: Certificate
    identifiability: dict
    base_parameters: dict
    prior_base_parameters: dict
    cad_consistency: dict
    boxes: dict
    fit_rmse: np.ndarray
    timings: dict
    settings: SolverSettings
    payload_placement: np.ndarray | None = None
    payload_body: int | None = None
    n_samples: int = 0

    # ------------------------------------------------------------------ views
    @property
    def parameters(self) -> np.ndarray:
        """(n_bodies, 10) identified body parameters (payload not merged)."""
        return self.theta[self.layout.inertial].reshape(-1, N_INERTIAL).copy()

    @property
    def payload(self) -> np.ndarray | None:
        """(10,) payload parameters in the payload frame, or None."""
        return self.theta[self.layout.payload].copy() if self.layout.payload_frame else None

    @property
    def coulomb(self) -> np.ndarray:
        return self.theta[self.layout.coulomb].copy()

    @property
    def viscous(self) -> np.ndarray:
        return self.theta[self.layout.viscous].copy()

    @property
    def offset(self) -> np.ndarray:
        return self.theta[self.layout.offset].copy()

    def merged_parameters(self) -> np.ndarray:
        """(n_bodies, 10) body parameters with the payload merged into its parent body."""
        params = self.parameters
        if self.layout.payload_frame:
            params[self.payload_body] += payload_map(pin.SE3(self.payload_placement)) @ self.payload
        return params

    def flag(self, name: str) -> dict:
        """The identifiability flag of a quantity (``body.mass``, ``chain:arm.mass``, ``payload.com``, …)."""
        for q in self.identifiability["quantities"]:
            if q["name"] == name:
                return q
        raise KeyError(f"no quantity {name!r}; quantities: {', '.join(q['name'] for q in self.identifiability['quantities'])}")

    def robot_model(self, cad: RobotModel) -> RobotModel:
        """The calibrated RobotModel (identified bodies, payload merged) derived from the CAD model."""
        if cad.name != self.robot or cad.body_names != self.layout.body_names:
            raise ConfigError(f"calibration is of robot {self.robot!r}, not {cad.name!r}")
        return cad.with_inertial_parameters(self.merged_parameters())

    def predict(self, cad: RobotModel, q, v, a) -> np.ndarray:
        """(N, nv) generalised forces of the calibrated model (rigid body + friction + offsets)."""
        return predict_torque(cad, self.layout, self.theta, q, v, a)

    # ------------------------------------------------------------------ persistence
    def to_dict(self) -> dict:
        lay = self.layout
        bodies = []
        merged = self.merged_parameters()
        prior = self.prior[lay.inertial].reshape(-1, N_INERTIAL)
        for k, name in enumerate(lay.body_names):
            bodies.append({"body": name, "free": name in self.free.bodies, "parameters": self.parameters[k].tolist(),
                           "merged_parameters": merged[k].tolist(), "prior": prior[k].tolist()})
        out = {
            "format": RESULT_FORMAT, "robot": self.robot,
            "free": {"bodies": list(self.free.bodies), "payload": self.free.payload, "friction": self.free.friction,
                     "offsets": self.free.offsets},
            "layout": {"body_names": list(lay.body_names), "joint_names": list(lay.joint_names),
                       "payload_frame": lay.payload_frame},
            "theta": self.theta.tolist(), "prior": self.prior.tolist(), "free_indices": self.free_indices.tolist(),
            "bodies": bodies,
            "payload": None if self.payload is None else {
                "frame": lay.payload_frame, "parameters": self.payload.tolist(),
                "placement": self.payload_placement.tolist(), "parent_body": self.payload_body,
                **_mass_com_inertia(self.payload)},
            "friction": {"joints": list(lay.joint_names), "coulomb": self.coulomb.tolist(),
                         "viscous": self.viscous.tolist(), "offset": self.offset.tolist()},
            "certificate": self.certificate.to_dict(),
            "identifiability": self.identifiability,
            "base_parameters": self.base_parameters, "prior_base_parameters": self.prior_base_parameters,
            "cad_consistency": self.cad_consistency,
            "boxes": {k: {"lower": list(b.lower), "upper": list(b.upper)} for k, b in self.boxes.items()},
            "fit_rmse": self.fit_rmse.tolist(), "timings": {k: v for k, v in self.timings.items()},
            "settings": asdict(self.settings), "n_samples": self.n_samples,
        }
        return out

    def save(self, path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=1))
        return path

    @classmethod
    def from_dict(cls, d: dict) -> "CalibrationResult":
        if d.get("format") != RESULT_FORMAT:
            raise ConfigError(f"not a calibration result (format {d.get('format')!r}, expected {RESULT_FORMAT!r})")
        lay = ParameterLayout(d["robot"], tuple(d["layout"]["body_names"]), tuple(d["layout"]["joint_names"]),
                              d["layout"]["payload_frame"])
        f = d["free"]
        cert = d["certificate"]
        certificate = Certificate(
            min_eigenvalues=cert["min_eigenvalues"], constraint_residuals=cert["constraint_residuals"],
            status=cert["status"], iterations=cert["iterations"], qp_iterations=cert["qp_iterations"],
            objective=cert["objective"], method=cert["method"], feasibility_tolerance=cert["feasibility_tolerance"],
        )
        payload = d.get("payload")
        timings = dict(d["timings"])
        return cls(
            robot=d["robot"], layout=lay,
            free=FreeSpec(tuple(f["bodies"]), f["payload"], f["friction"], f["offsets"]),
            theta=np.array(d["theta"]), prior=np.array(d["prior"]), free_indices=np.array(d["free_indices"], dtype=np.int64),
            certificate=certificate, identifiability=d["identifiability"], base_parameters=d["base_parameters"],
            prior_base_parameters=d["prior_base_parameters"], cad_consistency=d["cad_consistency"],
            boxes={k: Box(tuple(b["lower"]), tuple(b["upper"])) for k, b in d["boxes"].items()},
            fit_rmse=np.array(d["fit_rmse"]), timings=timings, settings=SolverSettings.from_dict(d["settings"]),
            payload_placement=None if payload is None else np.array(payload["placement"]),
            payload_body=None if payload is None else int(payload["parent_body"]), n_samples=d["n_samples"],
        )

    @classmethod
    def load(cls, path) -> "CalibrationResult":
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"calibration result not found: {path}")
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ConfigError(f"{path} is not JSON: {err}") from err
        return cls.from_dict(d)


def _mass_com_inertia(pi: np.ndarray) -> dict:
    if pi[0] <= 0:
        return {"mass": float(pi[0]), "com": None, "inertia_com": None}
    m, c, i = mass_com_inertia_from_parameters(pi)
    return {"mass": m, "com": c.tolist(), "inertia_com": i.tolist()}


def _solid_box(mass: float, box: Box, shrink: float = 0.5) -> np.ndarray:
    """Parameters of a uniform solid box (``shrink``·box, same centre) of this mass."""
    lo, hi = np.asarray(box.lower), np.asarray(box.upper)
    c = 0.5 * (lo + hi)
    side = shrink * (hi - lo)
    inertia = mass / 12.0 * np.diag([side[1] ** 2 + side[2] ** 2, side[0] ** 2 + side[2] ** 2, side[0] ** 2 + side[1] ** 2])
    return parameters_from_mass_com_inertia(mass, c, inertia)


def _centre(prior_pi: np.ndarray, constraints, box: Box | None) -> np.ndarray:
    """A strictly consistent starting point for a block: the prior if it is strictly feasible, else a solid box
    (or ball) of the prior's mass."""
    j = pseudo_inertia(prior_pi)
    w = np.linalg.eigvalsh(j)
    scale = max(np.abs(w).max(), 1e-12)
    strictly = w.min() > 1e-8 * scale and all(c.coefficients @ prior_pi - c.bound < -1e-10 * scale for c in constraints)
    if strictly:
        return prior_pi.copy()
    mass = float(prior_pi[0]) if prior_pi[0] > 1e-6 else 0.1
    if box is not None:
        return _solid_box(mass, box)
    com = prior_pi[1:4] / prior_pi[0] if prior_pi[0] > 1e-6 else np.zeros(3)
    return parameters_from_mass_com_inertia(mass, com, 0.4 * mass * 0.05 ** 2 * np.eye(3))


def _prior_theta(cad: RobotModel, layout: ParameterLayout, prior) -> np.ndarray:
    if prior is None:
        return layout.full_vector(cad.inertial_parameters())
    if isinstance(prior, CalibrationResult):
        if prior.layout.body_names != layout.body_names:
            raise ConfigError(f"earlier calibration is of robot {prior.robot!r} with other bodies than {cad.name!r}")
        return layout.full_vector(prior.merged_parameters(), None, prior.coulomb, prior.viscous, prior.offset)
    prior = np.asarray(prior, dtype=float)
    if prior.shape == (layout.n_bodies, N_INERTIAL):
        return layout.full_vector(prior)
    if prior.shape == (layout.size,):
        return prior.copy()
    raise ConfigError(f"prior must be a CalibrationResult, ({layout.n_bodies}, 10) or ({layout.size},), got {prior.shape}")


def identify(
    robot: RobotModel,
    data,
    free: FreeSpec,
    *,
    prior=None,
    weights=None,
    boxes="collision",
    payload_box: Box | None = None,
    box_margin: float = 0.0,
    total_mass: float | None = None,
    mass_min: float = 1e-6,
    settings: SolverSettings | None = None,
    rtol: float = 1e-7,
    ntol: float = 1e-6,
) -> CalibrationResult:
    """Identify the free parameters of ``robot`` from ``data``, physically consistent.

    Parameters
    ----------
    robot : RobotModel
        The CAD model (its bodies are the prior unless ``prior`` is given).
    data : TrajectoryDataset
        ``tau`` the generalised forces: actuated rows the joint torques; on a floating base the base rows are
        the base wrench (from measured contact forces on a real robot, ``Σ J_cᵀ f_c``; zero rows with weight 0
        when unknown).
    free : FreeSpec
    prior : CalibrationResult, (n_bodies, 10) or (layout.size,), optional
        Values of the frozen parameters and the ridge target (default CAD, no friction / offsets).
    weights : (nv,) array, "auto" or None
        Row weights; "auto" re-weights by the per-component residual RMS of a first unconstrained fit.
    boxes : "collision", dict body -> Box, or None
        Where each body's mass may lie: the URDF collision geometry (coal), given boxes, or nowhere.
    payload_box : Box, optional
        Where the payload's mass may lie, in its frame (default ``DEFAULT_PAYLOAD_BOX``).
    box_margin : float, m
        Collision boxes grown by this.
    total_mass : float, optional, kg
        Known total mass (bodies plus payload), an equality constraint.
    mass_min : float, kg
    settings : SolverSettings
    rtol, ntol : identifiability tolerances (see ``identifiability.analyse``).

    Raises
    ------
    DatasetError
        Data of another robot, too few samples, non-finite values.
    ConfigError
        Bad free spec, prior or weights.
    IdentificationError
        Infeasible constraints or a proxsuite failure.
    """
    settings = settings or SolverSettings()
    t0 = time.perf_counter()
    data.check_robot(robot)
    layout = ParameterLayout(robot.name, robot.body_names, robot.joint_names, free.payload)
    theta_prior = _prior_theta(robot, layout, prior)
    t_boxes = time.perf_counter()
    if isinstance(boxes, str):
        if boxes != "collision":
            raise ConfigError(f"boxes must be 'collision', a dict or None, got {boxes!r}")
        boxes = collision_boxes(robot, margin=box_margin)
    boxes = dict(boxes or {})
    unknown = set(boxes) - set(robot.body_names)
    if unknown:
        raise ConfigError(f"boxes for unknown bodies {sorted(unknown)}")

    auto = isinstance(weights, str)
    if auto and weights != "auto":
        raise ConfigError(f"weights must be an array, 'auto' or None, got {weights!r}")
    t_box_done = time.perf_counter()
    reg = build_regressor(robot, data, free, theta_prior, weights=None if auto else weights)
    t_reg = time.perf_counter()
    if auto:
        w = _auto_weights(reg, settings)
        reg = build_regressor(robot, data, free, theta_prior, weights=w)
    idx = reg.free
    n = idx.size
    # one QR of the weighted regressor gives AᵀA, the rank and the null space
    R = np.linalg.qr(reg.A, mode="r")
    ata = R.T @ R
    atb = reg.A.T @ reg.b
    bb = float(reg.b @ reg.b)
    t_qr = time.perf_counter()

    position = {int(c): k for k, c in enumerate(idx)}
    blocks = []
    block_labels = []
    for body in free.bodies:
        s = layout.body_slice(body)
        ind = np.array([position[c] for c in range(s.start, s.stop)])
        box = boxes.get(body)
        cons = tuple(body_constraints(body, box, mass_min=mass_min))
        blocks.append(Block(body, ind, cons, _centre(theta_prior[s], cons, box)))
        block_labels.append(body)
    payload_body, placement = None, None
    if free.payload:
        payload_body, se3 = payload_attachment(robot, free.payload)
        placement = se3.homogeneous
        s = layout.payload
        ind = np.array([position[c] for c in range(s.start, s.stop)])
        box = payload_box or DEFAULT_PAYLOAD_BOX
        cons = tuple(body_constraints("payload", box, mass_min=mass_min))
        blocks.append(Block("payload", ind, cons, _centre(theta_prior[s], cons, box)))
    nonneg = [position[c] for c in range(layout.coulomb.start, layout.viscous.stop) if c in position]
    equalities = []
    if total_mass is not None:
        coeff = np.zeros(n)
        mass_cols = [N_INERTIAL * k for k in range(layout.n_bodies)] + ([layout.payload.start] if free.payload else [])
        const = 0.0
        for c in mass_cols:
            if c in position:
                coeff[position[c]] = 1.0
            else:
                const += theta_prior[c]
        if not coeff.any():
            raise ConfigError("total_mass given but no mass is free")
        equalities.append((coeff, float(total_mass) - const))

    problem = ConsistentLeastSquares(ata, atb, bb, theta_prior[idx], blocks, nonnegative=nonneg,
                                     equalities=equalities, settings=settings)
    x, certificate = problem.solve()
    t_solve = time.perf_counter()

    theta = theta_prior.copy()
    theta[idx] = x
    ident = analyse(R, reg.names, rss=problem.data_residual(x), n_rows=reg.A.shape[0], rtol=rtol, ntol=ntol)
    ident = ident.with_flags(_flags(ident, robot, layout, free, position))
    base = ident.base
    t_ident = time.perf_counter()

    res = (reg.A @ x - reg.b).reshape(reg.n_samples, reg.nv)
    w = reg.weights
    rmse = np.sqrt(np.mean(res ** 2, axis=0)) / np.where(w > 0, w, 1.0)
    rmse[w == 0] = np.nan
    cad_report = check_parameters(robot.body_names, theta_prior[layout.inertial], boxes, mass_min=0.0)
    if not cad_report.consistent:
        warnings.warn(f"{robot.name}: prior (CAD) inertial parameters not physically consistent with their "
                      f"geometry: {cad_report.summary()}", InconsistentPriorWarning, stacklevel=2)
    timings = {"setup": t_boxes - t0, "boxes": t_box_done - t_boxes, "regressor": t_reg - t_box_done, "qr": t_qr - t_reg, "solve": t_solve - t_qr,
               "identifiability": t_ident - t_solve, "total": time.perf_counter() - t0}
    return CalibrationResult(
        robot=robot.name, layout=layout, free=free, theta=theta, prior=theta_prior, free_indices=idx,
        certificate=certificate, identifiability=ident.to_dict(),
        base_parameters=dict(zip(base.names, base(x).tolist())),
        prior_base_parameters=dict(zip(base.names, base(theta_prior[idx]).tolist())),
        cad_consistency=cad_report.to_dict(), boxes=boxes, fit_rmse=rmse, timings=timings, settings=settings,
        payload_placement=placement, payload_body=payload_body, n_samples=len(data),
    )


def _auto_weights(reg, settings) -> np.ndarray:
    ata = reg.A.T @ reg.A
    ridge = settings.regularization * np.maximum(np.diag(ata), 1e-12 * max(np.diag(ata).mean(), 1e-300))
    x = np.linalg.solve(ata + np.diag(ridge), reg.A.T @ reg.b)
    res = (reg.A @ x - reg.b).reshape(reg.n_samples, reg.nv)
    rms = np.sqrt(np.mean(res ** 2, axis=0))
    floor = 1e-6 * max(rms.max(), 1e-12)
    return 1.0 / np.maximum(rms, floor)


def _flags(ident: Identifiability, robot: RobotModel, layout: ParameterLayout, free: FreeSpec, position: dict):
    n = len(position)

    def functional(cols, weights=None):
        c = np.zeros(n)
        any_free = False
        for k, col in enumerate(cols):
            if col in position:
                c[position[col]] = 1.0 if weights is None else weights[k]
                any_free = True
        return c if any_free else None

    flags = []
    for body in free.bodies:
        s = layout.body_slice(body).start
        flags.append(flag_quantity(ident, f"{body}.mass", [functional([s])]))
        flags.append(flag_quantity(ident, f"{body}.com", [functional([s + i]) for i in range(4)]))
        flags.append(flag_quantity(ident, f"{body}.inertia", [functional([s + i]) for i in range(N_INERTIAL)]))
    for chain in robot.all_chains:
        cols = [N_INERTIAL * b for b in chain.body_indices]
        c = functional(cols)
        if c is not None:
            flags.append(flag_quantity(ident, f"chain:{chain.name}.mass", [c]))
    mass_cols = [N_INERTIAL * k for k in range(layout.n_bodies)] + ([layout.payload.start] if free.payload else [])
    c = functional(mass_cols)
    if c is not None:
        flags.append(flag_quantity(ident, "total_mass", [c]))
    if free.payload:
        s = layout.payload.start
        flags.append(flag_quantity(ident, "payload.mass", [functional([s])]))
        flags.append(flag_quantity(ident, "payload.com", [functional([s + i]) for i in range(4)]))
        flags.append(flag_quantity(ident, "payload.inertia", [functional([s + i]) for i in range(N_INERTIAL)]))
    for kind in ("coulomb", "viscous", "offset"):
        sl = getattr(layout, kind)
        for k, joint in enumerate(layout.joint_names):
            c = functional([sl.start + k])
            if c is not None:
                flags.append(flag_quantity(ident, f"{kind}.{joint}", [c]))
    return flags
