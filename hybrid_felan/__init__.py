"""hybrid_felan: trustworthy robot dynamics models.

A nominal Pinocchio model as the prior, modular Floating-Base Deep Lagrangian Networks for what the CAD model
gets wrong, physically consistent identification, and online contact estimation.
"""

from .errors import (
    ConfigError, DatasetError, HybridFelanError, NotFittedError, RobotModelError, SimulationError,
)
from .robots import Chain, RobotModel

__version__ = "0.1.0"

#: names re-exported lazily from :mod:`hybrid_felan.sim.true_robot` (the simulators' layer)
_TRUE_ROBOT_NAMES = ("Payload", "PerturbationBounds", "TrueRobot", "TrueRobotSpec", "make_true_robot")

__all__ = [
    "ConfigError", "DatasetError", "HybridFelanError", "NotFittedError", "RobotModelError", "SimulationError",
    "Chain", "RobotModel", *_TRUE_ROBOT_NAMES, "__version__",
]


def __getattr__(name: str):
    if name in _TRUE_ROBOT_NAMES:
        from .sim import true_robot

        return getattr(true_robot, name)
    raise AttributeError(f"module 'hybrid_felan' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_TRUE_ROBOT_NAMES))
