"""The consistency projection against independent solutions: SciPy SLSQP, closed forms, finite
differences (gradcheck), Moreau's decomposition for the PSD part, and the CAD chains of a Pinocchio robot."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from hybrid_felan.conventions import pseudo_inertia
from hybrid_felan.errors import ConfigError, HybridFelanError
from hybrid_felan.models._consistency_core import project_numpy
from hybrid_felan.models.consistency import (
    ChainConsistencyProjection,
    ConsistencyError,
    project_rotational_inertia,
    psd_clip,
)

NAMES3 = ("FL", "FR", "arm")
NAMES5 = ("FL", "FR", "RL", "RR", "arm")
METHODS = ("proxsuite", "active_set")


def random_case(rng, batch, k, *, scale=2.0, per_sample_box=False):
    m = torch.tensor(rng.uniform(-1.0, 4.0, (batch, k)))
    h = torch.tensor(rng.normal(0.0, scale * 0.5, (batch, k, 3)))
    shape = (batch, k, 3) if per_sample_box else (k, 3)
    lo = torch.tensor(-rng.uniform(0.05, 0.4, shape))
    hi = torch.tensor(rng.uniform(0.05, 0.4, shape))
    return m, h, lo, hi


def violations(proj, m, h, lo, hi):
    """Largest constraint violation (kg or kg·m) of an output."""
    spec = proj.spec
    m_min = torch.as_tensor(spec.m_min)
    worst = [(m_min - m).clamp(min=0).max()]
    if lo is not None:
        worst.append((lo * m[..., None] - h).clamp(min=0).max())
    if hi is not None:
        worst.append((h - hi * m[..., None]).clamp(min=0).max())
    if spec.total_mass is not None:
        worst.append((m.sum(-1) + spec.base_mass - spec.total_mass).abs().max())
    return float(max(worst))


def slsqp_reference(m, h, lo, hi, m_min, total, base, weights):
    """Independent solve of one sample with SciPy's SLSQP (constraints written from the problem text)."""
    k = len(m)
    xhat = np.concatenate([m, h.ravel()])
    w = np.concatenate([weights[:, 0], weights[:, 1:].ravel()])
    cons = []
    if total is not None:
        cons.append({"type": "eq", "fun": lambda x: np.array([x[:k].sum() + base - total]),
                     "jac": lambda x: np.concatenate([np.ones(k), np.zeros(3 * k)])[None]})
    rows = []
    for c in range(k):
        e = np.zeros(4 * k)
        e[c] = 1.0
        rows.append((e, m_min[c]))
        for j in range(3):
            if lo is not None and np.isfinite(lo[c, j]):
                e = np.zeros(4 * k)
                e[k + 3 * c + j], e[c] = 1.0, -lo[c, j]
                rows.append((e, 0.0))
            if hi is not None and np.isfinite(hi[c, j]):
                e = np.zeros(4 * k)
                e[k + 3 * c + j], e[c] = -1.0, hi[c, j]
                rows.append((e, 0.0))
    g = np.array([r[0] for r in rows])
    b = np.array([r[1] for r in rows])
    cons.append({"type": "ineq", "fun": lambda x: g @ x - b, "jac": lambda x: g})
    x0 = np.concatenate([np.maximum(m, m_min), np.zeros(3 * k)])
    res = minimize(lambda x: 0.5 * np.sum(w * (x - xhat) ** 2), x0, jac=lambda x: w * (x - xhat),
                   constraints=cons, method="SLSQP", options={"ftol": 1e-14, "maxiter": 1000})
    # status 8 ("positive directional derivative") is SLSQP stopping at the optimum below its ftol
    assert res.status in (0, 8), res.message
    assert (g @ res.x - b).min() >= -1e-8
    return res.x[:k], res.x[k:].reshape(k, 3), float(res.fun)


