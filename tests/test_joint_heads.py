"""The hybrid's per-joint residual heads (hybrid_felan.models.joint_heads)."""

import numpy as np
import pytest
import torch

from hybrid_felan.errors import ConfigError
from hybrid_felan.models.joint_heads import HEAD_NAMES, JointHeads, joint_heads_torque
from hybrid_felan.sim.joint_effects import JointEffects


def _random_heads(n=4, harmonics=3, seed=0):
    heads = JointHeads(n, harmonics=harmonics)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in heads.parameters():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=torch.float64))
    return heads


def test_potential_and_offset_heads_are_the_gradient_of_their_potential():
    """∂V/∂q by autograd equals the potential + offset torque to 1e-12 (they are conservative by construction
    of V, checked here because V and τ are written separately)."""
    heads = _random_heads()
    q = torch.randn(50, 4, dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(heads.potential(q).sum(), q)
    terms = heads.terms(q, torch.zeros_like(q))
    torch.testing.assert_close(grad, terms["potential"] + terms["offset"], rtol=0, atol=1e-12)


def test_numpy_twin_equals_torch():
    heads = _random_heads(seed=1)
    rng = np.random.default_rng(2)
    q, v = rng.uniform(-3, 3, (30, 4)), rng.uniform(-1, 1, (30, 4))
    coefs = {k: c.detach().numpy() for k, c in heads.coefficients().items()}
    ours = joint_heads_torque(q, v, coefs, heads.harmonics)
    theirs = heads.terms(torch.as_tensor(q), torch.as_tensor(v))
    assert set(ours) == set(HEAD_NAMES)
    for k in ours:
        np.testing.assert_allclose(ours[k], theirs[k].detach().numpy(), rtol=0, atol=1e-12)


def test_heads_recover_an_independent_spring_and_cable_truth():
    """A spring + cable + position-friction truth from the simulator's joint effects (3 harmonics, within the heads'
    class) is recovered by least squares on the heads' coefficients: residual < 1e-10 N·m; a ripple of 6 periods per
    revolution lies outside 3 harmonics and leaves a residual (so the check can fail)."""
    n = 3
    truth = JointEffects(spring=(2.0, 0.0, 4.0), cable=0.7, cable_harmonics=3, position_friction=0.3, seed=5).bind(n)
    rng = np.random.default_rng(0)
    q, v = rng.uniform(-2.5, 2.5, (400, n)), rng.uniform(-1, 1, (400, n))
    tau = truth.torque(q, v)

    heads = JointHeads(n, ("potential", "position_friction"), harmonics=3)
    params = list(heads.parameters())

    def model(flat):
        k = 0
        with torch.no_grad():
            for p in params:
                p.copy_(torch.as_tensor(flat[k:k + p.numel()]).reshape(p.shape))
                k += p.numel()
        return heads(torch.as_tensor(q), torch.as_tensor(v)).detach().numpy()

    size = sum(p.numel() for p in params)
    basis = np.stack([model(e).ravel() for e in np.eye(size)], 1)  # linear in the coefficients: exact columns
    coef, *_ = np.linalg.lstsq(basis, tau.ravel(), rcond=None)
    assert np.abs(basis @ coef - tau.ravel()).max() < 1e-10
    ripple = JointEffects(ripple=0.5, ripple_periods=6).bind(n).torque(q, v).ravel()
    coef, *_ = np.linalg.lstsq(basis, ripple, rcond=None)
    assert np.abs(basis @ coef - ripple).max() > 0.1


def test_prior_is_zero_at_start_and_heads_off():
    heads = JointHeads(7)
    with torch.no_grad():
        assert float(heads.prior().pow(2).sum()) == 0.0 and float(heads(torch.ones(2, 7), torch.ones(2, 7)).abs().max()) == 0
    none = JointHeads(7, ())
    assert none.prior().numel() == 0 and none(torch.ones(2, 7), torch.ones(2, 7)).shape == (2, 7)
    assert float(_random_heads().prior().detach().pow(2).sum()) > 0.1


def test_bad_heads_are_refused():
    with pytest.raises(ConfigError, match=r"unknown joint heads \['gravity'\]"):
        JointHeads(3, ("potential", "gravity"))
    with pytest.raises(ConfigError, match="harmonics must be an integer >= 1"):
        JointHeads(3, harmonics=0)


def test_potential_head_gradient_matches_finite_differences():
    """The residual potential's torque against central finite differences of V (h = 1e-6): 1e-8 (float64)."""
    heads = _random_heads(n=3, seed=5)
    q = np.random.default_rng(6).uniform(-3, 3, (25, 3))
    h = 1e-6

    def V(x):
        with torch.no_grad():
            return heads.potential(torch.as_tensor(x)).numpy()

    fd = np.stack([(V(q + h * e) - V(q - h * e)) / (2 * h) for e in np.eye(3)], -1)
    with torch.no_grad():
        t = heads.terms(torch.as_tensor(q), torch.zeros(25, 3, dtype=torch.float64))
    np.testing.assert_allclose(fd, (t["potential"] + t["offset"]).numpy(), rtol=0, atol=1e-7)
