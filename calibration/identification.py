"""Physically consistent identification of a robot's free parameters from one data set.

:func:`identify` stacks the weighted regressor on the rows where the data set's generalised-force target is
known (``regressor``), builds the consistency constraints (``constraints``), solves the QPs (``solver``),
analyses identifiability (``identifiability``) and returns a frozen :class:`CalibrationResult` with the
certificate. The result, applied to its robot, meets the :class:`hybrid_felan.dynamics.Dynamics` protocol.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pinocchio as pin

from hybrid_felan.conventions import (
    N_INERTIAL, friction_torque, mass_com_inertia_from_parameters, parameters_from_mass_com_inertia, pseudo_inertia,
)
from hybrid_felan.config import check_keys
from hybrid_felan.errors import ConfigError
from hybrid_felan.robots import RobotModel
from hybrid_felan.robots.source import FINGERPRINT_KEY, check_fingerprint

from .constraints import (
    BodyCheck, Box, ConsistencyReport, LinearConstraint, body_constraints, check_parameters, collision_boxes,
)
from .identifiability import Identifiability, IdentifiabilityReport, QuantityFlag, analyse, flag_quantity
from .regressor import (
    FreeSpec, ParameterLayout, StackedRegressor, build_regressor, full_regressor, parse_free, payload_attachment,
    payload_map, predict_torque,
)
from .solver import Block, Certificate, ConsistentLeastSquares, IdentificationError, SolverSettings

__all__ = ["CalibrationResult", "identify", "DEFAULT_PAYLOAD_BOX", "DEFAULT_MASS_BOUNDS", "RESULT_FORMAT",
           "InconsistentPriorWarning", "AT_BOUND_NOTE", "UnfingerprintedWarning", "MIN_BASE_FRACTION",
           "requested_quantities", "joint_fingerprints"]


RESULT_KEYS = (
    "format", "robot", FINGERPRINT_KEY, "joint_fingerprints", "nq", "nv", "layout", "free", "theta", "prior",
    "free_indices", "certificate", "identifiability", "base_parameters", "prior_base_parameters", "cad_consistency",
    "boxes", "fit_rmse", "timings", "settings", "generalized_force", "payload", "n_samples", "cad_masses",
    "mass_limits", "masses", "total_mass_limits", "structure", "chains", "prior_source", "requested",
    "unidentified_requested", "bodies", "friction",
)
"""The top-level keys of a saved calibration result (:meth:`CalibrationResult.to_dict`); others are refused."""


class InconsistentPriorWarning(UserWarning):
    """The prior (CAD) has bodies whose inertia is not realisable inside their geometry (reported in the
    result's ``cad_consistency`` as well)."""


class UnfingerprintedWarning(UserWarning):
    """A calibration result written before results recorded their robot's kinematic fingerprint: its robot is
    matched by name and bodies only."""


RESULT_FORMAT = "hybrid_felan.calibration/1"
DEFAULT_PAYLOAD_BOX = Box((-0.25, -0.25, -0.25), (0.25, 0.25, 0.25))
"""m, in the payload frame: where an unknown payload's mass may lie unless a box is given."""
DEFAULT_MASS_BOUNDS = (0.5, 2.0)
"""Each freed body's mass between these fractions of its CAD mass unless told otherwise: a CAD mass off by
more than a factor of two is not a plausible manufacturing error, and on the real Panda the data alone moved
link masses by factors up to 15 (``tools/benchmarks/calibration_panda_real.py``)."""
AT_BOUND_NOTE = "at bound: the data do not pin it"
_AT_BOUND_RTOL = 1e-3  # within 0.1 % of a bound: the bound, not the data, set it
MIN_BASE_FRACTION = 0.9
"""``--free all`` asks for the base parameters: the data must determine at least this fraction of those the
robot's structure lets the used rows determine (:attr:`CalibrationResult.structural_rank`). Some combinations
are never identifiable (a fixed base's first link mass, the trunk / hip split of a floating base): they are not
in the structural rank, so ``all`` on a well-excited real Panda (rank 65 of 65) passes, a motionless or one-joint
data set (a fraction of them) does not."""
_STRUCTURAL_SEED = 0


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """Identified parameters of one robot, with their certificate and identifiability; with its CAD robot
    attached it meets the ``Dynamics`` protocol (identified bodies, payload merged, identified friction).

    Attributes
    ----------
    robot : str
    layout : ParameterLayout
    free : FreeSpec
    theta : (layout.size,) identified θ (frozen columns at the prior)
    prior : (layout.size,) prior θ
    free_indices : (n_free,) int
    certificate : Certificate
    identifiability : IdentifiabilityReport
        Rank, base parameters, per-quantity flags.
    base_parameters : dict name -> value (identified; the prior's value under ``prior_base_parameters``)
    cad_consistency : ConsistencyReport
        The prior's bodies (CAD) against J ⪰ 0 and their boxes.
    boxes : dict body -> Box used
    fit_rmse : (nv,) training residual RMS per generalised-force row, N·m (N on base rows); NaN on rows not used
    timings : dict step -> s
    settings : SolverSettings
    nq, nv : int
        Sizes of the robot's configuration and velocity.
    rows_used : tuple of int
        Generalised-force rows the fit used (where the data set's target is known).
    target_source : str
        What the target summed and why these rows (``GeneralizedForceTarget.source``).
    payload_placement : (4, 4) or None, payload frame in its parent joint frame
    payload_body : int or None, row of the payload's parent body
    n_samples : int
    cad_masses : (n_bodies,) tuple, kg
        The CAD model's body masses (the reference of ``mass_bounds``).
    mass_limits : dict label -> (lower, upper), kg
        Mass bounds applied to each freed body (``upper`` None when unbounded above).
    mass_bounds : (lo, hi) or None
        The fractions of the CAD mass that gave ``mass_limits`` (None: only ``mass_min``).
    total_mass_limits : (lower, upper) or None, kg
        The known total mass (bodies plus payload) and its tolerance, when given.
    robot_fingerprint : str or None
        :meth:`RobotModel.fingerprint` of the robot calibrated (None in results written before it was saved);
        :meth:`load` checks it against the robot it attaches.
    joint_fingerprints : dict joint -> str
        :func:`joint_fingerprints` of that robot: a prior of another robot lends the bodies whose joints match.
    structural_rank : int or None
        Base parameters that the used rows could determine with any excitation (the rank of the regressor at
        random states); ``identifiability.rank`` below it means the data left some of them to the prior.
    identifiable : tuple of str or None
        The flagged quantities that such an excitation would determine (:meth:`identification_gaps` asks the
        data only for these).
    chains : tuple of dict
        One entry per chain holding a freed body (see :meth:`chain_table`).
    prior_source : str
        What the prior was (``CAD``, an earlier calibration, bodies transferred from another robot's).
    requested : tuple of str
        What the caller asked the data for (:func:`requested_quantities`; empty: not recorded); the saved
        result lists under ``unidentified_requested`` what of it the data did not determine.
    cad : RobotModel or None
        The CAD model the parameters apply to (needed by the Dynamics methods; not saved).
    """

    robot: str
    layout: ParameterLayout
    free: FreeSpec
    theta: np.ndarray
    prior: np.ndarray
    free_indices: np.ndarray
    certificate: Certificate
    identifiability: IdentifiabilityReport
    base_parameters: dict
    prior_base_parameters: dict
    cad_consistency: ConsistencyReport
    boxes: dict
    fit_rmse: np.ndarray
    timings: dict
    settings: SolverSettings
    nq: int
    nv: int
    rows_used: tuple[int, ...] = ()
    target_source: str = ""
    payload_placement: np.ndarray | None = None
    payload_body: int | None = None
    n_samples: int = 0
    cad_masses: tuple = ()
    mass_limits: dict = field(default_factory=dict)
    mass_bounds: tuple | None = None
    total_mass_limits: tuple | None = None
    robot_fingerprint: str | None = None
    joint_fingerprints: dict = field(default_factory=dict)
    structural_rank: int | None = None
    identifiable: tuple[str, ...] | None = None
    chains: tuple = ()
    prior_source: str = "CAD"
    requested: tuple[str, ...] = ()
    cad: RobotModel | None = field(default=None, repr=False)

    def __post_init__(self):
        calibrated = None
        if self.cad is not None:
            if self.cad.name != self.robot or self.cad.body_names != self.layout.body_names:
                raise ConfigError(f"calibration is of robot {self.robot!r}, not {self.cad.name!r}")
            calibrated = self.cad.with_inertial_parameters(self.merged_parameters())
        object.__setattr__(self, "_calibrated", calibrated)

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

    def flag(self, name: str) -> QuantityFlag:
        """The identifiability flag of a quantity (``body.mass``, ``chain:arm.mass``, ``payload.com``, …)."""
        return self.identifiability.flag(name)

    def chain_table(self) -> list[dict]:
        """The identified mass of every chain holding a freed body, with its standard deviation.

        Returns
        -------
        list of dict
            Per chain: ``chain``, ``bodies`` (its joints), ``freed`` (those identified), ``mass``, ``cad_mass``
            and ``prior_mass`` (kg, bodies only, the payload apart), ``mass_identified`` (the data determine
            the sum), ``mass_std`` (kg, 1σ from the residual noise, None when not identified),
            ``first_moment_identified``, and ``not_separately_identified``: freed bodies whose own mass the
            data do not determine (only the chain's sum, or nothing).
        """
        return [dict(c) for c in self.chains]

    def identification_gaps(self, requested) -> list[str]:
        """What the data fail to determine of what was asked for, one phrase each (empty: nothing).

        Parameters
        ----------
        requested : iterable of str
            Quantity names (:func:`requested_quantities`); ``"base_parameters"`` asks for at least
            :data:`MIN_BASE_FRACTION` of the structurally identifiable base parameters. Quantities that no
            excitation of these rows determines (not in :attr:`identifiable`) are not asked of the data.
        """
        gaps = []
        names = {f.name for f in self.identifiability.quantities}
        identifiable = set(names if self.identifiable is None else self.identifiable)
        for q in requested:
            if q == "base_parameters":
                structural = self.structural_rank
                rank = self.identifiability.rank
                if structural and rank < MIN_BASE_FRACTION * structural:
                    lost = [f.name for f in self.identifiability.quantities
                            if f.name in identifiable and not f.identified]
                    among = "" if not lost else f"; among them {', '.join(lost[:6])}" + (
                        f" and {len(lost) - 6} more" if len(lost) > 6 else "")
                    gaps.append(f"the base parameters (rank {rank} of the {structural} these rows can determine, "
                                f"below {MIN_BASE_FRACTION:.0%}{among})")
            elif q in names and q in identifiable and not self.flag(q).identified:
                gaps.append(q)
        return gaps

    def with_robot(self, cad: RobotModel) -> "CalibrationResult":
        """This result with its CAD robot attached (for the Dynamics methods)."""
        return replace(self, cad=cad)

    def robot_model(self, cad: RobotModel | None = None) -> RobotModel:
        """The calibrated RobotModel (identified bodies, payload merged) derived from the CAD model (default:
        the attached one)."""
        if cad is None:
            return self._robot()
        return self.with_robot(cad)._robot()

    def predict(self, cad: RobotModel, q, v, a) -> np.ndarray:
        """(N, nv) generalised forces the sensors read: rigid body + friction + torque offsets."""
        return predict_torque(cad, self.layout, self.theta, q, v, a)

    # ------------------------------------------------------------------ Dynamics protocol
    def _robot(self) -> RobotModel:
        if self._calibrated is None:
            raise ConfigError(f"calibration result of {self.robot!r} has no robot attached: use "
                              "result.with_robot(cad) or CalibrationResult.load(path, robot=cad)")
        return self._calibrated

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """``H(q)`` of the calibrated robot, (nv, nv) or (N, nv, nv)."""
        return self._robot().mass_matrix(q)

    def nonlinear_effects(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``C(q, ν)ν + g(q)``, (nv,) or (N, nv); friction excluded."""
        return self._robot().nonlinear_effects(q, v)

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """``g(q)``, (nv,) or (N, nv)."""
        return self._robot().gravity(q)

    def friction(self, v: np.ndarray) -> np.ndarray:
        """Identified joint friction ``f_c·tanh(q̇/v_s) + f_v·q̇`` on the actuated rows, (nv,) or (N, nv), N·m.

        The torque offsets are a sensor bias, not dynamics: :meth:`predict` adds them, this does not.
        """
        v = np.asarray(v, dtype=float)
        act = self._robot().actuated_v_slice
        out = np.zeros_like(v)
        out[..., act] = friction_torque(v[..., act], self.coulomb, self.viscous)
        return out

    def inverse_dynamics(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``H a + nle + friction`` of the calibrated robot (armature of the CAD model included), (nv,) or (N, nv)."""
        return self._robot().rnea(q, v, a) + self.friction(v)

    def chain_inertia(self, q: np.ndarray) -> dict:
        """Composite inertia per chain of the calibrated robot (``RobotModel.chain_inertia``)."""
        return self._robot().chain_inertia(q)

    def mass_table(self) -> dict:
        """Identified masses beside CAD's, and which ones sit at a bound.

        Returns
        -------
        dict
            ``bodies``: one entry per body (``body``, ``free``, ``mass`` and ``cad_mass`` in kg, ``ratio`` to CAD,
            ``lower`` / ``upper`` bounds in kg or None, ``at_bound`` "lower" / "upper" / None, ``note``);
            ``payload``: mass (kg) or None; ``total``: identified and CAD total (kg, payload included in the
            identified one), their ratio, the total-mass limits and whether it sits at one;
            ``bounds``: the fractions of CAD (or None).
        """
        masses = self.parameters[:, 0]
        cad = np.asarray(self.cad_masses, dtype=float) if len(self.cad_masses) else np.full(masses.shape, np.nan)
        bodies = []
        for k, name in enumerate(self.layout.body_names):
            lo, hi = self.mass_limits.get(name, (None, None))
            at = _at_bound(float(masses[k]), lo, hi) if name in self.free.bodies else None
            bodies.append({
                "body": name, "free": name in self.free.bodies, "mass": float(masses[k]), "cad_mass": float(cad[k]),
                "ratio": float(masses[k] / cad[k]) if cad[k] > 0 else None, "lower": lo, "upper": hi,
                "at_bound": at, "note": AT_BOUND_NOTE if at else None,
            })
        payload = None if self.payload is None else float(self.payload[0])
        total = float(masses.sum()) + (payload or 0.0)
        cad_total = float(cad.sum())
        t_lo, t_hi = self.total_mass_limits or (None, None)
        at_total = _at_bound(total, t_lo, t_hi) if self.total_mass_limits and t_lo != t_hi else None
        return {
            "bounds": None if self.mass_bounds is None else list(self.mass_bounds),
            "bodies": bodies, "payload": payload,
            "total": {"mass": total, "cad_mass": cad_total, "ratio": total / cad_total if cad_total > 0 else None,
                      "lower": t_lo, "upper": t_hi, "at_bound": at_total, "note": AT_BOUND_NOTE if at_total else None},
        }

    @property
    def bodies_at_bound(self) -> tuple[str, ...]:
        """Freed bodies whose mass sits at one of its bounds (the data do not pin it)."""
        return tuple(b["body"] for b in self.mass_table()["bodies"] if b["at_bound"])

    # ------------------------------------------------------------------ persistence
    def to_dict(self) -> dict:
        lay = self.layout
        bodies = []
        merged = self.merged_parameters()
        prior = self.prior[lay.inertial].reshape(-1, N_INERTIAL)
        for k, name in enumerate(lay.body_names):
            bodies.append({"body": name, "free": name in self.free.bodies, "parameters": self.parameters[k].tolist(),
                           "merged_parameters": merged[k].tolist(), "prior": prior[k].tolist()})
        return {
            "format": RESULT_FORMAT, "robot": self.robot, FINGERPRINT_KEY: self.robot_fingerprint,
            "joint_fingerprints": dict(self.joint_fingerprints), "nq": self.nq, "nv": self.nv,
            "prior_source": self.prior_source, "requested": list(self.requested),
            "unidentified_requested": self.identification_gaps(self.requested),
            "free": {"bodies": list(self.free.bodies), "payload": self.free.payload, "friction": self.free.friction,
                     "offsets": self.free.offsets},
            "layout": {"body_names": list(lay.body_names), "joint_names": list(lay.joint_names),
                       "payload_frame": lay.payload_frame},
            "theta": self.theta.tolist(), "prior": self.prior.tolist(), "free_indices": self.free_indices.tolist(),
            "generalized_force": {"rows_used": list(self.rows_used), "source": self.target_source},
            "bodies": bodies,
            "payload": None if self.payload is None else {
                "frame": lay.payload_frame, "parameters": self.payload.tolist(),
                "placement": self.payload_placement.tolist(), "parent_body": self.payload_body,
                **_mass_com_inertia(self.payload)},
            "friction": {"joints": list(lay.joint_names), "coulomb": self.coulomb.tolist(),
                         "viscous": self.viscous.tolist(), "offset": self.offset.tolist()},
            "certificate": self.certificate.to_dict(),
            "identifiability": self.identifiability.to_dict(),
            "structure": {"rank": self.structural_rank,
                          "identifiable": None if self.identifiable is None else list(self.identifiable)},
            "chains": self.chain_table(),
            "base_parameters": self.base_parameters, "prior_base_parameters": self.prior_base_parameters,
            "cad_consistency": self.cad_consistency.to_dict(),
            "boxes": {k: {"lower": list(b.lower), "upper": list(b.upper)} for k, b in self.boxes.items()},
            "fit_rmse": self.fit_rmse.tolist(), "timings": dict(self.timings),
            "settings": self.settings.to_dict(), "n_samples": self.n_samples,
            "cad_masses": list(self.cad_masses),
            "mass_limits": {k: list(v) for k, v in self.mass_limits.items()},
            "total_mass_limits": None if self.total_mass_limits is None else list(self.total_mass_limits),
            "masses": self.mass_table(),
        }

    def save(self, path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        from hybrid_felan.io import atomic_write_text

        return atomic_write_text(path, json.dumps(self.to_dict(), indent=1))

    @classmethod
    def from_dict(cls, d: dict, *, robot: RobotModel | None = None) -> "CalibrationResult":
        """Inverse of :meth:`to_dict`; ``robot`` (the CAD model) is attached when given.

        Raises
        ------
        ConfigError
            Not a calibration result, or a robot that does not match it.
        """
        if d.get("format") != RESULT_FORMAT:
            raise ConfigError(f"not a calibration result (format {d.get('format')!r}, expected {RESULT_FORMAT!r})")
        check_keys(d, RESULT_KEYS, "calibration result")
        lay = ParameterLayout(d["robot"], tuple(d["layout"]["body_names"]), tuple(d["layout"]["joint_names"]),
                              d["layout"]["payload_frame"])
        f = d["free"]
        payload = d.get("payload")
        target = d.get("generalized_force", {})
        nq, nv = d.get("nq"), d.get("nv")
        structure = d.get("structure") or {}
        if nq is None or nv is None:  # results written before the sizes were saved
            if robot is None:
                raise ConfigError(f"calibration result of {d['robot']!r} lacks nq / nv: load it with robot=")
            nq, nv = robot.nq, robot.nv
        return cls(
            robot=d["robot"], layout=lay,
            free=FreeSpec(tuple(f["bodies"]), f["payload"], f["friction"], f["offsets"]),
            theta=np.array(d["theta"]), prior=np.array(d["prior"]),
            free_indices=np.array(d["free_indices"], dtype=np.int64),
            certificate=_certificate_from_dict(d["certificate"]),
            identifiability=IdentifiabilityReport.from_dict(d["identifiability"]),
            base_parameters=d["base_parameters"], prior_base_parameters=d["prior_base_parameters"],
            cad_consistency=_consistency_from_dict(d["cad_consistency"]),
            boxes={k: Box(tuple(b["lower"]), tuple(b["upper"])) for k, b in d["boxes"].items()},
            fit_rmse=np.array(d["fit_rmse"], dtype=float), timings=dict(d["timings"]),
            settings=SolverSettings.from_dict(d["settings"]), nq=int(nq), nv=int(nv),
            rows_used=tuple(int(r) for r in target.get("rows_used", range(int(nv)))),
            target_source=str(target.get("source", "")),
            payload_placement=None if payload is None else np.array(payload["placement"]),
            payload_body=None if payload is None else int(payload["parent_body"]), n_samples=d["n_samples"],
            cad_masses=tuple(float(m) for m in d.get("cad_masses", ())),
            mass_limits={k: tuple(v) for k, v in d.get("mass_limits", {}).items()},
            mass_bounds=None if d.get("masses", {}).get("bounds") is None else tuple(d["masses"]["bounds"]),
            total_mass_limits=None if d.get("total_mass_limits") is None else tuple(d["total_mass_limits"]),
            robot_fingerprint=d.get(FINGERPRINT_KEY), joint_fingerprints=dict(d.get("joint_fingerprints") or {}),
            structural_rank=structure.get("rank"),
            identifiable=None if structure.get("identifiable") is None else tuple(structure["identifiable"]),
            chains=tuple(dict(c) for c in d.get("chains", ())), prior_source=str(d.get("prior_source", "CAD")),
            requested=tuple(d.get("requested", ())),
            cad=robot,
        )

    @classmethod
    def load(cls, path, *, robot: RobotModel | None = None) -> "CalibrationResult":
        """Read a result written by :meth:`save`; ``robot`` (default: the catalogue robot of that name, when
        there is one with the recorded fingerprint) is attached for the Dynamics methods.

        A given ``robot`` must have the kinematic fingerprint the result recorded (:func:`check_fingerprint`);
        results written before fingerprints were saved load with an :class:`UnfingerprintedWarning`.

        Raises
        ------
        ConfigError
            Missing file, not JSON, not a calibration result, or a robot that does not match it (another
            kinematic tree, another name or other bodies).
        """
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"calibration result not found: {path}")
        try:
            d = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ConfigError(f"{path} is not JSON: {err}") from err
        if not isinstance(d, dict):
            raise ConfigError(f"{path} is not a calibration result (a JSON {type(d).__name__}, not an object)")
        recorded = d.get(FINGERPRINT_KEY)
        what = f"calibration {path} (of robot {d.get('robot')!r})"
        if robot is not None:
            if recorded is None:
                warnings.warn(f"{what} records no kinematic fingerprint (written by an older version): robot "
                              f"{robot.name!r} is matched by name and bodies only", UnfingerprintedWarning,
                              stacklevel=2)
            check_fingerprint(robot, {FINGERPRINT_KEY: recorded}, what)
        elif d.get("robot") in RobotModel.available():
            catalogue = RobotModel.from_name(d["robot"])
            if (tuple(d.get("layout", {}).get("body_names", ())) == catalogue.body_names
                    and recorded in (None, catalogue.fingerprint())):
                robot = catalogue
        try:
            return cls.from_dict(d, robot=robot)
        except ConfigError as err:
            raise ConfigError(f"{path}: {err}") from err
        except (KeyError, TypeError, ValueError) as err:
            raise ConfigError(f"{path} is not a valid calibration result: {type(err).__name__}: {err}") from err


def _certificate_from_dict(cert: dict) -> Certificate:
    return Certificate(
        min_eigenvalues=cert["min_eigenvalues"], constraint_residuals=cert["constraint_residuals"],
        status=cert["status"], iterations=cert["iterations"], qp_iterations=cert["qp_iterations"],
        objective=cert["objective"], method=cert["method"], feasibility_tolerance=cert["feasibility_tolerance"],
        converged=cert.get("converged", True),
        refined=cert.get("refined", True),
    )


def _consistency_from_dict(d: dict) -> ConsistencyReport:
    return ConsistencyReport(tuple(
        BodyCheck(b["body"], float(b["min_eigenvalue"]), dict(b["violations"]), bool(b["has_box"])) for b in d["bodies"]
    ))


def _at_bound(value: float, lo, hi) -> str | None:
    """"lower" / "upper" when ``value`` sits at that bound (relative tolerance ``_AT_BOUND_RTOL``)."""
    for side, b in (("lower", lo), ("upper", hi)):
        if b is not None and abs(value - b) <= _AT_BOUND_RTOL * max(abs(b), 1e-6):
            return side
    return None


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


def _centre(prior_pi: np.ndarray, constraints, box: Box | None, mass_range=(0.0, None)) -> np.ndarray:
    """A strictly consistent starting point for a block: the prior if it is strictly feasible, else a solid box
    (or ball) of the prior's mass moved strictly inside ``mass_range`` (kg; upper None: unbounded)."""
    j = pseudo_inertia(prior_pi)
    w = np.linalg.eigvalsh(j)
    scale = max(np.abs(w).max(), 1e-12)
    strictly = w.min() > 1e-8 * scale and all(c.coefficients @ prior_pi - c.bound < -1e-10 * scale for c in constraints)
    if strictly:
        return prior_pi.copy()
    mass = float(prior_pi[0]) if prior_pi[0] > 1e-6 else 0.1
    lo, hi = mass_range
    if hi is not None:
        inset = 0.01 * (hi - lo)
        mass = min(max(mass, lo + inset), hi - inset)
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
    total_mass_tolerance: float = 0.0,
    mass_bounds: tuple[float, float] | None = DEFAULT_MASS_BOUNDS,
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
        Its generalised-force target (:func:`hybrid_felan.data.generalized_force_target`: ``Sᵀτ + push +
        Σ J_cᵀ f_c``) is fitted on the rows where it is known: every row with contact forces or on a fixed
        base; on a floating base without contact forces only the rows no contact reaches (the result says
        which, ``rows_used`` and ``target_source``).
    free : FreeSpec
        Friction / offsets are identified for the joints whose rows are used.
    prior : CalibrationResult, (n_bodies, 10) or (layout.size,), optional
        Values of the frozen parameters and the ridge target (default CAD, no friction / offsets).
    weights : (nv,) array, "auto" or None
        Row weights; "auto" re-weights by the per-row residual RMS of a first unconstrained fit.
    boxes : "collision", dict body -> Box, or None
        Where each body's mass may lie: the URDF collision geometry (coal), given boxes, or nowhere.
    payload_box : Box, optional
        Where the payload's mass may lie, in its frame (default ``DEFAULT_PAYLOAD_BOX``).
    box_margin : float, m
        Collision boxes grown by this.
    total_mass : float, optional, kg
        Known total mass (bodies plus payload, e.g. from a datasheet or a weighing).
    total_mass_tolerance : float
        Relative tolerance of ``total_mass``: 0 makes it an equality, ``t`` the bounds ``M·(1 ± t)``.
    mass_bounds : (lo, hi) or None
        Each freed body's mass within ``[lo, hi]`` times its CAD mass (``robot``'s, also with a ``prior``);
        bodies with no CAD mass only get ``mass_min``; the payload is not bounded. Default
        ``DEFAULT_MASS_BOUNDS``; None: only ``mass_min``. A body that ends at a bound is flagged in
        :meth:`CalibrationResult.mass_table` (the data do not pin it).
    mass_min : float, kg
    settings : SolverSettings
    rtol, ntol : identifiability tolerances (see ``identifiability.analyse``).

    Raises
    ------
    DatasetError
        Data of another robot, too few samples, non-finite values, or free bodies that no known row touches.
    ConfigError
        Bad free spec, prior, weights, mass bounds or total-mass tolerance.
    IdentificationError
        Infeasible constraints (mass bounds that cannot meet the total mass are reported before any QP) or a
        proxsuite failure.
    """
    settings = settings or SolverSettings()
    mass_bounds = _check_mass_bounds(mass_bounds)
    if not (np.isfinite(total_mass_tolerance) and 0.0 <= total_mass_tolerance < 1.0):
        raise ConfigError(f"total_mass_tolerance must be in [0, 1), got {total_mass_tolerance!r}")
    if total_mass is not None and not (np.isfinite(total_mass) and total_mass > 0):
        raise ConfigError(f"total_mass must be a positive mass in kg, got {total_mass!r}")
    clock = _Clock()
    data.check_robot(robot)
    layout = ParameterLayout(robot.name, robot.body_names, robot.joint_names, free.payload)
    theta_prior = _prior_theta(robot, layout, prior)
    clock.lap("setup")
    boxes = _resolve_boxes(robot, boxes, box_margin)
    clock.lap("boxes")
    reg = _stack(robot, data, free, theta_prior, weights, settings)
    clock.lap("regressor")
    R = np.linalg.qr(reg.A, mode="r")  # one QR gives AᵀA, the rank and the null space
    clock.lap("qr")
    position = {int(c): k for k, c in enumerate(reg.free)}
    cad_masses = np.asarray(robot.inertial_parameters(), dtype=float)[:, 0]
    limits = _mass_limits(layout, free, cad_masses, mass_bounds, mass_min)
    blocks, payload_body, placement = _blocks(robot, layout, free, theta_prior, position, boxes, payload_box, mass_min,
                                              limits)
    total_limits = None
    if total_mass is not None:
        total_limits = (float(total_mass) * (1.0 - total_mass_tolerance), float(total_mass) * (1.0 + total_mass_tolerance))
        _check_total_feasible(layout, free, theta_prior, limits, total_limits, mass_min)
    equalities, inequalities = _total_mass_rows(layout, free, theta_prior, position, total_limits)
    problem = ConsistentLeastSquares(
        R.T @ R, reg.A.T @ reg.b, float(reg.b @ reg.b), theta_prior[reg.free], blocks,
        nonnegative=[position[c] for c in range(layout.coulomb.start, layout.viscous.stop) if c in position],
        equalities=equalities, inequalities=inequalities, settings=settings,
    )
    x, certificate = problem.solve()
    clock.lap("solve")
    ident = analyse(R, reg.names, rss=problem.data_residual(x), n_rows=reg.A.shape[0], rtol=rtol, ntol=ntol)
    ident = ident.with_flags(_flags(ident, robot, layout, free, position))
    structure = _structural(robot, layout, free, reg, position, rtol, ntol)
    clock.lap("identifiability")
    theta = theta_prior.copy()
    theta[reg.free] = x
    return CalibrationResult(
        robot=robot.name, layout=layout, free=free, theta=theta, prior=theta_prior, free_indices=reg.free,
        certificate=certificate, identifiability=ident.report(),
        base_parameters=dict(zip(ident.base.names, ident.base(x).tolist())),
        prior_base_parameters=dict(zip(ident.base.names, ident.base(theta_prior[reg.free]).tolist())),
        cad_consistency=_check_prior(robot, layout, theta_prior, boxes), boxes=boxes,
        fit_rmse=reg.residual_rms(x), timings=clock.laps(), settings=settings, nq=robot.nq, nv=robot.nv,
        rows_used=tuple(int(r) for r in reg.rows), target_source=reg.source,
        payload_placement=placement, payload_body=payload_body, n_samples=len(data),
        cad_masses=tuple(float(m) for m in cad_masses), mass_limits=limits, mass_bounds=mass_bounds,
        total_mass_limits=total_limits, robot_fingerprint=robot.fingerprint(),
        joint_fingerprints=joint_fingerprints(robot), structural_rank=structure.base.rank,
        identifiable=tuple(f.name for f in structure.flags if f.identified),
        chains=_chain_table(robot, layout, free, theta, theta_prior, ident.flags), cad=robot,
    )


def joint_fingerprints(robot: RobotModel) -> dict[str, str]:
    """:meth:`RobotModel.joint_fingerprints`: per joint a hash of its place in the kinematic tree."""
    return robot.joint_fingerprints()


def requested_quantities(robot: RobotModel, tokens, *, payload_frame: str | None = None) -> tuple[str, ...]:
    """The quantities a ``--free`` request asks the data for, by flag name (:meth:`CalibrationResult.flag`).

    Every request asks for the base parameters (``"base_parameters"``: at least :data:`MIN_BASE_FRACTION`
    of those the used rows can determine; all of them would refuse real data for one weak direction, and on
    most robots some single masses are never identifiable, so ``all`` asks for nothing more). Besides:
    ``payload``: its mass, CoM and inertia; ``chain:NAMES``: each chain's mass and first moment (not its
    bodies one by one: a chain's mass split is often not identifiable, its sum is); ``bodies:NAMES``: each
    body's mass, CoM and inertia, and the sums over the freed bodies of its chain; ``friction``: every joint's
    Coulomb and viscous friction and offset. :meth:`CalibrationResult.identification_gaps` asks the data only
    for what the used rows could determine at all.

    Raises
    ------
    ConfigError
        An unknown token, chain or body (:func:`parse_free`'s message).
    """
    tokens = [tokens] if isinstance(tokens, str) else list(tokens)
    out: list[str] = []
    for token in tokens:
        kind, _, rest = token.partition(":")
        if kind == "payload":
            out += ["payload.mass", "payload.com", "payload.inertia"]
        elif kind == "chain":
            parse_free(robot, token)  # checks the names
            out += [f"chain:{n}.{q}" for n in rest.split(",") if n for q in ("mass", "first_moment")]
        elif kind == "bodies":
            bodies = parse_free(robot, token, payload_frame=payload_frame).bodies
            out += [f"{b}.{q}" for b in bodies for q in ("mass", "com", "inertia")]
            chains = dict.fromkeys(robot.chain_of_joint(b).name for b in bodies)
            out += [f"chain:{c}.{q}" for c in chains for q in ("mass", "first_moment")]
        elif kind == "friction":
            out += [f"{k}.{j}" for k in ("coulomb", "viscous", "offset") for j in robot.joint_names]
        elif kind != "all":
            parse_free(robot, token)  # raises the unknown-token error
    return tuple(dict.fromkeys(["base_parameters", *out]))


def _structural(robot: RobotModel, layout: ParameterLayout, free: FreeSpec, reg: StackedRegressor, position: dict,
                rtol: float, ntol: float) -> Identifiability:
    """Identifiability of the same free columns on the same rows at random states (seeded): what any excitation
    of these rows could determine, the reference of what the data did."""
    rng = np.random.default_rng(_STRUCTURAL_SEED)
    n = max(20, int(np.ceil(4 * reg.free.size / max(reg.rows.size, 1))))
    q = robot.random_configurations(n, rng)
    v, a = rng.standard_normal((2, n, robot.nv))
    attach = payload_attachment(robot, free.payload) if free.payload else None
    y = full_regressor(robot, layout, q, v, a, attach)[:, reg.rows][:, :, reg.free]
    A = (y * reg.weights[reg.rows][None, :, None]).reshape(-1, reg.free.size)
    ident = analyse(A, reg.names, rtol=rtol, ntol=ntol)
    return ident.with_flags(_flags(ident, robot, layout, free, position))


def _chain_table(robot: RobotModel, layout: ParameterLayout, free: FreeSpec, theta, theta_prior, flags) -> tuple:
    """The :meth:`CalibrationResult.chain_table` entries (chains holding a freed body)."""
    by_name = {f.name: f for f in flags}
    cad = robot.inertial_parameters()[:, 0]
    masses = theta[layout.inertial].reshape(-1, N_INERTIAL)[:, 0]
    prior = theta_prior[layout.inertial].reshape(-1, N_INERTIAL)[:, 0]
    out = []
    for chain in robot.all_chains:
        names = [robot.body_names[b] for b in chain.body_indices]
        freed = [b for b in names if b in free.bodies]
        if not freed:
            continue
        flag = by_name.get(f"chain:{chain.name}.mass")
        moment = by_name.get(f"chain:{chain.name}.first_moment")
        idx = list(chain.body_indices)
        out.append({
            "chain": chain.name, "bodies": names, "freed": freed, "mass": float(masses[idx].sum()),
            "cad_mass": float(cad[idx].sum()), "prior_mass": float(prior[idx].sum()),
            "mass_identified": bool(flag is not None and flag.identified),
            "mass_std": None if flag is None or not flag.identified or flag.std is None or not np.isfinite(flag.std)
            else float(flag.std),
            "first_moment_identified": bool(moment is not None and moment.identified),
            "not_separately_identified": [b for b in freed if not by_name[f"{b}.mass"].identified],
        })
    return tuple(out)


class _Clock:
    """Wall-clock laps of the identification steps (s)."""

    def __init__(self):
        self._start = self._last = time.perf_counter()
        self._laps: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self._laps[name] = now - self._last
        self._last = now

    def laps(self) -> dict[str, float]:
        return {**self._laps, "total": time.perf_counter() - self._start}


def _resolve_boxes(robot: RobotModel, boxes, margin: float) -> dict:
    """Body -> Box: the collision geometry's (``"collision"``), the given ones, or none."""
    if isinstance(boxes, str):
        if boxes != "collision":
            raise ConfigError(f"boxes must be 'collision', a dict or None, got {boxes!r}")
        boxes = collision_boxes(robot, margin=margin)
    boxes = dict(boxes or {})
    unknown = set(boxes) - set(robot.body_names)
    if unknown:
        raise ConfigError(f"boxes for unknown bodies {sorted(unknown)}")
    return boxes


def _stack(robot: RobotModel, data, free: FreeSpec, theta_prior: np.ndarray, weights, settings) -> StackedRegressor:
    """The weighted regressor; with ``weights="auto"`` re-stacked with 1 / (residual RMS) of a first fit."""
    if isinstance(weights, str):
        if weights != "auto":
            raise ConfigError(f"weights must be an array, 'auto' or None, got {weights!r}")
        first = build_regressor(robot, data, free, theta_prior)
        return build_regressor(robot, data, free, theta_prior, weights=_auto_weights(first, settings))
    return build_regressor(robot, data, free, theta_prior, weights=weights)


def _auto_weights(reg: StackedRegressor, settings) -> np.ndarray:
    """(nv,) 1 / residual RMS per stacked row of a ridge least-squares fit (0 on rows not stacked)."""
    ata = reg.A.T @ reg.A
    ridge = settings.regularization * np.maximum(np.diag(ata), 1e-12 * max(np.diag(ata).mean(), 1e-300))
    x = np.linalg.solve(ata + np.diag(ridge), reg.A.T @ reg.b)
    rms = reg.residual_rms(x)[reg.rows]
    floor = 1e-6 * max(rms.max(), 1e-12)
    out = np.zeros(reg.nv)
    out[reg.rows] = 1.0 / np.maximum(rms, floor)
    return out


def _check_mass_bounds(mass_bounds):
    """``(lo, hi)`` as floats, or None; ConfigError naming the bad pair."""
    if mass_bounds is None:
        return None
    try:
        lo, hi = (float(v) for v in mass_bounds)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"mass_bounds must be two fractions of the CAD mass (lo, hi), got {mass_bounds!r}") from err
    if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 <= lo < hi):
        raise ConfigError(f"mass_bounds must satisfy 0 <= lo < hi (fractions of the CAD mass), got ({lo:g}, {hi:g})")
    return (lo, hi)


