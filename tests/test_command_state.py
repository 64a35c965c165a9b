"""States that hold the last applied command (``GoalEnvSpec.command_names``): the spec, the dataset, the
policy input, and the propagation's exact ``x'_c = u`` step, checked against Monte Carlo, batched against
looped, by gradcheck and against the plain composition of the public transforms.

The plant is a toy servo with an unknown offset: ``p' = p + K (u - c) + 0.05 sin(u) + noise``, where ``c`` is
the command of the last step (so ``p - K c`` holds the offset). A GP that sees ``c`` can predict the motion;
one that does not could not.
"""

import numpy as np
import pytest
import torch

from spmt_rl.agents.policies import AffinePolicy, FeedbackPolicy, PolicyFeatures, cost_residual_map, make_policy
from spmt_rl.agents.propagation import Propagator
from spmt_rl.data import gp_inputs, transition_dataset
from spmt_rl.gp import GPModel
from spmt_rl.spec import GoalEnvSpec

DT = torch.float64
K = np.array([[0.8, 0.1], [0.0, 0.6]])


def toy_spec(**kw) -> GoalEnvSpec:
    args = dict(
        state_names=("p0", "p1", "c0", "c1"), angle_names=(), action_names=("u0", "u1"), action_bound=np.ones(2),
        target_names=("g0", "g1"), target_embedding=np.vstack([np.eye(2), np.zeros((2, 2))]),
        target_offset=np.zeros(4), goal_to_target=np.eye(2), cost_weight=np.diag([1.0, 1.0, 0.0, 0.0]),
        cost_width=0.5, dt=1.0, start_mean=np.array([0.2, -0.1, 0.05, 0.0]),
        start_cov=np.array([[0.010, 0.002, 0.003, 0.0], [0.002, 0.010, 0.0, 0.002],
                            [0.003, 0.0, 0.004, 0.0], [0.0, 0.002, 0.0, 0.004]]),
        target_low=-np.ones(2), target_high=np.ones(2), command_names=("c0", "c1"),
    )  # fmt: skip
    args.update(kw)
    return GoalEnvSpec(**args)


SPEC = toy_spec()
XI = torch.diag(torch.tensor([0.01, 0.02, 0.0, 0.0], dtype=DT))


def plant(p, c, u, rng):
    return p + (u - c) @ K.T + 0.05 * np.sin(u) + 0.01 * rng.standard_normal(p.shape)


@pytest.fixture(scope="module")
def toy_gp():
    rng = np.random.default_rng(0)
    n = 150
    p = 0.4 * rng.standard_normal((n, 2))
    c = rng.uniform(-0.8, 0.8, (n, 2))
    u = rng.uniform(-0.8, 0.8, (n, 2))
    S, S1 = np.hstack([p, c]), np.hstack([plant(p, c, u, rng), u])
    X, Y = transition_dataset(S, u, S1, SPEC)
    gp = GPModel(6, 2)
    gp.fit(X, Y)
    return gp


def affine(seed=1, scale=0.3, increment=None):
    return AffinePolicy(PolicyFeatures(SPEC), init_scale=scale, generator=torch.Generator().manual_seed(seed),
                        increment=increment)


def feedback(seed=3, scale=0.5, increment=None, spec=SPEC):
    return FeedbackPolicy(PolicyFeatures(spec), init_scale=scale, generator=torch.Generator().manual_seed(seed),
                          increment=increment)


def rbf(seed=2, lengthscale_scale=1.0, increment=None):
    g = torch.Generator().manual_seed(seed)
    feat = PolicyFeatures(SPEC)
    x0 = torch.tensor(SPEC.start_mean) + 0.2 * torch.randn(100, 4, generator=g, dtype=DT)
    samples = feat(x0, torch.tensor(SPEC.target_state(np.array([[0.3, -0.2], [-0.4, 0.1]])))[torch.arange(100) % 2])
    pol = make_policy("rbf", feat, num_basis=8, centre_samples=samples, generator=g, increment=increment)
    with torch.no_grad():
        pol.raw_lengthscale.copy_(pol.lengthscale_constraint.inverse_transform(pol.lengthscale * lengthscale_scale))
    return pol


def targets(*taus) -> torch.Tensor:
    return torch.tensor(SPEC.target_state(np.array(taus, dtype=float)))


