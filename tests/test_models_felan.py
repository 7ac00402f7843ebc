"""FeLaN and modular FeLaN: structure (SPD, branch sparsity, factor), Lagrangian terms, energy, reuse."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch
from torch.autograd.functional import jacobian

from _model_data import cross_chain_mask, one_torch_thread, random_state_dataset  # noqa: F401 (autouse fixture)
from hybrid_felan.data import DatasetCollection
from hybrid_felan.errors import ConfigError, NotFittedError
from hybrid_felan.models import FeLaN, FeLaNSettings, ModularFeLaN, ModularFeLaNSettings, load
from hybrid_felan.models.felan import FeLaNNetwork, robot_layout
from hybrid_felan.models.lagrangian import base_bias_force, spatial_inertia
from hybrid_felan.models.training import TrainingConfig


def _network(robot, modular, seed=0, diag_eps=1e-4):
    common = dict(width=16, depth=2, seed=seed, total_mass_guess=robot.total_mass, diag_eps=diag_eps)
    settings = ModularFeLaNSettings(w_m=1e-3, **common) if modular else FeLaNSettings(**common)
    net = FeLaNNetwork([robot_layout(robot)], settings)
    if modular:  # a visible per-robot armature (the modular default), so the factor has to fold it in
        with torch.no_grad():
            net.robots[robot.name].armature_raw.fill_(-2.0)
    return net


@pytest.mark.parametrize("name", ["b1_z1", "anymal_kinova"])
@pytest.mark.parametrize("modular", [True, False])
def test_mass_matrix_spd_and_exactly_branch_sparse(robots, rng, name, modular):
    robot = robots[name]
    net = _network(robot, modular)
    q = torch.as_tensor(robot.random_configurations(1000, rng))
    with torch.no_grad():
        H = net.composite_terms(name, q[:, 7:])["H"]
    assert torch.equal(H, H.transpose(1, 2))
    assert torch.linalg.eigvalsh(H).min() > 0
    off = cross_chain_mask(robot)
    assert off.any()
    assert torch.count_nonzero(H[:, torch.as_tensor(off)]) == 0  # exact zeros between chains
    # the reordered factor: lower triangular, LᵀL = H, same sparsity
    with torch.no_grad():
        L = net.factor(name, q[:20, 7:])
    assert torch.count_nonzero(torch.triu(L, 1)) == 0
    torch.testing.assert_close(L.transpose(1, 2) @ L, H[:20], atol=1e-10, rtol=1e-10)
    assert torch.count_nonzero(L[:, torch.as_tensor(off)]) == 0


@pytest.mark.parametrize("modular", [True, False])
def test_jvp_coriolis_equals_full_jacobian(robots, rng, modular):
    robot = robots["b1_z1"]
    net = _network(robot, modular)
    q = torch.as_tensor(robot.random_configurations(3, rng))
    v = torch.as_tensor(rng.standard_normal((3, robot.nv)))
    a = torch.zeros_like(v)
    out = net.terms("b1_z1", q, v, a)
    for b in range(3):
        Hfun = lambda x: net.composite_terms("b1_z1", x[None])["H"][0]  # noqa: E731
        # (nv, nv, n_j): the tensor the models never build
        dH = jacobian(Hfun, q[b, 7:], vectorize=True, strategy="forward-mode")
        H = Hfun(q[b, 7:])
        cor = torch.einsum("ijk,k,j->i", dH, v[b, 6:], v[b])
        cor[6:] -= 0.5 * torch.einsum("i,ijk,j->k", v[b], dH, v[b])
        cor[:6] += base_bias_force(v[b, :6], (H @ v[b])[:6])
        torch.testing.assert_close(out["coriolis"][b].detach(), cor.detach(), atol=1e-10, rtol=0)


def test_modular_composite_is_the_sum_of_chains(robots, rng):
    robot = robots["b1_z1"]
    model = _untrained(ModularFeLaN(robot, ModularFeLaNSettings(seed=3, total_mass_guess=robot.total_mass)), rng)
    q = robot.random_configurations(4, rng)
    ci = model.chain_inertia(q)
    assert set(ci) == {"base", *[c.name for c in robot.chains]}
    H = model.mass_matrix(q)
    m = sum(c.mass for c in ci.values())
    h = sum(c.first_moment for c in ci.values())
    inertia = sum(c.rotational_inertia for c in ci.values())
    np.testing.assert_allclose(H[:, 0, 0], m, rtol=1e-12)
    np.testing.assert_allclose(H[:, 4, 2], -h[:, 0], atol=1e-12)  # [h]× in the angular-linear block
    np.testing.assert_allclose(H[:, 3:6, 3:6], inertia, atol=1e-12)
    # eq. 19 holds by construction: λmax(U_k) < m_k
    with torch.no_grad():
        t = model.module_.composite_terms("b1_z1", torch.as_tensor(q[:, 7:]))
    for name, d in t["chains"].items():
        assert (torch.linalg.eigvalsh(d["U"])[:, -1] < d["m"]).all()


def _simulate_free_motion(accel, q0, v0, model, dt, steps):
    """RK4 in ν with Pinocchio's exponential map for q; returns the visited (q, v)."""
    qs, vs = [q0], [v0]
    q, v = q0, v0
    for _ in range(steps):
        k1 = accel(q, v)
        q2, v2 = pin.integrate(model, q, 0.5 * dt * v), v + 0.5 * dt * k1
        k2 = accel(q2, v2)
        q3, v3 = pin.integrate(model, q, 0.5 * dt * v2), v + 0.5 * dt * k2
        k3 = accel(q3, v3)
        q4, v4 = pin.integrate(model, q, dt * v3), v + dt * k3
        k4 = accel(q4, v4)
        q = pin.integrate(model, q, dt / 6 * (v + 2 * v2 + 2 * v3 + v4))
        v = v + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        qs.append(q)
        vs.append(v)
    return np.array(qs), np.array(vs)