def _mass_limits(layout, free, cad_masses, mass_bounds, mass_min) -> dict:
    """Freed body -> (lower, upper) mass in kg: ``mass_bounds`` times the CAD mass, never below ``mass_min``;
    (mass_min, None) for a body without CAD mass or without bounds."""
    out = {}
    for body in free.bodies:
        m = float(cad_masses[layout.body_names.index(body)])
        if mass_bounds is None or m <= 0:
            out[body] = (float(mass_min), None)
        else:
            out[body] = (max(float(mass_min), mass_bounds[0] * m), mass_bounds[1] * m)
    return out


def _check_total_feasible(layout, free, theta_prior, limits, total_limits, mass_min) -> None:
    """IdentificationError when the freed bodies' mass bounds cannot reach the known total mass."""
    frozen = sum(theta_prior[N_INERTIAL * k] for k, b in enumerate(layout.body_names) if b not in free.bodies)
    lowest = frozen + sum(lo for lo, _ in limits.values()) + (mass_min if free.payload else 0.0)
    unbounded = free.payload or any(hi is None for _, hi in limits.values())
    highest = np.inf if unbounded else frozen + sum(hi for _, hi in limits.values())
    t_lo, t_hi = total_limits
    if lowest > t_hi or highest < t_lo:
        raise IdentificationError(
            f"infeasible mass bounds: the bodies' masses can only total {lowest:.4g}..{highest:.4g} kg "
            f"(frozen {frozen:.4g} kg plus the freed bodies' bounds), the known total mass asks for "
            f"{t_lo:.4g}..{t_hi:.4g} kg: widen the mass bounds or the total-mass tolerance"
        )


