"""Synthetic data sets for the model tests (random states of a (true) robot and its rigid-body forces) and a stand-in
learned family for the command-line tests."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from hybrid_felan.config import Config
from hybrid_felan.conventions import COULOMB_VELOCITY_SCALE
from hybrid_felan.data import CONTACT_FREE_KEY, TrajectoryDataset
from hybrid_felan.models import InverseDynamicsModel, TorqueDecomposition
from hybrid_felan.models.training import dataset_tensors, train


def random_state_dataset(robot, n: int, rng: np.random.Generator, *, n_traj: int = 4, truth=None,
                         friction=None, v_scale: float = 1.0) -> TrajectoryDataset:
    """``n`` random states of ``robot`` with ``tau = truth.rnea(q, v, a) (+ friction(v))`` on every row.

    The floating-base rows then hold the base wrench that produces the motion (as a push would).
    """
    truth = robot if truth is None else truth
    q = robot.random_configurations(n, rng)
    v = v_scale * rng.standard_normal((n, robot.nv))
    a = rng.standard_normal((n, robot.nv))
    tau = truth.rnea(q, v, a)
    if friction is not None:
        tau[:, robot.actuated_v_slice] += friction(v[:, robot.actuated_v_slice])
    traj = np.repeat(np.arange(n_traj), int(np.ceil(n / n_traj)))[:n]
    t = np.zeros(n)
    for k in range(n_traj):
        idx = traj == k
        t[idx] = 0.01 * np.arange(idx.sum())
    return TrajectoryDataset(t=t, q=q, v=v, a=a, tau=tau, robot=robot.name, trajectory=traj,
                             metadata={CONTACT_FREE_KEY: True})


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Small torch problems run far faster on one thread on a shared machine; restore the setting after."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def cross_chain_mask(robot) -> np.ndarray:
    """(nv, nv) True where row and column belong to two different chains (the blocks that must be zero)."""
    owner = np.full(robot.nv, -1)
    for k, c in enumerate(robot.chains):
        owner[c.v_slice] = k
    return (owner[:, None] >= 0) & (owner[None, :] >= 0) & (owner[:, None] != owner[None, :])


def assert_spd_and_branch_sparse(H: np.ndarray, robot) -> None:
    """A batch of mass matrices (N, nv, nv): symmetric, positive definite, exactly zero between chains."""
    assert np.abs(H - H.transpose(0, 2, 1)).max() < 1e-12
    assert np.linalg.eigvalsh(H).min() > 0
    off = cross_chain_mask(robot)
    assert off.any() and np.count_nonzero(H[:, off]) == 0


# ---------------------------------------------------------------- a stand-in learned family for CLI tests
@dataclass(frozen=True)
class FrictionSettings(Config):
    """Settings of the stand-in family: the initial friction coefficients."""

    init: float = 0.0


class LearnedFriction(InverseDynamicsModel):
    """Stand-in learned family: the robot's rigid-body terms plus per-joint Coulomb + viscous friction fitted
    by :func:`train` (a convex problem with a known answer) — a family written against the contract's hooks."""

    family = "test_friction"
    Settings = FrictionSettings
    weights_file = "weights.pt"

    def _rigid(self, q, v, a):
        r = self.robot
        return r.rnea(q, v, a)

    def _fit(self, data, val_data):
        n = self.robot.n_actuated
        self.params_ = torch.nn.ParameterDict({k: torch.nn.Parameter(torch.full((n,), self.settings.init))
                                               for k in ("coulomb", "viscous")})

        def tensors(ds):
            t = dataset_tensors(ds, dtype=self.training.dtype)
            t["residual"] = torch.as_tensor(ds.tau - self._rigid(ds.q, ds.v, ds.a))
            return t

        def loss_fn(module, batch):
            v = batch["v"]
            pred = module["coulomb"] * torch.tanh(v / COULOMB_VELOCITY_SCALE) + module["viscous"] * v
            loss = ((pred - batch["residual"]) ** 2).mean()
            return loss, {"mse": float(loss.detach())}

        self.history_ = train(self.params_, loss_fn, tensors(data), None if val_data is None else tensors(val_data),
                              self.training)

    def _friction(self, v, robot=None):
        with torch.no_grad():
            c, b = (self.params_[k].double().numpy() for k in ("coulomb", "viscous"))
        return c * np.tanh(v / COULOMB_VELOCITY_SCALE) + b * v

    def _decompose(self, q, v, a, robot=None):
        r = self.robot
        gravity = r.gravity(q)
        coriolis = r.nonlinear_effects(q, v) - gravity
        return TorqueDecomposition(r.rnea(q, v, a) - coriolis - gravity, coriolis, gravity, self._friction(v))

    def _mass_matrix(self, q, robot=None):
        return self.robot.mass_matrix(q)

    def _chain_inertia(self, q, robot=None):
        return self.robot.chain_inertia(q)

    def parameter_count(self) -> int:
        return 2 * self.robot.n_actuated

    def _write_state(self, folder: Path) -> None:
        from hybrid_felan.models.persistence import save_weights

        save_weights(self.params_.state_dict(), folder / self.weights_file)

    def _read_state(self, folder: Path, meta: dict) -> None:
        from hybrid_felan.models.persistence import load_weights

        state = load_weights(folder / self.weights_file)
        self.params_ = torch.nn.ParameterDict({k: torch.nn.Parameter(v) for k, v in state.items()})
