"""The GIP-kernel GP (``hybrid_felan.models.gp``): the kernel against hand and NumPy evaluations of eq. 5-6, the
posterior against an exactly polynomial 2-DOF arm (Pinocchio's terms as truth), marginal-likelihood gradients
against finite differences, the residual on the CAD prior, friction, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybrid_felan.data.dataset import TrajectoryDataset
from hybrid_felan.errors import ConfigError, DatasetError, NotFittedError
from hybrid_felan.models.export import GIPEvaluator, load_evaluator
from hybrid_felan.models.gp import GIPKernel, GIPLayout, GIPModel, GIPSettings, RBFGPModel, RBFGPSettings, joint_kinds
from hybrid_felan.robots import RobotModel

ARM_URDF = """<robot name="arm2">
  <link name="base"/>
  <link name="l1"><inertial><origin xyz="0.25 0 0.02"/><mass value="2.0"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.05" iyz="0" izz="0.05"/></inertial></link>
  <link name="l2"><inertial><origin xyz="0.2 0.01 0"/><mass value="1.0"/>
    <inertia ixx="0.005" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 1 0"/>
    <limit lower="-3.2" upper="3.2" effort="100" velocity="3"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0.5 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3.2" upper="3.2" effort="100" velocity="3"/></joint>
</robot>"""


@pytest.fixture(scope="module")
def arm(tmp_path_factory) -> RobotModel:
    path = tmp_path_factory.mktemp("arm") / "arm2.urdf"
    path.write_text(ARM_URDF)
    return RobotModel.from_urdf(path, floating_base=False)


def _states(robot, n, seed, *, noise=0.0, coulomb=0.0, viscous=0.0, true=None):
    """Random states over the whole circle; torques of ``true`` (default the robot) + exact sign friction."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (n, 2))
    v = rng.uniform(-2, 2, (n, 2))
    a = rng.uniform(-5, 5, (n, 2))
    true = robot if true is None else true
    friction = coulomb * np.sign(v) + viscous * v
    tau = true.rnea(q, v, a) + friction
    g = true.gravity(q)
    c = true.nonlinear_effects(q, v) - g
    truth = {"inertial": tau - friction - c - g, "coriolis": c, "gravity": g, "friction": friction}
    return TrajectoryDataset(t=np.arange(n) * 0.01, q=q, v=v, a=a, tau=tau + noise * rng.standard_normal(tau.shape),
                             robot=robot.name, extras={"tau_noiseless": tau, **truth})


def _nmse(pred, truth):
    return ((pred - truth) ** 2).mean(0) / truth.var(0)


def _random_hyperparameters(kernel, seed):
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in kernel.named_parameters():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=p.dtype))


# ------------------------------------------------------------------------------------------------ kernel
MIXED = ("revolute", "prismatic", "revolute")


def _numpy_gip(kernel, q1, v1, a1, q2, v2, a2):
    """Eq. 5-6 (+ sec. 6.2 friction) written out in NumPy, from the raw states and the kernel's hyperparameters."""
    kinds, joint = kernel.layout.kinds, kernel.joint
    hp = {n: p.detach().numpy() for n, p in
          [("rw", kernel.revolute.weights), ("ro", kernel.revolute.offset), ("pw", kernel.prismatic.weights),
           ("po", kernel.prismatic.offset), ("dw", kernel.dynamic.weights), ("do", kernel.dynamic.offset),
           ("fw", kernel.friction.weights)]}
    K = np.ones((q1.shape[0], q2.shape[0]))
    r = p = 0
    for b, kind in enumerate(kinds):
        if kind == "revolute":
            f1, f2 = np.stack([np.cos(q1[:, b]), np.sin(q1[:, b])], 1), np.stack([np.cos(q2[:, b]), np.sin(q2[:, b])], 1)
            w, o, r = hp["rw"][r], hp["ro"][r], r + 1
        else:
            f1, f2 = q1[:, b:b + 1], q2[:, b:b + 1]
            w, o, p = hp["pw"][p], hp["po"][p], p + 1
        for s in range(2):
            K *= o[s] + (f1 * w[s]) @ f2.T
    n = q1.shape[1]
    pairs = [(i, j) for i in range(n) for j in range(i, n)]
    d1 = np.concatenate([a1, np.stack([v1[:, i] * v1[:, j] for i, j in pairs], 1)], 1)
    d2 = np.concatenate([a2, np.stack([v2[:, i] * v2[:, j] for i, j in pairs], 1)], 1)
    K *= hp["do"][0] + (d1 * hp["dw"][0]) @ d2.T
    e1 = np.stack([v1[:, joint], np.sign(v1[:, joint])], 1)
    e2 = np.stack([v2[:, joint], np.sign(v2[:, joint])], 1)
    return K + (e1 * hp["fw"][0]) @ e2.T


