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


# ---------------------------------------------------------------------------------------------- input scaling, heads
def test_joint_limit_scaling_of_the_panda_and_its_fallbacks(robots):
    from types import SimpleNamespace

    from hybrid_felan.models.delan import joint_limit_scaling

    c, r = joint_limit_scaling(robots["panda"], 7)
    # Franka's datasheet limits: joint 4 [-3.0718, -0.0698], joint 6 [-0.0175, 3.7525], the others ±2.8973 / ±1.7628
    np.testing.assert_allclose(c, [0, 0, 0, -1.5708, 0, 1.8675, 0], atol=1e-12)
    np.testing.assert_allclose(r, [2.8973, 1.7628, 2.8973, 1.5010, 2.8973, 1.8850, 2.8973], atol=1e-12)
    c, r = joint_limit_scaling(None, 3)
    assert c.tolist() == [0, 0, 0] and r.tolist() == [1, 1, 1]
    limits = SimpleNamespace(model=SimpleNamespace(lowerPositionLimit=[-1.0, -np.inf, -3.4e38, 2.0],
                                                   upperPositionLimit=[3.0, 1.0, 3.4e38, 2.0]))
    c, r = joint_limit_scaling(limits, 4)  # infinite, "no limit" and empty ranges fall back to no scaling
    assert c.tolist() == [1, 0, 0, 0] and r.tolist() == [2, 1, 1, 1]
    # a robot-free model ignores joint_limits: its network reads q itself
    m = DeLaN(None, DeLaNSettings(n_dof=2, input_scaling="joint_limits"))
    assert m._build_module().input_half_range.tolist() == [1.0, 1.0]


#: trig masks of the scaled-network tests: joint-limit scaling only, and joints 1 and 3 read as (cos q, sin q)
TRIG_MASKS = {"scaled": np.zeros(4, dtype=bool), "mixed trig": np.array([True, False, True, False])}


def _scaled_network(seed=3, heads=("potential", "offset", "position_friction"), trig=TRIG_MASKS["scaled"]):
    from hybrid_felan.models.lagrangian import perturb_parameters

    centre, half = np.array([0.1, -1.5, 0.3, 1.8]), np.array([2.9, 1.5, 0.7, 1.9])
    net = DeLaNNetwork(4, DeLaNSettings(width=16, depth=2, friction=True, potential_scale=10.0, joint_heads=heads,
                                        head_harmonics=2, seed=seed), input_centre=centre, input_half_range=half,
                       trig=trig)
    return perturb_parameters(net, seed=seed + 1), centre, half


@pytest.mark.parametrize("mask", list(TRIG_MASKS))
def test_scaled_network_gravity_is_the_gradient_in_joint_units(rng, mask):
    trig = TRIG_MASKS[mask]
    net, centre, half = _scaled_network(trig=trig)
    q = torch.as_tensor(rng.uniform(-2, 2, (3, 4)))
    out = net.terms(q, torch.zeros_like(q), torch.zeros_like(q))
    for b in range(3):  # central differences of V in rad (the chain rule through (q − c)/r, step 1e-6 rad)
        V = lambda x: float(net.mass_and_potential(torch.as_tensor(x)[None])[1][0].detach())  # noqa: E731
        fd = [(V(q[b].numpy() + 1e-6 * e) - V(q[b].numpy() - 1e-6 * e)) / 2e-6 for e in np.eye(4)]
        np.testing.assert_allclose(out["gravity"][b].detach().numpy(), fd, atol=1e-6, rtol=0)  # measured ~1e-8
    # the network really reads (q − c)/r of the scaled joints, cos q and sin q of the trig ones, and scales its
    # potential by 10
    x = (q - torch.as_tensor(centre)) / torch.as_tensor(half)
    x = torch.cat([x[:, ~trig], torch.cos(q[:, trig]), torch.sin(q[:, trig])], 1)
    assert x.shape[1] == 4 + trig.sum()
    V_net = 10.0 * net.net(x)[:, -1] + net.heads.potential(q)
    torch.testing.assert_close(net.mass_and_potential(q)[1], V_net, atol=1e-12, rtol=0)


