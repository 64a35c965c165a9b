"""Monte Carlo checks of every Gaussian transform in ``spmt_rl.moments``.

Each analytic mean, covariance and cross-covariance must agree with a Monte Carlo estimate from
2e5 samples to within 4 standard errors; the standard errors come from the sample variance of the
per-sample quantity being averaged (``y``, ``(y - ybar)(y - ybar)^T``, ``(x - xbar)(y - ybar)^T``).
All randomness comes from seeded ``torch.Generator`` objects.
"""

import math

import pytest
import torch

from spmt_rl.moments import (
    affine_moments,
    cross_cov,
    gp_factors,
    gp_moments,
    gp_moments_from_factors,
    join,
    marginal,
    sat_moments,
    saturating_cost,
    sin_moments,
    state_target_joint,
    trig_moments,
)

F64 = torch.float64
N_MC = 200_000
Z = 4.0  # standard errors allowed


def _randn(g, *shape):
    return torch.randn(*shape, generator=g, dtype=F64)


def _rand(g, *shape):
    return torch.rand(*shape, generator=g, dtype=F64)


def _gaussian(g, d, rank=None, scale=0.5):
    """Mean ``(D,)``, covariance ``A A^T`` and its factor ``A: (D, rank)`` (rank-deficient if rank < D)."""
    a = scale * _randn(g, d, rank or d) / math.sqrt(rank or d)
    return _randn(g, d), a @ a.T, a


def _samples(g, mean, factor, n=N_MC):
    return mean + _randn(g, n, factor.shape[1]) @ factor.T


def _assert_close_mc(name, analytic, samples_of_estimate):
    """``analytic`` vs the mean over the leading axis of per-sample values, within Z standard errors."""
    est = samples_of_estimate.mean(0)
    se = samples_of_estimate.std(0) / math.sqrt(samples_of_estimate.shape[0])
    err = (analytic - est).abs()
    bad = err > Z * se + 1e-10
    assert not bool(bad.any()), (
        f"{name}: analytic vs MC differ by {(err / (se + 1e-300))[bad].max().item():.1f} standard errors\n"
        f"analytic={analytic}\nmc={est}\nse={se}"
    )


def assert_moments_mc(M, V, C, x, y, extra_var=None):
    """Check ``(M (E,), V (E, E), C (D, E))`` against samples ``x (n, D)`` and outputs ``y (n, E)``.

    ``extra_var (n, E)`` adds per-sample conditional variances to the diagonal of ``V`` (law of total
    variance for a random function: ``V = Cov_x[m(x)] + diag(E_x[var(x)])``).
    """
    yc = y - y.mean(0)
    xc = x - x.mean(0)
    _assert_close_mc("mean", M, y)
    prod = yc[:, :, None] * yc[:, None, :]
    if extra_var is not None:
        prod = prod + torch.diag_embed(extra_var)
    _assert_close_mc("cov", V, prod)
    _assert_close_mc("cross", C, xc[:, :, None] * yc[:, None, :])


# ---------------------------------------------------------------------------------------------- GP
def _se_kernel(x, support, ls, sv):
    """``(n, E, N)`` SE-ARD kernel values between samples and support points."""
    xs = x[None] / ls[:, None, :]  # (E, n, D)
    ss = support[None] / ls[:, None, :]  # (E, N, D)
    d2 = xs.square().sum(-1)[..., None] + ss.square().sum(-1)[:, None, :] - 2 * xs @ ss.mT
    return (sv[:, None, None] * torch.exp(-0.5 * d2.clamp_min(0))).transpose(0, 1)


def _gp_samples(x, support, beta, ls, sv, inv_kernel, chunk=20_000):
    """Posterior mean ``(n, E)`` and latent variance ``(n, E)`` (None without ``inv_kernel``) at ``x``."""
    means, variances = [], []
    for xs in x.split(chunk):
        k = _se_kernel(xs, support, ls, sv)
        means.append((k * beta).sum(-1))
        if inv_kernel is not None:
            kt = k.transpose(0, 1)  # (E, n, N)
            variances.append(sv - ((kt @ inv_kernel) * kt).sum(-1).T)
    return torch.cat(means), (torch.cat(variances) if inv_kernel is not None else None)


def _gp_problem(g, d, e, n, ls_range=(0.7, 2.0), rank=None, noise=1e-2):
    support = _randn(g, n, d)
    targets = torch.sin(support @ _randn(g, d, e)) + 0.1 * _randn(g, n, e)
    lo, hi = ls_range
    ls = lo + (hi - lo) * _rand(g, e, d)
    sv = 0.5 + _rand(g, e)
    nv = torch.full((e,), noise, dtype=F64)
    mean, cov, factor = _gaussian(g, d, rank=rank, scale=0.8)
    mean = 0.5 * mean
    return support, targets, ls, sv, nv, mean, cov, factor


