"""The NumPy evaluators (``hybrid_felan.models.export``) against the torch modules, finite differences and
Pinocchio; the Dynamics protocol, single and batched; the one file format; threads; the torch-free import."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading

import numpy as np
import pinocchio as pin
import pytest
import torch

from hybrid_felan.dynamics import Dynamics
from hybrid_felan.errors import ConfigError
from hybrid_felan.models import load
from hybrid_felan.models.delan import DeLaNNetwork, DeLaNSettings
from hybrid_felan.models.export import (
    EVALUATORS,
    NUMPY_ACTIVATIONS,
    HybridEvaluator,
    export_delan,
    export_felan,
    load_evaluator,
)
from hybrid_felan.models.lagrangian import perturb_parameters
from hybrid_felan.models.felan import FeLaNNetwork, FeLaNSettings, ModularFeLaNSettings, robot_layout
from hybrid_felan.robots import RobotModel

TERMS = ("inertial", "coriolis", "gravity", "friction")


@pytest.fixture(scope="module")
def bots() -> dict[str, RobotModel]:
    return {name: RobotModel.from_name(name) for name in ("panda", "b1", "b1_z1")}


def _perturb(module, seed: int, scale: float = 0.3):
    return perturb_parameters(module, seed=seed, scale=scale)


def _close(actual, expected, rtol=1e-12):
    """Equal to ``rtol`` relative to the largest entry (float64 rounding of different operation orders)."""
    expected = np.asarray(expected)
    np.testing.assert_allclose(actual, expected, rtol=0, atol=rtol * max(1.0, float(np.abs(expected).max())))


def _delan(friction: bool, seed: int = 1):
    return _perturb(DeLaNNetwork(7, DeLaNSettings(width=32, depth=2, friction=friction, seed=seed)), seed + 10)


def _felan(bots, settings, names, seed: int = 3):
    return _perturb(FeLaNNetwork([robot_layout(bots[n]) for n in names], settings), seed)


def _samples(robot_or_n, n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    if isinstance(robot_or_n, int):
        q = rng.uniform(-2, 2, (n, robot_or_n))
        nv = robot_or_n
    else:
        q, nv = robot_or_n.random_configurations(n, rng), robot_or_n.nv
    return q, rng.standard_normal((n, nv)), rng.standard_normal((n, nv))


def _random_hybrid(robot: RobotModel, seed: int = 0, scale: float = 0.3) -> HybridEvaluator:
    """A hybrid evaluator with random residual networks, perturbed body parameters and friction."""
    rng = np.random.default_rng(seed)
    nets = {}
    for c in robot.chains:
        n = c.nv
        dims = [n, 8, 8, n * (n + 1) // 2 + (3 * n if robot.floating_base else 0)]
        nets[c.name] = [(scale * rng.standard_normal((o, i)), scale * rng.standard_normal(o))
                        for i, o in zip(dims[:-1], dims[1:])]
    params = robot.inertial_parameters() * (1 + 0.05 * rng.uniform(-1, 1, (robot.model.nbodies - 1, 1)))
    return HybridEvaluator(robot, inertial_parameters=params, networks=nets, activation="softplus",
                           base_factor=0.1 * rng.standard_normal(6) if robot.floating_base else None,
                           coulomb=rng.uniform(0, 1, robot.n_actuated), viscous=rng.uniform(0, 1, robot.n_actuated))


# ---------------------------------------------------------------------------------------------- against torch
@pytest.mark.parametrize("friction", [False, True])
def test_delan_evaluator_equals_torch(friction):
    module = _delan(friction)
    ev = export_delan(module)
    q, v, a = _samples(7, 6)
    ref = module.terms(*(torch.as_tensor(x) for x in (q, v, a)))
    dec = ev.decompose(q, v, a)
    for k in TERMS:
        _close(getattr(dec, k), ref[k].detach().numpy())
    _close(ev.mass_matrix(q), module.mass_matrix(torch.as_tensor(q)).detach().numpy())
    assert np.abs(dec.friction).max() > 0 if friction else not dec.friction.any()
    assert ev.chain_inertia(q) == {}


@pytest.mark.parametrize("case", ["felan", "felan_inertia", "modular", "modular_inertia"])
def test_felan_evaluator_equals_torch(bots, case):
    if case.startswith("felan"):
        settings = FeLaNSettings(seed=1, armature=True, schur_form="inertia" if "inertia" in case else "cholesky")
        names = ["b1"]
    else:
        settings = ModularFeLaNSettings(seed=2, schur_form="inertia" if "inertia" in case else "cholesky",
                                        friction=case == "modular")
        names = ["b1", "b1_z1"]  # one module, two robots: each exported on its own
    module = _felan(bots, settings, names)
    for name in names:
        robot = bots[name]
        ev = export_felan(module, name)
        assert (ev.nq, ev.nv) == (robot.nq, robot.nv)
        q, v, a = _samples(robot, 5, seed=len(name))
        ref = module.terms(name, *(torch.as_tensor(x) for x in (q, v, a)))
        dec = ev.decompose(q, v, a)
        for k in TERMS:
            _close(getattr(dec, k), ref[k].detach().numpy())
        ct = module.composite_terms(name, torch.as_tensor(q[:, 7:]))
        _close(ev.mass_matrix(q), ct["H"].detach().numpy())
        ci = ev.chain_inertia(q)
        if module.modular:
            expected = {"base": ct["base"], **ct["chains"]}
            assert list(ci) == ["base"] + [c.name for c in robot.chains]
        else:
            expected = {"total": {"m": ct["m"], "h": ct["h"], "I": ct["I"]}}
            assert list(ci) == ["total"]
        for k, d in expected.items():
            _close(ci[k].mass, d["m"].detach().numpy())
            _close(ci[k].first_moment, d["h"].detach().numpy())
            _close(ci[k].rotational_inertia, d["I"].detach().numpy())


@pytest.mark.parametrize("activation", sorted(NUMPY_ACTIVATIONS))
def test_every_activation_equals_torch_including_softplus_threshold(activation):
    """Large weights push pre-activations past torch's softplus threshold (20), where it returns x itself."""
    module = _perturb(DeLaNNetwork(3, DeLaNSettings(width=16, depth=2, activation=activation, seed=4,
                                                    input_scaling="none")), 5, scale=6.0)  # inputs q itself
    ev = export_delan(module)
    q, v, a = _samples(3, 8, seed=2)
    qt = torch.as_tensor(q)
    first = module.net.layers[0](qt).detach()
    assert float(first.max()) > 20 and float(first.min()) < 0
    ref = module.terms(qt, torch.as_tensor(v), torch.as_tensor(a))
    dec = ev.decompose(q, v, a)
    for k in TERMS:
        _close(getattr(dec, k), ref[k].detach().numpy())