# ----------------------------------------------------------------------------- forward pass
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("total", [None, 20.0])
def test_constraints_hold_to_1e_9(method, total):
    rng = np.random.default_rng(1)
    m, h, lo, hi = random_case(rng, 400, 5, per_sample_box=True)
    proj = ChainConsistencyProjection(NAMES5, [0.5, 0.5, 0.4, 0.4, 1.0], total_mass=total, base_mass=7.5,
                                      method=method)
    mp, hp = proj(m, h, lo, hi)
    assert violations(proj, mp, hp, lo, hi) <= 1e-9
    # the raw inputs were far from feasible: the test exercises active constraints
    assert violations(proj, m, h, lo, hi) > 1.0
    assert not proj.last_solution.feasible_input.all()
    if total is not None:
        np.testing.assert_allclose((mp.sum(-1) + 7.5).numpy(), total, rtol=0, atol=1e-10)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_feasible_input_returned_unchanged(dtype):
    rng = np.random.default_rng(2)
    k = 3
    m = torch.tensor(rng.uniform(1.0, 3.0, (50, k)), dtype=dtype)
    c = torch.tensor(rng.uniform(-0.1, 0.1, (50, k, 3)), dtype=dtype)
    h = m[..., None] * c
    lo = torch.full((k, 3), -0.2, dtype=dtype)
    hi = torch.full((k, 3), 0.2, dtype=dtype)
    proj = ChainConsistencyProjection(NAMES3, 0.5)
    mp, hp = proj(m, h, lo, hi)
    assert mp.dtype == dtype and hp.dtype == dtype
    assert torch.equal(mp, m) and torch.equal(hp, h)
    assert proj.last_solution.feasible_input.all() and proj.last_solution.n_qp == 0
    # with a total mass that the input meets exactly (dyadic masses sum without rounding)
    m2 = torch.tensor([[1.5, 2.25, 3.125]], dtype=dtype)
    h2 = torch.zeros(1, 3, 3, dtype=dtype)
    proj2 = ChainConsistencyProjection(NAMES3, 0.5, total_mass=10.0, base_mass=3.125)
    mp2, hp2 = proj2(m2, h2, lo, hi)
    assert torch.equal(mp2, m2) and torch.equal(hp2, h2)


@pytest.mark.parametrize("method", METHODS)
def test_equals_independent_slsqp_solve(method):
    rng = np.random.default_rng(3)
    k = 3
    m, h, lo, hi = random_case(rng, 12, k, per_sample_box=True)
    lo[0, 1, 2] = -np.inf  # an absent bound
    hi[1, 0, 0] = np.inf
    weights = rng.uniform(0.5, 4.0, (k, 4))
    m_min = np.array([0.3, 0.6, 0.9])
    proj = ChainConsistencyProjection(NAMES3, m_min, total_mass=9.0, base_mass=2.0, weights=weights,
                                      method=method)
    mp, hp = proj(m, h, lo, hi)
    for i in range(m.shape[0]):
        mr, hr, fr = slsqp_reference(m[i].numpy(), h[i].numpy(), lo[i].numpy(), hi[i].numpy(), m_min, 9.0,
                                     2.0, weights)
        np.testing.assert_allclose(mp[i].numpy(), mr, atol=1e-6)
        np.testing.assert_allclose(hp[i].numpy(), hr, atol=1e-6)
        dx = np.concatenate([(mp[i] - m[i]).numpy(), (hp[i] - h[i]).numpy().ravel()])
        w = np.concatenate([weights[:, 0], weights[:, 1:].ravel()])
        assert 0.5 * np.sum(w * dx ** 2) <= fr + 1e-10  # never worse than the independent optimum