@pytest.mark.parametrize("d, e, n, model_uncertainty", [
    (10, 4, 100, True), (10, 4, 100, False), (3, 2, 30, True), (1, 1, 8, True), (6, 3, 60, False),
])
def test_gp_moments_match_monte_carlo(d, e, n, model_uncertainty):
    g = torch.Generator().manual_seed(1000 * d + 10 * e + n)
    support, targets, ls, sv, nv, mean, cov, factor = _gp_problem(g, d, e, n)
    M, V, C = gp_moments(mean, cov, support, targets, ls, sv, nv, model_uncertainty=model_uncertainty)
    f = gp_factors(support, targets, ls, sv, nv)
    x = _samples(g, mean, factor)
    y, var = _gp_samples(x, support, f.beta, ls, sv, f.inv_kernel if model_uncertainty else None)
    assert_moments_mc(M, V, C, x, y, var)


def test_gp_random_sizes_match_monte_carlo():
    g = torch.Generator().manual_seed(7)
    for _ in range(3):
        d, e, n = (int(torch.randint(lo, hi + 1, (), generator=g)) for lo, hi in ((1, 10), (1, 4), (2, 100)))
        support, targets, ls, sv, nv, mean, cov, factor = _gp_problem(g, d, e, n)
        M, V, C = gp_moments(mean, cov, support, targets, ls, sv, nv)
        f = gp_factors(support, targets, ls, sv, nv)
        x = _samples(g, mean, factor, n=N_MC)
        y, var = _gp_samples(x, support, f.beta, ls, sv, f.inv_kernel)
        assert_moments_mc(M, V, C, x, y, var)


@pytest.mark.parametrize("ls_value", [1e-2, 1e2])
def test_gp_extreme_lengthscales_match_monte_carlo(ls_value):
    """Lengthscales far below / above the input spread: finite, and still the exact moments."""
    g = torch.Generator().manual_seed(int(ls_value * 1000))
    d, e, n = 2, 2, 20
    support = 0.3 * _randn(g, n, d)
    beta = _randn(g, e, n)
    a = _randn(g, n, n)
    inv_kernel = torch.stack([a @ a.T, a.T @ a]) / (n * n)
    ls = torch.full((e, d), ls_value, dtype=F64) * (1 + 0.5 * _rand(g, e, d))
    sv = torch.tensor([1.0, 0.5], dtype=F64)
    mean, cov, factor = _gaussian(g, d, scale=0.3)
    mean = 0.1 * mean
    M, V, C = gp_moments_from_factors(mean, cov, support, beta, ls, sv, inv_kernel)
    assert all(bool(torch.isfinite(t).all()) for t in (M, V, C))
    x = _samples(g, mean, factor)
    y, var = _gp_samples(x, support, beta, ls, sv, inv_kernel)
    assert_moments_mc(M, V, C, x, y, var)


def test_gp_rank_deficient_input_matches_monte_carlo_and_expected_jacobian():
    """Rank-1 input covariance: moments by MC, and ``solved_cross`` is the expected Jacobian E[dm/dx]."""
    g = torch.Generator().manual_seed(11)
    d, e, n = 4, 3, 40
    support, targets, ls, sv, nv, mean, cov, factor = _gp_problem(g, d, e, n, rank=1)
    f = gp_factors(support, targets, ls, sv, nv)
    M, V, C = gp_moments_from_factors(mean, cov, *f)
    _, _, J = gp_moments_from_factors(mean, cov, *f, solved_cross=True)
    x = _samples(g, mean, factor)
    y, var = _gp_samples(x, support, f.beta, ls, sv, f.inv_kernel)
    assert_moments_mc(M, V, C, x, y, var)
    # d m_a / dx = sum_i beta_ai k_a(x, X_i) (X_i - x) / l_a^2
    k = _se_kernel(x[:20_000], support, ls, sv)  # (n, E, N)
    diff = (support[None, None] - x[:20_000, None, None]) / ls[None, :, None].square()  # (n, E, N, D)
    jac = torch.einsum("nai,ai,naid->nda", k, f.beta, diff)
    _assert_close_mc("expected Jacobian", J, jac)


# ------------------------------------------------------------------------------- cheap transforms
SQUASHES = {  # name -> (transform, the function it takes moments of)
    "sin": (sin_moments, torch.sin),
    "sat": (sat_moments, lambda a: (9 * torch.sin(a) + torch.sin(3 * a)) / 8),
}


@pytest.mark.parametrize("name", list(SQUASHES))
@pytest.mark.parametrize("d, k, seed", [(1, 1, 0), (4, 2, 1), (10, 4, 2)])
def test_squash_moments_match_monte_carlo(name, d, k, seed):
    transform, fn = SQUASHES[name]
    g = torch.Generator().manual_seed(seed)
    mean, cov, factor = _gaussian(g, d, scale=1.2)
    idx = torch.randperm(d, generator=g)[:k]
    scale = 1 + 2 * _rand(g, k)
    M, V, C = transform(mean, cov, idx, scale)
    x = _samples(g, mean, factor)
    assert_moments_mc(M, V, C, x, scale * fn(x[:, idx]))


