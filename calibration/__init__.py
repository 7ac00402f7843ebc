"""Physically consistent inertial identification (proxsuite), payload / arm calibration, calibrated URDFs.

Typical use::

    from hybrid_felan.calibration import parse_free, identify, write_calibrated_urdf
    free = parse_free(robot, "payload", payload_frame="panda_link8")
    result = identify(robot, data, free)            # CalibrationResult: certificate, identifiability, Dynamics
    write_calibrated_urdf(result, robot, "out/panda_calibrated.urdf")
"""

from .constraints import Box, ConsistencyReport, LinearConstraint, body_constraints, check_parameters, collision_boxes
from .excitation_design import (
    ExcitationLimits, FourierTrajectory, design_excitation, regressor_condition, sample_dataset, trajectory_states,
)
from .identifiability import (
    BaseParameters, Identifiability, IdentifiabilityReport, QuantityFlag, analyse, flag_quantity,
)
from .identification import (
    DEFAULT_PAYLOAD_BOX, MIN_BASE_FRACTION, CalibrationResult, InconsistentPriorWarning, UnfingerprintedWarning, identify,
    joint_fingerprints, requested_quantities,
)
from .jobs import calibrate_arm_on_quadruped, calibrate_payload, shared_bodies, transfer_bodies
from .regressor import (
    FreeSpec, ParameterLayout, StackedRegressor, build_regressor, full_regressor, link_bodies, parse_free,
    payload_map, predict_torque,
)
from .report import Comparison, compare, load_learned_model, load_truth
from .solver import PSD_METHODS, Certificate, ConsistentLeastSquares, IdentificationError, SolverSettings
from .urdf_io import read_link_inertials, write_calibrated_urdf

__all__ = [
    "Box", "ConsistencyReport", "LinearConstraint", "body_constraints", "check_parameters", "collision_boxes",
    "ExcitationLimits", "FourierTrajectory", "design_excitation", "regressor_condition", "sample_dataset",
    "trajectory_states", "BaseParameters", "Identifiability", "IdentifiabilityReport", "QuantityFlag", "analyse",
    "flag_quantity",
    "DEFAULT_PAYLOAD_BOX", "CalibrationResult", "InconsistentPriorWarning", "identify", "calibrate_arm_on_quadruped",
    "calibrate_payload", "transfer_bodies", "shared_bodies", "MIN_BASE_FRACTION", "UnfingerprintedWarning",
    "joint_fingerprints", "requested_quantities", "link_bodies",
    "FreeSpec", "ParameterLayout", "StackedRegressor", "build_regressor", "full_regressor", "parse_free", "payload_map",
    "predict_torque", "Comparison", "compare", "load_learned_model", "load_truth", "PSD_METHODS",
    "Certificate", "ConsistentLeastSquares", "IdentificationError", "SolverSettings", "read_link_inertials",
    "write_calibrated_urdf",
]
