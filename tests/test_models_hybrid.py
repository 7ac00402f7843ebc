"""The hybrid model (CAD prior + chain residuals + consistency projection) and its NumPy evaluator."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pinocchio as pin
import pytest
import torch
from torch.autograd.functional import jacobian

from _model_data import (  # noqa: F401 (one_torch_thread: autouse fixture)
    assert_spd_and_branch_sparse, cross_chain_mask, one_torch_thread, random_state_dataset,
)
from hybrid_felan.data import DatasetCollection
from hybrid_felan.models import HybridModel, MODELS, model_family
from hybrid_felan.models.export import HybridEvaluator
from hybrid_felan.models.lagrangian import base_bias_force
from hybrid_felan.models.training import TrainingConfig
from hybrid_felan.errors import ConfigError


def _perturbed(robot, seed=0, residual=True, friction=True, **kw):
    """A hybrid with random residual weights and non-zero mass corrections (untrained is enough here)."""
    kw.setdefault("correction", "mass")
    model = HybridModel(robot, residual=residual, friction=friction, residual_scale=0.5, seed=seed, **kw)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        deltas = list(model.module_.mass_delta.values())
        deltas += [p for part in model.module_.robots.values() for p in part.own_delta.values()]
        for p in deltas:
            p.copy_(0.3 * (torch.rand((), generator=g, dtype=torch.float64) - 0.5))
        for part in model.module_.robots.values():
            if part.friction is not None:
                part.friction.raw_coulomb.fill_(-1.0)
    model.fitted_ = True
    return model


@pytest.mark.parametrize("name, grouping", [("b1_z1", "chain"), ("b1_z1", "body"), ("panda", "chain")])
def test_zero_residual_is_pinocchio(robots, rng, name, grouping):
    robot = robots[name]
    model = HybridModel(robot, residual=False, friction=False, mass_grouping=grouping, correction="mass")
    model.fitted_ = True
    q = robot.random_configurations(50, rng)
    v, a = rng.standard_normal((50, robot.nv)), rng.standard_normal((50, robot.nv))
    dec = model.decompose(q, v, a)
    np.testing.assert_allclose(model.mass_matrix(q), robot.mass_matrix(q), atol=1e-8, rtol=0)
    np.testing.assert_allclose(dec.coriolis + dec.gravity, robot.nonlinear_effects(q, v), atol=1e-8, rtol=0)
    np.testing.assert_allclose(dec.gravity, robot.gravity(q), atol=1e-8, rtol=0)
    np.testing.assert_allclose(dec.total, robot.rnea(q, v, a), atol=1e-8, rtol=0)
    ev = model.export()
    H, nle = ev.evaluate(q[0], v[0])
    np.testing.assert_allclose(H, robot.mass_matrix(q[0]), atol=1e-8, rtol=0)
    np.testing.assert_allclose(nle, robot.nonlinear_effects(q[0], v[0]), atol=1e-8, rtol=0)


@pytest.mark.parametrize("name", ["b1_z1", "anymal_kinova"])
def test_mass_matrix_spd_and_branch_sparse(robots, rng, name):
    robot = robots[name]
    model = _perturbed(robot, seed=1)
    q = robot.random_configurations(1000, rng)
    H = model.mass_matrix(q)
    assert_spd_and_branch_sparse(H, robot)
    # the residual alone is PSD with the same pattern, and changes no mass or first moment
    with torch.no_grad():
        dH = model.module_.residual_mass_matrix(name, torch.as_tensor(q[:50, 7:])).numpy()
    assert np.linalg.eigvalsh(dH).min() > -1e-12
    assert np.count_nonzero(dH[:, cross_chain_mask(robot)]) == 0
    assert np.count_nonzero(dH[:, :3, :]) == 0


def test_residual_coriolis_jvp_equals_full_jacobian(robots, rng):
    robot = robots["b1_z1"]
    model = _perturbed(robot, seed=2)
    net = model.module_
    q = torch.as_tensor(robot.random_configurations(2, rng))
    v = torch.as_tensor(rng.standard_normal((2, robot.nv)))
    out = net.residual_terms("b1_z1", q, v, torch.zeros_like(v), create_graph=False)
    for b in range(2):
        Hf = lambda x: net.residual_mass_matrix("b1_z1", x[None])[0]  # noqa: E731
        dH = jacobian(Hf, q[b, 7:], vectorize=True, strategy="forward-mode")
        cor = torch.einsum("ijk,k,j->i", dH, v[b, 6:], v[b])
        cor[6:] -= 0.5 * torch.einsum("i,ijk,j->k", v[b], dH, v[b])
        cor[:6] += base_bias_force(v[b, :6], (Hf(q[b, 7:]) @ v[b])[:6])
        torch.testing.assert_close(out["coriolis"][b].detach(), cor.detach(), atol=1e-10, rtol=0)


@pytest.mark.parametrize("name, grouping", [("b1_z1", "chain"), ("b1_z1", "body"), ("panda", "chain")])
def test_numpy_evaluator_equals_torch_model(robots, rng, tmp_path, name, grouping):
    robot = robots[name]
    model = _perturbed(robot, seed=3, mass_grouping=grouping)
    q = robot.random_configurations(5, rng)
    v, a = rng.standard_normal((5, robot.nv)), rng.standard_normal((5, robot.nv))
    dec = model.decompose(q, v, a)
    H = model.mass_matrix(q)
    ci = model.chain_inertia(q)
    ev = HybridEvaluator.load(model.export().save(tmp_path / "hybrid.npz"))
    for i in range(5):
        Hn, nle = ev.evaluate(q[i], v[i])
        np.testing.assert_allclose(Hn, H[i], atol=1e-10, rtol=0)
        np.testing.assert_allclose(nle, dec.coriolis[i] + dec.gravity[i], atol=1e-10, rtol=0)
        np.testing.assert_allclose(ev.friction(v[i]), dec.friction[i], atol=1e-10, rtol=0)
        np.testing.assert_allclose(ev.rnea(q[i], v[i], a[i]), dec.total[i], atol=1e-10, rtol=0)
        np.testing.assert_allclose(ev.mass_matrix(q[i]), H[i], atol=1e-10, rtol=0)
        cn = ev.chain_inertia(q[i])
        assert set(cn) == set(ci)
        for k in ci:
            np.testing.assert_allclose(cn[k].mass, ci[k].mass[i], rtol=1e-12)
            np.testing.assert_allclose(cn[k].first_moment, ci[k].first_moment[i], atol=1e-10)
            np.testing.assert_allclose(cn[k].rotational_inertia, ci[k].rotational_inertia[i], atol=1e-10)


def test_evaluator_imports_no_torch(robots, tmp_path):
    path = _perturbed(robots["b1_z1"], seed=4).export().save(tmp_path / "ev.npz")
    code = textwrap.dedent(f"""
        import sys
        import numpy as np
        from hybrid_felan.models.export import HybridEvaluator
        ev = HybridEvaluator.load({str(path)!r})
        H, nle = ev.evaluate(ev.robot.neutral(), np.ones(ev.nv))
        assert np.isfinite(H).all() and np.isfinite(nle).all()
        assert "torch" not in sys.modules, "torch was imported"
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_energy_balance_of_the_evaluator_along_free_motion(robots, rng):
    """d/dt(½νᵀHν) + dP/dt = −νᵀ friction along a free motion of the learned model (finite differences)."""
    robot = robots["b1_z1"]
    model = _perturbed(robot, seed=5)
    with torch.no_grad():  # viscous friction only: Coulomb's tanh(q̇/0.01) is too stiff for this step
        model.module_.robots["b1_z1"].friction.raw_coulomb.fill_(-40.0)
    ev = model.export()
    data = ev.robot.new_data()

    def accel(q, v):
        H, nle = ev.evaluate(q, v)
        return np.linalg.solve(H, -(nle + ev.friction(v)))

    q, v = robot.random_configurations(1, rng)[0], 0.5 * rng.standard_normal(robot.nv)
    dt, energy, power = 1e-3, [], []
    for _ in range(60):
        H, _ = ev.evaluate(q, v)
        energy.append(0.5 * v @ H @ v + pin.computePotentialEnergy(ev.model, data, q))
        power.append(-v @ ev.friction(v))
        k1 = accel(q, v)
        k2 = accel(pin.integrate(ev.model, q, 0.5 * dt * v), v + 0.5 * dt * k1)
        v2 = v + 0.5 * dt * k1
        k3 = accel(pin.integrate(ev.model, q, 0.5 * dt * v2), v + 0.5 * dt * k2)
        v3 = v + 0.5 * dt * k2
        v4 = v + dt * k3
        k4 = accel(pin.integrate(ev.model, q, dt * v3), v4)
        q = pin.integrate(ev.model, q, dt / 6 * (v + 2 * v2 + 2 * v3 + v4))
        v = v + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    energy, power = np.array(energy), np.array(power)
    fd = (energy[2:] - energy[:-2]) / (2 * dt)
    assert np.abs(power).max() > 1e-2
    np.testing.assert_allclose(fd, power[1:-1], atol=2e-3 * np.abs(power).max())


