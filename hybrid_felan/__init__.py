"""hybrid_felan: trustworthy robot dynamics models.

A nominal Pinocchio model as the prior, modular Floating-Base Deep Lagrangian Networks for what the CAD model
gets wrong, physically consistent identification, and online contact estimation.
"""

from .errors import (
    ConfigError, DatasetError, HybridFelanError, NotFittedError, RobotModelError, SimulationError,
)
from .robots import Chain, Payload, PerturbationBounds, RobotModel, TrueRobot, make_true_robot

__version__ = "0.1.0"

__all__ = [
    "ConfigError", "DatasetError", "HybridFelanError", "NotFittedError", "RobotModelError", "SimulationError",
    "Chain", "Payload", "PerturbationBounds", "RobotModel", "TrueRobot", "make_true_robot", "__version__",
]