def test_export_felan_needs_a_robot_name_for_a_multi_robot_module(bots):
    module = FeLaNNetwork([robot_layout(bots["b1"]), robot_layout(bots["b1_z1"])], ModularFeLaNSettings())
    with pytest.raises(ConfigError, match="b1_z1"):
        export_felan(module)
    with pytest.raises(ConfigError, match="unknown robot 'go2'"):
        export_felan(module, "go2")


# ---------------------------------------------------------------------------------------------- independent truth
def _lagrangian_coriolis_fd(ev, q, v, joint0: int, h: float = 1e-6) -> np.ndarray:
    """``Ḣν − ½∂(νᵀHν)/∂q_j`` by central differences of ``mass_matrix`` over the joint coordinates."""
    nj = q.size - joint0
    nb = ev.nv - nj
    dH = []
    for j in range(nj):
        e = np.zeros_like(q)
        e[joint0 + j] = h
        dH.append((ev.mass_matrix(q + e) - ev.mass_matrix(q - e)) / (2 * h))
    dH = np.array(dH)  # (nj, nv, nv)
    out = np.einsum("jab,j,b->a", dH, v[nb:], v)
    out[nb:] -= 0.5 * np.einsum("a,jab,b->j", v, dH, v)
    return out


@pytest.mark.parametrize("family", ["delan", "hybrid_panda"])
def test_fixed_base_coriolis_equals_finite_differences_of_the_mass_matrix(bots, family):
    ev = export_delan(_delan(True)) if family == "delan" else _random_hybrid(bots["panda"], seed=2)
    q, v, _ = _samples(bots["panda"], 3, seed=4)
    for i in range(3):
        d = ev.decompose(q[i], v[i], np.zeros(7))
        expected = _lagrangian_coriolis_fd(ev, q[i], v[i], 0)  # rigid part included: also Lagrangian
        np.testing.assert_allclose(d.coriolis, expected, atol=1e-6 * max(1, np.abs(expected).max()))