@pytest.mark.parametrize("mask", list(TRIG_MASKS))
def test_exported_scaled_delan_with_heads_equals_torch(rng, tmp_path, mask):
    from hybrid_felan.models.export import DeLaNEvaluator, export_delan

    net, _, _ = _scaled_network(trig=TRIG_MASKS[mask])
    q, v, a = rng.uniform(-2, 2, (30, 4)), rng.standard_normal((30, 4)), rng.standard_normal((30, 4))
    t = net.terms(*(torch.as_tensor(x) for x in (q, v, a)))
    ref = {k: t[k].detach().numpy() for k in ("inertial", "coriolis", "gravity", "friction")}
    assert np.abs(ref["gravity"]).max() > 1.0 and np.abs(ref["friction"] - net.friction(torch.as_tensor(v)).detach()
                                                         .numpy()).max() > 0.1  # the heads are not zero
    for ev in (export_delan(net), DeLaNEvaluator.load(export_delan(net).save(tmp_path / "d.npz"))):
        d = ev.decompose(q, v, a)
        for k in ref:
            np.testing.assert_allclose(getattr(d, k), ref[k], atol=1e-12, rtol=0)
        np.testing.assert_allclose(ev.inverse_dynamics(q, v, a), sum(ref.values()), atol=1e-12, rtol=0)
        np.testing.assert_allclose(ev.inverse_dynamics(q[4], v[4], a[4]), sum(ref.values())[4], atol=1e-12, rtol=0)
        with torch.no_grad():
            H = net.mass_matrix(torch.as_tensor(q)).numpy()
        np.testing.assert_allclose(ev.mass_matrix(q), H, atol=1e-12, rtol=0)


def test_new_settings_are_checked():
    with pytest.raises(ConfigError, match="input_scaling 'limits' is unknown; valid: none, joint_limits"):
        DeLaNSettings(input_scaling="limits")
    with pytest.raises(ConfigError, match=r"DeLaNSettings.potential_scale must be a finite number > 0, got 0"):
        DeLaNSettings(potential_scale=0)
    with pytest.raises(ConfigError, match=r"joint_heads names unknown heads \['bias'\]; heads: potential"):
        DeLaNSettings(joint_heads=("offset", "bias"))
    with pytest.raises(ConfigError, match="head_harmonics must be an integer >= 1"):
        DeLaNSettings(head_harmonics=0)
    assert DeLaNSettings.from_dict({"joint_heads": ["offset"]}).joint_heads == ("offset",)


def test_a_model_saved_before_the_scaling_settings_loads_and_predicts_as_before(robots, rng, tmp_path):
    """A model.json without input_scaling / potential_scale / joint_heads and a weights.pt without the scaling
    buffers (the earlier format) load, whatever today's defaults are, and predict bit-identically."""
    import json

    from hybrid_felan.models import load

    panda = robots["panda"]
    train = random_state_dataset(panda, 64, rng)
    old = DeLaN(panda, DeLaNSettings(width=8, friction=True, input_scaling="none", potential_scale=1.0, joint_heads=()),
                training=TrainingConfig(epochs=2, batch_size=32)).fit(train)
    folder = old.save(tmp_path / "old")
    meta = json.loads((folder / "model.json").read_text())
    for key in ("input_scaling", "potential_scale", "joint_heads", "head_harmonics"):
        del meta["settings"][key]
    (folder / "model.json").write_text(json.dumps(meta))
    state = torch.load(folder / "weights.pt", weights_only=True)
    for key in ("input_centre", "input_half_range", "potential_scale"):
        del state[key]
    torch.save(state, folder / "weights.pt")
    back = load(folder)
    assert back.settings.input_scaling == "none" and back.settings.potential_scale == 1.0
    np.testing.assert_array_equal(back.predict(train.q, train.v, train.a), old.predict(train.q, train.v, train.a))
    # and a model of today's format with every new setting on round-trips
    new = DeLaN(panda, DeLaNSettings(width=8, friction=True, input_scaling="joint_limits", potential_scale=10.0,
                                     joint_heads=("offset",)), training=TrainingConfig(epochs=2, batch_size=32)).fit(train)
    back = load(new.save(tmp_path / "new"))
    assert back.module_.input_half_range[3] == pytest.approx(1.501)
    np.testing.assert_array_equal(back.predict(train.q, train.v, train.a), new.predict(train.q, train.v, train.a))
    np.testing.assert_allclose(back.export().inverse_dynamics(train.q, train.v, train.a),
                               new.predict(train.q, train.v, train.a), atol=1e-12, rtol=0)


