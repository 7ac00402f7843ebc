"""The hybrid model (CAD prior + consistent body corrections + chain residuals) and its NumPy evaluator."""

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
from hybrid_felan.conventions import friction_torque, pseudo_inertia
from hybrid_felan.data import DatasetCollection, TrajectoryDataset
from hybrid_felan.errors import ConfigError, DatasetError
from hybrid_felan.models import MODELS, model_family
from hybrid_felan.models.export import HybridEvaluator
from hybrid_felan.models.hybrid import (
    HybridModel, HybridSettings, body_parameters, group_neutral_moments, mass_groups, parameters_from_pseudo_inertia,
)
from hybrid_felan.models.lagrangian import base_bias_force
from hybrid_felan.models.metrics import nmse_per_joint
from hybrid_felan.models.training import TrainingConfig
from hybrid_felan.robots.geometry import group_com_boxes
from hybrid_felan.sim.true_robot import PerturbationBounds, make_true_robot

NO_TRAINING = TrainingConfig(epochs=0)


def _built(robots, settings: HybridSettings, rng=None, n: int = 16) -> HybridModel:
    """A hybrid fitted for zero epochs without the warm start: its freshly built module, CAD corrections."""
    rng = np.random.default_rng(0) if rng is None else rng
    robots = robots if isinstance(robots, tuple) else (robots,)
    sets = tuple(random_state_dataset(r, n, rng) for r in robots)
    data = sets[0] if len(sets) == 1 else DatasetCollection(sets)
    model = HybridModel(robots if len(robots) > 1 else robots[0], settings.replace(levenberg_marquardt=False, select_terms=False, holdout_fraction=0.0),
                        training=NO_TRAINING)
    return model.fit(data)


def _perturbed(robot, seed=0, scale=0.1, **kw) -> HybridModel:
    """A hybrid with random body coordinates θ, armature, Coulomb friction and residual weights (untrained)."""
    kw.setdefault("residual_scale", 0.5)
    model = _built(robot, HybridSettings(seed=seed, **kw))
    g = torch.Generator().manual_seed(seed)
    m = model.module_
    with torch.no_grad():
        for name in m.theta_names():
            m.get_parameter(name).copy_(scale * (2 * torch.rand(10, generator=g, dtype=torch.float64) - 1))
        for p in m.robots.values():
            if p.armature_raw is not None:
                p.armature_raw.copy_(torch.rand(p.armature_raw.shape, generator=g, dtype=torch.float64) - 4.0)
            if p.friction is not None:
                p.friction.raw_coulomb.fill_(-1.0)
    return model


def _true_data(robot, n, rng, seed=101, **kw):
    true = make_true_robot(robot, seed=seed, bounds=PerturbationBounds(mass=0.1, com=0.01, inertia=0.1), **kw)
    fr = lambda vj: friction_torque(vj, true.coulomb, true.viscous)  # noqa: E731
    return true, (lambda m: random_state_dataset(robot, m, rng, truth=true.robot, friction=fr, v_scale=0.5))


# ------------------------------------------------------------------ settings
def test_settings_are_strict_and_round_trip():
    s = HybridSettings(width=8, total_mass={"b1": 50.0}, freeze_chains=["FL"])
    assert s.freeze_chains == ("FL",)
    assert HybridSettings.from_dict(s.to_dict()) == s
    with pytest.raises(ConfigError, match=r"unknown keys \['correction'\] in hybrid settings; valid keys: width"):
        HybridSettings.from_dict({"correction": "mass"})
    with pytest.raises(ConfigError, match="'m_min_fraction' must be a number in \\(0, 1\\)"):
        HybridSettings(m_min_fraction=1.5)
    with pytest.raises(ConfigError, match="unknown activation 'swish'"):
        HybridSettings(activation="swish")
    with pytest.raises(ConfigError, match="com_lo and com_hi must both be 'geometry'"):
        HybridSettings(com_lo="geometry", com_hi=None)
    with pytest.raises(ConfigError, match="'total_mass' names unknown robots \\['go2'\\]"):
        HybridSettings(total_mass={"go2": 1.0}).per_robot("b1", ("b1",))
    with pytest.raises(ConfigError, match="'total_mass' must be a mapping robot name -> value"):
        HybridSettings(total_mass=50.0).per_robot("b1", ("b1", "b1_z1"))