def test_energy_balance_along_free_motion(robots, rng):
    """d/dt(½νᵀHν) + dP/dt = νᵀ(Sᵀτ − friction) (τ = 0: free motion with friction), by central differences."""
    robot = robots["b1"]
    net = _network(robot, True, seed=5, diag_eps=0.05)  # well-conditioned H: a non-stiff free motion
    with torch.no_grad():  # viscous friction only: Coulomb's tanh(q̇/0.01) is too stiff for this step
        net.robots["b1"].friction.raw_coulomb.fill_(-40.0)
        net.robots["b1"].friction.raw_viscous.fill_(-2.0)
    name = "b1"

    cache = {}

    def terms(q, v):
        key = (q.tobytes(), v.tobytes())
        if key not in cache:
            t = net.terms(name, torch.as_tensor(q)[None], torch.as_tensor(v)[None],
                          torch.zeros(1, robot.nv, dtype=torch.float64))
            cache[key] = {k: t[k].detach().numpy()[0] for k in ("coriolis", "gravity", "friction")}
            with torch.no_grad():
                cache[key]["H"] = net.composite_terms(name, torch.as_tensor(q)[None, 7:])["H"][0].numpy()
        return cache[key]

    def accel(q, v):
        t = terms(q, v)
        return np.linalg.solve(t["H"], -(t["coriolis"] + t["gravity"] + t["friction"]))

    q0 = robot.random_configurations(1, rng)[0]
    v0 = 0.3 * rng.standard_normal(robot.nv)
    dt = 1e-4
    qs, vs = _simulate_free_motion(accel, q0, v0, robot.model, dt, 40)
    with torch.no_grad():
        potential = net.potential(name, torch.as_tensor(qs)).numpy()
    energy, power = [], []
    for q, v, P in zip(qs, vs, potential):
        t = terms(q, v)
        energy.append(0.5 * v @ t["H"] @ v + P)
        power.append(-v @ t["friction"])
    energy, power = np.array(energy), np.array(power)
    fd = (energy[2:] - energy[:-2]) / (2 * dt)
    assert np.abs(power).max() > 1e-2
    np.testing.assert_allclose(fd, power[1:-1], atol=2e-3 * np.abs(power).max())


def _quick(epochs=2, seed=0):
    return TrainingConfig(epochs=epochs, batch_size=128, lr=3e-3, seed=seed)


def _untrained(model, rng):
    """``model`` fitted for zero epochs: its seeded initial weights (structural checks need no training)."""
    model.training = TrainingConfig(epochs=0)
    return model.fit(random_state_dataset(model.robots[0], 8, rng))


def test_fit_same_seed_same_weights_and_unfitted_raises(robots, rng):
    robot = robots["b1"]
    data = random_state_dataset(robot, 256, rng)
    with pytest.raises(NotFittedError):
        ModularFeLaN(robot).predict(data.q, data.v, data.a)
    settings = ModularFeLaNSettings(seed=1, total_mass_guess=50.0)
    a = ModularFeLaN(robot, settings, training=_quick()).fit(data)
    b = ModularFeLaN(robot, settings, training=_quick()).fit(data)
    for (ka, pa), (kb, pb) in zip(a.module_.state_dict().items(), b.module_.state_dict().items()):
        assert ka == kb and torch.equal(pa, pb), ka
    c = _untrained(ModularFeLaN(robot, settings.replace(seed=2)), rng)
    assert not torch.equal(c.module_.chain_nets["FL"].layers[0].weight, a.module_.chain_nets["FL"].layers[0].weight)
    assert a.history_.epochs_run == 2
    assert a.history_.train_loss[-1] < a.history_.train_loss[0]
    pred = a.predict(data.q, data.v, data.a)
    assert pred.shape == data.tau.shape and np.isfinite(pred).all()