def test_hybrid_evaluator_without_residual_is_pinocchio(bots, rng):
    robot = bots["b1_z1"]
    ev = HybridEvaluator(robot, inertial_parameters=robot.inertial_parameters(), networks={}, activation="tanh")
    q, v, a = _samples(robot, 4)
    np.testing.assert_allclose(ev.inverse_dynamics(q, v, a), robot.rnea(q, v, a), atol=1e-9)
    np.testing.assert_allclose(ev.mass_matrix(q), robot.mass_matrix(q), atol=1e-9)
    np.testing.assert_allclose(ev.gravity(q), robot.gravity(q), atol=1e-9)


def test_floating_base_evaluators_conserve_energy_without_friction(bots):
    """``νᵀ(C ν) = ½ νᵀḢν`` (the Coriolis forces do no work) — also with the base terms ``V ×* p``."""
    robot = bots["b1_z1"]
    module = _felan(bots, ModularFeLaNSettings(seed=5, friction=False), ["b1_z1"])
    for ev in (export_felan(module), _random_hybrid(robot, seed=1)):
        q, v, _ = _samples(robot, 2, seed=7)
        for i in range(2):
            cor = ev.decompose(q[i], v[i], np.zeros(robot.nv)).coriolis
            h = 1e-6
            qp = pin.integrate(robot.model, q[i], h * v[i])
            qm = pin.integrate(robot.model, q[i], -h * v[i])
            hdot = (ev.mass_matrix(qp) - ev.mass_matrix(qm)) / (2 * h)
            np.testing.assert_allclose(v[i] @ cor, 0.5 * v[i] @ hdot @ v[i], atol=1e-5 * max(1, np.abs(cor).max()))


# ---------------------------------------------------------------------------------------------- the protocol
@pytest.fixture(scope="module")
def evaluators(bots):
    return {"delan": export_delan(_delan(True)),
            "felan": export_felan(_felan(bots, FeLaNSettings(seed=1, armature=True), ["b1"])),
            "modular_felan": export_felan(_felan(bots, ModularFeLaNSettings(seed=2), ["b1", "b1_z1"]), "b1_z1"),
            "hybrid": _random_hybrid(bots["b1_z1"])}


@pytest.mark.parametrize("family", ["delan", "felan", "modular_felan", "hybrid"])
def test_evaluators_meet_the_dynamics_protocol_single_and_batched(bots, evaluators, family):
    ev = evaluators[family]
    assert isinstance(ev, Dynamics) and ev.family == family
    robot = {"delan": 7, "felan": bots["b1"]}.get(family, bots["b1_z1"])
    q, v, a = _samples(robot, 4, seed=9)
    dec = ev.decompose(q, v, a)
    assert dec.inertial.shape == (4, ev.nv)
    np.testing.assert_allclose(ev.inverse_dynamics(q, v, a), dec.total, rtol=1e-13, atol=1e-10)
    np.testing.assert_allclose(ev.nonlinear_effects(q, v), dec.coriolis + dec.gravity, rtol=1e-13, atol=1e-10)
    np.testing.assert_allclose(ev.gravity(q), ev.decompose(q, 0 * v, 0 * a).gravity, rtol=1e-13, atol=1e-10)
    np.testing.assert_allclose(ev.friction(v), dec.friction, atol=1e-14)
    H = ev.mass_matrix(q)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", H, a), dec.inertial, rtol=1e-12, atol=1e-9)
    assert np.linalg.eigvalsh(H).min() > 0
    ci = ev.chain_inertia(q)
    for i in range(4):
        one = ev.decompose(q[i], v[i], a[i])
        assert one.inertial.shape == (ev.nv,)
        for k in TERMS:
            np.testing.assert_allclose(getattr(one, k), getattr(dec, k)[i], rtol=1e-13, atol=1e-11)
        np.testing.assert_allclose(ev.inverse_dynamics(q[i], v[i], a[i]), dec.total[i], rtol=1e-13, atol=1e-10)
        np.testing.assert_allclose(ev.mass_matrix(q[i]), H[i], rtol=1e-13, atol=1e-11)
        for name, c in ev.chain_inertia(q[i]).items():
            np.testing.assert_allclose(c.rotational_inertia, ci[name].rotational_inertia[i], atol=1e-12)
    with pytest.raises(Exception, match=r"q must have shape"):
        ev.inverse_dynamics(q[:, :-1], v, a)