def test_projection_enforces_total_mass_and_passes_gradients(robots, rng):
    robot = robots["b1_z1"]
    total = robot.total_mass + 2.0
    model = HybridModel(robot, total_mass=total, friction=False, correction="mass")
    model.fitted_ = True
    masses = model.chain_masses()
    assert set(masses) == {"base", *[c.name for c in robot.chains]}
    assert abs(sum(masses.values()) - total) < 1e-9
    assert all(masses[c.name] >= 0.2 * float(robot.chain_inertia(robot.neutral())[c.name].mass) for c in robot.chains)
    # the gradient of the loss reaches the mass corrections through the QP
    data = random_state_dataset(robot, 32, rng)
    batch = model.tensors(data)
    loss, _ = model.module_.loss(batch)
    loss.backward()
    grads = [p.grad for p in model.module_.mass_delta.values()]
    assert all(g is not None for g in grads) and any(float(g.abs()) > 0 for g in grads)


def test_fit_recovers_scaled_chain_masses(robots, rng):
    """Data of a robot whose arm is 30 % heavier (and legs unchanged): the fit moves the arm mass up."""
    robot = robots["b1_z1"]
    params = robot.inertial_parameters().copy()
    arm = robot.chain("arm")
    params[list(arm.body_indices)] *= 1.3
    truth = robot.with_inertial_parameters(params)
    data = random_state_dataset(robot, 512, rng, truth=truth, v_scale=0.5)
    cfg = TrainingConfig(epochs=40, batch_size=256, lr=1e-2, seed=0)
    m_cad = float(robot.chain_inertia(robot.neutral())["arm"].mass)
    for grouping in ("chain", "body"):
        model = HybridModel(robot, residual=False, friction=False, mass_grouping=grouping, correction="mass",
                            training=cfg).fit(data)
        assert abs(model.chain_masses()["arm"] / m_cad - 1.3) < 0.05, grouping
        assert model.history_.train_loss[-1] < 0.1 * model.history_.train_loss[0]