def test_registry_lists_the_hybrid():
    assert "hybrid" in MODELS and model_family("hybrid") is HybridModel
    assert HybridModel.Settings is HybridSettings and HybridModel.multi_robot


# ------------------------------------------------------------------ invariants against Pinocchio
@pytest.mark.parametrize("name", ["b1_z1", "panda"])
def test_residual_off_at_cad_is_pinocchio(robots, rng, name):
    """θ = 0, no residual, no friction: Pinocchio's CAD model (+ the initial armature) to 1e-8, on the
    evaluation path, the training path (CAD rnea + regressor · Δπ + Δa·q̈) and the exported evaluator."""
    robot = robots[name]
    q = robot.random_configurations(40, rng)
    v, a = rng.standard_normal((40, robot.nv)), rng.standard_normal((40, robot.nv))
    for armature in (False, True):
        model = _built(robot, HybridSettings(residual=False, friction=False, armature=armature, armature_init=0.02))
        ref = robot.with_armature(robot.armature + 0.02) if armature else robot
        dec = model.decompose(q, v, a)
        np.testing.assert_allclose(dec.total, ref.rnea(q, v, a), atol=1e-8, rtol=0)
        np.testing.assert_allclose(dec.coriolis + dec.gravity, ref.nonlinear_effects(q, v), atol=1e-8, rtol=0)
        np.testing.assert_allclose(dec.gravity, ref.gravity(q), atol=1e-8, rtol=0)
        np.testing.assert_allclose(model.mass_matrix(q), ref.mass_matrix(q), atol=1e-8, rtol=0)
        m = model.module_
        batch = model.tensors(random_state_dataset(robot, 16, rng))
        pred = m.rigid_forces(name, m.rigid_correction(), batch["cad_rnea"], batch["Y"], batch["v"], batch["a"])
        np.testing.assert_allclose(pred.detach().numpy(),
                                   ref.rnea(batch["q"].numpy(), batch["v"].numpy(), batch["a"].numpy()), atol=1e-8)
        H, nle = model.export().evaluate(q[0], v[0])
        np.testing.assert_allclose(H, ref.mass_matrix(q[0]), atol=1e-8, rtol=0)
        np.testing.assert_allclose(nle, ref.nonlinear_effects(q[0], v[0]), atol=1e-8, rtol=0)


@pytest.mark.parametrize("name", ["b1_z1", "anymal_kinova"])
def test_mass_matrix_spd_branch_sparse_and_bodies_consistent(robots, rng, name):
    robot = robots[name]
    model = _perturbed(robot, seed=11, scale=0.3)
    q = robot.random_configurations(1000, rng)
    assert_spd_and_branch_sparse(model.mass_matrix(q), robot)
    # the residual alone is PSD with the same pattern, and changes no mass or first moment
    with torch.no_grad():
        dH = model.module_.residual_mass_matrix(name, torch.as_tensor(q[:50, 7:])).numpy()
    assert np.linalg.eigvalsh(dH).min() > -1e-12
    assert np.count_nonzero(dH[:, cross_chain_mask(robot)]) == 0
    assert np.count_nonzero(dH[:, :3, :]) == 0
    corrected = model.corrected_robot().inertial_parameters()
    assert np.abs(corrected - robot.inertial_parameters()).max() > 1e-3  # really moved
    for pi in corrected[corrected[:, 0] > 0]:
        J = pseudo_inertia(pi)
        assert np.linalg.eigvalsh(J).min() >= -1e-12 * np.abs(J).max()