@pytest.mark.parametrize("d, k, seed", [(1, 1, 0), (3, 2, 1), (8, 3, 2)])
def test_trig_moments_match_monte_carlo(d, k, seed):
    g = torch.Generator().manual_seed(seed)
    mean, cov, factor = _gaussian(g, d, scale=1.2)
    idx = torch.randperm(d, generator=g)[:k]
    M, V, C = trig_moments(mean, cov, idx)
    x = _samples(g, mean, factor)
    y = torch.stack([torch.sin(x[:, idx]), torch.cos(x[:, idx])], -1).reshape(N_MC, 2 * k)
    assert_moments_mc(M, V, C, x, y)


@pytest.mark.parametrize("d, rank_w, seed", [(1, 1, 0), (3, 2, 1), (10, 3, 2), (4, 4, 3)])
def test_saturating_cost_matches_monte_carlo(d, rank_w, seed):
    g = torch.Generator().manual_seed(seed)
    mean, cov, factor = _gaussian(g, d, scale=0.8)
    target = mean + 0.5 * _randn(g, d)
    b = _randn(g, d, rank_w)
    weight = b @ b.T / 0.5**2 / d
    cost, var, cross = saturating_cost(mean, cov, target, weight)
    x = _samples(g, mean, factor)
    delta = x - target
    c = 1 - torch.exp(-0.5 * ((delta @ weight) * delta).sum(-1))
    assert_moments_mc(cost[None], var[None, None], cross[:, None], x, c[:, None])
    # the solved cross is the expected gradient E[dc/dx] = E[exp(-q/2) W (x - z)]
    _, _, jac = saturating_cost(mean, cov, target, weight, solved_cross=True)
    _assert_close_mc("expected gradient", jac, (1 - c)[:, None] * (delta @ weight))


def test_affine_moments_match_monte_carlo():
    g = torch.Generator().manual_seed(5)
    d, e = 5, 3
    mean, cov, factor = _gaussian(g, d)
    A, b = _randn(g, e, d), _randn(g, e)
    M, V, C = affine_moments(mean, cov, A, b)
    x = _samples(g, mean, factor)
    assert_moments_mc(M, V, C, x, x @ A.T + b)


@pytest.mark.parametrize("target_rank", [0, 2])
def test_state_target_joint_matches_monte_carlo(target_rank):
    g = torch.Generator().manual_seed(6 + target_rank)
    d = 3
    mean, cov, factor = _gaussian(g, d)
    xi = _randn(g, d)
    f_tau = 0.3 * _randn(g, d, target_rank)
    M, V, C = state_target_joint(mean, cov, xi, f_tau @ f_tau.T)
    x = _samples(g, mean, factor)
    tau = xi + _randn(g, N_MC, target_rank) @ f_tau.T
    assert_moments_mc(M, V, C, x, torch.cat([x, tau - x], -1))


# -------------------------------------------------------------------------------------------- join
@pytest.mark.parametrize("singular", [False, True])
def test_join_of_subset_transform_matches_monte_carlo(singular):
    """A GP reading ``z[idx]`` joined back: ``cov[z, y] = S_{z,idx} S_idx^{-1} C`` against MC.

    ``singular`` makes ``z = [x1, x2, x1 + x2, x3]`` (rank 3) with ``idx`` covering
    ``x1, x2, x1 + x2``, so ``S_idx`` is singular.
    """
    g = torch.Generator().manual_seed(12 + singular)
    d_in, e, n = 3, 2, 25
    support, targets, ls, sv, nv, _, _, _ = _gp_problem(g, d_in, e, n)
    base_mean, _, base_factor = _gaussian(g, 3)
    sum_mix = torch.tensor([[1.0, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1]], dtype=F64)
    mix = sum_mix if singular else _randn(g, 4, 3)
    zm, zf = mix @ base_mean * 0.3, mix @ base_factor
    zs = zf @ zf.T
    idx = [2, 0, 1]
    mi, si = marginal(zm, zs, idx)
    M, V, J = gp_moments(mi, si, support, targets, ls, sv, nv, model_uncertainty=False, solved_cross=True)
    jm, jc = join(zm, zs, M, V, J, idx)
    torch.testing.assert_close(jc[:4, 4:], cross_cov(zs, J, idx))
    z = _samples(g, zm, zf)
    f = gp_factors(support, targets, ls, sv, nv)
    y, _ = _gp_samples(z[:, idx], support, f.beta, ls, sv, None)
    assert_moments_mc(jm[4:], jc[4:, 4:], jc[:4, 4:], z, y)
    torch.testing.assert_close(jm[:4], zm)
    torch.testing.assert_close(jc[:4, :4], zs)