@pytest.mark.parametrize("gap", [0.0, 1e-6, 3.0])
def test_hard_cases_solved_exactly_without_fallback(gap):
    """Near-pinned masses, thin / pinned / one-sided / off-origin CoM boxes, weights spanning 1e5."""
    rng = np.random.default_rng(15)
    k, batch = 6, 128
    m_min = rng.uniform(0.01, 2.0, k)
    lo = -rng.uniform(-0.1, 0.5, (batch, k, 3))
    hi = lo + rng.uniform(0.0, 0.6, (batch, k, 3))
    pin = rng.random((batch, k, 3)) < 0.1
    hi[pin] = lo[pin]
    lo[rng.random((batch, k, 3)) < 0.1] = -np.inf
    hi[rng.random((batch, k, 3)) < 0.1] = np.inf
    weights = np.exp(rng.uniform(-5.0, 5.0, (k, 4)))
    m = torch.tensor(rng.normal(1.0, 3.0, (batch, k)))
    h = torch.tensor(rng.normal(0.0, 2.0, (batch, k, 3)))
    lo_t, hi_t = torch.tensor(lo), torch.tensor(hi)
    outs = []
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for method in METHODS:
            proj = ChainConsistencyProjection([f"c{i}" for i in range(k)], m_min, total_mass=m_min.sum() + gap,
                                              weights=weights, method=method)
            outs.append(proj(m, h, lo_t, hi_t))
            assert violations(proj, *outs[-1], lo_t, hi_t) <= 1e-10
    for x, y in zip(*outs):
        np.testing.assert_allclose(x.numpy(), y.numpy(), rtol=0, atol=1e-10)
    if gap == 0.0:
        np.testing.assert_array_equal(outs[0][0].numpy(), np.broadcast_to(m_min, (batch, k)))


def test_fallback_to_proxsuite_solution_warns(monkeypatch):
    """If polishing never converges, proxsuite's own solution (to eps) is used, with a warning."""
    import importlib

    core = importlib.import_module("hybrid_felan.models._consistency_core")  # its documented test hook

    rng = np.random.default_rng(16)
    m, h, lo, hi = random_case(rng, 20, 5)
    exact = ChainConsistencyProjection(NAMES5, 0.5, total_mass=12.0)(m, h, lo, hi)
    real = core.polish_active_set

    def never(*args, **kwargs):
        out = list(real(*args, **kwargs))
        out[4] = np.zeros_like(out[4])  # "converged" flags
        return tuple(out)

    monkeypatch.setattr(core, "polish_active_set", never)
    proj = ChainConsistencyProjection(NAMES5, 0.5, total_mass=12.0)
    mm = m.clone().requires_grad_()
    with pytest.warns(RuntimeWarning, match="did not converge"):
        mp, hp = proj(mm, h, lo, hi)
    assert violations(proj, mp.detach(), hp.detach(), lo, hi) <= 1e-8
    np.testing.assert_allclose(mp.detach().numpy(), exact[0].numpy(), atol=1e-7)
    np.testing.assert_allclose(hp.detach().numpy(), exact[1].numpy(), atol=1e-7)
    mp.sum().backward()
    assert torch.isfinite(mm.grad).all()


def test_methods_agree():
    rng = np.random.default_rng(4)
    m, h, lo, hi = random_case(rng, 300, 5, per_sample_box=True)
    a = ChainConsistencyProjection(NAMES5, 0.5, total_mass=16.0, base_mass=4.0, method="proxsuite")(m, h, lo, hi)
    b = ChainConsistencyProjection(NAMES5, 0.5, total_mass=16.0, base_mass=4.0, method="active_set")(m, h, lo, hi)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x.numpy(), y.numpy(), rtol=0, atol=1e-12)


def test_closed_form_total_mass_only():
    """Uniform weights, no active bound: the mass error is spread equally, h untouched."""
    rng = np.random.default_rng(5)
    m = torch.tensor(rng.uniform(2.0, 3.0, (20, 5)))
    h = torch.tensor(rng.normal(0.0, 0.1, (20, 5, 3)))
    total, base = 16.0, 3.0
    mp, hp = ChainConsistencyProjection(NAMES5, 0.1, total_mass=total, base_mass=base)(m, h)
    expected = m + (total - base - m.sum(-1, keepdim=True)) / 5
    np.testing.assert_allclose(mp.numpy(), expected.numpy(), rtol=0, atol=1e-12)
    assert torch.equal(hp, h)