def test_residual_coriolis_jvp_equals_full_jacobian(robots, rng):
    robot = robots["b1_z1"]
    net = _perturbed(robot, seed=2).module_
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


@pytest.mark.parametrize("name", ["b1_z1", "panda"])
def test_numpy_evaluator_equals_torch_model(robots, rng, tmp_path, name):
    robot = robots[name]
    model = _perturbed(robot, seed=12)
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
        np.testing.assert_allclose(ev.friction(v[i]), dec.friction[i], atol=1e-10, rtol=0)
        np.testing.assert_allclose(ev.rnea(q[i], v[i], a[i]), dec.total[i], atol=1e-10, rtol=0)
        cn = ev.chain_inertia(q[i])
        assert set(cn) == set(ci)
        for k in ci:
            np.testing.assert_allclose(cn[k].mass, ci[k].mass[i], rtol=1e-12)
            np.testing.assert_allclose(cn[k].first_moment, ci[k].first_moment[i], atol=1e-10)
            np.testing.assert_allclose(cn[k].rotational_inertia, ci[k].rotational_inertia[i], atol=1e-10)
            np.testing.assert_allclose(float(ci[k].mass[i]), masses[k], rtol=1e-10)
    # the training path (regressor, float64 here) equals the evaluated rigid part + armature + friction
    m = model.module_
    cols = np.concatenate([np.arange(10 * (b.joint_id - 1), 10 * b.joint_id) for b in m.part(name).bodies])
    Y = torch.as_tensor(robot.regressor(q, v, a)[..., cols])
    rigid = m.rigid_forces(name, m.rigid_correction(), torch.as_tensor(robot.rnea(q, v, a)), Y, torch.as_tensor(v),
                           torch.as_tensor(a))
    np.testing.assert_allclose(rigid.detach().numpy(), model.corrected_robot().rnea(q, v, a) + dec.friction,
                               atol=1e-9, rtol=0)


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
        v2 = v + 0.5 * dt * k1
        k2 = accel(pin.integrate(ev.model, q, 0.5 * dt * v), v2)
        v3 = v + 0.5 * dt * k2
        k3 = accel(pin.integrate(ev.model, q, 0.5 * dt * v2), v3)
        v4 = v + dt * k3
        k4 = accel(pin.integrate(ev.model, q, dt * v3), v4)
        q = pin.integrate(ev.model, q, dt / 6 * (v + 2 * v2 + 2 * v3 + v4))
        v = v + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    energy, power = np.array(energy), np.array(power)
    fd = (energy[2:] - energy[:-2]) / (2 * dt)
    assert np.abs(power).max() > 1e-2
    np.testing.assert_allclose(fd, power[1:-1], atol=2e-3 * np.abs(power).max())


