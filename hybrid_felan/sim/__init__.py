"""Simulators that make data sets with independent ground truth (deterministic for a seed).

- ``true_robot``: the simulated robot (CAD perturbed, payload, armature, friction) and its spec.
- ``excitation``: fixed-base sum-of-sinusoids excitation, the second seed's protocol (eq. 12).
- ``free_floating``: floating base, no contact, integrated with ABA.
- ``contact``: floating base on a floor in MuJoCo (needs the ``sim`` extra; imported lazily).

Every data set carries the truth decomposition as extras ``inertial``, ``coriolis``, ``gravity``,
``friction`` (N, nv) where the simulator knows it (see :data:`TRUTH_KEYS`).
"""

from .excitation import ExcitationConfig, MultisineTrajectory, decomposition_truth, draw_multisine, simulate_excitation
from .free_floating import FreeFloatingConfig, simulate_free_floating
from .scenarios import SCENARIOS, Scenario, get_scenario, scenario_names
from .true_robot import (
    Payload, PerturbationBounds, TrueRobot, TrueRobotSpec, add_payload, as_true_robot, make_true_robot,
    true_robot_from_dataset,
)

TRUTH_KEYS = ("inertial", "coriolis", "gravity", "friction")
"""Extras holding the true decomposition of the generalised forces, each (N, nv)."""

__all__ = [
    "ExcitationConfig", "MultisineTrajectory", "decomposition_truth", "draw_multisine", "simulate_excitation",
    "FreeFloatingConfig", "simulate_free_floating", "SCENARIOS", "Scenario", "get_scenario", "scenario_names",
    "TRUTH_KEYS", "Payload", "PerturbationBounds", "TrueRobot", "TrueRobotSpec", "add_payload", "as_true_robot",
    "make_true_robot", "true_robot_from_dataset",
]