def test_chain_reuse_b1_to_b1_z1(robots, rng, tmp_path):
    """Leg chains trained on b1 load into a b1_z1 model; only the arm trains there."""
    b1, b1_z1 = robots["b1"], robots["b1_z1"]
    src = ModularFeLaN(b1, ModularFeLaNSettings(seed=4, total_mass_guess=50.0), training=_quick(1))
    src.fit(random_state_dataset(b1, 128, rng))
    src.save(tmp_path / "b1")
    legs = ("FL", "FR", "RL", "RR")
    settings = ModularFeLaNSettings(seed=9, total_mass_guess=55.0, freeze_chains=legs, chains_from=str(tmp_path / "b1"))
    arm_before = _untrained(ModularFeLaN(b1_z1, settings), rng).module_.chain_nets["arm"].layers[0].weight.clone()
    dst = ModularFeLaN(b1_z1, settings, training=_quick(2))
    dst.fit(random_state_dataset(b1_z1, 128, rng))
    assert set(dst.loaded_chains_) == set(legs)
    for leg in legs:
        for p_src, p_dst in zip(src.module_.chain_nets[leg].parameters(), dst.module_.chain_nets[leg].parameters()):
            assert torch.equal(p_src, p_dst)
        assert torch.equal(src.module_.chain_raw_mass[leg], dst.module_.chain_raw_mass[leg])
    assert not torch.equal(arm_before, dst.module_.chain_nets["arm"].layers[0].weight)
    # the reused leg blocks of H are those of the b1 model at the same leg joints
    q1 = b1.random_configurations(3, rng)
    q2 = b1_z1.random_configurations(3, rng)
    q2[:, 7:7 + 12] = q1[:, 7:]
    H1, H2 = src.mass_matrix(q1), dst.mass_matrix(q2)
    # the leg networks' blocks are the same; each robot adds its own (learned) motor armature
    a1 = np.diag(src.module_.robots["b1"].armature.detach().numpy())
    a2 = np.diag(dst.module_.robots["b1_z1"].armature.detach().numpy()[:12])
    np.testing.assert_allclose(H1[:, 6:, 6:] - a1, H2[:, 6:18, 6:18] - a2, rtol=0, atol=1e-15)
    with pytest.raises(ConfigError, match="valid chains"):
        ModularFeLaN(b1, ModularFeLaNSettings(freeze_chains=("tail",)))
    with pytest.raises(ConfigError, match="is not a saved model folder"):
        ModularFeLaN(b1, ModularFeLaNSettings(chains_from=str(tmp_path)), training=_quick(1)).fit(
            random_state_dataset(b1, 16, rng))


def test_multi_robot_modular_shares_leg_networks(robots, rng):
    b1, b1_z1 = robots["b1"], robots["b1_z1"]
    data = DatasetCollection((random_state_dataset(b1, 96, rng), random_state_dataset(b1_z1, 96, rng)))
    model = ModularFeLaN([b1, b1_z1], ModularFeLaNSettings(w_m=1e-3, seed=0, total_mass_guess=50.0),
                         training=_quick(1)).fit(data)
    assert set(model.module_.chain_nets) == {"FL", "FR", "RL", "RR", "arm"}
    assert set(model.module_.robots) == {"b1", "b1_z1"}
    assert model.history_.logs[0]["mass"] > 0
    d1 = model.for_robot("b1").decompose(data["b1"].q, data["b1"].v, data["b1"].a)
    d2 = model.for_robot("b1_z1").decompose(data["b1_z1"].q, data["b1_z1"].v, data["b1_z1"].a)
    with pytest.raises(ConfigError, match="use for_robot"):
        model.predict(data["b1"].q, data["b1"].v, data["b1"].a)
    assert d1.total.shape == (96, 18) and d2.total.shape == (96, 24)
    # the original FeLaN is one robot only
    with pytest.raises(ConfigError):
        FeLaNNetwork([robot_layout(b1), robot_layout(b1_z1)], FeLaNSettings())
    with pytest.raises(ConfigError, match="one robot only"):
        FeLaN((b1, b1_z1))
    felan = FeLaN(b1, FeLaNSettings(total_mass_guess=50.0), training=_quick(1)).fit(data["b1"])
    assert set(felan.chain_inertia(b1.neutral())) == {"total"}


def test_save_load_roundtrip(robots, rng, tmp_path):
    robot = robots["b1"]
    model = FeLaN(robot, FeLaNSettings(seed=2, total_mass_guess=50.0), training=_quick(1))
    model.fit(random_state_dataset(robot, 64, rng))
    model.save(tmp_path / "m")
    again = load(tmp_path / "m")
    assert isinstance(again, FeLaN) and again.settings.seed == 2 and again.is_fitted
    assert again.training == model.training
    q = robot.random_configurations(3, rng)
    np.testing.assert_array_equal(model.mass_matrix(q), again.mass_matrix(q))
    (tmp_path / "m" / "weights.pt").unlink()
    with pytest.raises(ConfigError, match="no weights file"):
        load(tmp_path / "m")
    with pytest.raises(ConfigError, match="no saved model"):
        load(tmp_path / "nothing")