def test_closed_form_mass_bounds_only():
    m = torch.tensor([[-1.0, 0.2, 3.0], [0.6, 0.59, 0.0]], dtype=torch.float64)
    h = torch.randn(2, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    mp, hp = ChainConsistencyProjection(NAMES3, [0.5, 0.5, 0.6])(m, h)
    np.testing.assert_allclose(mp.numpy(), np.maximum(m.numpy(), [0.5, 0.5, 0.6]), rtol=0, atol=1e-14)
    np.testing.assert_allclose(hp.numpy(), h.numpy(), rtol=0, atol=1e-14)


def test_closed_form_single_com_half_plane():
    """One active CoM row ``h_x ≥ lo·m``: weighted projection onto a half-plane, ``x̂ + W⁻¹a(b − aᵀx̂)/(aᵀW⁻¹a)``."""
    lo_x, w_m, w_h = -0.1, 2.0, 5.0
    m = torch.tensor([[3.0]], dtype=torch.float64)
    h = torch.tensor([[[-0.5, 0.0, 0.0]]], dtype=torch.float64)
    lo = torch.tensor([[lo_x, -1.0, -1.0]], dtype=torch.float64)
    proj = ChainConsistencyProjection(["arm"], 0.1, weights=[[w_m, w_h, w_h, w_h]])
    mp, hp = proj(m, h, lo=lo)
    a = np.array([-lo_x, 1.0])  # row on (m, h_x)
    winv = np.array([1 / w_m, 1 / w_h])
    xhat = np.array([3.0, -0.5])
    x = xhat + winv * a * (0.0 - a @ xhat) / (a @ (winv * a))
    np.testing.assert_allclose([float(mp[0, 0]), float(hp[0, 0, 0])], x, rtol=0, atol=1e-13)
    np.testing.assert_allclose(hp[0, 0, 1:].numpy(), 0.0, atol=1e-15)


def test_fixed_com_coordinate_lo_equals_hi():
    """``lo = hi`` pins a CoM coordinate (two dependent active rows); output and gradient stay exact."""
    k = 3
    lo = torch.full((k, 3), -0.3, dtype=torch.float64)
    hi = torch.full((k, 3), 0.3, dtype=torch.float64)
    lo[1, 2] = hi[1, 2] = 0.05
    m = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64, requires_grad=True)
    h = torch.zeros(1, k, 3, dtype=torch.float64, requires_grad=True)
    proj = ChainConsistencyProjection(NAMES3, 0.5, total_mass=8.0)
    mp, hp = proj(m, h, lo, hi)
    assert abs(float(hp.detach()[0, 1, 2] - 0.05 * mp.detach()[0, 1])) <= 1e-14
    assert violations(proj, mp.detach(), hp.detach(), lo, hi) <= 1e-12
    assert torch.autograd.gradcheck(lambda a, b: proj(a, b, lo, hi), (m, h), eps=1e-6, atol=1e-8)
    # along lo = hi = c (the pinned value moves, the box stays non-empty)
    c = torch.tensor(0.05, dtype=torch.float64, requires_grad=True)

    def along(c):
        lo_c, hi_c = lo.clone(), hi.clone()
        lo_c[1, 2] = c
        hi_c[1, 2] = c
        return proj(m.detach(), h.detach(), lo_c, hi_c)

    assert torch.autograd.gradcheck(along, (c,), eps=1e-6, atol=1e-8)
    # masses pinned by the specification (Σ m_min + base = total): dependent rows, unique answer
    pinned = ChainConsistencyProjection(NAMES3, [1.0, 2.0, 3.0], total_mass=8.0, base_mass=2.0)
    assert torch.autograd.gradcheck(lambda a, b: pinned(a, b, lo, hi), (m, h), eps=1e-6, atol=1e-8)


