"""The training loop: determinism, resume, early stopping, checkpoints, config validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hybrid_felan.errors import ConfigError, DatasetError
from hybrid_felan.models.training import (
    TrainingConfig,
    dataset_tensors,
    parameter_count,
    split_tensors_by_trajectory,
    train,
)


class Quadratic(torch.nn.Module):
    """Stand-in model: a small MLP regressing y from x (dropout exercises the global RNG state)."""

    def __init__(self, seed: int = 0, dropout: float = 0.1):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.l1 = torch.nn.Linear(2, 16)
        self.l2 = torch.nn.Linear(16, 1)
        self.drop = torch.nn.Dropout(dropout)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.5)
        self.double()

    def forward(self, x):
        return self.l2(self.drop(torch.tanh(self.l1(x))))


def mse_loss(module, batch):
    err = module(batch["x"]).squeeze(-1) - batch["y"]
    loss = (err ** 2).mean()
    return loss, {"mse": float(loss.detach()), "max_abs": float(err.detach().abs().max())}


def make_data(n=600, n_traj=6, seed=1):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, 2))
    y = x[:, 0] ** 2 - 0.5 * x[:, 1] + 0.01 * rng.standard_normal(n)
    return {"x": torch.tensor(x), "y": torch.tensor(y),
            "trajectory": torch.tensor(np.repeat(np.arange(n_traj), n // n_traj))}


def weights(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def same(a, b):
    return all(torch.equal(a[k], b[k]) for k in a)


def test_same_seed_same_weights_and_losses():
    data = make_data()
    cfg = TrainingConfig(epochs=4, batch_size=64, lr=1e-2, seed=3)
    m1, m2 = Quadratic(), Quadratic()
    h1 = train(m1, mse_loss, data, None, cfg)
    h2 = train(m2, mse_loss, data, None, cfg)
    assert same(weights(m1), weights(m2))
    assert h1.train_loss == h2.train_loss
    m3 = Quadratic()
    train(m3, mse_loss, data, None, TrainingConfig(epochs=4, batch_size=64, lr=1e-2, seed=4))
    assert not same(weights(m1), weights(m3))


def test_training_lowers_the_loss_and_reports_history():
    data = make_data()
    val = make_data(n=120, seed=2)
    m = Quadratic(dropout=0.0)
    before = float(mse_loss(m, val)[0].detach())
    h = train(m, mse_loss, data, val, TrainingConfig(epochs=30, batch_size=64, lr=1e-2, seed=0))
    after = float(mse_loss(m, val)[0].detach())
    assert after < 0.2 * before
    assert len(h.train_loss) == len(h.val_loss) == len(h.logs) == len(h.lr) == h.epochs_run == 30
    assert h.stopped_reason == "epochs"
    assert h.best_epoch == int(np.argmin(h.val_loss))
    # the module holds the best-validation weights: its validation loss is the best one recorded
    assert math.isclose(after, h.best_val_loss, rel_tol=1e-12)
    assert set(h.logs[0]) == {"mse", "max_abs", "val/mse", "val/max_abs"}
    assert h.wall_time > 0


def test_resume_is_bit_exact(tmp_path):
    """3 epochs, checkpoint, a fresh process-like restart, 3 more == 6 epochs straight."""
    data = make_data()
    common = dict(batch_size=50, lr=5e-3, seed=7, val_fraction=0.34, lr_schedule="step", lr_step=2,
                  lr_gamma=0.5, grad_clip=1.0, weight_decay=1e-4)
    straight = Quadratic()
    h_straight = train(straight, mse_loss, data, None, TrainingConfig(epochs=6, **common))

    ckpt = tmp_path / "run" / "ckpt.pt"
    first = Quadratic()
    h_first = train(first, mse_loss, data, None,
                    TrainingConfig(epochs=3, checkpoint_path=str(ckpt), checkpoint_every=1, **common))
    assert ckpt.exists() and not (ckpt.parent / "ckpt.pt.tmp").exists()
    torch.manual_seed(12345)  # disturb the global RNG: the checkpoint must restore it
    second = Quadratic(seed=99)  # different initial weights: the checkpoint must override them
    h = train(second, mse_loss, data, None,
              TrainingConfig(epochs=6, checkpoint_path=str(ckpt), resume=True, **common))
    assert h.resumed_from_epoch == 3
    assert same(weights(second), weights(straight))
    assert h.train_loss == h_straight.train_loss and h.val_loss == h_straight.val_loss
    assert h.train_loss[:3] == h_first.train_loss
    assert h.lr == (5e-3, 5e-3, 2.5e-3, 2.5e-3, 1.25e-3, 1.25e-3)


def test_resume_rejects_changed_settings(tmp_path):
    data = make_data()
    ckpt = str(tmp_path / "c.pt")
    train(Quadratic(), mse_loss, data, None, TrainingConfig(epochs=1, checkpoint_path=ckpt, lr=1e-3))
    with pytest.raises(ConfigError, match="lr"):
        train(Quadratic(), mse_loss, data, None,
              TrainingConfig(epochs=2, checkpoint_path=ckpt, resume=True, lr=2e-3))


def test_early_stopping_restores_best_weights():
    data = make_data()
    val = make_data(n=120, seed=2)
    m = Quadratic(dropout=0.0)
    # a learning rate far too high: the validation loss stops improving quickly
    h = train(m, mse_loss, data, val, TrainingConfig(epochs=200, batch_size=600, lr=2.0, patience=3, seed=0))
    assert h.stopped_reason == "patience"
    assert h.epochs_run == h.best_epoch + 1 + 3
    assert math.isclose(float(mse_loss(m, val)[0].detach()), min(h.val_loss), rel_tol=1e-12)


def test_max_seconds_stops():
    data = make_data()
    h = train(Quadratic(), mse_loss, data, None, TrainingConfig(epochs=10_000, batch_size=8, max_seconds=0.2))
    assert h.stopped_reason == "max_seconds" and h.epochs_run < 10_000


def test_validation_split_is_by_trajectory():
    data = make_data(n_traj=6)
    tr, va = split_tensors_by_trajectory(data, 0.34, seed=0)
    assert set(tr["trajectory"].tolist()).isdisjoint(va["trajectory"].tolist())
    assert len(set(va["trajectory"].tolist())) == 2
    assert tr["x"].shape[0] + va["x"].shape[0] == 600
    with pytest.raises(DatasetError, match="trajectory"):
        train(Quadratic(), mse_loss, {"x": data["x"], "y": data["y"]}, None,
              TrainingConfig(epochs=1, val_fraction=0.2))


def test_float32_dtype():
    data = make_data()
    m = Quadratic()
    train(m, mse_loss, data, None, TrainingConfig(epochs=1, dtype="float32"))
    assert all(p.dtype == torch.float32 for p in m.parameters())


def test_config_rejects_unknown_and_bad_values():
    with pytest.raises(ConfigError, match=r"unknown keys \['epoch'\] in training; valid keys: epochs, batch_size"):
        TrainingConfig.from_dict({"epoch": 3}, where="training")
    with pytest.raises(ConfigError, match="batch_size"):
        TrainingConfig(batch_size=0)
    with pytest.raises(ConfigError, match="lr_schedule"):
        TrainingConfig(lr_schedule="linear")
    with pytest.raises(ConfigError, match="dtype"):
        TrainingConfig(dtype="float16")
    with pytest.raises(ConfigError, match="resume"):
        TrainingConfig(resume=True)
    cfg = TrainingConfig.from_dict({"epochs": 3, "lr": 0.1})  # missing keys take their defaults
    assert cfg == TrainingConfig(epochs=3, lr=0.1)
    assert TrainingConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="unknown keys \\['epoch'\\]"):
        cfg.replace(epoch=2)


def test_ragged_data_raise():
    with pytest.raises(DatasetError, match="different numbers of rows"):
        train(Quadratic(), mse_loss, {"x": torch.zeros(5, 2), "y": torch.zeros(4)}, None, TrainingConfig(epochs=1))


def test_parameter_count_matches_hand_count():
    assert parameter_count(Quadratic()) == 2 * 16 + 16 + 16 + 1


def test_dataset_tensors(tmp_path):
    from hybrid_felan.data import TrajectoryDataset

    n = 5
    ds = TrajectoryDataset(t=np.arange(n, dtype=float), q=np.ones((n, 2)), v=np.zeros((n, 2)), a=np.zeros((n, 2)),
                           tau=np.full((n, 2), 2.0), robot="x", trajectory=np.array([0, 0, 1, 1, 1]),
                           extras={"gravity": np.ones((n, 2))})
    t = dataset_tensors(ds, dtype="float32", extras=("gravity",))
    assert t["q"].dtype == torch.float32 and t["trajectory"].tolist() == [0, 0, 1, 1, 1]
    assert torch.equal(t["tau"], torch.full((n, 2), 2.0))
    with pytest.raises(DatasetError, match="no extra 'nope'"):
        dataset_tensors(ds, extras=("nope",))