# ---------------------------------------------------------------------------------------------- files
@pytest.mark.parametrize("family", ["delan", "felan", "modular_felan", "hybrid"])
def test_save_and_load_evaluator_round_trip(bots, evaluators, family, tmp_path):
    ev = evaluators[family]
    path = ev.save(tmp_path / f"{family}.npz")
    back = load_evaluator(path)
    assert type(back) is type(ev) is EVALUATORS[family] and back.family == family
    assert type(load(path)) is type(ev)  # the one loader: a folder is a model, a file an evaluator
    assert type(ev).load(path).family == family
    robot = {"delan": 7, "felan": bots["b1"]}.get(family, bots["b1_z1"])
    q, v, a = _samples(robot, 3, seed=11)
    np.testing.assert_array_equal(back.inverse_dynamics(q, v, a), ev.inverse_dynamics(q, v, a))
    np.testing.assert_array_equal(back.mass_matrix(q), ev.mass_matrix(q))


def test_load_rejects_other_families_and_other_files(evaluators, tmp_path):
    path = evaluators["delan"].save(tmp_path / "d.npz")
    with pytest.raises(ConfigError, match="holds a 'delan' evaluator, not a HybridEvaluator"):
        HybridEvaluator.load(path)
    with pytest.raises(ConfigError, match="no evaluator file"):
        load_evaluator(tmp_path / "missing.npz")
    np.savez(tmp_path / "x.npz", a=np.zeros(3))
    with pytest.raises(ConfigError, match="no 'header' entry"):
        load_evaluator(tmp_path / "x.npz")


# ---------------------------------------------------------------------------------------------- threads
def test_two_instances_in_two_threads_equal_serial_results(bots, evaluators, tmp_path):
    for family in ("delan", "modular_felan", "hybrid"):
        q, v, a = _samples(7 if family == "delan" else bots["b1_z1"], 40, seed=13)
        path = evaluators[family].save(tmp_path / f"{family}.npz")
        evs = [load_evaluator(path), load_evaluator(path)]
        serial = [np.array([e.inverse_dynamics(q[i], v[i], a[i]) for i in range(40)]) for e in evs]
        out = [np.empty_like(s) for s in serial]

        def work(k):
            for _ in range(5):
                for i in range(40):
                    out[k][i] = evs[k].inverse_dynamics(q[(i + 7 * k) % 40], v[(i + 7 * k) % 40],
                                                        a[(i + 7 * k) % 40])

        threads = [threading.Thread(target=work, args=(k,)) for k in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        np.testing.assert_array_equal(out[0], serial[0])
        np.testing.assert_array_equal(out[1], np.roll(serial[1], -7, axis=0))


# ---------------------------------------------------------------------------------------------- torch-free
def test_evaluators_import_and_run_without_torch(evaluators, tmp_path):
    paths = {f: str(evaluators[f].save(tmp_path / f"{f}.npz")) for f in evaluators}
    code = textwrap.dedent(f"""
        import sys
        import numpy as np
        from hybrid_felan.models.export import load_evaluator
        for family, path in {paths!r}.items():
            ev = load_evaluator(path)
            q = np.zeros(ev.nq)
            if ev.nq == ev.nv + 1:
                q[6] = 1.0
            tau = ev.inverse_dynamics(q, np.ones(ev.nv), np.ones(ev.nv))
            assert np.isfinite(tau).all() and tau.shape == (ev.nv,), family
        assert "torch" not in sys.modules, "torch was imported"
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