def test_matches_cad_chains_of_a_pinocchio_robot(robots):
    """CAD chain quantities of ``b1`` (Pinocchio) are consistent: returned unchanged; their J ⪰ 0 too."""
    robot = robots["b1"]
    q = robot.random_configurations(16, np.random.default_rng(6))
    ci = robot.chain_inertia(q)
    names = [c.name for c in robot.chains]
    m = torch.tensor(np.stack([ci[n].mass for n in names], axis=1))
    h = torch.tensor(np.stack([ci[n].first_moment for n in names], axis=1))
    inertia = torch.tensor(np.stack([ci[n].rotational_inertia for n in names], axis=1))
    com = h / m[..., None]
    lo, hi = com.amin(0) - 0.05, com.amax(0) + 0.05
    total = float(ci["base"].mass[0] + m[0].sum())
    proj = ChainConsistencyProjection(names, 0.5, total_mass=total, base_mass=float(ci["base"].mass[0]))
    mp, hp = proj(m, h, lo, hi)
    np.testing.assert_allclose(mp.numpy(), m.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(hp.numpy(), h.numpy(), rtol=0, atol=1e-12)
    ip = project_rotational_inertia(mp, hp, inertia)
    assert torch.equal(ip, inertia)
    # an over-heavy arm-less robot: masses change, the total is met, centres of mass stay in their boxes
    mp2, hp2 = proj(m * 1.3, h * 1.3, lo, hi)
    assert violations(proj, mp2, hp2, lo, hi) <= 1e-9


def test_numpy_path_matches_and_imports_no_torch():
    rng = np.random.default_rng(13)
    m, h, lo, hi = random_case(rng, 30, 5, per_sample_box=True)
    proj = ChainConsistencyProjection(NAMES5, 0.5, total_mass=14.0, base_mass=3.0)
    mp, hp = proj(m, h, lo, hi)
    mn, hn = project_numpy(proj.spec, m.numpy(), h.numpy(), lo.numpy(), hi.numpy())
    assert np.array_equal(mn, mp.numpy()) and np.array_equal(hn, hp.numpy())
    code = ("import sys, pickle, numpy as np\n"
            "from hybrid_felan.models._consistency_core import project_numpy\n"
            "spec = pickle.loads(sys.stdin.buffer.read())\n"
            "m, h = project_numpy(spec, np.array([-1.0, 2, 3, 4, 5]), np.zeros((5, 3)))\n"
            "assert abs(m.sum() + 3.0 - 14.0) < 1e-12 and m.min() >= 0.5\n"
            "assert 'torch' not in sys.modules, 'the NumPy path imported torch'\n")
    subprocess.run([sys.executable, "-c", code], input=pickle.dumps(proj.spec), check=True, timeout=60)


# ----------------------------------------------------------------------------- gradients
def _strict_cases(proj, m, h, lo, hi, margin=1e-3):
    """Samples whose every row is clearly active (ν > margin) or clearly inactive (slack > margin)."""
    proj(m, h, lo, hi)
    sol = proj.last_solution
    batch, k = m.shape
    from hybrid_felan.models._consistency_core import build_rows

    lo_b = None if lo is None else np.broadcast_to(lo.numpy(), (batch, k, 3))
    hi_b = None if hi is None else np.broadcast_to(hi.numpy(), (batch, k, 3))
    rows = build_rows(proj.spec, batch, lo_b, hi_b)
    slack = np.einsum("brn,bn->br", rows.G, sol.x) - rows.b
    clear = (sol.nu > margin) | (slack > margin)
    return np.flatnonzero(clear.all(axis=1))


@pytest.mark.parametrize("total", [None, 6.0])
def test_gradcheck_active_constraints(total):
    rng = np.random.default_rng(7)
    m, h, lo, hi = random_case(rng, 60, 3, per_sample_box=True)
    proj = ChainConsistencyProjection(NAMES3, [0.5, 0.7, 0.9], total_mass=total, base_mass=2.0,
                                      weights=rng.uniform(0.5, 3.0, (3, 4)))
    keep = _strict_cases(proj, m, h, lo, hi)[:8]
    assert keep.size == 8
    sol = proj.last_solution
    act = sol.active[keep]
    assert act[:, :3].any() and act[:, 3:12].any() and act[:, 12:].any(), "mass, lower and upper CoM rows active"
    m, h, lo, hi = (t[keep].clone().requires_grad_() for t in (m, h, lo, hi))
    assert torch.autograd.gradcheck(lambda *a: proj(*a), (m, h, lo, hi), eps=1e-6, atol=1e-7)


def test_gradcheck_active_shared_box():
    """A (K, 3) box shared by the batch: its gradient sums over the samples."""
    rng = np.random.default_rng(14)
    m, h, lo, hi = random_case(rng, 40, 3)
    proj = ChainConsistencyProjection(NAMES3, 0.5, total_mass=6.0, base_mass=1.0, method="active_set")
    keep = _strict_cases(proj, m, h, lo, hi)[:5]
    assert keep.size == 5 and proj.last_solution.active[keep][:, 3:].any()
    m, h = (t[keep].clone().requires_grad_() for t in (m, h))
    lo, hi = lo.clone().requires_grad_(), hi.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda *a: proj(*a), (m, h, lo, hi), eps=1e-6, atol=1e-7)


