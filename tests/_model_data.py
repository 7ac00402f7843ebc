"""Synthetic data sets for the model tests: random states of a (true) robot and its rigid-body forces."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybrid_felan.data import CONTACT_FREE_KEY, TrajectoryDataset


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