# ------------------------------------------------------------------ body corrections and the projection
def test_body_parameters_are_consistent_and_cad_at_zero(robots):
    p = _built(robots["b1_z1"], HybridSettings()).module_.part("b1_z1")
    pi0 = body_parameters(torch.zeros(len(p.bodies), 10, dtype=torch.float64), p.sqrt_cad).numpy()
    np.testing.assert_allclose(pi0, p.pi_cad.numpy(), rtol=0, atol=1e-12 * np.abs(p.pi_cad.numpy()).max())
    theta = torch.randn(len(p.bodies), 10, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    pi = body_parameters(theta, p.sqrt_cad).numpy()
    for b in range(len(p.bodies)):
        J = pseudo_inertia(pi[b])
        assert np.linalg.eigvalsh(J).min() >= -1e-12 * np.abs(J).max()
        # the parameter map inverts Pinocchio's own pseudo-inertia
        np.testing.assert_allclose(pin.PseudoInertia.FromMatrix(J).toDynamicParameters(), pi[b], atol=1e-12, rtol=0)
        np.testing.assert_allclose(parameters_from_pseudo_inertia(torch.as_tensor(J)).numpy(), pi[b], atol=1e-13)
    lc = pin.LogCholeskyParameters(np.random.default_rng(0).standard_normal(10))
    np.testing.assert_allclose(parameters_from_pseudo_inertia(torch.as_tensor(lc.toPseudoInertia().toMatrix())).numpy(),
                               lc.toDynamicParameters(), atol=1e-10, rtol=1e-12)


def test_projection_keeps_the_total_mass_with_exact_gradients(robots, rng):
    robot = robots["b1_z1"]
    total = robot.total_mass * 1.05
    model = _perturbed(robot, seed=13, total_mass=total, friction=False)
    m = model.module_
    masses = model.chain_masses()
    assert set(masses) == {"base", *[c.name for c in robot.chains]}
    assert abs(sum(masses.values()) - total) < 1e-9
    assert abs(model.corrected_robot().inertial_parameters()[:, 0].sum() - total) < 1e-9
    theta = m.body_theta["arm_joint1"] if "arm_joint1" in m.body_theta else next(iter(m.body_theta.values()))
    w = torch.as_tensor(rng.standard_normal((len(m.part("b1_z1").bodies), 10)))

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
    loss, _ = m.loss(model.tensors(random_state_dataset(robot, 32, rng)))  # the loss reaches every body's θ
    loss.backward()
    assert all(t.grad is not None and float(t.grad.abs().max()) > 0 for t in m.body_theta.values())


def test_geometry_com_boxes_hold_the_cad_and_bound_the_corrected_chains(robots, rng):
    """Default CoM boxes come from the link geometry and contain the CAD CoMs; a correction that moves a
    chain's CoM out of its box is projected back (bodies moved with it, still consistent)."""
    robot = robots["b1_z1"]
    groups = mass_groups(robot)
    lo, hi = group_com_boxes(robot, [g.joint_ids for g in groups], margin=0.0)
    m_cad, h_cad = group_neutral_moments(robot, groups)
    c_cad = h_cad / m_cad[:, None]
    assert np.all(lo < c_cad) and np.all(c_cad < hi)
    assert np.all(hi - lo < 1.0) and np.all(hi - lo > 0.05)  # metres: link-sized boxes
    default = _built(robot, HybridSettings(residual=False))
    np.testing.assert_allclose(default.module_.part("b1_z1").com_hi.numpy(), hi + 0.02, atol=1e-12)
    tight = _built(robot, HybridSettings(residual=False, com_lo=c_cad - 1e-3, com_hi=c_cad + 1e-3))
    m = tight.module_
    part = m.part("b1_z1")
    with torch.no_grad():
        for b in part.bodies:
            if b.chain == "arm":
                m.get_parameter(b.parameter).copy_(torch.as_tensor(0.3 * rng.standard_normal(10)))
    _, m_hat, h_hat = m.corrected_parameters("b1_z1")
    c_hat = (h_hat / m_hat[:, None]).detach().numpy()
    assert np.all(c_hat >= c_cad - 1e-3 - 1e-9) and np.all(c_hat <= c_cad + 1e-3 + 1e-9)
    arm = [g.name for g in groups].index("arm")
    assert np.abs(c_hat[arm] - c_cad[arm]).max() == pytest.approx(1e-3, abs=1e-9)  # on the box
    corrected = tight.corrected_robot()
    m_c, h_c = group_neutral_moments(corrected, groups)
    np.testing.assert_allclose(m_c, m_hat.detach().numpy(), rtol=1e-12)
    np.testing.assert_allclose(h_c, h_hat.detach().numpy(), atol=1e-12)  # the bodies carry the projected CoM
    heavy = corrected.inertial_parameters()[:, 0] > 0
    assert np.linalg.eigvalsh(pseudo_inertia(corrected.inertial_parameters()[heavy])).min() > 0


# ------------------------------------------------------------------ the loss and the warm start
def test_loss_is_the_squared_norm_of_the_residuals_with_its_priors(robots, rng):
    """``loss = |r|²`` = torque term + ``parameter_prior·mean θ²`` + ``chain_mass_prior·mean((m̂−m)/m)²``."""
    robot = robots["b1"]
    data = random_state_dataset(robot, 16, rng)
    base = _perturbed(robot, seed=14, parameter_prior=0.0, chain_mass_prior=0.0)
    plain, _ = base.module_.loss(base.tensors(data))
    model = _perturbed(robot, seed=14, parameter_prior=2.0, chain_mass_prior=3.0)
    m = model.module_
    batch = model.tensors(data)
    loss, logs = m.loss(batch)
    theta = torch.cat([m.get_parameter(n).detach() for n in m.theta_names()])
    cad = {c: float(ci.mass) for c, ci in robot.chain_inertia(robot.neutral()).items()}
    masses = model.chain_masses()
    rel = np.mean([((masses[c] - cad[c]) / cad[c]) ** 2 for c in masses])
    assert logs["parameter_prior"] == pytest.approx(float(theta.pow(2).mean()), rel=1e-12)
    assert logs["chain_mass_prior"] == pytest.approx(rel, rel=1e-9)
    assert float(loss - plain) == pytest.approx(2.0 * float(theta.pow(2).mean()) + 3.0 * rel, rel=1e-9)
    r = m.residuals(batch)
    assert float(r @ r) == pytest.approx(float(loss), rel=1e-12)
    # the torque term by hand: mean over rows and samples of ((τ̂ − τ)/σ)²
    pred = model.predict(data.q, data.v, data.a)
    scale = m.part("b1").tau_scale.numpy()
    assert logs["torque"] == pytest.approx(np.mean(((pred - data.tau) / scale) ** 2), rel=1e-9)


def test_unknown_rows_do_not_enter_the_loss(robots, rng):
    """A floating-base data set without contact forces or a contact-free flag: only the rows no foot contact
    reaches (the arm's) are known, and the others do not change the loss; none known is an error."""
    b1_z1, b1 = robots["b1_z1"], robots["b1"]
    d = random_state_dataset(b1_z1, 16, rng)
    plain = TrajectoryDataset(t=d.t, q=d.q, v=d.v, a=d.a, tau=d.tau, robot=d.robot, trajectory=d.trajectory)
    model = _built(b1_z1, HybridSettings(residual=False))
    batch = model.tensors(plain)
    arm = b1_z1.chain("arm").v_slice
    expected = np.zeros(b1_z1.nv)
    expected[arm] = 1.0
    np.testing.assert_array_equal(batch["mask"].numpy(), np.broadcast_to(expected, (16, b1_z1.nv)))
    before = float(model.module_.loss(batch)[0])
    batch["tau"][:, :arm.start] += 100.0
    assert float(model.module_.loss(batch)[0]) == pytest.approx(before, rel=1e-12)
    d1 = random_state_dataset(b1, 8, rng)
    with pytest.raises(DatasetError, match="no generalised-force row is known"):
        _built(b1, HybridSettings()).tensors(TrajectoryDataset(t=d1.t, q=d1.q, v=d1.v, a=d1.a, tau=d1.tau,
                                                                robot="b1", trajectory=d1.trajectory))


def test_warm_start_runs_least_squares_on_the_model_residuals(robots, rng):
    """The Levenberg–Marquardt warm start (``fit`` with no epoch) lowers the model's own loss monotonically,
    far below its start at CAD, and leaves the model at its last value."""
    robot = robots["b1"]
    _, make = _true_data(robot, 0, rng, seed=3, armature=0.01, coulomb=0.2, viscous=0.05)
    train = make(256)
    model = HybridModel(robot, HybridSettings(residual=False, lm_iterations=8, holdout_fraction=0.0),
                        training=NO_TRAINING).fit(train)
    at_cad = HybridModel(robot, HybridSettings(residual=False, levenberg_marquardt=False), training=NO_TRAINING)
    tensors = at_cad.fit(train).tensors(train)
    out = model.warm_start_
    assert out.losses[0] == pytest.approx(float(at_cad.module_.loss(tensors)[0]), rel=1e-9)
    assert all(b < a for a, b in zip(out.losses[:-1], out.losses[1:])) and out.losses[-1] < 0.05 * out.losses[0]
    assert float(model.module_.loss(tensors)[0]) == pytest.approx(out.losses[-1], rel=1e-9)
    assert out.n_samples == 256 and out.n_variables == len(model.module_.theta_names()) * 10 + 3 * 12
    assert out.njev <= 8


def test_fit_recovers_the_true_robot(robots, rng):
    """Data of a perturbed true robot (masses, CoMs, inertias, armature, friction): the fitted hybrid predicts
    held-out data far better than CAD and than Adam alone, keeps every body consistent, and gets the total
    mass exactly when it is given."""
    robot = robots["b1_z1"]
    true, make = _true_data(robot, 0, rng, armature=0.01, coulomb=0.3, viscous=0.05)
    train, test = make(512), make(512)
    total = float(true.robot.inertial_parameters()[:, 0].sum())
    cfg = TrainingConfig(epochs=10, batch_size=128, lr=1e-2, seed=0)
    nmse = lambda pred: float(np.nanmean(nmse_per_joint(test.tau, pred)))  # noqa: E731
    cad_err = nmse(robot.rnea(test.q, test.v, test.a))
    model = HybridModel(robot, HybridSettings(residual=False, total_mass=total, lm_iterations=10),
                        training=cfg).fit(train)
    adam = HybridModel(robot, HybridSettings(residual=False, total_mass=total, levenberg_marquardt=False),
                       training=cfg).fit(train)
    err = nmse(model.predict(test.q, test.v, test.a))
    assert err < 0.01 * cad_err and err < 0.5 * nmse(adam.predict(test.q, test.v, test.a))
    assert abs(sum(model.chain_masses().values()) / total - 1) < 1e-9
    corrected = model.corrected_robot()
    for pi in corrected.inertial_parameters()[corrected.inertial_parameters()[:, 0] > 0]:
        J = pseudo_inertia(pi)
        assert np.linalg.eigvalsh(J).min() >= -1e-12 * np.abs(J).max()
    assert np.all(corrected.armature >= 0) and (corrected.armature - robot.armature).mean() > 5e-3  # true 1e-2


def test_warm_start_true_continues_and_a_new_fit_restarts(robots, rng):
    robot = robots["b1"]
    data = random_state_dataset(robot, 64, rng)
    cfg = TrainingConfig(epochs=1, batch_size=64, seed=0)
    model = HybridModel(robot, HybridSettings(levenberg_marquardt=False), training=cfg, warm_start=True).fit(data)
    first = {k: v.clone() for k, v in model.module_.state_dict().items()}
    module = model.module_
    model.fit(data)
    assert model.module_ is module and any(not torch.equal(first[k], v) for k, v in module.state_dict().items())
    fresh = HybridModel(robot, HybridSettings(levenberg_marquardt=False), training=cfg).fit(data).fit(data)
    for k, v in fresh.module_.state_dict().items():
        assert torch.equal(v, first[k]), k


# ------------------------------------------------------------------ several robots
def test_multi_robot_hybrid_shares_chain_residuals(robots, rng):
    b1, b1_z1 = robots["b1"], robots["b1_z1"]
    data = DatasetCollection((random_state_dataset(b1, 64, rng), random_state_dataset(b1_z1, 64, rng)))
    model = HybridModel((b1, b1_z1), HybridSettings(levenberg_marquardt=False),
                        training=TrainingConfig(epochs=1, batch_size=64, seed=0)).fit(data)
    assert set(model.module_.nets) == {"FL", "FR", "RL", "RR", "arm"}
    d = data["b1_z1"]
    assert model.for_robot("b1_z1").decompose(d.q, d.v, d.a).total.shape == (64, 24)
    ev1, ev2 = model.export("b1"), model.export("b1_z1")
    assert ev1.nv == 18 and ev2.nv == 24
    with pytest.raises(ConfigError, match="has robots \\['b1', 'b1_z1'\\]"):
        model.export()
    with pytest.raises(ConfigError, match="use for_robot"):
        model.predict(d.q, d.v, d.a)


def test_per_robot_body_corrections_fit_two_different_robots(robots, rng):
    """Two physically different quadrupeds (independently perturbed legs): one body correction per robot
    (``share_bodies=False``) fits both far better than corrections shared by body name."""
    b1, b1_z1 = robots["b1"], robots["b1_z1"]
    bounds = PerturbationBounds(mass=0.15, com=0.01, inertia=0.1)
    trues = {"b1": make_true_robot(b1, seed=101, bounds=bounds),
             "b1_z1": make_true_robot(b1_z1, seed=202, bounds=bounds)}
    cads = {"b1": b1, "b1_z1": b1_z1}
    train = DatasetCollection(tuple(random_state_dataset(cads[k], 256, rng, truth=t.robot, v_scale=0.5)
                                    for k, t in trues.items()))
    test = {k: random_state_dataset(cads[k], 256, rng, truth=t.robot, v_scale=0.5) for k, t in trues.items()}
    cfg = TrainingConfig(epochs=2, batch_size=128, lr=1e-2, seed=0)
    errors = {}
    for share in (True, False):
        model = HybridModel((b1, b1_z1), HybridSettings(residual=False, friction=False, share_bodies=share,
                                                        lm_iterations=12, holdout_fraction=0.0), training=cfg).fit(train)
        assert (len(model.module_.body_theta) > 0) == share
        errors[share] = max(float(np.nanmean(nmse_per_joint(d.tau, model.for_robot(k).predict(d.q, d.v, d.a))))
                            for k, d in test.items())
    assert errors[False] < 0.2 * errors[True], errors


def test_chains_from_reuses_and_freezes_b1_legs_in_b1_z1(robots, rng, tmp_path):
    b1, b1_z1 = robots["b1"], robots["b1_z1"]
    cfg = TrainingConfig(epochs=1, batch_size=64, seed=0)
    src = HybridModel(b1, HybridSettings(seed=1, levenberg_marquardt=False), training=cfg)
    src.fit(random_state_dataset(b1, 64, rng)).save(tmp_path / "b1")
    legs = ("FL", "FR", "RL", "RR")
    dst = HybridModel(b1_z1, HybridSettings(seed=2, freeze_chains=legs, chains_from=str(tmp_path / "b1"),
                                            lm_iterations=4),
                      training=cfg).fit(random_state_dataset(b1_z1, 64, rng))
    assert set(dst.loaded_chains_) == set(legs)
    s, d = dict(src.module_.named_parameters()), dict(dst.module_.named_parameters())
    for leg in legs:
        names = dst.module_.chain_parameter_names(leg)
        assert sum(n.startswith("body_theta.") for n in names) == 3  # the leg's three bodies
        for n in names:
            assert torch.equal(s[n], d[n]) and not d[n].requires_grad, n
    assert d["nets.arm.layers.0.weight"].requires_grad
    with pytest.raises(ConfigError, match="unknown chain 'tail'"):
        HybridModel(b1, HybridSettings(freeze_chains=("tail",)), training=cfg).fit(random_state_dataset(b1, 8, rng))
    with pytest.raises(ConfigError, match="chains_from: no weights file"):
        HybridModel(b1, HybridSettings(chains_from=str(tmp_path / "none")), training=cfg).fit(
            random_state_dataset(b1, 8, rng))
