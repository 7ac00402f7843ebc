"""One contract for every inverse-dynamics model (scikit-learn's estimator habit).

* ``Model(robot, settings=None, *, training=None, warm_start=False)``: ``__init__`` only stores. ``robot`` is
  always the first argument: one :class:`~hybrid_felan.robots.RobotModel`, a tuple of them for a family that
  fits several robots at once, or None where a family allows it (DeLaN on a bare ``n_dof``). ``settings`` is
  the family's frozen settings dataclass (``Model.Settings``, a :class:`hybrid_felan.config.Config`);
  ``training`` a :class:`~hybrid_felan.models.training.TrainingConfig` for the families that train.
* ``fit(data, *, val_data=None) -> self`` is final here: it checks the data against the robot(s), calls the
  family's one hook ``_fit(data, val_data)`` and marks the model fitted. Learned state (names ending in
  ``_``) is built in ``_fit`` from scratch unless ``warm_start`` is True and the model was fitted before.
* Once fitted, a single-robot model meets :class:`hybrid_felan.dynamics.Dynamics` (``mass_matrix``,
  ``nonlinear_effects``, ``gravity``, ``friction``, ``inverse_dynamics``, ``chain_inertia``) and answers
  ``decompose`` / ``predict``; a multi-robot model gives each robot's view with ``for_robot(name)``. Every
  method takes one sample or a batch and returns the matching shape.
* Before ``fit`` every prediction raises :class:`~hybrid_felan.errors.NotFittedError`.

* ``save(folder)`` writes the one save format and ``hybrid_felan.models.load(folder)`` reads any family back
  (``persistence``); ``export()`` gives the torch-free NumPy evaluator where the family has one.

Subclasses fill ``_fit``, ``_decompose`` (batched, (N, ·) arrays), ``_mass_matrix``, ``_friction`` and
``_chain_inertia`` (each taking the robot's name as ``robot=`` in a multi-robot family), and the persistence
hooks ``_json_state`` / ``_write_state`` / ``_read_state`` where they keep learned state.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import ClassVar, final

import numpy as np

from ..data.batch import as_batch
from ..data.decomposition import TorqueDecomposition
from ..errors import ConfigError, DatasetError, NotFittedError

__all__ = ["TorqueDecomposition", "InverseDynamicsModel", "as_batch", "RobotView"]


def _unbatch(x: np.ndarray, single: bool) -> np.ndarray:
    return x[0] if single else x


class _DynamicsMixin:
    """The ``Dynamics`` methods of one robot, from batched hooks; ``single-sample in, single-sample out``."""

    def _robot_hooks(self):  # (nq, nv, decompose(q, v, a), mass_matrix(q), friction(v), chain_inertia(q))
        raise NotImplementedError

    def decompose(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> TorqueDecomposition:
        """Inertial, Coriolis / centripetal, gravity and friction generalised forces, (N, nv) or (nv,) each."""
        nq, nv, decompose, *_ = self._robot_hooks()
        single = np.ndim(q) == 1
        qb, vb, ab = as_batch(q, nq, "q"), as_batch(v, nv, "v"), as_batch(a, nv, "a")
        if not (qb.shape[0] == vb.shape[0] == ab.shape[0]):
            raise DatasetError(f"q, v, a have different numbers of samples: {qb.shape[0]}, {vb.shape[0]}, "
                               f"{ab.shape[0]}")
        d = decompose(qb, vb, ab)
        return d.sample(0) if single else d

    def predict(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Predicted generalised forces ``H a + C ν + g + friction`` ((N, nv) or (nv,))."""
        return self.decompose(q, v, a).total

    def inverse_dynamics(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Same as :meth:`predict` (the ``Dynamics`` protocol's name)."""
        return self.predict(q, v, a)

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space inertia ``H(q)``, (N, nv, nv) or (nv, nv)."""
        nq, _, _, mass_matrix, *_ = self._robot_hooks()
        return _unbatch(mass_matrix(as_batch(q, nq, "q")), np.ndim(q) == 1)

    def nonlinear_effects(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``C(q, ν)ν + g(q)`` (friction excluded), (N, nv) or (nv,)."""
        d = self.decompose(q, v, np.zeros_like(np.asarray(v, dtype=float)))
        return d.coriolis + d.gravity

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """``g(q)``, (N, nv) or (nv,)."""
        nq, nv, *_ = self._robot_hooks()
        qb = as_batch(q, nq, "q")
        zero = np.zeros((qb.shape[0], nv))
        return _unbatch(self.decompose(qb, zero, zero).gravity, np.ndim(q) == 1)

    def friction(self, v: np.ndarray) -> np.ndarray:
        """Joint friction as a generalised force (zero on base rows), (N, nv) or (nv,)."""
        _, nv, _, _, friction, _ = self._robot_hooks()
        return _unbatch(friction(as_batch(v, nv, "v")), np.ndim(v) == 1)

    def chain_inertia(self, q: np.ndarray) -> dict:
        """Composite inertia per chain (``"base"`` and the chains; ``"total"`` without chain structure),
        :class:`hybrid_felan.robots.ChainInertia` values in the base frame, arrays (N, ...) for a batch."""
        nq, *_, chain_inertia = self._robot_hooks()
        single = np.ndim(q) == 1
        out = chain_inertia(as_batch(q, nq, "q"))
        if not single:
            return out
        from ..robots import ChainInertia

        return {k: ChainInertia(c.mass[0], c.first_moment[0], c.rotational_inertia[0]) for k, c in out.items()}


class RobotView(_DynamicsMixin):
    """One robot's ``Dynamics`` view of a fitted multi-robot model (``model.for_robot(name)``)."""

    def __init__(self, model: "InverseDynamicsModel", robot):
        self.model = model
        self.robot = robot
        self.nq, self.nv = robot.nq, robot.nv

    def _robot_hooks(self):
        m, name = self.model, self.robot.name
        m._check_fitted()
        return (self.nq, self.nv, lambda q, v, a: m._decompose(q, v, a, robot=name),
                lambda q: m._mass_matrix(q, robot=name), lambda v: m._friction(v, robot=name),
                lambda q: m._chain_inertia(q, robot=name))

    def __repr__(self) -> str:
        return f"RobotView({type(self.model).__name__}, {self.robot.name!r})"


class InverseDynamicsModel(_DynamicsMixin, ABC):
    """Base class of the inverse-dynamics models (nominal, DeLaN, FeLaN, modular FeLaN, hybrid, GP).

    Class attributes
    ----------------
    family : str
        Registered name (``hybrid_felan.models.MODELS``).
    Settings : type
        The family's frozen settings dataclass (a ``Config``).
    multi_robot : bool
        The family fits several robots at once (``robot`` is then a tuple).
    trains : bool
        ``fit`` runs the training loop (the family takes a ``training`` config); False for closed-form fits.
    """

    family: ClassVar[str] = ""
    Settings: ClassVar[type]
    multi_robot: ClassVar[bool] = False
    trains: ClassVar[bool] = True

    def __init__(self, robot, settings=None, *, training=None, warm_start: bool = False):
        if settings is not None and not isinstance(settings, self.Settings):
            raise ConfigError(f"{type(self).__name__} takes a {self.Settings.__name__} as settings, got "
                              f"{type(settings).__name__}")
        self.robot = robot
        self.settings = self.Settings() if settings is None else settings
        self.training = training
        self.warm_start = bool(warm_start)

    # -------------------------------------------------------------------------------------------- robots
    @property
    def robots(self) -> tuple:
        """The robot(s) the model was built for, as a tuple (empty for a robot-free model)."""
        if self.robot is None:
            return ()
        return tuple(self.robot) if isinstance(self.robot, (tuple, list)) else (self.robot,)

    def for_robot(self, name: str | None = None) -> "_DynamicsMixin":
        """The ``Dynamics`` view of one of the model's robots (the model itself for a single-robot model)."""
        if not self.multi_robot:
            if name is not None and self.robots and name != self.robots[0].name:
                raise ConfigError(f"this {type(self).__name__} is of robot {self.robots[0].name!r}, not {name!r}")
            return self
        names = [r.name for r in self.robots]
        if name is None:
            if len(names) == 1:
                name = names[0]
            else:
                raise ConfigError(f"this {type(self).__name__} has robots {names}: name one")
        if name not in names:
            raise ConfigError(f"robot {name!r} is not one of this model's robots {names}")
        return RobotView(self, self.robots[names.index(name)])

    # ---------------------------------------------------------------------------------------------- fit
    @property
    def is_fitted(self) -> bool:
        """True once ``fit`` (or ``hybrid_felan.models.load``) has built the learned state."""
        return getattr(self, "fitted_", False)

    def _check_fitted(self):
        if not self.is_fitted:
            raise NotFittedError(f"{type(self).__name__} is not fitted: call fit(data) first")

    @final
    def fit(self, data, *, val_data=None) -> "InverseDynamicsModel":
        """Fit on a TrajectoryDataset (a DatasetCollection for multi-robot models); return self.

        ``val_data`` (same kind) drives early stopping where the family trains. Learned state is rebuilt from
        scratch unless the model was built with ``warm_start=True`` and is fitted already.
        """
        self._check_data(data)
        if val_data is not None:
            self._check_data(val_data)
        self._fit(data, val_data)
        self.fitted_ = True
        return self

    def _starts_from_scratch(self) -> bool:
        """True when ``_fit`` must build the learned state anew (not a warm start of a fitted model)."""
        return not (self.warm_start and self.is_fitted)

    # ----------------------------------------------------------------------------------- save / export
    def save(self, folder) -> Path:
        """Write the fitted model into ``folder`` in the one save format (see ``persistence``); return it."""
        from .persistence import save

        return save(self, folder)

    def export(self, robot: str | None = None):
        """The torch-free NumPy evaluator of the fitted model (of robot ``robot`` in a multi-robot model)."""
        raise NotImplementedError(f"{type(self).__name__} has no NumPy evaluator")

    def _json_state(self) -> dict:
        """Learned state kept in ``model.json`` (JSON-able); none by default."""
        return {}

    def _write_state(self, folder: Path) -> None:
        """Write learned state files (weights) into ``folder``; none by default."""

    def _read_state(self, folder: Path, meta: dict) -> None:
        """Restore the learned state from ``folder`` and its ``model.json`` content ``meta``; none by default."""

    def _check_data(self, data) -> None:
        """Every data set of ``data`` is of one of the model's robots (shapes and name)."""
        sets = [data[name] for name in data.robots] if hasattr(data, "robots") and hasattr(data, "__getitem__") \
            else [data]
        for d in sets:
            if not self.robots:
                continue
            match = [r for r in self.robots if r.name == d.robot] or list(self.robots[:1])
            d.check_robot(match[0])

    # ----------------------------------------------------------------------------------------- Dynamics
    def _robot_hooks(self):
        if self.multi_robot:
            if len(self.robots) != 1:
                raise ConfigError(f"this {type(self).__name__} has robots {[r.name for r in self.robots]}: "
                                  "use for_robot(name)")
            return self.for_robot()._robot_hooks()
        self._check_fitted()
        nq, nv = self._sizes()
        return nq, nv, self._decompose, self._mass_matrix, self._friction, self._chain_inertia

    @property
    def nq(self) -> int:
        return self._sizes()[0]

    @property
    def nv(self) -> int:
        return self._sizes()[1]

    def _sizes(self) -> tuple[int, int]:
        r = self.robots[0] if self.robots else None
        if r is None:
            raise NotImplementedError(f"{type(self).__name__} defines no robot: override _sizes")
        return r.nq, r.nv

    # ------------------------------------------------------------------------------------------- hooks
    @abstractmethod
    def _fit(self, data, val_data) -> None: ...

    @abstractmethod
    def _decompose(self, q, v, a, robot: str | None = None) -> TorqueDecomposition: ...

    @abstractmethod
    def _mass_matrix(self, q, robot: str | None = None) -> np.ndarray: ...

    @abstractmethod
    def _friction(self, v, robot: str | None = None) -> np.ndarray: ...

    @abstractmethod
    def _chain_inertia(self, q, robot: str | None = None) -> dict: ...
