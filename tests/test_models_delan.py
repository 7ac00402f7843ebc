"""DeLaN: the JVP Lagrangian terms against a full Jacobian, SPD mass matrix, energy terms, training."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.autograd.functional import jacobian

from _model_data import one_torch_thread, random_state_dataset  # noqa: F401 (autouse fixture)
from hybrid_felan.errors import ConfigError, NotFittedError
from hybrid_felan.models import DeLaN, DeLaNSettings
from hybrid_felan.models.delan import DeLaNNetwork
from hybrid_felan.models.training import TrainingConfig
from hybrid_felan.conventions import friction_torque


def test_jvp_terms_equal_full_jacobian_float64(rng):
    net = DeLaNNetwork(7, DeLaNSettings(width=32, depth=2, friction=True, seed=3))
    q, v, a = (torch.as_tensor(rng.standard_normal((4, 7))) for _ in range(3))
    out = net.terms(q, v, a)
    for b in range(4):
        H = lambda x: net.mass_matrix(x[None])[0]  # noqa: E731
        dH = jacobian(H, q[b], vectorize=True, strategy="forward-mode")  # (n, n, n): what DeLaN avoids
        cor = torch.einsum("ijk,k,j->i", dH, v[b], v[b]) - 0.5 * torch.einsum("i,ijk,j->k", v[b], dH, v[b])
        torch.testing.assert_close(out["coriolis"][b].detach(), cor.detach(), atol=1e-10, rtol=0)
        V = lambda x: net.mass_and_potential(x[None])[1][0]  # noqa: E731
        torch.testing.assert_close(out["gravity"][b].detach(), jacobian(V, q[b]).detach(), atol=1e-12, rtol=0)
    # Ê of eq. 9 is q̇ᵀ(τ̂ − friction) exactly
    rigid = out["inertial"] + out["coriolis"] + out["gravity"]
    torch.testing.assert_close(out["energy_rate"], (v * rigid).sum(-1), atol=1e-10, rtol=1e-12)


def test_mass_matrix_spd(rng):
    net = DeLaNNetwork(7, DeLaNSettings(width=64, depth=2, diag_eps=1e-3))
    with torch.no_grad():
        H = net.mass_matrix(torch.as_tensor(rng.uniform(-3, 3, (1000, 7))))
    assert torch.equal(H, H.transpose(1, 2))
    assert torch.linalg.eigvalsh(H).min() >= 1e-3 * (1 - 1e-9)


def test_fit_learns_panda_dynamics_and_repeats(robots, rng):
    robot = robots["panda"]
    coulomb, viscous = np.full(robot.nv, 0.5), np.full(robot.nv, 0.2)
    train = random_state_dataset(robot, 512, rng, friction=lambda v: friction_torque(v, coulomb, viscous))
    cfg = TrainingConfig(epochs=15, batch_size=128, lr=3e-3, seed=5)
    with pytest.raises(NotFittedError):
        DeLaN(robot).predict(train.q, train.v, train.a)
    settings = DeLaNSettings(width=32, depth=2, friction=True, energy_loss=1.0, seed=1)
    a = DeLaN(robot, settings, training=cfg).fit(train)
    b = DeLaN(robot, settings, training=cfg).fit(train)
    for (ka, pa), (kb, pb) in zip(a.module_.state_dict().items(), b.module_.state_dict().items()):
        assert torch.equal(pa, pb), ka
    h = a.history_
    assert h.train_loss[-1] < 0.5 * h.train_loss[0]
    assert "energy" in h.logs[0]
    dec = a.decompose(train.q, train.v, train.a)
    assert dec.total.shape == train.tau.shape
    assert (dec.friction * train.v >= -1e-12).all()  # learned friction dissipates


def test_settings_are_checked(robots):
    with pytest.raises(ConfigError, match="fixed-base"):
        DeLaN(robots["b1"])
    with pytest.raises(ConfigError, match="needs a robot or DeLaNSettings.n_dof"):
        DeLaN()
    with pytest.raises(ConfigError, match="n_dof=3 contradicts robot panda"):
        DeLaN(robots["panda"], DeLaNSettings(n_dof=3))
    with pytest.raises(ConfigError, match="activation 'gelu' is unknown; valid activations: softplus"):
        DeLaNSettings(activation="gelu")
    model = DeLaN(None, DeLaNSettings(n_dof=2))
    assert model.n_dof == 2 and model.robot is None and (model.nq, model.nv) == (2, 2)


def test_robot_free_delan_fits_and_round_trips(rng, tmp_path):
    """A DeLaN on a bare ``n_dof`` (no RobotModel): the reference 2-DOF data's case."""
    from hybrid_felan.data import TrajectoryDataset
    from hybrid_felan.models import load

    n = 64
    q, v, a = (rng.standard_normal((n, 2)) for _ in range(3))
    data = TrajectoryDataset(t=0.01 * np.arange(n), q=q, v=v, a=a, tau=q + a, robot="two_link",
                             trajectory=np.zeros(n, dtype=int))
    model = DeLaN(None, DeLaNSettings(n_dof=2, width=8), training=TrainingConfig(epochs=1, batch_size=32)).fit(data)
    back = load(model.save(tmp_path / "m"))
    assert back.robot is None and back.n_dof == 2
    np.testing.assert_array_equal(back.predict(q, v, a), model.predict(q, v, a))