# ----------------------------------------------------------------------------- spec, data, features
def test_spec_names_the_command_and_modelled_dims():
    assert SPEC.command_dims == (2, 3) and SPEC.modelled_dims == (0, 1)
    plain = toy_spec(command_names=())
    assert plain.command_dims == () and plain.modelled_dims == (0, 1, 2, 3)


@pytest.mark.parametrize("names", [("c0",), ("c0", "nope"), ("c0", "c0"), ("c1", "c0", "p0")])
def test_spec_rejects_bad_command_names(names):
    with pytest.raises(ValueError, match="command_names"):
        toy_spec(command_names=names)


def test_spec_rejects_an_angle_as_command():
    with pytest.raises(ValueError, match="not angles"):
        toy_spec(angle_names=("c1",), cost_weight=np.diag([1.0, 1, 0, 0, 0, 0]))


def test_dataset_keeps_the_modelled_dims_and_checks_the_commands():
    rng = np.random.default_rng(1)
    S, u = rng.standard_normal((5, 4)), rng.uniform(-1, 1, (5, 2))
    S1 = np.hstack([S[:, :2] + 0.1, u])
    X, Y = transition_dataset(S, u, S1, SPEC)
    assert X.shape == (5, 6) and Y.shape == (5, 2)
    torch.testing.assert_close(Y, torch.full((5, 2), 0.1, dtype=DT))
    S1[3, 2] += 0.01
    with pytest.raises(ValueError, match="transition 3"):
        transition_dataset(S, u, S1, SPEC)


def test_policy_input_leaves_the_commands_out_of_the_target_half():
    feat = PolicyFeatures(SPEC)
    assert feat.names == ("p0", "p1", "c0", "c1", "d_p0", "d_p1")
    x = torch.tensor([[0.1, 0.2, 0.3, 0.4]], dtype=DT)
    t = targets([0.5, -0.5])
    torch.testing.assert_close(feat(x, t), torch.tensor([[0.1, 0.2, 0.3, 0.4, 0.4, -0.7]], dtype=DT))


def test_propagator_checks_the_gp_outputs(toy_gp):
    f = toy_gp.factors()
    wrong = f._replace(**{k: torch.cat([getattr(f, k), getattr(f, k)[:1]])
                          for k in ("beta", "lengthscales", "signal_var", "inv_kernel")})
    with pytest.raises(ValueError, match="3 outputs; expected 2"):
        Propagator(SPEC, affine(), wrong, XI, 3)


# ----------------------------------------------------------------------------- the propagation
def monte_carlo(policy, gp, xi, horizon, n=40000, seed=3):
    """Particles: ``u = policy(x, tau)`` with a fresh target draw per step, ``delta ~ N(GP mean, GP var)``
    on the modelled dims, and the command dims set to ``u`` (for an incremental policy no particle may reach
    the action bound, where :meth:`Policy.act` clips and the prediction does not)."""
    g = torch.Generator().manual_seed(seed)
    chol = torch.linalg.cholesky(torch.tensor(SPEC.start_cov))
    out_m, out_s = [], []
    for b in range(len(xi)):
        x = torch.tensor(SPEC.start_mean) + torch.randn(n, 4, generator=g, dtype=DT) @ chol.T
        m, s = [], []
        for _ in range(horizon):
            tau = xi[b] + torch.randn(n, 4, generator=g, dtype=DT) @ XI.sqrt()
            with torch.no_grad():
                u = policy.act(x, tau)
            assert bool((u.abs() < 1).all())
            mu, var = gp.predict(gp_inputs(x.numpy(), u.numpy(), SPEC))
            x = torch.cat([x[:, :2] + mu + var.sqrt() * torch.randn(n, 2, generator=g, dtype=DT), u], -1)
            m.append(x.mean(0))
            s.append(x.std(0))
        out_m.append(torch.stack(m))
        out_s.append(torch.stack(s))
    return torch.stack(out_m), torch.stack(out_s)


# the absolute-command policies are slow-marked: the incremental ones take the same command-dim path with the
# increment on top, and test_propagation.py checks both policy classes against Monte Carlo without command dims
@pytest.mark.parametrize("make", [pytest.param(affine, marks=pytest.mark.slow),
                                  pytest.param(lambda: rbf(seed=5), marks=pytest.mark.slow),
                                  lambda: affine(increment=0.15), lambda: rbf(seed=5, increment=0.15),
                                  lambda: feedback(scale=1.0, increment=0.15)],
                         ids=["affine", "rbf", "affine-increment", "rbf-increment", "feedback-increment"])  # fmt: skip