def _blocks(robot, layout, free, theta_prior, position, boxes, payload_box, mass_min, limits):
    """The PSD blocks (freed bodies, payload) with their linear constraints and strictly consistent centres;
    also the payload's parent body row and (4, 4) placement (None without a payload)."""
    blocks = []
    for body in free.bodies:
        s = layout.body_slice(body)
        box = boxes.get(body)
        lo, hi = limits[body]
        cons = tuple(body_constraints(body, box, mass_min=lo, mass_max=hi))
        ind = np.array([position[c] for c in range(s.start, s.stop)])
        blocks.append(Block(body, ind, cons, _centre(theta_prior[s], cons, box, (lo, hi))))
    if not free.payload:
        return blocks, None, None
    payload_body, se3 = payload_attachment(robot, free.payload)
    s = layout.payload
    box = payload_box or DEFAULT_PAYLOAD_BOX
    cons = tuple(body_constraints("payload", box, mass_min=mass_min))
    ind = np.array([position[c] for c in range(s.start, s.stop)])
    blocks.append(Block("payload", ind, cons, _centre(theta_prior[s], cons, box)))
    return blocks, payload_body, se3.homogeneous


def _total_mass_rows(layout, free, theta_prior, position, total_limits) -> tuple[list, list]:
    """Equalities ``[(coefficients (n_free,), value)]`` and inequalities (LinearConstraint) of a known total
    mass (bodies plus payload) within ``total_limits`` (kg): one equality when both limits agree."""
    if total_limits is None:
        return [], []
    coeff = np.zeros(len(position))
    const = 0.0
    for c in _mass_columns(layout, free):
        if c in position:
            coeff[position[c]] = 1.0
        else:
            const += theta_prior[c]
    if not coeff.any():
        raise ConfigError("total_mass given but no mass is free")
    lo, hi = total_limits
    if lo == hi:
        return [(coeff, lo - const)], []
    return [], [LinearConstraint(f"total_mass<={hi:g}", coeff, hi - const),
                LinearConstraint(f"total_mass>={lo:g}", -coeff, const - lo)]


