"""Simulation scenarios chosen by name: ``"excitation"``, ``"free_floating"``, ``"contact"``.

Each scenario is a config class (a frozen dataclass with ``from_dict`` / ``to_dict``) and a function
``simulate(true_robot, config, *, progress=False) -> TrajectoryDataset``. The contact scenario needs MuJoCo
(the ``sim`` extra) and is imported only when asked for.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from typing import Callable

from ..errors import SimulationError, unknown_name_error

__all__ = ["Scenario", "SCENARIOS", "get_scenario", "scenario_names"]


@dataclass(frozen=True)
class Scenario:
    """One simulator.

    Attributes
    ----------
    name : str
    config_class : type
        Its config dataclass (``from_dict`` rejects unknown keys).
    simulate : callable
        ``simulate(true_robot, config, *, progress=False) -> TrajectoryDataset``.
    floating_base : bool or None
        The base the scenario needs (``None``: any).
    """

    name: str
    config_class: type
    simulate: Callable
    floating_base: bool | None = None


# name -> (module, config class, simulate function, required base, extra dependency)
SCENARIOS: dict[str, tuple[str, str, str, bool | None, str | None]] = {
    "excitation": ("hybrid_felan.sim.excitation", "ExcitationConfig", "simulate_excitation", None, None),
    "free_floating": ("hybrid_felan.sim.free_floating", "FreeFloatingConfig", "simulate_free_floating", True, None),
    "contact": ("hybrid_felan.sim.contact", "ContactSimConfig", "simulate_contact", True, "mujoco"),
}
"""The registry; modules are imported lazily by :func:`get_scenario`."""


def scenario_names() -> tuple[str, ...]:
    return tuple(SCENARIOS)


def get_scenario(name: str) -> Scenario:
    """The scenario registered under ``name``.

    Raises
    ------
    SimulationError
        Unknown name (the message lists the valid ones), or the scenario's optional dependency is missing
        (the message says how to install it).
    """
    if name not in SCENARIOS:
        raise unknown_name_error("scenario", name, SCENARIOS, cls=SimulationError)
    module_name, config_name, function_name, floating, dependency = SCENARIOS[name]
    if dependency is not None and importlib.util.find_spec(dependency) is None:
        raise SimulationError(
            f"scenario {name!r} needs the {dependency!r} package, which is not installed: pip install -e '.[sim]'"
        )
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if dependency is not None and err.name == dependency:
            raise SimulationError(
                f"scenario {name!r} needs the {dependency!r} package, which is not installed: pip install -e '.[sim]'"
            ) from err
        raise SimulationError(f"scenario {name!r} is not available: {err}") from err
    return Scenario(name, getattr(module, config_name), getattr(module, function_name), floating)