def test_multi_robot_hybrid_shares_chain_residuals(robots, rng):
    b1, b1_z1 = robots["b1"], robots["b1_z1"]
    data = DatasetCollection((random_state_dataset(b1, 64, rng), random_state_dataset(b1_z1, 64, rng)))
    model = HybridModel([b1, b1_z1], training=TrainingConfig(epochs=1, batch_size=64, seed=0)).fit(data)
    assert set(model.module_.nets) == {"FL", "FR", "RL", "RR", "arm"}
    d = model.decompose(data["b1_z1"].q, data["b1_z1"].v, data["b1_z1"].a)
    assert d.total.shape == (64, 24)
    ev1, ev2 = model.export("b1"), model.export("b1_z1")
    assert ev1.nv == 18 and ev2.nv == 24
    with pytest.raises(ConfigError):
        model.export()


def test_registry_lists_families():
    assert {"nominal", "delan", "felan", "modular_felan", "hybrid"} <= set(MODELS)
    assert model_family("hybrid") is HybridModel
    with pytest.raises(ConfigError, match="valid model families: .*hybrid"):
        model_family("gp-typo")


@pytest.mark.parametrize("correction", ["mass", "parameters"])
def test_hybrid_chain_reuse_b1_to_b1_z1(robots, rng, tmp_path, correction):
    b1, b1_z1 = robots["b1"], robots["b1_z1"]
    src = HybridModel(b1, seed=1, correction=correction, training=TrainingConfig(epochs=1, batch_size=64, seed=0))
    src.fit(random_state_dataset(b1, 64, rng))
    src.save(tmp_path / "b1")
    legs = ("FL", "FR", "RL", "RR")
    dst = HybridModel(b1_z1, seed=2, freeze_chains=legs, correction=correction,
                      training=TrainingConfig(epochs=1, batch_size=64, seed=0))
    dst.load_chains(tmp_path / "b1")
    assert set(dst.loaded_chains_) == set(legs)
    arm = dst.module_.nets["arm"].layers[0].weight.clone()
    dst.fit(random_state_dataset(b1_z1, 64, rng))
    for leg in legs:
        for a, b in zip(src.module_.nets[leg].parameters(), dst.module_.nets[leg].parameters()):
            assert torch.equal(a, b)
        keys = dst._shared_keys(leg)
        assert len(keys) == 3  # one mass group (or parameter set) per leg body
        for k in keys:
            assert torch.equal(src._shared_dict()[1][k], dst._shared_dict()[1][k])
    assert not torch.equal(arm, dst.module_.nets["arm"].layers[0].weight)