# ---------------------------------------------------------------------------------------------- issue 11 benchmark
@pytest.fixture(scope="module")
def delan_panda_quick(tmp_path_factory):
    """The quick run of tools/benchmarks/delan_panda.py (seed 0, the full-period protocol, 2 test trajectories,
    today's template only)."""
    import json

    from hybrid_felan.tools.benchmarks import delan_panda

    out = tmp_path_factory.mktemp("bench") / "delan_panda_quick.json"
    assert delan_panda.main(["--quick", "--output", str(out)]) == 0
    return json.loads(out.read_text())


def test_delan_ten_times_below_cad_on_the_simulated_panda(delan_panda_quick):
    """Issue 11's target on the in-class Panda (seed 0, one 500-sample trajectory over one fundamental period):
    the template's DeLaN at least 10x below CAD's test nMSE, and near its training fit."""
    res = delan_panda_quick
    assert res["quick"] is True and res["config"]["seeds"] == [0] and "machine" in res
    assert res["config"]["dt_s"] == {"full_period": pytest.approx(2 * np.pi / (0.02 * 500))}
    models = res["simulated"]["full_period"]["0"]["models"]
    # the identification of friction and offsets on the CAD bodies: measured 0.0045; CAD 0.47
    assert models["cad+friction"]["nmse_mean"] < 0.02 < 0.3 < models["cad"]["nmse_mean"]
    # measured (5 test trajectories, 2000 cosine steps): 0.0206 at 3000 steps, 0.046 at 1000, CAD 0.47
    delan = models["+ trig inputs"]
    assert delan["nmse_mean"] < 0.1 * models["cad"]["nmse_mean"]
    assert delan["train_nmse_mean"] < 0.01  # converged: measured 0.0013 at 3000 steps


def test_exported_delan_equals_torch_on_the_benchmark_panda(robots):
    from hybrid_felan.sim.excitation import ExcitationConfig, simulate_excitation
    from hybrid_felan.sim.true_robot import make_true_robot
    from hybrid_felan.tools.benchmarks.delan_panda import TRUE_ROBOT, VARIANTS

    panda = robots["panda"]
    train = simulate_excitation(make_true_robot(panda, seed=0, **TRUE_ROBOT), ExcitationConfig(n_samples=200, seed=0))
    spec = VARIANTS["+ trig inputs"]  # the chain rule of the trig inputs, the potential scale and the offsets
    model = DeLaN(panda, DeLaNSettings(**spec["settings"]),
                  training=TrainingConfig(**dict(spec["training"], epochs=20))).fit(train)
    ev = model.export()
    ref = model.predict(train.q, train.v, train.a)
    np.testing.assert_allclose(ev.inverse_dynamics(train.q, train.v, train.a), ref, atol=1e-12, rtol=0)
    np.testing.assert_allclose(ev.inverse_dynamics(train.q[7], train.v[7], train.a[7]), ref[7], atol=1e-12, rtol=0)


def test_loss_scale_floor_lifts_a_noise_only_joint_to_a_fraction_of_the_largest(rng):
    """``loss_scale_floor``: joint 1 carries only noise (std 0.01), joint 2 a large torque: its loss scale is floored
    at the fraction of joint 2's std; 0 keeps each joint's own std; the setting is checked."""
    from hybrid_felan.data import TrajectoryDataset

    n = 64
    q, v, a = (rng.standard_normal((n, 2)) for _ in range(3))
    tau = np.column_stack([0.01 * rng.standard_normal(n), 20.0 * np.sin(q[:, 1])])
    data = TrajectoryDataset(t=0.01 * np.arange(n), q=q, v=v, a=a, tau=tau, robot="two_link",
                             trajectory=np.zeros(n, dtype=int))
    std = torch.as_tensor(tau).std(0).numpy()
    for floor, expected in ((0.0, std), (0.05, [0.05 * std[1], std[1]])):
        model = DeLaN(None, DeLaNSettings(n_dof=2, width=8, loss_scale_floor=floor),
                      training=TrainingConfig(epochs=1, batch_size=32)).fit(data)
        np.testing.assert_allclose(model.module_.tau_scale.numpy(), expected, rtol=1e-12)
    for bad in (-0.1, 1.5, True):
        with pytest.raises(ConfigError, match=rf"DeLaNSettings.loss_scale_floor must be a number in \[0, 1\], "
                                              rf"got {bad!r}"):
            DeLaNSettings(loss_scale_floor=bad)