def _rotational_schur(M: np.ndarray, AtA: np.ndarray) -> np.ndarray:
    """Rotational Schur complement of ``M − AᵀA`` (6×6, ``[linear; angular]``)."""
    S = M - AtA
    return S[3:, 3:] - S[3:, :3] @ np.linalg.solve(S[:3, :3], S[:3, 3:])


def _triangle_gap(P: np.ndarray) -> float:
    """``min_i (p_j + p_k − p_i)`` over P's eigenvalues: ≥ 0 iff P is a rigid body's rotational inertia."""
    p = np.linalg.eigvalsh(P)
    return float(p.sum() - 2 * p.max())


@pytest.mark.parametrize("form", ["cholesky", "inertia"])
def test_chain_schur_complement_forms(robots, rng, form):
    """Each chain's ``M_k − A_kᵀA_k`` is PSD with the chosen rotational Schur form; the true b1's legs need
    the general (Cholesky) form: their articulated inertia seen from the base breaks the triangle inequality,
    which the inertia form ``tr(Σ)·1 − Σ`` always satisfies."""
    robot = robots["b1"]
    q = robot.random_configurations(50, rng)
    # independent truth: Pinocchio's composite chain inertias and mass matrix of the CAD b1
    H = robot.mass_matrix(q)
    ci = robot.chain_inertia(q)
    gaps = []
    for c in robot.chains:
        s = c.v_slice
        Hkb = H[:, s, :6]
        AtA = np.einsum("bki,bkl,blj->bij", Hkb, np.linalg.inv(H[:, s, s]), Hkb)
        M = np.zeros((len(q), 6, 6))
        mk, hk, Ik = ci[c.name].mass, ci[c.name].first_moment, ci[c.name].rotational_inertia
        hx = np.array([[[0, -h[2], h[1]], [h[2], 0, -h[0]], [-h[1], h[0], 0]] for h in hk])
        M[:, :3, :3] = mk[:, None, None] * np.eye(3)
        M[:, :3, 3:] = -hx
        M[:, 3:, :3] = hx
        M[:, 3:, 3:] = Ik
        gaps += [_triangle_gap(_rotational_schur(M[b], AtA[b])) for b in range(len(q))]
    assert min(gaps) < -1e-3  # kg·m²: not representable by the inertia form
    # the model's chains: PSD Schur complements of the requested form
    model = _untrained(ModularFeLaN(robot, ModularFeLaNSettings(seed=1, total_mass_guess=robot.total_mass,
                                                                schur_form=form)), rng)
    with torch.no_grad():
        t = model.module_.composite_terms("b1", torch.as_tensor(q[:, 7:]))
    for name, d in t["chains"].items():
        M = torch.stack([torch.as_tensor(_spatial(d["m"][b], d["h"][b], d["I"][b])) for b in range(len(q))])
        AtA = (d["A"].transpose(-1, -2) @ d["A"]).numpy()
        for b in range(len(q)):
            P = _rotational_schur(M[b].numpy(), AtA[b])
            assert np.linalg.eigvalsh(P).min() > -1e-10
            if form == "inertia":
                assert _triangle_gap(P) > -1e-10
    with pytest.raises(ConfigError, match="schur_form"):
        ModularFeLaNSettings(schur_form="diagonal")


def _spatial(m, h, inertia):
    return spatial_inertia(torch.as_tensor(m), torch.as_tensor(h), torch.as_tensor(inertia)).numpy()


def test_the_initial_total_mass_defaults_to_the_cad_models(b1, rng):
    """``total_mass_guess=None`` (the default) starts the networks at the CAD total mass (55.7 kg for b1), not at
    a fixed 10 kg; a given guess is still taken. One epoch at a vanishing learning rate leaves the start."""
    data = random_state_dataset(b1, 64, rng)
    still = TrainingConfig(epochs=1, lr=1e-12, val_fraction=0.0, seed=0)
    for cls, settings, expected in ((FeLaN, FeLaNSettings(seed=0), b1.total_mass),
                                    (FeLaN, FeLaNSettings(seed=0, total_mass_guess=30.0), 30.0),
                                    (ModularFeLaN, ModularFeLaNSettings(seed=0), b1.total_mass)):
        model = cls(b1, settings, training=still).fit(data)
        mass = sum(float(c.mass) for c in model.chain_inertia(b1.neutral()).values())
        assert mass == pytest.approx(expected, rel=1e-3), (settings, mass)