def test_propagation_matches_monte_carlo(toy_gp, make):
    """Documented tolerance: |mean difference| < 0.05 MC sd and sds within 6 % over 6 steps, every state dim
    (the command dims included); the MC error of a mean is 0.005 sd and of an sd 0.4 %. Measured: 0.011 sd and
    0.995-1.017 for this RBF policy, and for the incremental policies (``u = c + 0.15 sin(v)``, which in 6
    steps cannot reach the bound) 0.013 sd and 0.995-1.010 (affine), 0.015 sd and 0.983-1.006 (RBF). Moment
    matching is exact per transform; what it approximates is the state distribution by a Gaussian, and a
    policy that bends sharply over the state spread moves that error: another draw of the RBF centres
    (seed 2) gives 0.054 sd and an sd ratio of 0.82 after 6 steps, the same for the plain composition of the
    public transforms, which the fast step matches to rounding (the last test here)."""
    policy = make()
    xi = targets([0.3, -0.2], [-0.4, 0.1])
    with torch.no_grad():
        traj = Propagator(SPEC, policy, toy_gp.factors(), XI, 6)(SPEC.start_mean, SPEC.start_cov, xi)
    mc_m, mc_s = monte_carlo(policy, toy_gp, xi, 6)
    mm_m, mm_s = traj.means[:, 1:], traj.covs[:, 1:].diagonal(dim1=-2, dim2=-1).sqrt()
    assert ((mm_m - mc_m).abs() / mc_s).max() < 0.05
    ratio = mm_s / mc_s
    assert ratio.min() > 0.94 and ratio.max() < 1.06, ratio