def test_body_grouping_chain_masses_are_sums_of_bodies(robots):
    robot = robots["b1_z1"]
    model = _perturbed(robot, seed=6, mass_grouping="body")
    bodies = model.group_masses()
    chains = model.chain_masses()
    assert len(bodies) == sum(1 for j in range(1, robot.model.njoints) if robot.model.inertias[j].mass > 0)
    for c in robot.all_chains:
        names = [robot.model.names[j] for j in c.joint_ids if robot.model.inertias[j].mass > 0]
        assert abs(chains[c.name] - sum(bodies[n] for n in names)) < 1e-12
    ci = model.chain_inertia(robot.neutral())
    for c in robot.all_chains:
        assert abs(float(ci[c.name].mass) - chains[c.name]) < 1e-9


def test_mass_prior_term(robots, rng):
    robot = robots["b1"]
    data = random_state_dataset(robot, 16, rng)
    losses = []
    for weight in (0.0, 2.0):
        model = _perturbed(robot, seed=7, mass_grouping="body", mass_prior=weight)
        loss, logs = model.module_.loss(model.tensors(data))
        losses.append(float(loss.detach()))
    deltas = [float(p.detach()) for p in model.module_.mass_delta.values()]
    deltas += [float(p.detach()) for part in model.module_.robots.values() for p in part.own_delta.values()]
    assert logs["mass_prior"] == pytest.approx(np.mean(np.square(deltas)), rel=1e-12)
    assert losses[1] - losses[0] == pytest.approx(2.0 * np.mean(np.square(deltas)), rel=1e-9)


# ------------------------------------------------------------------ correction="parameters"
from hybrid_felan.conventions import pseudo_inertia  # noqa: E402
from hybrid_felan.models.hybrid import body_parameters, parameters_from_pseudo_inertia  # noqa: E402
from hybrid_felan.models.metrics import nmse_per_joint  # noqa: E402
from hybrid_felan.robots.true_robot import PerturbationBounds, friction_torque, make_true_robot  # noqa: E402


def _perturbed_params(robot, seed=0, residual=True, friction=True, scale=0.1, **kw):
    """A parameter-correcting hybrid with random body coordinates θ and armature (untrained)."""
    model = HybridModel(robot, correction="parameters", residual=residual, friction=friction, residual_scale=0.5,
                        seed=seed, **kw)
    g = torch.Generator().manual_seed(seed)
    m = model.module_
    with torch.no_grad():
        thetas = list(m.body_theta.values()) + [t for p in m.robots.values() for t in p.own_theta.values()]
        for t in thetas:
            t.copy_(scale * (2 * torch.rand(10, generator=g, dtype=torch.float64) - 1))
        for p in m.robots.values():
            if p.armature_raw is not None:
                p.armature_raw.copy_(torch.rand(p.armature_raw.shape, generator=g, dtype=torch.float64) - 4.0)
            if p.friction is not None:
                p.friction.raw_coulomb.fill_(-1.0)
    model.fitted_ = True
    return model