def test_gradcheck_inactive_and_shared_box():
    rng = np.random.default_rng(8)
    k = 3
    m = torch.tensor(rng.uniform(1.0, 2.0, (4, k)), requires_grad=True)
    h = (m.detach()[..., None] * torch.tensor(rng.uniform(-0.1, 0.1, (4, k, 3)))).requires_grad_()
    lo = torch.full((k, 3), -0.2, dtype=torch.float64, requires_grad=True)
    hi = torch.full((k, 3), 0.2, dtype=torch.float64, requires_grad=True)
    free = ChainConsistencyProjection(NAMES3, 0.5)
    assert torch.autograd.gradcheck(lambda *a: free(*a), (m, h, lo, hi), eps=1e-6, atol=1e-8)
    # identity Jacobian where nothing is active
    mp, _ = free(m, h, lo, hi)
    (g,) = torch.autograd.grad(mp[:, 0].sum(), m)
    assert torch.equal(g, torch.tensor([[1.0, 0.0, 0.0]] * 4, dtype=torch.float64))
    # total mass only: Jacobian of m is the projector I − 11ᵀ/K
    eq = ChainConsistencyProjection(NAMES3, 0.1, total_mass=float(m.detach().sum(1)[0]) + 0.3)
    assert torch.autograd.gradcheck(lambda *a: eq(*a), (m, h, lo, hi), eps=1e-6, atol=1e-8)
    jac = torch.autograd.functional.jacobian(lambda a: eq(a, h.detach(), lo.detach(), hi.detach())[0], m.detach())
    np.testing.assert_allclose(jac[0, :, 0, :].numpy(), np.eye(3) - 1.0 / 3.0, atol=1e-13)


def test_float32_gradients_match_float64():
    rng = np.random.default_rng(9)
    m, h, lo, hi = random_case(rng, 64, 5)
    proj = ChainConsistencyProjection(NAMES5, 0.5, total_mass=14.0, base_mass=3.0)
    grads = {}
    for dtype in (torch.float32, torch.float64):
        a = m.to(dtype).requires_grad_()
        b = h.to(dtype).requires_grad_()
        mp, hp = proj(a, b, lo.to(dtype), hi.to(dtype))
        assert mp.dtype == dtype
        loss = (mp ** 2).sum() + (hp * torch.arange(3, dtype=dtype)).sum()
        loss.backward()
        assert a.grad.dtype == dtype
        grads[dtype] = (a.grad.double(), b.grad.double(), mp.detach().double())
    for x, y in zip(grads[torch.float32], grads[torch.float64]):
        np.testing.assert_allclose(x.numpy(), y.numpy(), rtol=0, atol=2e-4)