@pytest.mark.parametrize("increment", [None, 0.4], ids=["absolute", "increment"])
def test_commands_equal_the_predicted_control(toy_gp, increment):
    """After a step the command dims' moments are the control's, exactly: those of ``u = u_max sin(v)``, or
    for an incremental policy of ``u = c + y`` with ``y = s u_max sin(v)``, from the joint of ``[c, y]``."""
    policy = affine(increment=increment)
    prop = Propagator(SPEC, policy, toy_gp.factors(), XI, 1)
    xi = targets([0.3, -0.2])
    m0, S0 = torch.tensor(SPEC.start_mean)[None], torch.tensor(SPEC.start_cov)[None]
    with torch.no_grad():
        m1, S1 = prop.step(m0, S0, xi)
        from spmt_rl.moments import join, marginal, sin_moments, state_target_joint

        z, Z, _ = state_target_joint(m0, S0, xi, XI, solved_cross=True)
        pidx = [0, 1, 2, 3, 4, 5]
        Mv, Vv, Jv = policy.pre_squash_moments(*marginal(z, Z, pidx))
        z, Z = join(z, Z, Mv, Vv, Jv, pidx)
        scale = policy.u_max * (1.0 if increment is None else increment)
        My, Vy, Jy = sin_moments(*marginal(z, Z, [8, 9]), [0, 1], scale, solved_cross=True)
        z, Z = join(z, Z, My, Vy, Jy, [8, 9])
        L = torch.zeros(2, z.shape[-1], dtype=DT)
        L[0, 10] = L[1, 11] = 1.0  # y
        if increment is not None:
            L[0, 2] = L[1, 3] = 1.0  # c + y
    torch.testing.assert_close(m1[:, 2:], z @ L.T, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(S1[:, 2:, 2:], L @ Z @ L.T, rtol=1e-12, atol=1e-14)


def test_incremental_policy_acts_on_the_last_command():
    """``act`` adds its bounded step to the state's command and clips to the action bound; with ``A`` on
    ``tau - x`` alone it holds still at ``x = tau`` for any target, inside the training range or far past it."""
    policy = affine(scale=0.0, increment=0.5)
    x = torch.tensor([[0.1, 0.2, 0.3, -0.95]], dtype=DT)
    with torch.no_grad():
        torch.testing.assert_close(policy.act(x, targets([0.5, 0.5])), x[:, 2:])  # theta = 0: holds still
        policy.A[:, 4:] = torch.tensor([[2.0, 0.0], [0.0, -3.0]])
        for tau in ([0.1, 0.2], [5.0, -7.0]):
            state = torch.tensor([[*tau, 0.3, -0.4]], dtype=DT)
            torch.testing.assert_close(policy.act(state, targets(tau)), state[:, 2:])
        u = policy.act(x, targets([0.6, 0.2]))  # v = (1.0, 0.0) for the first, and the second at the bound
        torch.testing.assert_close(u, torch.tensor([[0.3 + 0.5 * np.sin(1.0), -0.95]], dtype=DT))
        u = policy.act(x, targets([0.1, 0.3]))  # v = (0, -0.3): -0.95 - 0.5 sin(0.3) is clipped to -1
        torch.testing.assert_close(u, torch.tensor([[0.3, -1.0]], dtype=DT))


# ----------------------------------------------------------------------------- the feedback policy
LEVEL = np.array([0.0, 0.0, 0.3, -0.2])  # a cost on a linear function of the commands, as the arm's level cost
LEVEL_SPEC = toy_spec(cost_weight=np.diag([1.0, 2.0, 0.0, 0.0]) + np.outer(LEVEL, LEVEL),
                      target_offset=np.array([0.0, 0.0, 0.1, -0.3]))


@pytest.mark.parametrize("spec", [SPEC, LEVEL_SPEC], ids=["position", "position-and-command"])
def test_feedback_residual_is_the_cost_residual(spec):
    """``E p + e = L (tau_s - x)`` with ``L^T L = W``: the residual's squared norm is the cost's quadratic form
    ``(x - tau_s)^T W (x - tau_s)``, and the policy input gives it exactly (command dims read from the state)."""
    feat = PolicyFeatures(spec)
    E, e = cost_residual_map(feat)
    assert E.shape == (np.linalg.matrix_rank(spec.cost_weight), feat.dim)
    g = torch.Generator().manual_seed(4)
    x = torch.randn(7, 4, generator=g, dtype=DT)
    tau_s = torch.tensor(spec.target_state(0.8 * torch.randn(7, 2, generator=g, dtype=DT).numpy()))
    r = feat(x, tau_s) @ torch.tensor(E).T + torch.tensor(e)
    d = tau_s - x
    torch.testing.assert_close(r.square().sum(-1), torch.einsum("bi,ij,bj->b", d, torch.tensor(spec.cost_weight), d),
                               rtol=1e-12, atol=1e-14)
    pol = feedback(spec=spec, scale=1.0)
    torch.testing.assert_close(pol.pre_squash(feat(x, tau_s)), r @ pol.K.detach().T, rtol=1e-12, atol=1e-14)


def test_feedback_policy_rests_exactly_at_every_target():
    """The incremental feedback policy holds still wherever the cost is zero, for any ``K``: at ``p = tau`` with
    the commands where the cost wants them, inside the training range and far past it, and moves elsewhere."""
    policy = feedback(scale=2.0, increment=0.5, spec=LEVEL_SPEC)
    g = torch.Generator().manual_seed(5)
    c = [0.4 + 0.1, 0.6 - 0.3]  # LEVEL (c - offset) = 0
    with torch.no_grad():
        for tau in ([0.1, 0.2], [-0.9, 0.7], [5.0, -7.0]):
            state = torch.tensor([[*tau, *c]], dtype=DT)
            goal = torch.tensor(LEVEL_SPEC.target_state(np.array(tau)))[None]
            torch.testing.assert_close(policy.act(state, goal), state[:, 2:], rtol=0, atol=1e-15)
            moved = state + 0.05 * torch.randn(1, 4, generator=g, dtype=DT)
            assert (policy.act(moved, goal) - moved[:, 2:]).abs().max() > 1e-3


def test_feedback_policy_moments_are_its_affine_map():
    """The pre-squash moments are those of ``A = K E``, ``b = K e`` applied to the input (exact: it is linear),
    checked against Monte Carlo of the same map (mean to 0.01 sd, covariance and input cross-covariance to 2 %)."""
    from spmt_rl.moments import affine_moments

    policy = feedback(scale=1.0, spec=LEVEL_SPEC)
    g = torch.Generator().manual_seed(6)
    P = policy.input_dim
    m = torch.randn(P, generator=g, dtype=DT)
    Lc = 0.3 * torch.randn(P, P, generator=g, dtype=DT)
    S = Lc @ Lc.T + 0.01 * torch.eye(P, dtype=DT)
    with torch.no_grad():
        M, V, C = policy.pre_squash_moments(m, S)
        A, b = policy.K @ policy.residual_map, policy.K @ policy.residual_offset
        Ma, Va, Ca = affine_moments(m, S, A, b, solved_cross=True)
        p = m + torch.randn(200000, P, generator=g, dtype=DT) @ torch.linalg.cholesky(S).T
        v = policy.pre_squash(p)
    torch.testing.assert_close((M, V, C), (Ma, Va, Ca), rtol=1e-12, atol=1e-14)
    sd = v.std(0)
    assert ((M - v.mean(0)).abs() / sd).max() < 0.01
    torch.testing.assert_close(V, torch.cov(v.T), rtol=0.02, atol=0.02 * sd.max() ** 2)
    cross = torch.cov(torch.cat([p, v], -1).T)[:P, P:]  # cov[p, v] = S (S^{-1} C)
    torch.testing.assert_close(S @ C, cross, rtol=0.02, atol=0.02 * (S.diagonal().max() * sd.max() ** 2).sqrt())


def test_feedback_policy_rejects_angles_and_a_zero_cost():
    from spmt_rl.agents.policies import check_feedback

    with pytest.raises(ValueError, match="without angles"):
        check_feedback(toy_spec(angle_names=("p1",), cost_weight=np.eye(6)))
    with pytest.raises(ValueError, match="cost_weight is zero"):
        FeedbackPolicy(PolicyFeatures(toy_spec(cost_weight=np.zeros((4, 4)))))


@pytest.mark.parametrize("bad", [0.0, -1.0, float("inf"), float("nan"), True, "1"])
def test_incremental_policy_rejects_a_bad_increment(bad):
    with pytest.raises(ValueError, match="increment"):
        affine(increment=bad)


def test_incremental_policy_needs_the_command_in_the_state():
    spec = toy_spec(command_names=())
    with pytest.raises(ValueError, match="command_names"):
        AffinePolicy(PolicyFeatures(spec), increment=0.5)


@pytest.mark.parametrize("make", [rbf, lambda: rbf(increment=0.4), lambda: feedback(increment=0.4)],
                         ids=["absolute", "increment", "feedback-increment"])
def test_propagation_batched_equals_looped(toy_gp, make):
    prop = Propagator(SPEC, make(), toy_gp.factors(), XI, 5)
    taus = [[0.3, -0.2], [-0.4, 0.1], [0.0, 0.6]]
    with torch.no_grad():
        batched = prop(SPEC.start_mean, SPEC.start_cov, targets(*taus))
        for b, tau in enumerate(taus):
            single = prop(SPEC.start_mean, SPEC.start_cov, targets(tau))
            torch.testing.assert_close(single.means[0], batched.means[b], rtol=1e-6, atol=1e-9)
            torch.testing.assert_close(single.covs[0], batched.covs[b], rtol=1e-6, atol=1e-9)
            torch.testing.assert_close(single.cost_means[0], batched.cost_means[b], rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("make", [lambda: affine(scale=0.5), lambda: affine(scale=0.5, increment=0.4),
                                  lambda: feedback(increment=0.4)], ids=["absolute", "increment", "feedback-increment"])
def test_objective_gradcheck(toy_gp, make):
    """``torch.autograd.gradcheck`` of the summed expected cost in the affine and feedback policies' parameters
    (the GP's noise raised 1000x, condition number about 1e4, so that the rounding in ``J`` is small against the
    finite differences' steps; measured: autograd and central differences agree to 6e-8)."""
    from spmt_rl.moments import gp_factors

    gp = toy_gp
    factors = gp_factors(gp.train_inputs, gp.train_targets, gp.lengthscales, gp.signal_var, 1000 * gp.noise_var)
    policy = make()
    prop = Propagator(SPEC, policy, factors, XI, 4)
    xi = targets([0.3, -0.2], [-0.4, 0.1])

    class Objective(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.policy = policy

        def forward(self):
            return prop(SPEC.start_mean, SPEC.start_cov, xi).cost_means.sum(-1).mean()

    obj = Objective()

    names = [n for n, _ in policy.named_parameters()]

    def J(*values):
        return torch.func.functional_call(obj, {f"policy.{n}": v for n, v in zip(names, values, strict=True)}, ())

    start = tuple(p.detach().clone().requires_grad_() for p in policy.parameters())
    assert torch.autograd.gradcheck(J, start, eps=1e-4, atol=1e-6, rtol=1e-5)


def _reference_step(prop: Propagator, m, S, xi):
    """One step from the public contract functions and a general join: the joint of ``[x, tau - x, v, u,
    delta]``, then ``x' = [x_m + delta, u]`` as the marginal of that linear map. For an incremental policy
    the squash gives the step ``y`` and ``u = c + y`` is joined as a linear map of ``[c, y]``."""
    from spmt_rl.moments import cross_cov, gp_moments_from_factors, join, marginal, sin_moments, state_target_joint

    D, F = 4, 2
    z, Z, _ = state_target_joint(m, S, xi, prop.target_cov, solved_cross=True)
    pidx = [0, 1, 2, 3, 4, 5]  # x, then tau - x of the modelled dims
    Mv, Vv, Jv = prop.policy.pre_squash_moments(*marginal(z, Z, pidx))
    z, Z = join(z, Z, Mv, Vv, Jv, pidx)
    vidx = [2 * D, 2 * D + 1]
    Mu, Vu, Ju = sin_moments(*marginal(z, Z, vidx), list(range(F)), prop.policy.output_scale, solved_cross=True)
    z, Z = join(z, Z, Mu, Vu, Ju, vidx)
    uidx = [2 * D + F, 2 * D + F + 1]
    if prop.policy.increment is not None:  # u = c + y, with c = x[2:4] and y = z[uidx]
        cy = [2, 3, *uidx]
        Lu = torch.tensor([[1.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 1.0]], dtype=DT)
        mc, Sc = marginal(z, Z, cy)
        C = Z[..., :, cy] @ Lu.T  # cov[z, u]
        z = torch.cat([z, mc @ Lu.T], -1)
        Z = torch.cat([torch.cat([Z, C], -1), torch.cat([C.mT, Lu @ Sc @ Lu.T], -1)], -2)
        uidx = [2 * D + 2 * F, 2 * D + 2 * F + 1]
    gidx = [0, 1, 2, 3, *uidx]
    Md, Vd, Jd = gp_moments_from_factors(*marginal(z, Z, gidx), *prop.factors, solved_cross=True)
    C = cross_cov(Z, Jd, gidx)  # cov[z, delta]
    z, Z = torch.cat([z, Md], -1), torch.cat([torch.cat([Z, C], -1), torch.cat([C.mT, Vd], -1)], -2)
    n = z.shape[-1]
    L = torch.zeros(D, n, dtype=DT)
    L[0, 0] = L[1, 1] = L[0, n - 2] = L[1, n - 1] = 1.0  # p' = p + delta
    L[2, uidx[0]] = L[3, uidx[1]] = 1.0  # c' = u
    return z @ L.T, L @ Z @ L.T


@pytest.mark.parametrize("make", [affine, rbf, lambda: affine(increment=0.4), lambda: rbf(increment=0.4),
                                  lambda: feedback(increment=0.4)],
                         ids=["affine", "rbf", "affine-increment", "rbf-increment", "feedback-increment"])
def test_fast_step_equals_composition_of_public_transforms(toy_gp, make):
    policy = make()
    prop = Propagator(SPEC, policy, toy_gp.factors(), XI, 2)
    xi = targets([0.3, -0.2], [-0.4, 0.1])
    m0 = torch.tensor(SPEC.start_mean).expand(2, 4)
    S0 = torch.tensor(SPEC.start_cov).expand(2, 4, 4)
    m_f, S_f = prop.step(m0, S0, xi)
    m_r, S_r = _reference_step(prop, m0, S0, xi)
    torch.testing.assert_close(m_f, m_r, rtol=1e-10, atol=1e-13)
    torch.testing.assert_close(S_f, S_r, rtol=1e-10, atol=1e-13)
    params = list(policy.parameters())
    lf, lr = m_f.square().sum() + S_f.sum(), m_r.square().sum() + S_r.sum()
    for gf, gr in zip(torch.autograd.grad(lf, params), torch.autograd.grad(lr, params), strict=True):
        torch.testing.assert_close(gf, gr, rtol=1e-9, atol=1e-13)