def test_body_parameters_are_consistent_and_cad_at_zero(robots):
    robot = robots["b1_z1"]
    model = HybridModel(robot, correction="parameters")
    p = model.module_.part("b1_z1")
    pi0 = body_parameters(torch.zeros(len(p.bodies), 10, dtype=torch.float64), p.sqrt_cad).numpy()
    np.testing.assert_allclose(pi0, p.pi_cad.numpy(), rtol=0, atol=1e-12 * np.abs(p.pi_cad.numpy()).max())
    theta = torch.randn(len(p.bodies), 10, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    pi = body_parameters(theta, p.sqrt_cad).numpy()
    for b in range(len(p.bodies)):
        J = pseudo_inertia(pi[b])
        assert np.linalg.eigvalsh(J).min() >= -1e-12 * np.abs(J).max()
        # the parameter map inverts Pinocchio's own pseudo-inertia
        back = pin.PseudoInertia.FromMatrix(J).toDynamicParameters()
        np.testing.assert_allclose(back, pi[b], atol=1e-12, rtol=0)
        Jt = torch.as_tensor(J)
        np.testing.assert_allclose(parameters_from_pseudo_inertia(Jt).numpy(), pi[b], atol=1e-13, rtol=0)
    # Pinocchio's log-Cholesky parameters give pseudo-inertias the map reads back the same way
    lc = pin.LogCholeskyParameters(np.random.default_rng(0).standard_normal(10))
    np.testing.assert_allclose(parameters_from_pseudo_inertia(torch.as_tensor(lc.toPseudoInertia().toMatrix())).numpy(),
                               lc.toDynamicParameters(), atol=1e-10, rtol=1e-12)


@pytest.mark.parametrize("name", ["b1_z1", "panda"])
def test_parameter_correction_at_cad_is_pinocchio(robots, rng, name):
    robot = robots[name]
    q = robot.random_configurations(40, rng)
    v, a = rng.standard_normal((40, robot.nv)), rng.standard_normal((40, robot.nv))
    for armature in (False, True):
        model = HybridModel(robot, correction="parameters", residual=False, friction=False, armature=armature,
                            armature_init=0.02)
        model.fitted_ = True
        ref = robot.with_armature(robot.armature + 0.02) if armature else robot
        dec = model.decompose(q, v, a)
        np.testing.assert_allclose(dec.total, ref.rnea(q, v, a), atol=1e-8, rtol=0)
        np.testing.assert_allclose(dec.gravity, ref.gravity(q), atol=1e-8, rtol=0)
        np.testing.assert_allclose(model.mass_matrix(q), ref.mass_matrix(q), atol=1e-8, rtol=0)
        # the training path (CAD rnea + regressor · Δπ + Δa·q̈) too
        batch = model.tensors(random_state_dataset(robot, 16, rng))
        pred = model.module_.rigid_parameter_forces(name, batch["cad_rnea"], batch["Y"], batch["a"])
        ds_q = batch["q"].numpy()
        np.testing.assert_allclose(pred.detach().numpy(), ref.rnea(ds_q, batch["v"].numpy(), batch["a"].numpy()),
                                   atol=1e-8, rtol=0)
        H, nle = model.export().evaluate(q[0], v[0])
        np.testing.assert_allclose(H, ref.mass_matrix(q[0]), atol=1e-8, rtol=0)
        np.testing.assert_allclose(nle, ref.nonlinear_effects(q[0], v[0]), atol=1e-8, rtol=0)


def test_parameter_hybrid_spd_branch_sparse_and_consistent(robots, rng):
    robot = robots["b1_z1"]
    model = _perturbed_params(robot, seed=11, scale=0.3)
    q = robot.random_configurations(1000, rng)
    H = model.mass_matrix(q)
    assert_spd_and_branch_sparse(H, robot)
    corrected = model.corrected_robot().inertial_parameters()
    assert np.abs(corrected - robot.inertial_parameters()).max() > 1e-3  # really moved
    for pi in corrected:
        if pi[0] > 0:
            J = pseudo_inertia(pi)
            assert np.linalg.eigvalsh(J).min() >= -1e-12 * np.abs(J).max()


@pytest.mark.parametrize("name", ["b1_z1", "panda"])
def test_parameter_hybrid_evaluator_equals_torch(robots, rng, tmp_path, name):
    robot = robots[name]
    model = _perturbed_params(robot, seed=12)
    q = robot.random_configurations(5, rng)
    v, a = rng.standard_normal((5, robot.nv)), rng.standard_normal((5, robot.nv))
    dec = model.decompose(q, v, a)
    H = model.mass_matrix(q)
    ci = model.chain_inertia(q)
    masses = model.chain_masses()
    ev = HybridEvaluator.load(model.export().save(tmp_path / "hybrid.npz"))
    for i in range(5):
        Hn, nle = ev.evaluate(q[i], v[i])
        np.testing.assert_allclose(Hn, H[i], atol=1e-10, rtol=0)
        np.testing.assert_allclose(nle, dec.coriolis[i] + dec.gravity[i], atol=1e-10, rtol=0)
        np.testing.assert_allclose(ev.rnea(q[i], v[i], a[i]), dec.total[i], atol=1e-10, rtol=0)
        cn = ev.chain_inertia(q[i])
        for k in ci:
            np.testing.assert_allclose(cn[k].mass, ci[k].mass[i], rtol=1e-12)
            np.testing.assert_allclose(cn[k].first_moment, ci[k].first_moment[i], atol=1e-10)
            np.testing.assert_allclose(cn[k].rotational_inertia, ci[k].rotational_inertia[i], atol=1e-10)
            np.testing.assert_allclose(float(ci[k].mass[i]), masses[k], rtol=1e-10)
    # the training path (regressor, float64 here) equals the evaluated rigid part + armature
    Y = torch.as_tensor(robot.regressor(q, v, a)[..., np.concatenate(
        [np.arange(10 * (b["joint_id"] - 1), 10 * b["joint_id"]) for b in model.module_.part(name).bodies])])
    rigid = model.module_.rigid_parameter_forces(name, torch.as_tensor(robot.rnea(q, v, a)), Y, torch.as_tensor(a))
    np.testing.assert_allclose(rigid.detach().numpy(), model.corrected_robot().rnea(q, v, a), atol=1e-9, rtol=0)


def test_parameter_projection_gradient_matches_finite_differences(robots, rng):
    robot = robots["b1_z1"]
    total = robot.total_mass * 1.05
    model = _perturbed_params(robot, seed=13, total_mass=total, friction=False)
    m = model.module_
    masses = model.chain_masses()
    assert abs(sum(masses.values()) - total) < 1e-9
    assert abs(model.corrected_robot().inertial_parameters()[:, 0].sum() - total) < 1e-9
    theta = m.body_theta["arm_joint1"] if "arm_joint1" in m.body_theta else next(iter(m.body_theta.values()))
    w = torch.as_tensor(rng.standard_normal((len(m.part("b1_z1").bodies), 10)))

    def f():
        return (m.corrected_parameters("b1_z1")[0] * w).sum()

    out = f()
    g, = torch.autograd.grad(out, theta)
    fd = np.zeros(10)
    with torch.no_grad():
        for i in range(10):
            e = 1e-6
            theta[i] += e
            up = float(f())
            theta[i] -= 2 * e
            down = float(f())
            theta[i] += e
            fd[i] = (up - down) / (2 * e)
    np.testing.assert_allclose(g.numpy(), fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max())
    # and the training loss reaches every body's θ
    loss, _ = m.loss(model.tensors(random_state_dataset(robot, 32, rng)))
    loss.backward()
    assert all(t.grad is not None and float(t.grad.abs().max()) > 0 for t in m.body_theta.values())


def test_parameter_hybrid_fit_recovers_true_robot(robots, rng):
    """Data of a perturbed true robot (masses, CoMs, inertias, armature, friction): the parameter hybrid
    predicts held-out data far better than CAD and better than the mass-scale hybrid (same data, same
    training), keeps every body consistent, and gets the total mass to 0.5 % when it is given."""
    robot = robots["b1_z1"]
    true = make_true_robot(robot, seed=101, bounds=PerturbationBounds(mass=0.1, com=0.01, inertia=0.1),
                           armature=0.01, coulomb=0.3, viscous=0.05)
    fr = lambda vj: friction_torque(vj, true.coulomb, true.viscous)  # noqa: E731
    train = random_state_dataset(robot, 1024, rng, truth=true.robot, friction=fr, v_scale=0.5)
    test = random_state_dataset(robot, 512, rng, truth=true.robot, friction=fr, v_scale=0.5)
    total = float(true.robot.inertial_parameters()[:, 0].sum())
    cfg = TrainingConfig(epochs=25, batch_size=128, lr=1e-2, seed=0)
    nmse = lambda pred: float(np.nanmean(nmse_per_joint(test.tau, pred)))  # noqa: E731
    cad_err = nmse(robot.rnea(test.q, test.v, test.a))
    mass = HybridModel(robot, residual=False, correction="mass", training=cfg).fit(train)
    params = HybridModel(robot, residual=False, correction="parameters", total_mass=total, training=cfg).fit(train)
    mass_err = nmse(mass.predict(test.q, test.v, test.a))
    params_err = nmse(params.predict(test.q, test.v, test.a))
    assert params_err < 0.05 * cad_err
    assert params_err < 0.5 * mass_err
    assert abs(sum(params.chain_masses().values()) / total - 1) < 5e-3
    for pi in params.corrected_robot().inertial_parameters():
        if pi[0] > 0:
            J = pseudo_inertia(pi)
            assert np.linalg.eigvalsh(J).min() >= -1e-12 * np.abs(J).max()
    arm = params.corrected_robot().armature
    assert np.all(arm >= 0) and arm.mean() > 2e-3  # moved from 1e-3 towards the true 1e-2


def test_parameter_priors_and_warm_start(robots, rng):
    """The loss adds ``parameter_prior·mean θ²`` and ``chain_mass_prior·mean((m̂−m_CAD)/m_CAD)²``; the
    Levenberg–Marquardt warm start lowers the loss monotonically and leaves the model at its last value."""
    robot = robots["b1"]
    data = random_state_dataset(robot, 16, rng)
    model = _perturbed_params(robot, seed=14, parameter_prior=0.0, chain_mass_prior=0.0)
    base, _ = model.module_.loss(model.tensors(data))
    model = _perturbed_params(robot, seed=14, parameter_prior=2.0, chain_mass_prior=3.0)
    loss, logs = model.module_.loss(model.tensors(data))
    m = model.module_
    theta = torch.cat([t.detach().reshape(-1) for t in m.body_theta.values()]
                      + [t.detach().reshape(-1) for p in m.robots.values() for t in p.own_theta.values()])
    masses = model.chain_masses()
    cad = {c: float(ci.mass) for c, ci in robot.chain_inertia(robot.neutral()).items()}
    rel = np.mean([((masses[c] - cad[c]) / cad[c]) ** 2 for c in masses])
    assert logs["parameter_prior"] == pytest.approx(float(theta.pow(2).mean()), rel=1e-12)
    assert logs["chain_mass_prior"] == pytest.approx(rel, rel=1e-9)
    assert float(loss - base) == pytest.approx(2.0 * float(theta.pow(2).mean()) + 3.0 * rel, rel=1e-9)
    # warm start on data of a perturbed robot
    from hybrid_felan.models._hybrid_warm_start import warm_start_rigid

    true = make_true_robot(robot, seed=3, armature=0.01, coulomb=0.2, viscous=0.05)
    fr = lambda vj: friction_torque(vj, true.coulomb, true.viscous)  # noqa: E731
    train = random_state_dataset(robot, 256, rng, truth=true.robot, friction=fr, v_scale=0.5)
    model = HybridModel(robot, residual=False)
    tensors = model.tensors(train)
    model.module_.robots["b1"].tau_scale.copy_(tensors["tau"].std(0))
    before = float(model.module_.loss(tensors)[0])
    out = warm_start_rigid(model.module_, tensors, iterations=6)
    losses = out["loss"]
    assert losses[0] == pytest.approx(before, rel=1e-9)
    assert all(b < a for a, b in zip(losses[:-1], losses[1:])) and losses[-1] < 0.05 * losses[0]
    assert float(model.module_.loss(tensors)[0]) == pytest.approx(losses[-1], rel=1e-6)


def test_per_robot_body_corrections_fit_two_different_robots(robots, rng):
    """Two physically different quadrupeds (independently perturbed legs): one body correction per robot
    (``share_bodies=False``) fits both far better than corrections shared by body name, which must average
    the two robots' legs; the residual networks stay shared either way."""
    b1, b1_z1 = robots["b1"], robots["b1_z1"]
    bounds = PerturbationBounds(mass=0.15, com=0.01, inertia=0.1)
    trues = {"b1": make_true_robot(b1, seed=101, bounds=bounds), "b1_z1": make_true_robot(b1_z1, seed=202, bounds=bounds)}
    cads = {"b1": b1, "b1_z1": b1_z1}
    train = DatasetCollection(tuple(random_state_dataset(cads[k], 256, rng, truth=t.robot, v_scale=0.5)
                                    for k, t in trues.items()))
    test = {k: random_state_dataset(cads[k], 256, rng, truth=t.robot, v_scale=0.5) for k, t in trues.items()}
    cfg = TrainingConfig(epochs=8, batch_size=128, lr=1e-2, seed=0)
    errors = {}
    for share in (True, False):
        model = HybridModel([b1, b1_z1], residual=False, friction=False, share_bodies=share, training=cfg).fit(train)
        assert (len(model.module_.body_theta) > 0) == share  # shared leg bodies, or none shared
        errors[share] = max(float(np.nanmean(nmse_per_joint(d.tau, model.decompose_robot(k, d.q, d.v, d.a).total)))
                            for k, d in test.items())
    assert errors[False] < 0.2 * errors[True], errors


def test_geometry_com_boxes_hold_the_cad_and_bound_the_corrected_chains(robots, rng):
    """Default CoM boxes come from the link geometry and contain the CAD CoMs; a correction that moves a
    chain's CoM out of its box is projected back (bodies moved with it, still consistent), with exact
    gradients through the shift."""
    from hybrid_felan.models.hybrid import mass_groups, _group_neutral_moments
    from hybrid_felan.robots.geometry import group_com_boxes

    robot = robots["b1_z1"]
    groups = mass_groups(robot, "chain")
    lo, hi = group_com_boxes(robot, [g["joint_ids"] for g in groups], margin=0.0)
    m_cad, h_cad = _group_neutral_moments(robot, groups)
    c_cad = h_cad / m_cad[:, None]
    assert np.all(lo < c_cad) and np.all(c_cad < hi)
    assert np.all(hi - lo < 1.0) and np.all(hi - lo > 0.05)  # metres: link-sized boxes
    default = HybridModel(robot, residual=False)
    np.testing.assert_allclose(default.module_.part("b1_z1").com_hi.numpy(), hi + 0.02, atol=1e-12)
    # tight boxes (±1 mm about the CAD CoM) and a correction that moves the arm's CoM by centimetres
    tight = HybridModel(robot, residual=False, com_lo=c_cad - 1e-3, com_hi=c_cad + 1e-3)
    m = tight.module_
    part = m.part("b1_z1")
    arm = [k for k, b in enumerate(part.bodies) if b["chain"] == "arm"]
    with torch.no_grad():
        for k in arm:
            key = part.bodies[k]["name"].replace(".", "_")
            theta = m.body_theta[key] if key in m.body_theta else part.own_theta[key]
            theta.copy_(torch.as_tensor(0.3 * rng.standard_normal(10)))
    pi, m_hat, h_hat = m.corrected_parameters("b1_z1")
    c_hat = (h_hat / m_hat[:, None]).detach().numpy()
    assert np.all(c_hat >= c_cad - 1e-3 - 1e-9) and np.all(c_hat <= c_cad + 1e-3 + 1e-9)
    arm_group = [g["name"] for g in groups].index("arm")
    assert np.abs(c_hat[arm_group] - c_cad[arm_group]).max() == pytest.approx(1e-3, abs=1e-9)  # on the box
    corrected = tight.corrected_robot()
    m_c, h_c = _group_neutral_moments(corrected, groups)
    np.testing.assert_allclose(m_c, m_hat.detach().numpy(), rtol=1e-12)
    np.testing.assert_allclose(h_c, h_hat.detach().numpy(), atol=1e-12)  # the bodies carry the projected CoM
    from hybrid_felan.conventions import pseudo_inertia
    heavy = corrected.inertial_parameters()[:, 0] > 0
    assert np.linalg.eigvalsh(pseudo_inertia(corrected.inertial_parameters()[heavy])).min() > 0
    # gradient through the projection and the shift against central differences
    key = part.bodies[arm[0]]["name"].replace(".", "_")
    theta = m.body_theta[key] if key in m.body_theta else part.own_theta[key]
    w = torch.as_tensor(rng.standard_normal(pi.shape))

    def f():
        return (m.corrected_parameters("b1_z1")[0] * w).sum()

    g, = torch.autograd.grad(f(), theta)
    fd = np.zeros(10)
    with torch.no_grad():
        for i in range(10):
            theta[i] += 1e-6
            up = float(f())
            theta[i] -= 2e-6
            down = float(f())
            theta[i] += 1e-6
            fd[i] = (up - down) / 2e-6
    np.testing.assert_allclose(g.numpy(), fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max())
    with pytest.raises(ConfigError, match="geometry"):
        HybridModel(robot, com_lo="geometry", com_hi=None)