# ----------------------------------------------------------------------------- errors and shapes
def test_infeasible_and_bad_specifications():
    with pytest.raises(ConfigError, match="exceeds total_mass"):
        ChainConsistencyProjection(NAMES3, [2.0, 2.0, 2.0], total_mass=9.0, base_mass=3.5)
    with pytest.raises(ConfigError, match="m_min of chain 'FR'"):
        ChainConsistencyProjection(NAMES3, {"FL": 1.0, "FR": 0.0, "arm": 1.0})
    with pytest.raises(ConfigError, match="unknown chain"):
        ChainConsistencyProjection(NAMES3, {"FL": 1.0, "FR": 1.0, "arm": 1.0, "tail": 1.0})
    with pytest.raises(ConfigError, match="weights"):
        ChainConsistencyProjection(NAMES3, 1.0, weights=[1.0, -1.0, 1.0])
    with pytest.raises(ConfigError, match="one entry per chain"):
        ChainConsistencyProjection(NAMES3, 1.0, weights=[1.0, 2.0])
    # 1-D weights are per chain, also for K = 4 (no silent per-component reading)
    four = ChainConsistencyProjection(NAMES5[:4], 1.0, weights=[1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(four.spec.weights, np.repeat([[1.0], [2.0], [3.0], [4.0]], 4, axis=1))
    shared = ChainConsistencyProjection(NAMES5[:4], 1.0, weights=[[1.0, 2.0, 3.0, 4.0]])
    np.testing.assert_array_equal(shared.spec.weights, np.tile([1.0, 2.0, 3.0, 4.0], (4, 1)))
    by_name = ChainConsistencyProjection(NAMES3, 1.0, weights={"FL": 2.0, "FR": [1.0, 2.0, 2.0, 2.0], "arm": 1.0})
    np.testing.assert_array_equal(by_name.spec.weights[:, 0], [2.0, 1.0, 1.0])
    with pytest.raises(ConfigError, match="valid methods"):
        ChainConsistencyProjection(NAMES3, 1.0, method="cvx")
    # Σ m_min + base = total exactly is feasible (a single mass point)
    proj = ChainConsistencyProjection(NAMES3, [1.0, 2.0, 3.0], total_mass=10.0, base_mass=4.0)
    mp, _ = proj(torch.tensor([[5.0, 0.0, 1.0]], dtype=torch.float64), torch.zeros(1, 3, 3, dtype=torch.float64))
    np.testing.assert_allclose(mp.numpy(), [[1.0, 2.0, 3.0]], atol=1e-12)


def test_bad_inputs_raise_clear_errors():
    proj = ChainConsistencyProjection(NAMES3, 0.5)
    m = torch.ones(4, 3, dtype=torch.float64)
    h = torch.zeros(4, 3, 3, dtype=torch.float64)
    with pytest.raises(ConsistencyError, match=r"m must have shape \(B, 3\)"):
        proj(torch.ones(4, 2, dtype=torch.float64), h)
    with pytest.raises(ConsistencyError, match="h must have shape"):
        proj(m, torch.zeros(4, 3, dtype=torch.float64))
    with pytest.raises(ConsistencyError, match="lo must have shape"):
        proj(m, h, lo=torch.zeros(2, 3, dtype=torch.float64))
    lo = torch.full((3, 3), -0.1, dtype=torch.float64)
    hi = torch.full((3, 3), 0.1, dtype=torch.float64)
    hi[2, 1] = -0.2
    with pytest.raises(ConsistencyError, match="chain 'arm', axis y"):
        proj(m, h, lo, hi)
    lo_inf = lo.clone()
    lo_inf[0, 2] = np.inf
    with pytest.raises(ConsistencyError, match="lo of chain 'FL', axis z is \\+inf"):
        proj(m, h, lo_inf, None)
    bad = m.clone()
    bad[1, 1] = float("nan")
    with pytest.raises(ConsistencyError, match="chain 'FR'"):
        proj(bad, h)
    with pytest.raises(HybridFelanError):
        proj(m.float(), h)


def test_shapes_unbatched_broadcast_and_empty():
    rng = np.random.default_rng(10)
    m, h, lo, hi = random_case(rng, 7, 3)
    proj = ChainConsistencyProjection(NAMES3, 0.5, total_mass=10.0)
    mp, hp = proj(m, h, lo, hi)
    assert mp.shape == (7, 3) and hp.shape == (7, 3, 3)
    mb, hb = proj(m, h, lo.expand(7, 3, 3), hi.expand(7, 3, 3))
    assert torch.equal(mb, mp) and torch.equal(hb, hp)
    m1, h1 = proj(m[2], h[2], lo, hi)
    assert m1.shape == (3,) and h1.shape == (3, 3)
    np.testing.assert_allclose(m1.numpy(), mp[2].numpy(), atol=1e-14)
    m0, h0 = proj(m[:0], h[:0], lo, hi)
    assert m0.shape == (0, 3) and h0.shape == (0, 3, 3)


# ----------------------------------------------------------------------------- rotational part
def _rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q


def test_psd_clip_is_the_frobenius_projection_and_gradcheck():
    rng = np.random.default_rng(11)
    mats = []
    for eig in ([-1.0, 0.5, 2.0], [-1.0, -1.0, 2.0], [0.3, 0.3, 0.3], [-2.0, -0.5, 1.0]):
        r = _rotation(rng)
        mats.append(r @ np.diag(eig) @ r.T)
    s = torch.tensor(np.array(mats), requires_grad=True)
    p = psd_clip(s).detach().numpy()
    x = s.detach().numpy()
    for xi, pi in zip(x, p):
        # Moreau: X = P − N with P ⪰ 0, N ⪰ 0, ⟨P, N⟩ = 0
        n = pi - xi
        assert np.linalg.eigvalsh(pi).min() >= -1e-12
        assert np.linalg.eigvalsh(n).min() >= -1e-12
        assert abs(np.sum(pi * n)) <= 1e-12
    assert np.array_equal(p[2], 0.5 * (x[2] + x[2].T))  # already PSD: its symmetric part, unchanged
    sym = lambda a: psd_clip(0.5 * (a + a.transpose(-1, -2)))  # noqa: E731
    assert torch.autograd.gradcheck(sym, (s,), eps=1e-6, atol=1e-8)


def test_project_rotational_inertia_makes_pseudo_inertia_psd():
    rng = np.random.default_rng(12)
    k = 3
    m = torch.tensor(rng.uniform(0.5, 3.0, (4, k)), requires_grad=True)
    h = torch.tensor(rng.normal(0.0, 0.2, (4, k, 3)), requires_grad=True)
    raw = rng.normal(0.0, 0.05, (4, k, 3, 3))
    inertia = torch.tensor(raw + np.swapaxes(raw, -1, -2) + 0.02 * np.eye(3), requires_grad=True)
    before = np.array([[np.linalg.eigvalsh(pseudo_inertia(_params(m, h, inertia, b, c))).min()
                        for c in range(k)] for b in range(4)])
    assert (before < -1e-3).any()
    out = project_rotational_inertia(m, h, inertia, min_eigenvalue=1e-4)
    for b in range(4):
        for c in range(k):
            j = pseudo_inertia(_params(m, h, out, b, c))
            assert np.linalg.eigvalsh(j).min() >= -1e-12
            sc = j[:3, :3] - np.outer(j[:3, 3], j[:3, 3]) / j[3, 3]
            assert np.linalg.eigvalsh(sc).min() >= 1e-4 - 1e-12
    assert torch.autograd.gradcheck(lambda *a: project_rotational_inertia(*a, min_eigenvalue=1e-4),
                                    (m, h, inertia), eps=1e-6, atol=1e-7)
    with pytest.raises(ConsistencyError, match="positive masses"):
        project_rotational_inertia(-m, h, inertia)


def _params(m, h, inertia, b, c):
    i = inertia[b, c].detach().numpy()
    return np.array([float(m.detach()[b, c]), *h[b, c].detach().numpy(), i[0, 0], i[0, 1], i[1, 1], i[0, 2], i[1, 2],
                     i[2, 2]])


# ----------------------------------------------------------------------------- benchmark smoke test
def test_benchmark_quick(tmp_path):
    script = Path(__file__).resolve().parents[1] / "tools" / "benchmarks" / "consistency_qp.py"
    out = tmp_path / "consistency_qp.json"
    subprocess.run([sys.executable, str(script), "--quick", "--output", str(out)], check=True, timeout=120,
                   capture_output=True)
    data = json.loads(out.read_text())
    assert data["config"]["quick"] is True
    assert all(row["max_violation"] <= 1e-9 for row in data["results"] if row["method"] != "QPFunction")