def _mass_columns(layout: ParameterLayout, free: FreeSpec) -> list[int]:
    return [N_INERTIAL * k for k in range(layout.n_bodies)] + ([layout.payload.start] if free.payload else [])


def _check_prior(robot: RobotModel, layout: ParameterLayout, theta_prior: np.ndarray, boxes: dict) -> ConsistencyReport:
    """The prior's (CAD's) bodies against J ⪰ 0 and their boxes; warns when one is not consistent."""
    report = check_parameters(robot.body_names, theta_prior[layout.inertial], boxes, mass_min=0.0)
    if not report.consistent:
        warnings.warn(f"{robot.name}: prior (CAD) inertial parameters not physically consistent with their "
                      f"geometry: {report.summary()}", InconsistentPriorWarning, stacklevel=3)
    return report


def _body_placements(robot: RobotModel) -> list[pin.SE3]:
    """Pose of each body's joint frame in the base frame (world on a fixed base) at the neutral configuration."""
    data = robot.new_data()
    pin.forwardKinematics(robot.model, data, robot.neutral())
    return [pin.SE3(data.oMi[k + 1]) for k in range(robot.n_bodies)]


def _flags(ident: Identifiability, robot: RobotModel, layout: ParameterLayout, free: FreeSpec, position: dict):
    """Identifiability flags of every reported quantity that depends on a free column (chain first moments at
    the neutral configuration, base frame)."""
    n = len(position)

    def functional(cols, weights=None):
        c = np.zeros(n)
        any_free = False
        for k, col in enumerate(cols):
            if col in position:
                c[position[col]] = 1.0 if weights is None else weights[k]
                any_free = True
        return c if any_free else None

    def inertial_flags(label: str, start: int):
        return [flag_quantity(ident, f"{label}.mass", [functional([start])]),
                flag_quantity(ident, f"{label}.com", [functional([start + i]) for i in range(4)]),
                flag_quantity(ident, f"{label}.inertia", [functional([start + i]) for i in range(N_INERTIAL)])]

    flags = []
    for body in free.bodies:
        flags += inertial_flags(body, layout.body_slice(body).start)
    placements = _body_placements(robot)
    for chain in robot.all_chains:
        c = functional([N_INERTIAL * b for b in chain.body_indices])
        if c is None:
            continue
        flags.append(flag_quantity(ident, f"chain:{chain.name}.mass", [c]))
        # h = Σ_b (m_b t_b + R_b (m c)_b) at the neutral configuration, in the base frame: linear in π
        cols = [N_INERTIAL * b + k for b in chain.body_indices for k in range(4)]  # m, mcx, mcy, mcz
        moment = []
        for i in range(3):
            w = np.concatenate([np.r_[placements[b].translation[i], placements[b].rotation[i]]
                                for b in chain.body_indices])
            moment.append(functional(cols, w))
        flags.append(flag_quantity(ident, f"chain:{chain.name}.first_moment", [m for m in moment if m is not None]))
    c = functional(_mass_columns(layout, free))
    if c is not None:
        flags.append(flag_quantity(ident, "total_mass", [c]))
    if free.payload:
        flags += inertial_flags("payload", layout.payload.start)
    for kind in ("coulomb", "viscous", "offset"):
        sl = getattr(layout, kind)
        for k, joint in enumerate(layout.joint_names):
            c = functional([sl.start + k])
            if c is not None:
                flags.append(flag_quantity(ident, f"{kind}.{joint}", [c]))
    return flags