# ---------------------------------------------------------------------------------------------- issue 11 benchmark
@pytest.fixture(scope="module")
def delan_panda_quick(tmp_path_factory):
    """The quick run of tools/benchmarks/delan_panda.py (seed 0, the second seed's protocol, 2 test trajectories)."""
    import json

    from hybrid_felan.tools.benchmarks import delan_panda

    out = tmp_path_factory.mktemp("bench") / "delan_panda_quick.json"
    assert delan_panda.main(["--quick", "--output", str(out)]) == 0
    return json.loads(out.read_text())


def test_delan_panda_quick_runs_and_training_to_convergence_helps(delan_panda_quick):
    res = delan_panda_quick
    assert res["quick"] is True and res["config"]["seeds"] == [0] and "machine" in res
    models = res["simulated"]["seed"]["0"]["models"]
    # measured: before 122.6 (100 Adam steps at 1e-3: train nMSE 166), after 1.76 (train 0.25)
    assert models["delan after"]["nmse_mean"] < 0.1 * models["delan before"]["nmse_mean"]
    assert models["delan after"]["train_nmse_mean"] < 0.5
    # the identification of friction and offsets on the CAD bodies: measured 0.0070
    assert models["cad+friction"]["nmse_mean"] < 0.02


@pytest.mark.xfail(strict=True, reason="issue 11 target not met: on one 500-sample, 50-s trajectory (1/6 of the "
                   "fundamental period) the test configurations lie outside the training patch; even a per-joint "
                   "linear least-squares model reaches 0.93 (measured), DeLaN after 1.76 against CAD's 1.23")
def test_delan_after_beats_cad_on_the_simulated_panda(delan_panda_quick):
    models = delan_panda_quick["simulated"]["seed"]["0"]["models"]
    assert models["delan after"]["nmse_mean"] < models["cad"]["nmse_mean"]


def test_exported_delan_equals_torch_on_the_benchmark_panda(robots):
    from hybrid_felan.sim.excitation import ExcitationConfig, simulate_excitation
    from hybrid_felan.sim.true_robot import make_true_robot
    from hybrid_felan.tools.benchmarks.delan_panda import AFTER, TRUE_ROBOT

    panda = robots["panda"]
    train = simulate_excitation(make_true_robot(panda, seed=0, **TRUE_ROBOT), ExcitationConfig(n_samples=200, seed=0))
    model = DeLaN(panda, DeLaNSettings(**AFTER["settings"]),
                  training=TrainingConfig(**dict(AFTER["training"], epochs=20))).fit(train)
    ev = model.export()
    ref = model.predict(train.q, train.v, train.a)
    np.testing.assert_allclose(ev.inverse_dynamics(train.q, train.v, train.a), ref, atol=1e-12, rtol=0)
    np.testing.assert_allclose(ev.inverse_dynamics(train.q[7], train.v[7], train.a[7]), ref[7], atol=1e-12, rtol=0)
