"""The analytic multi-target trajectory prediction: against Monte Carlo, batched against looped, its
objective gradient against finite differences, and its fast step against the public transforms."""

import numpy as np
import pytest
import torch
from helpers import DT, SPEC, XI, rbf_policy, targets_state

from spmt_rl.agents.policies import AffinePolicy, PolicyFeatures
from spmt_rl.agents.propagation import Propagator
from spmt_rl.data import gp_inputs


def monte_carlo(policy, gp, taus, horizon, n=20000, seed=1, start_cov=SPEC.start_cov):
    """Particles through the same policy and GP: each step draws delta ~ N(mean(x, u), var(x, u)) and a target.

    Independent draws per step and particle are the assumption moment matching makes too (the GP's
    uncertainty enters every step as fresh variance); the two then differ only by the Gaussian
    approximation of the state distribution.
    """
    g = torch.Generator().manual_seed(seed)
    xi = targets_state(taus)
    means, sds = [], []
    for b in range(len(taus)):
        chol = torch.linalg.cholesky(torch.tensor(start_cov))
        x = torch.tensor(SPEC.start_mean) + torch.randn(n, 4, generator=g, dtype=DT) @ chol.T
        m, s = [], []
        for _ in range(horizon):
            # Eq. 11 treats the target as independent of the state at every step: a fresh draw per step
            tau = xi[b] + torch.randn(n, 4, generator=g, dtype=DT) @ XI.sqrt()
            with torch.no_grad():
                u = policy.act(x, tau)
            mu, var = gp.predict(gp_inputs(x.numpy(), u.numpy(), SPEC))
            x = x + mu + var.sqrt() * torch.randn(n, 4, generator=g, dtype=DT)
            m.append(x.mean(0))
            s.append(x.std(0))
        means.append(torch.stack(m))
        sds.append(torch.stack(s))
    return torch.stack(means), torch.stack(sds)


@pytest.mark.parametrize("kind, seed", [("affine", 1), ("affine", 2), ("rbf", 0)])
def test_propagation_matches_monte_carlo(cartpole_gp, kind, seed):
    """Documented tolerance: while every state sd stays below 0.7 (asserted: the regime tested),
    |mean difference| < 0.05 MC sd and sd within 10 % over 8 steps.

    Moment matching is exact per transform but replaces the state distribution by a Gaussian at every
    step; once that distribution is wide against the GP's lengthscales (velocity sd of order 1 or more,
    through a GP fitted to 120 random transitions) the two drift apart (0.1-0.9 sd after 8 steps in
    a scan of gains and seeds), a known property of PILCO's approximation rather than of this code.
    """
    g = torch.Generator().manual_seed(seed)
    if kind == "affine":
        policy = AffinePolicy(PolicyFeatures(SPEC), init_scale=0.1, generator=g)
    else:
        policy = rbf_policy(seed=seed, lengthscale_scale=3.0)
        with torch.no_grad():  # a gentle RBF controller: pseudo-targets of order 0.01
            policy.targets.mul_(0.1)
    taus, H, start_cov = [-0.5, 0.5], 8, 0.03**2 * np.eye(4)
    prop = Propagator(SPEC, policy, cartpole_gp.factors(), XI, H)
    with torch.no_grad():
        traj = prop(SPEC.start_mean, start_cov, targets_state(taus))
    mc_mean, mc_sd = monte_carlo(policy, cartpole_gp, taus, H, start_cov=start_cov)
    assert mc_sd.max() < 0.7
    mm_mean = traj.means[:, 1:]
    mm_sd = traj.covs[:, 1:].diagonal(dim1=-2, dim2=-1).sqrt()
    assert ((mm_mean - mc_mean).abs() / mc_sd).max() < 0.05
    ratio = mm_sd / mc_sd
    assert ratio.min() > 0.9 and ratio.max() < 1.1, ratio
    assert traj.cost_means.shape == (2, H) and ((traj.cost_means >= 0) & (traj.cost_means <= 1)).all()