def _random_states(n, dof, seed):
    rng = np.random.default_rng(seed)
    v = rng.uniform(-2, 2, (n, dof))
    v[0, 1] = 0.0  # sign(0) = 0
    return rng.uniform(-3, 3, (n, dof)), v, rng.uniform(-4, 4, (n, dof))


def test_kernel_matrix_equals_numpy_and_is_symmetric_psd():
    layout = GIPLayout(MIXED)
    kernel = GIPKernel(layout, joint=1, friction=True).double()
    _random_hyperparameters(kernel, 0)
    q, v, a = _random_states(60, 3, 1)
    qs, vs, as_ = _random_states(7, 3, 2)
    x, xs = (torch.as_tensor(layout.features(*s)) for s in ((q, v, a), (qs, vs, as_)))
    with torch.no_grad():
        K = kernel(x).to_dense().numpy()
        Ks = kernel(xs, x).to_dense().numpy()
        diag = kernel(x, diag=True).numpy()
    ref = _numpy_gip(kernel, q, v, a, q, v, a)
    np.testing.assert_allclose(K, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    np.testing.assert_allclose(Ks, _numpy_gip(kernel, qs, vs, as_, q, v, a), rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    np.testing.assert_allclose(diag, np.diag(ref), rtol=1e-12)
    np.testing.assert_allclose(K, K.T, rtol=0, atol=1e-13 * np.abs(K).max())
    eig = np.linalg.eigvalsh(0.5 * (K + K.T))
    assert eig.min() > -1e-10 * eig.max(), eig.min() / eig.max()


def test_kernel_reproduces_a_hand_computed_value():
    """One revolute and one prismatic joint, friction on joint 0; every factor of eq. 5-6 by hand."""
    layout = GIPLayout(("revolute", "prismatic"))
    kernel = GIPKernel(layout, joint=0, friction=True).double()
    kernel.revolute.weights = [[[1.0, 2.0], [0.5, 3.0]]]
    kernel.revolute.offset = [[0.25, 2.0]]
    kernel.prismatic.weights = [[[4.0], [0.1]]]
    kernel.prismatic.offset = [[1.0, 0.5]]
    kernel.dynamic.weights = [[1.0, 2.0, 0.5, 0.25, 3.0]]  # [q̈1, q̈2, q̇1², q̇1q̇2, q̇2²]
    kernel.dynamic.offset = [0.3]
    kernel.friction.weights = [[2.0, 0.7]]  # [q̇1, sign q̇1]
    q1, v1, a1 = np.array([0.3, 0.2]), np.array([0.5, -1.0]), np.array([1.0, 2.0])
    q2, v2, a2 = np.array([-1.1, 0.4]), np.array([-2.0, 0.5]), np.array([0.5, -1.0])
    c1, s1, c2, s2 = np.cos(0.3), np.sin(0.3), np.cos(-1.1), np.sin(-1.1)
    k_rev = (0.25 + 1.0 * c1 * c2 + 2.0 * s1 * s2) * (2.0 + 0.5 * c1 * c2 + 3.0 * s1 * s2)
    k_pri = (1.0 + 4.0 * 0.2 * 0.4) * (0.5 + 0.1 * 0.2 * 0.4)
    k_dyn = 0.3 + 1.0 * 1.0 * 0.5 + 2.0 * 2.0 * -1.0 + 0.5 * 0.25 * 4.0 + 0.25 * (-0.5) * (-1.0) + 3.0 * 1.0 * 0.25
    k_fric = 2.0 * 0.5 * -2.0 + 0.7 * 1.0 * -1.0
    expected = k_rev * k_pri * k_dyn + k_fric
    x1, x2 = (torch.as_tensor(layout.features(q[None], v[None], a[None])) for q, v, a in ((q1, v1, a1), (q2, v2, a2)))
    with torch.no_grad():
        value = float(kernel(x1, x2).to_dense()[0, 0])
    assert value == pytest.approx(expected, rel=1e-13)


def test_joint_kinds_and_layout(arm, panda):
    assert joint_kinds(arm) == ("revolute", "revolute")
    assert joint_kinds(panda) == ("revolute",) * 7
    layout = GIPLayout(joint_kinds(panda))
    assert layout.n_features == 7 + 7 + 7 + 28 + 14  # cos, sin, q̈, q̇_v, [q̇, sign q̇]
    with pytest.raises(ConfigError, match="fixed-base robot with nq == nv; b1"):
        GIPModel(RobotModel.from_name("b1"))


# --------------------------------------------------------------------------------------------- posterior
@pytest.fixture(scope="module")
def fitted(arm):
    train = _states(arm, 300, 0, noise=0.01)
    return GIPModel(arm, GIPSettings()).fit(train), _states(arm, 400, 1)


def test_gip_recovers_two_link_dynamics_and_its_decomposition(fitted):
    model, test = fitted
    pred = model.predict(test.q, test.v, test.a)
    nmse = _nmse(pred, test.extras["tau_noiseless"])
    assert nmse.max() < 1e-3, nmse  # measured 2e-7, 7e-6
    d = model.decompose(test.q, test.v, test.a)
    for term in ("inertial", "coriolis", "gravity"):
        err = _nmse(getattr(d, term), test.extras[term])
        assert err.max() < 1e-2, (term, err)  # measured at most 6e-4 (Coriolis of joint 2)
    assert np.abs(d.friction).max() == 0.0  # no friction kernel
    # exact in exact arithmetic (the mean is affine in q̈ and q̇_v); α ~ 1/σ² amplifies rounding: measured 2e-6
    np.testing.assert_allclose(d.total, pred, rtol=0, atol=1e-4 * np.abs(pred).max())
    H = model.mass_matrix(test.q[:20])
    np.testing.assert_allclose(H, model.robot.mass_matrix(test.q[:20]), atol=2e-2 * np.abs(H).max())


def test_posterior_mean_and_variance(fitted):
    model, test = fitted
    post = model.posterior(test.q[:50], test.v[:50], test.a[:50])
    # predict sums the decomposed terms, gpytorch sums k(x*, X) α: α ~ 1/σ² amplifies rounding, measured 6e-6
    np.testing.assert_allclose(post.mean, model.predict(test.q[:50], test.v[:50], test.a[:50]), rtol=3e-5, atol=1e-6)
    assert (post.variance > 0).all()
    # far from the data (velocities 10× the training range) the posterior is less certain
    far = model.posterior(test.q[:50], 10 * test.v[:50], test.a[:50])
    assert (far.variance.mean(0) > 10 * post.variance.mean(0)).all()
    one = model.posterior(test.q[0], test.v[0], test.a[0])
    assert one.mean.shape == (2,)


def test_marginal_likelihood_gradients_match_finite_differences(arm):
    import gpytorch

    data = _states(arm, 40, 3, noise=0.05, coulomb=0.3, viscous=0.2)
    model = GIPModel(arm, GIPSettings(friction=True, iterations=0)).fit(data)
    gp = model.gps_[1]
    gp.train()
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(gp.likelihood, gp)
    x, y = gp.train_inputs[0], gp.train_targets
    params = list(gp.named_parameters())
    assert len(params) == 6  # revolute weights / offsets, dynamic weights / offset, friction, noise

    def loss():
        return -mll(gp(x), y)

    gp.zero_grad()
    loss().backward()
    checked = 0
    for name, p in params:
        grad = p.grad.detach().clone().reshape(-1)
        for k in range(p.numel()):
            h = 1e-6
            with torch.no_grad():
                flat = p.view(-1)
                flat[k] += h
                up = float(loss())
                flat[k] -= 2 * h
                down = float(loss())
                flat[k] += h
            fd = (up - down) / (2 * h)
            assert grad[k].item() == pytest.approx(fd, rel=1e-5, abs=1e-8), (name, k)
            checked += 1
    assert checked == 2 * 2 * 2 + 2 * 2 + 5 + 1 + 2 + 1


# -------------------------------------------------------------------------------------- friction, prior
def test_friction_kernel_separates_friction(arm):
    train = _states(arm, 300, 4, noise=0.01, coulomb=0.5, viscous=0.3)
    test = _states(arm, 300, 5, coulomb=0.5, viscous=0.3)
    model = GIPModel(arm, GIPSettings(friction=True)).fit(train)
    assert _nmse(model.predict(test.q, test.v, test.a), test.extras["tau_noiseless"]).max() < 1e-3
    d = model.decompose(test.q, test.v, test.a)
    assert _nmse(d.friction, test.extras["friction"]).max() < 1e-2
    assert _nmse(d.gravity, test.extras["gravity"]).max() < 1e-2
    np.testing.assert_allclose(model.friction(test.v), d.friction, atol=1e-10)


def test_residual_on_the_cad_prior(arm):
    params = arm.inertial_parameters().copy()
    params[-1] *= 1.3  # the true second link is 30 % heavier than CAD says (all its parameters)
    true = arm.with_inertial_parameters(params, name=arm.name)
    train, test = _states(arm, 40, 6, noise=0.01, true=true), _states(arm, 300, 7, true=true)
    plain = GIPModel(arm, GIPSettings()).fit(train)
    residual = GIPModel(arm, GIPSettings(prior=True)).fit(train)
    y = test.extras["tau_noiseless"]
    e_plain = _nmse(plain.predict(test.q, test.v, test.a), y)
    e_res = _nmse(residual.predict(test.q, test.v, test.a), y)
    # measured: residual [2.3e-6, 3.0e-5], plain [2.4e-6, 3.3e-5] (40 samples)
    assert e_res.max() < 1e-3 and (e_res < e_plain).all(), (e_res, e_plain)
    d = residual.decompose(test.q, test.v, test.a)
    assert _nmse(d.gravity, test.extras["gravity"]).max() < 1e-2
    pred = residual.predict(test.q, test.v, test.a)
    np.testing.assert_allclose(d.total, pred, rtol=0, atol=1e-4 * np.abs(pred).max())


# ------------------------------------------------------------------------------------------------ errors
def test_errors(arm, tmp_path):
    model = GIPModel(arm)
    with pytest.raises(NotFittedError, match="GIPModel is not fitted"):
        model.predict(np.zeros(2), np.zeros(2), np.zeros(2))
    with pytest.raises(ConfigError, match="GIPSettings.optimizer must be one of lbfgs, adam"):
        GIPSettings(optimizer="sgd")
    with pytest.raises(ConfigError, match="does not take a training config"):
        GIPModel(arm, training=object())
    data = _states(arm, 30, 8)
    v = data.v.copy()
    v[3] = 1e170  # q̇_v overflows: the kernel matrix is not finite
    bad = TrajectoryDataset(t=data.t, q=data.q, v=v, a=data.a, tau=data.tau, robot=arm.name)
    with pytest.raises(DatasetError, match="GIP GP of joint 'j1': the kernel matrix .* not positive definite"):
        GIPModel(arm, GIPSettings(iterations=2)).fit(bad)


# ------------------------------------------------------------------------------------- NumPy evaluator
def test_export_equals_the_model_and_round_trips(arm, tmp_path):
    """Friction and the CAD prior on; the evaluator against the torch model and against gpytorch's own mean."""
    train = _states(arm, 150, 9, noise=0.01, coulomb=0.4, viscous=0.2)
    test = _states(arm, 100, 10, coulomb=0.4, viscous=0.2)
    model = GIPModel(arm, GIPSettings(friction=True, prior=True, iterations=15)).fit(train)
    ev = model.export()
    assert isinstance(ev, GIPEvaluator)
    pred = model.predict(test.q, test.v, test.a)
    scale = np.abs(pred).max()
    out = ev.inverse_dynamics(test.q, test.v, test.a)
    assert np.abs(out - pred).max() < 1e-10 * scale, np.abs(out - pred).max() / scale
    post = model.posterior(test.q, test.v, test.a).mean  # gpytorch's k(x*, X) α: an independent summation
    assert np.abs(out - post).max() < 1e-5 * scale, np.abs(out - post).max() / scale
    np.testing.assert_allclose(ev.inverse_dynamics(test.q[0], test.v[0], test.a[0]), out[0], rtol=0, atol=1e-12 * scale)
    d, e = model.decompose(test.q, test.v, test.a), ev.decompose(test.q, test.v, test.a)
    for term in ("inertial", "coriolis", "gravity", "friction"):
        np.testing.assert_allclose(getattr(e, term), getattr(d, term), rtol=0, atol=1e-10 * scale, err_msg=term)
    np.testing.assert_allclose(ev.mass_matrix(test.q[:5]), model.mass_matrix(test.q[:5]), rtol=0, atol=1e-10 * scale)
    back = load_evaluator(ev.save(tmp_path / "gip.npz"))
    np.testing.assert_array_equal(back.inverse_dynamics(test.q, test.v, test.a), out)
    assert back.prior is not None and back.has_friction


def test_rbf_gp_fits_and_decomposes_by_zeroed_inputs(arm):
    train, test = _states(arm, 300, 11, noise=0.01), _states(arm, 200, 12)
    model = RBFGPModel(arm, RBFGPSettings(iterations=30)).fit(train)
    y = test.extras["tau_noiseless"]
    e_rbf = _nmse(model.predict(test.q, test.v, test.a), y)
    e_gip = _nmse(GIPModel(arm, GIPSettings(iterations=30)).fit(train).predict(test.q, test.v, test.a), y)
    assert e_rbf.max() < 0.2 and (e_gip < e_rbf).all(), (e_rbf, e_gip)  # the seed's ranking
    d = model.decompose(test.q, test.v, test.a)
    zero = np.zeros_like(test.v)
    # equal up to the rounding of α (measured 1.1e-9 on 7.6 N·m)
    np.testing.assert_allclose(d.gravity, model.predict(test.q, zero, zero), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(d.inertial + d.gravity, model.predict(test.q, zero, test.a), rtol=0, atol=1e-6)
    assert np.abs(d.friction).max() == 0.0
    with pytest.raises(NotImplementedError, match="RBFGPModel has no NumPy evaluator"):
        model.export()


# ------------------------------------------------------------------------------------------ robot-free
def _robot_free(data):
    """The same samples as a data set of a robot without a URDF ("no_urdf")."""
    return TrajectoryDataset(t=data.t, q=data.q, v=data.v, a=data.a, tau=data.tau, robot="no_urdf",
                             extras=dict(data.extras))


def test_robot_free_gip_equals_the_robot_one_and_round_trips(arm, tmp_path):
    from hybrid_felan.models import load

    train, test = _states(arm, 120, 13, noise=0.01), _states(arm, 80, 14)
    settings = GIPSettings(iterations=5)
    with_robot = GIPModel(arm, settings).fit(train)
    free = GIPModel(None, settings.replace(joint_kinds=("revolute", "revolute"))).fit(_robot_free(train))
    assert free.robots == () and free.n_dof == 2
    pred = free.predict(test.q, test.v, test.a)
    np.testing.assert_array_equal(pred, with_robot.predict(test.q, test.v, test.a))
    # the decomposition and H(q) need only the kernel: against the simulator's terms, as for the robot model
    d = free.decompose(test.q, test.v, test.a)
    assert _nmse(d.gravity, test.extras["gravity"]).max() < 1e-2  # measured 5e-5
    # measured max |ΔH| 7e-3 kg·m² (120 samples)
    np.testing.assert_allclose(free.mass_matrix(test.q[:5]), arm.mass_matrix(test.q[:5]), atol=0.05)
    back = load(free.save(tmp_path / "free"))
    assert back.robot is None and back.settings.joint_kinds == ("revolute", "revolute")
    np.testing.assert_array_equal(back.predict(test.q, test.v, test.a), pred)
    np.testing.assert_allclose(back.export().inverse_dynamics(test.q, test.v, test.a), pred, rtol=0,
                               atol=1e-10 * np.abs(pred).max())
    rbf = RBFGPModel(None, RBFGPSettings(n_dof=2, iterations=5)).fit(_robot_free(train))
    rbf_back = load(rbf.save(tmp_path / "rbf"))
    np.testing.assert_array_equal(rbf_back.predict(test.q, test.v, test.a), rbf.predict(test.q, test.v, test.a))


def test_robot_free_errors(arm):
    with pytest.raises(ConfigError, match="needs a robot or GIPSettings.joint_kinds"):
        GIPModel(None)
    with pytest.raises(ConfigError, match="needs a robot or RBFGPSettings.n_dof"):
        RBFGPModel(None)
    with pytest.raises(ConfigError, match=r"GIPSettings.joint_kinds=\['revolute', 'prismatic'\] contradicts robot "
                                          r"arm2 \(joint kinds \['revolute', 'revolute'\]\)"):
        GIPModel(arm, GIPSettings(joint_kinds=("revolute", "prismatic")))
    with pytest.raises(ConfigError, match=r"RBFGPSettings.n_dof=3 contradicts robot arm2 \(nv=2\)"):
        RBFGPModel(arm, RBFGPSettings(n_dof=3))
    with pytest.raises(ConfigError, match="GIPSettings.prior=True needs a robot"):
        GIPModel(None, GIPSettings(joint_kinds=("revolute",), prior=True))
    with pytest.raises(ConfigError, match="GIPSettings.joint_kinds must be None or a non-empty list of revolute"):
        GIPSettings(joint_kinds=("hinge",))
    with pytest.raises(ConfigError, match="RBFGPSettings.n_dof must be None or an integer >= 1"):
        RBFGPSettings(n_dof=0)
    data = _robot_free(_states(arm, 20, 15))
    with pytest.raises(DatasetError, match="data have nq=2, nv=2; this GIPModel has n_dof=3"):
        GIPModel(None, GIPSettings(joint_kinds=("revolute",) * 3, iterations=0)).fit(data)


# ---------------------------------------------------------------------------------- inducing points (SGPR)
@pytest.mark.parametrize("cls, settings", [(RBFGPModel, RBFGPSettings(iterations=0)),
                                           (GIPModel, GIPSettings(iterations=0, friction=True))])
def test_inducing_with_z_equal_x_reproduces_the_exact_gp(arm, cls, settings):
    """With Z = X (n_inducing >= N) SGPR is the exact GP: same hyperparameters (the data-scaled start, no
    optimisation), so the mean and variance must match gpytorch's exact predictive distribution."""
    train, test = _states(arm, 150, 16, noise=0.01, coulomb=0.3, viscous=0.2), _states(arm, 60, 17)
    exact = cls(arm, settings.replace(approximation="exact")).fit(train)
    sgpr = cls(arm, settings.replace(approximation="inducing", n_inducing=10**6)).fit(train)
    assert sgpr.approximation_ == "inducing" and exact.approximation_ == "exact"
    pe, ps = exact.posterior(test.q, test.v, test.a), sgpr.posterior(test.q, test.v, test.a)
    scale = np.abs(pe.mean).max()
    # measured: RBF 3e-15, GIP 1e-13
    assert np.abs(ps.mean - pe.mean).max() < 1e-8 * scale, np.abs(ps.mean - pe.mean).max() / scale
    # measured: RBF 1e-15, GIP 2e-12 of the largest variance (tolerance for a jittered, rank-deficient K_ZZ)
    assert np.abs(ps.variance - pe.variance).max() < 1e-3 * pe.variance.max()
    np.testing.assert_allclose(sgpr.predict(test.q, test.v, test.a), pe.mean, rtol=0, atol=1e-8 * scale)


def test_inducing_accuracy_against_exact_at_and_below_the_kernel_rank(arm, tmp_path):
    """The 2-DOF GIP kernel spans 5² position functions ({1, cos q, sin q, cos 2q, sin 2q} per joint) times 6
    dynamic ones ([1, q̈, q̇_v]): rank 150. With m = 150 generic inducing points the Nyström matrix
    K_XZ K_ZZ⁻¹ K_ZX is K itself (Titsias' bound is then the exact likelihood), so SGPR must match the exact GP;
    with m = 100 < 150 it must not."""
    from hybrid_felan.models import load

    train, test = _states(arm, 400, 21, noise=0.01), _states(arm, 300, 22)
    y = test.extras["tau_noiseless"]
    base = GIPSettings(iterations=10)
    e = {}
    for m in (None, 150, 100):
        s = base.replace(approximation="exact") if m is None else base.replace(approximation="inducing", n_inducing=m)
        model = GIPModel(arm, s).fit(train)
        e[m] = _nmse(model.predict(test.q, test.v, test.a), y).mean()
    # measured: exact 3.484e-6, m=150 3.489e-6 (ratio 1.0016), m=100 7.8e-4 (ratio 223)
    assert e[150] < 1.05 * e[None] and e[100] > 10 * e[None], e
    # the decomposition, the export and save / load on the m = 100 inducing points
    pred = model.predict(test.q, test.v, test.a)
    assert model.x_train_.shape == (100, model.n_features) and model.alpha_.shape == (2, 100)
    d = model.decompose(test.q, test.v, test.a)
    assert _nmse(d.gravity, test.extras["gravity"]).max() < 1e-2, _nmse(d.gravity, test.extras["gravity"])  # 9e-4
    np.testing.assert_allclose(model.export().inverse_dynamics(test.q, test.v, test.a), pred, rtol=0,
                               atol=1e-9 * np.abs(pred).max())
    post = model.posterior(test.q, test.v, test.a)
    np.testing.assert_allclose(post.mean, pred, rtol=0, atol=1e-6 * np.abs(pred).max())
    assert (post.variance > 0).all()
    back = load(model.save(tmp_path / "sgpr"))
    assert back.approximation_ == "inducing"
    np.testing.assert_allclose(back.predict(test.q, test.v, test.a), pred, rtol=0, atol=1e-12 * np.abs(pred).max())


def test_auto_approximation_switches_above_the_limit_with_a_warning(arm, monkeypatch):
    import hybrid_felan.models.gp as gp_module

    monkeypatch.setattr(gp_module, "EXACT_LIMIT", 100)
    train = _states(arm, 150, 19, noise=0.01)
    with pytest.warns(UserWarning, match=r"GIPModel: 150 training samples > 100: fitting the SGPR approximation on "
                                         r"40 inducing points"):
        model = GIPModel(arm, GIPSettings(iterations=0, n_inducing=40)).fit(train)
    assert model.approximation_ == "inducing" and model.x_train_.shape[0] == 40
    small = GIPModel(arm, GIPSettings(iterations=0, n_inducing=40)).fit(_states(arm, 100, 20))
    assert small.approximation_ == "exact" and small.x_train_.shape[0] == 100


def test_bad_approximation_settings():
    with pytest.raises(ConfigError, match="GIPSettings.approximation must be one of auto, exact, inducing, got 'sgpr'"):
        GIPSettings(approximation="sgpr")
    with pytest.raises(ConfigError, match="RBFGPSettings.n_inducing must be an integer >= 1, got 0"):
        RBFGPSettings(n_inducing=0)
    with pytest.raises(ConfigError, match="GIPSettings.seed must be an integer, got 0.5"):
        GIPSettings(seed=0.5)


def test_a_failed_lbfgs_step_keeps_the_best_hyperparameters(arm, monkeypatch):
    """An L-BFGS trial step that leaves the positive-definite region (seen on the 4-DOF Panda's RBF GP) ends the
    optimisation at the best hyperparameters reached, with a warning, instead of failing the fit."""
    import torch

    data = _states(arm, 60, 11, noise=0.01)
    start = GIPModel(arm, GIPSettings(iterations=0)).fit(data)  # the data-scaled starting hyperparameters

    def failing_step(self, closure):
        closure()  # the starting point: the best so far
        with torch.no_grad():
            for group in self.param_groups:
                for p in group["params"]:
                    p.fill_(float("nan"))
        return closure()

    monkeypatch.setattr(torch.optim.LBFGS, "step", failing_step)
    with pytest.warns(UserWarning, match=r"GIP GP of joint 'j1': L-BFGS stopped at a failed step \(NanError\); "
                                         r"kept the best hyperparameters"):
        model = GIPModel(arm, GIPSettings(iterations=5)).fit(data)
    np.testing.assert_allclose(model.predict(data.q, data.v, data.a), start.predict(data.q, data.v, data.a),
                               rtol=1e-12, atol=1e-12)


def test_the_hyperparameter_search_says_whether_it_converged(arm, tmp_path):
    """``optimiser_`` records each joint's L-BFGS search; a joint stopped at its iteration limit warns (its
    hyperparameters are not a maximum) and the record survives a save."""
    import warnings

    from hybrid_felan.models import load

    data = _states(arm, 60, 11, noise=0.01)
    with pytest.warns(UserWarning, match=r"GIP GP: the marginal-likelihood search did not converge on 2 of 2 joints: "
                                         r"j1 \(iteration_limit, \d+ iterations\), j2 \(iteration_limit, .*raise "
                                         r"GIPSettings.iterations, now 3"):
        short = GIPModel(arm, GIPSettings(iterations=3)).fit(data)
    assert [r["stopped"] for r in short.optimiser_] == ["iteration_limit"] * 2
    assert not any(r["converged"] for r in short.optimiser_)
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*did not converge")
        full = GIPModel(arm, GIPSettings(iterations=300)).fit(data)  # measured: 48 and 64 iterations
    assert all(r["converged"] and r["stopped"] == "tolerance" and 3 < r["iterations"] < 300 for r in full.optimiser_)
    assert (full.mll_ > short.mll_).all()  # the converged search reached a higher likelihood
    assert load(full.save(tmp_path / "gip")).optimiser_ == full.optimiser_
    adam = GIPModel(arm, GIPSettings(optimizer="adam", iterations=4)).fit(data)
    assert adam.optimiser_ == [{"iterations": 4, "evaluations": 4, "converged": None, "stopped": "fixed_steps"}] * 2


def test_a_likelihood_above_its_noise_floor_ceiling_is_a_failed_step_not_a_best(arm, monkeypatch):
    """A marginal likelihood per sample above -log(2πσ²_min)/2 is impossible for noise >= σ²_min (SGPR's bound
    reached 5e8 on SARCOS): the step counts as failed and the best valid hyperparameters are kept."""
    import gpytorch

    data = _states(arm, 60, 11, noise=0.01)
    start = GIPModel(arm, GIPSettings(iterations=0)).fit(data)
    real = gpytorch.mlls.ExactMarginalLogLikelihood.forward
    calls = []

    def breaking(self, *args, **kwargs):
        calls.append(1)
        value = real(self, *args, **kwargs)
        return value + 1e9 if len(calls) == 2 else value  # the first trial step "finds" an impossible value

    monkeypatch.setattr(gpytorch.mlls.ExactMarginalLogLikelihood, "forward", breaking)
    with pytest.warns(UserWarning, match=r"GIP GP of joint 'j1': L-BFGS stopped at a failed step \(NanError\)"):
        model = GIPModel(arm, GIPSettings(iterations=5)).fit(data)
    assert model.optimiser_[0]["stopped"] == "failed_step" and model.mll_[0] < 10  # ceiling 8.3 at floor 1e-8
    np.testing.assert_allclose(model.predict(data.q[:5], data.v[:5], data.a[:5])[:, 0],
                               start.predict(data.q[:5], data.v[:5], data.a[:5])[:, 0], rtol=1e-12)


def test_a_warm_start_carries_the_hyperparameters_across_approximations(arm):
    """``warm_start=True``: a refit starts from the fitted hyperparameters, also from the exact GP to SGPR. With
    0 iterations and Z = X the SGPR refit is the exact GP of the searched hyperparameters (not of the start)."""
    train, test = _states(arm, 120, 18, noise=0.01), _states(arm, 50, 19)
    exact = GIPModel(arm, GIPSettings(iterations=15, approximation="exact"), warm_start=True).fit(train)
    start = GIPModel(arm, GIPSettings(iterations=0, approximation="exact")).fit(train)
    pe = exact.posterior(test.q, test.v, test.a)
    assert np.abs(start.predict(test.q, test.v, test.a) - pe.mean).max() > 1e-3 * np.abs(pe.mean).max()
    # refits of the same model; SGPR with Z = X is exact up to rounding through K_ZZ (measured 4.9e-6 of the largest)
    for approximation, m, tol in (("exact", 1000, 1e-8), ("inducing", 10**6, 1e-5), ("exact", 1000, 1e-8)):
        exact.settings = exact.settings.replace(iterations=0, approximation=approximation, n_inducing=m)
        exact.fit(train)
        assert exact.approximation_ == approximation
        np.testing.assert_allclose(exact.posterior(test.q, test.v, test.a).mean, pe.mean, rtol=0,
                                   atol=tol * np.abs(pe.mean).max())