def test_propagation_batched_equals_looped(cartpole_gp):
    """Targets as a batch dimension give the per-target results.

    Not bit-identical: the kernel blocks its GEMMs by batch size, and the model-uncertainty term
    ``s^2 - tr(W Q)`` with ``W = (K + n^2 I)^{-1}`` cancels terms of size up to ``s^4 ||W||`` (6.8e6 for
    this fixture's first output: ``s^2`` = 40.6, ``||W||`` = 4.1e3) down to variances near the noise level
    (2e-4). That amplifies a rounding-order difference of one ulp (1.1e-16) by ~3e10, to ~4e-6: absolute
    differences of up to ~2e-6 are seen in the state covariances after 5 steps (tolerance 1e-5 absolute,
    1e-4 relative); a real error would be of order one.
    """
    policy = rbf_policy()
    prop = Propagator(SPEC, policy, cartpole_gp.factors(), XI, 5)
    taus = [-1.0, 0.0, 0.7]
    with torch.no_grad():
        batched = prop(SPEC.start_mean, SPEC.start_cov, targets_state(taus))
        for b, tau in enumerate(taus):
            single = prop(SPEC.start_mean, SPEC.start_cov, targets_state([tau]))
            torch.testing.assert_close(single.means[0], batched.means[b], rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(single.covs[0], batched.covs[b], rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(single.cost_means[0], batched.cost_means[b], rtol=1e-4, atol=1e-5)


def test_objective_gradient_matches_finite_differences(cartpole_gp):
    """dJ/dtheta by autograd against central differences, for every policy parameter tensor.

    Rounding noise in J must be small against ``h * |dJ|`` for central differences to mean anything.
    The fitted GP's ``W = (K + n^2 I)^{-1}`` has condition number ~1e7, which puts ~1e-7 relative
    noise into J; here the GP's noise variances are raised 100x (condition ~1e5) so that h = 1e-3
    gives differences accurate to ~1e-4. A cost width of 2 m makes the cost sensitive where the
    pendulum hangs. (Autograd through the custom kernel is also checked against plain autograd and by
    gradcheck in the moments tests.)
    """
    from spmt_rl.envs.cartpole import cartpole_spec
    from spmt_rl.moments import gp_factors

    spec = cartpole_spec(cost_width=2.0)
    gp = cartpole_gp
    factors = gp_factors(gp.train_inputs, gp.train_targets, gp.lengthscales, gp.signal_var, 100 * gp.noise_var)
    policy = rbf_policy(num_basis=5)
    with torch.no_grad():
        policy.targets.mul_(10.0)
    prop = Propagator(spec, policy, factors, XI, 6)
    xi = targets_state([-0.5, 0.5])

    def J():
        return prop(spec.start_mean, spec.start_cov, xi).cost_means.sum(-1).mean()

    policy.zero_grad()
    J().backward()
    rng = np.random.default_rng(0)
    for p in policy.parameters():
        for _ in range(3):
            idx = tuple(int(rng.integers(s)) for s in p.shape)
            h = 1e-3
            with torch.no_grad():
                p[idx] += h
                jp = J().item()
                p[idx] -= 2 * h
                jm = J().item()
                p[idx] += h
            fd = (jp - jm) / (2 * h)
            assert p.grad[idx].item() == pytest.approx(fd, rel=2e-3, abs=1e-5)


def _reference_step(prop: Propagator, m, S, xi):
    """One step as the plain composition of the public contract functions (checked, general joins)."""
    from spmt_rl.moments import (
        cross_cov,
        gp_moments_from_factors,
        join,
        marginal,
        sat_moments,
        sin_moments,
        state_target_joint,
        trig_moments,
    )

    squash = sat_moments if prop.policy.squash == "sat" else sin_moments
    spec, D, F, A = prop.spec, prop.spec.state_dim, prop.spec.action_dim, len(prop.spec.angle_dims)
    ang, plain = list(spec.angle_dims), list(spec.non_angle_dims)
    trig_x = [2 * D + j for j in range(2 * A)]
    trig_d = [2 * D + 2 * A + j for j in range(2 * A)]
    z, Z, _ = state_target_joint(m, S, xi, prop.target_cov, solved_cross=True)
    Mt, Vt, Jt = trig_moments(z, Z, ang + [D + a for a in ang], solved_cross=True)
    z, Z = join(z, Z, Mt, Vt, Jt)
    pidx = plain + trig_x + [D + i for i in plain] + trig_d
    Mv, Vv, Jv = prop.policy.pre_squash_moments(*marginal(z, Z, pidx))
    z, Z = join(z, Z, Mv, Vv, Jv, pidx)
    vidx = list(range(2 * D + 4 * A, 2 * D + 4 * A + F))
    Mu, Vu, Ju = squash(*marginal(z, Z, vidx), list(range(F)), prop.policy.u_max, solved_cross=True)
    z, Z = join(z, Z, Mu, Vu, Ju, vidx)
    gidx = plain + trig_x + [i + F for i in vidx]
    f = prop.factors
    Md, Vd, Jd = gp_moments_from_factors(*marginal(z, Z, gidx), *f, solved_cross=True)
    C = cross_cov(Z, Jd, gidx)[..., :D, :]
    S1 = S + Vd + C + C.mT
    return m + Md, 0.5 * (S1 + S1.mT)


@pytest.mark.parametrize("kind, squash", [("affine", "sin"), ("rbf", "sin"), ("affine", "sat"), ("rbf", "sat")])
def test_fast_step_equals_composition_of_public_transforms(cartpole_gp, kind, squash):
    """The propagator's hand-joined step (unchecked kernels, direct cross-covariances, one trig per step
    shared with the cost) gives what the general contract functions give, values and gradients."""
    from spmt_rl.moments import join, saturating_cost, trig_moments

    g = torch.Generator().manual_seed(3)
    policy = AffinePolicy(PolicyFeatures(SPEC), init_scale=0.3, generator=g) if kind == "affine" else rbf_policy()
    policy.squash = squash
    prop = Propagator(SPEC, policy, cartpole_gp.factors(), XI, 3)
    xi = targets_state([-0.5, 0.2, 0.8])
    m0 = torch.tensor(SPEC.start_mean).expand(3, 4)
    S0 = torch.tensor(SPEC.start_cov).expand(3, 4, 4) + 0.01 * torch.eye(4, dtype=DT)
    centre = prop.cost_centre(xi)
    weight = torch.tensor(SPEC.cost_weight, dtype=DT) / SPEC.cost_width**2

    def ref_cost(m, S):
        am, aS = join(m, S, *trig_moments(m, S, list(SPEC.angle_dims), solved_cross=True))
        return saturating_cost(am, aS, centre, weight)[:2]

    m_f, S_f, ec_f, vc_f = prop.step(m0, S0, xi, centre=centre)
    m_r, S_r = _reference_step(prop, m0, S0, xi)
    ec_r, vc_r = ref_cost(m0, S0)
    for a, b in ((m_f, m_r), (S_f, S_r), (ec_f, ec_r), (vc_f, vc_r)):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)
    # gradients of a scalar of the outputs with respect to the policy parameters
    params = list(policy.parameters())
    lf = m_f.square().sum() + S_f.sum() + ec_f.sum()
    lr = m_r.square().sum() + S_r.sum() + ec_r.sum()
    for gf, gr in zip(torch.autograd.grad(lf, params), torch.autograd.grad(lr, params), strict=True):
        torch.testing.assert_close(gf, gr, rtol=1e-8, atol=1e-12)
    # the whole trajectory's costs: x_1..x_H, the last one from the separate augmentation
    traj = prop(SPEC.start_mean, SPEC.start_cov, xi)
    m, S = torch.tensor(SPEC.start_mean).expand(3, 4), torch.tensor(SPEC.start_cov).expand(3, 4, 4)
    for t in range(3):
        m, S = _reference_step(prop, m, S, xi)
        torch.testing.assert_close(traj.cost_means[:, t], ref_cost(m, S)[0], rtol=1e-9, atol=1e-12)
