"""GP moment matching: literal formulas, GPyTorch at a point input, gradients, batching, stability."""

import gpytorch
import pytest
import torch
from torch.autograd import gradcheck

from spmt_rl.moments import GPFactors, _kernel, gp_factors, gp_moments, gp_moments_from_factors
from spmt_rl.moments._kernel import ExpPairContract, contract_autograd, pair_order
from spmt_rl.moments.gp import _gp_moments_autograd

F64 = torch.float64


def _randn(g, *shape):
    return torch.randn(*shape, generator=g, dtype=F64)


def _problem(g, d, e, n, batch=(), ls_lo=0.6):
    support = _randn(g, n, d)
    beta = _randn(g, e, n)
    ls = ls_lo + torch.rand(e, d, generator=g, dtype=F64)
    sv = 0.5 + torch.rand(e, generator=g, dtype=F64)
    a = _randn(g, e, n, n)
    inv_kernel = a @ a.mT / n**2
    mean = 0.5 * _randn(g, *batch, d)
    f = 0.4 * _randn(g, *batch, d, d)
    return mean, f @ f.mT, GPFactors(support, beta, ls, sv, inv_kernel)


def _literal(m, S, f):
    """The GP moment-matching formulas written out with explicit inverses and determinants (one input, no batch)."""
    X, beta, ls, sv, W = f
    e, d = ls.shape
    eye = torch.eye(d, dtype=F64)
    nu = X - m
    M, cs = [], []
    for a in range(e):
        La = torch.diag(ls[a] ** 2)
        q = sv[a] * torch.det(S @ torch.linalg.inv(La) + eye) ** -0.5 * torch.exp(
            -0.5 * ((nu @ torch.linalg.inv(S + La)) * nu).sum(-1))
        M.append(beta[a] @ q)
        cs.append(S @ torch.linalg.inv(S + La) @ (nu.T @ (beta[a] * q)))
    M = torch.stack(M)
    V = torch.zeros(e, e, dtype=F64)
    for a in range(e):
        for b in range(e):
            iLa, iLb = torch.diag(ls[a] ** -2), torch.diag(ls[b] ** -2)
            R = S @ (iLa + iLb) + eye
            ka = sv[a] * torch.exp(-0.5 * ((nu @ iLa) * nu).sum(-1))
            kb = sv[b] * torch.exp(-0.5 * ((nu @ iLb) * nu).sum(-1))
            z = (nu @ iLa)[:, None, :] + (nu @ iLb)[None, :, :]
            Q = ka[:, None] * kb[None, :] * torch.det(R) ** -0.5 * torch.exp(
                0.5 * torch.einsum("ijd,de,ije->ij", z, torch.linalg.solve(R, S), z))
            V[a, b] = beta[a] @ Q @ beta[b] - M[a] * M[b]
            if a == b and W is not None:
                V[a, b] += sv[a] - torch.trace(W[a] @ Q)
    return M, V, torch.stack(cs, -1)


@pytest.mark.parametrize("with_w", [True, False])
def test_matches_literal_formulas(with_w):
    g = torch.Generator().manual_seed(0)
    mean, cov, f = _problem(g, 3, 3, 9, batch=(3,))
    f = f._replace(inv_kernel=f.inv_kernel if with_w else None)
    M, V, C = gp_moments_from_factors(mean, cov, *f)
    _, _, J = gp_moments_from_factors(mean, cov, *f, solved_cross=True)
    for i in range(3):
        Mr, Vr, Cr = _literal(mean[i], cov[i], f)
        torch.testing.assert_close(M[i], Mr, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(V[i], Vr, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(C[i], Cr, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(J[i], torch.linalg.solve(cov[i], C[i]), rtol=1e-8, atol=1e-10)


def test_zero_cov_equals_gpytorch_posterior():
    g = torch.Generator().manual_seed(1)
    d, e, n, t = 3, 2, 30, 7
    x = _randn(g, n, d)
    y = torch.sin(x @ _randn(g, d, e)) + 0.05 * _randn(g, n, e)
    ls = 0.5 + torch.rand(e, d, generator=g, dtype=F64)
    sv = 0.5 + torch.rand(e, generator=g, dtype=F64)
    nv = torch.tensor([1e-2, 3e-3], dtype=F64)
    xt = _randn(g, t, d)
    M, V, _ = gp_moments(xt, torch.zeros(t, d, d, dtype=F64), x, y, ls, sv, nv)

    class GP(gpytorch.models.ExactGP):
        def __init__(self, tx, ty, lik):
            super().__init__(tx, ty, lik)
            self.mean_module = gpytorch.means.ZeroMean()
            self.covar_module = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=d))

        def forward(self, z):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(z), self.covar_module(z))

    for a in range(e):
        lik = gpytorch.likelihoods.GaussianLikelihood(
            noise_constraint=gpytorch.constraints.GreaterThan(1e-6)).double()
        model = GP(x, y[:, a], lik).double()
        model.covar_module.base_kernel.lengthscale = ls[a]
        model.covar_module.outputscale = sv[a]
        lik.noise = nv[a]
        model.eval()
        settings = gpytorch.settings
        with torch.no_grad(), settings.fast_pred_var(False), settings.max_cholesky_size(10_000):
            post = model(xt)
            torch.testing.assert_close(M[:, a], post.mean, rtol=0, atol=1e-8)
            torch.testing.assert_close(V[:, a, a], post.variance, rtol=0, atol=1e-8)
    # the deterministic GP has zero output variance at a point input
    _, V0, _ = gp_moments(xt, torch.zeros(t, d, d, dtype=F64), x, y, ls, sv, nv, model_uncertainty=False)
    torch.testing.assert_close(V0, torch.zeros_like(V0), rtol=0, atol=1e-10)


def _sym_wrappers(fn, **kw):
    """Wrap ``fn(mean, cov, support, beta, ls, sv, W)`` so that cov = L L^T and W is symmetrised."""
    def wrapped(mean, chol, support, beta, ls, sv, w_raw=None):
        w = None if w_raw is None else 0.5 * (w_raw + w_raw.mT)
        return fn(mean, chol @ chol.mT, support, beta, ls, sv, w, **kw)
    return wrapped


@pytest.mark.parametrize("with_w", [True, False])
def test_gradcheck_from_factors(with_w):
    g = torch.Generator().manual_seed(2)
    mean, _, f = _problem(g, 2, 2, 4, batch=(2,))
    chol = 0.4 * _randn(g, 2, 2, 2)
    args = [mean, chol, *f[:4]] + ([f.inv_kernel] if with_w else [])
    args = [a.clone().requires_grad_() for a in args]
    assert gradcheck(_sym_wrappers(gp_moments_from_factors), args)
    # the solved cross differs from C only by the final product with S: a randomised check suffices
    assert gradcheck(_sym_wrappers(gp_moments_from_factors, solved_cross=True), args, fast_mode=True)


def test_gradcheck_gp_moments_through_factors():
    g = torch.Generator().manual_seed(3)
    d, e, n = 2, 2, 5
    args = [0.5 * _randn(g, d), 0.4 * _randn(g, d, d), _randn(g, n, d), _randn(g, n, e),
            0.7 + torch.rand(e, d, generator=g, dtype=F64), 0.5 + torch.rand(e, generator=g, dtype=F64),
            torch.tensor([0.1, 0.05], dtype=F64)]
    args = [a.requires_grad_() for a in args]

    def fn(m, chol, x, y, ls, sv, nv):
        return gp_moments(m, chol @ chol.mT, x, y, ls, sv, nv)
    assert gradcheck(fn, args)


def test_gradcheck_kernel_function():
    g = torch.Generator().manual_seed(4)
    bsz, e, n, d = 2, 2, 5, 3
    k = len(pair_order(e))
    p, r = 0.3 * _randn(g, k, bsz, n, d + 1), 0.3 * _randn(g, k, bsz, n, d + 1)
    beta_a, beta_b, w = _randn(g, k, n), _randn(g, k, n), _randn(g, e, n, n)
    args = [t.requires_grad_() for t in (p, r, beta_a, beta_b, w)]
    assert gradcheck(lambda *a: ExpPairContract.apply(*a, e, True, False), args)
    # symmetric diagonal blocks (r = p with the alpha/gamma columns swapped, beta_b = beta_a, W
    # symmetric, on the diagonal pairs): the one-GEMM path

    def symmetric(p, r, beta_a, beta_b, w):
        # r = p on the diagonal pairs: Q = exp(P P^T + alpha 1^T + 1 alpha^T) = Q^T
        r = torch.cat([p[:e], r[e:]], 0)
        beta_b = torch.cat([beta_a[:e], beta_b[e:]], 0)
        return ExpPairContract.apply(p, r, beta_a, beta_b, 0.5 * (w + w.mT), e, True, True)
    assert gradcheck(symmetric, args)
    # the autograd reference agrees
    outs = ExpPairContract.apply(*args, e, False, False)
    torch.testing.assert_close(outs, contract_autograd(*args, e))


@pytest.mark.parametrize("with_w", [True, False])
def test_custom_backward_equals_plain_autograd(with_w):
    g = torch.Generator().manual_seed(5)
    mean, cov, f = _problem(g, 4, 3, 40, batch=(2, 3))
    f = f._replace(inv_kernel=f.inv_kernel if with_w else None)
    inputs = [t.clone().requires_grad_() for t in (mean, cov, *f) if t is not None]
    grads_out = [_randn(g, 2, 3, 3), _randn(g, 2, 3, 3, 3), _randn(g, 2, 3, 4, 3)]
    results = []
    for fn in (gp_moments_from_factors, _gp_moments_autograd):
        outs = fn(*inputs) if with_w else fn(*inputs, None)
        results.append((outs, torch.autograd.grad(outs, inputs, grads_out)))
    (o1, g1), (o2, g2) = results
    for a, b in zip(o1 + g1, o2 + g2, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("pairs_per_block", [1, 2])
def test_pair_blocking_does_not_change_results(monkeypatch, pairs_per_block):
    """Large N processes one output pair at a time: force small blocks and compare with one block."""
    g = torch.Generator().manual_seed(10)
    mean, cov, f = _problem(g, 3, 3, 12, batch=(2,))
    inputs = [t.clone().requires_grad_() for t in (mean, cov, *f)]
    grads_out = [_randn(g, 2, 3), _randn(g, 2, 3, 3), _randn(g, 2, 3, 3)]
    outs = gp_moments_from_factors(*inputs)
    ref = outs + torch.autograd.grad(outs, inputs, grads_out)
    monkeypatch.setattr(_kernel, "_BLOCK_BYTES", pairs_per_block * 2 * 12 * 12 * 8)
    outs = gp_moments_from_factors(*inputs)
    for a, b in zip(outs + torch.autograd.grad(outs, inputs, grads_out), ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)
    with torch.no_grad():
        torch.testing.assert_close(gp_moments_from_factors(*inputs), ref[:3], rtol=1e-12, atol=1e-14)


def test_batched_equals_looped():
    g = torch.Generator().manual_seed(6)
    mean, cov, f = _problem(g, 3, 2, 15, batch=(2, 3))
    M, V, C = gp_moments_from_factors(mean, cov, *f)
    assert M.shape == (2, 3, 2) and V.shape == (2, 3, 2, 2) and C.shape == (2, 3, 3, 2)
    for i in range(2):
        for j in range(3):
            Mi, Vi, Ci = gp_moments_from_factors(mean[i, j], cov[i, j], *f)
            torch.testing.assert_close((M[i, j], V[i, j], C[i, j]), (Mi, Vi, Ci), rtol=1e-12, atol=1e-14)
    # a shared covariance broadcasts against batched means
    Mb, Vb, Cb = gp_moments_from_factors(mean, cov[0, 0], *f)
    torch.testing.assert_close(Mb[1, 2], gp_moments_from_factors(mean[1, 2], cov[0, 0], *f)[0])


@pytest.mark.parametrize("ls_value", [1e-2, 1.0, 1e2])
def test_zero_and_rank_deficient_cov_are_finite_with_finite_gradients(ls_value):
    g = torch.Generator().manual_seed(7)
    d, e, n = 3, 2, 12
    x = _randn(g, n, d)
    y = _randn(g, n, e)
    ls = torch.full((e, d), ls_value, dtype=F64)
    sv, nv = torch.ones(e, dtype=F64), torch.full((e,), 1e-2, dtype=F64)
    v = _randn(g, d, 1)
    for cov in (torch.zeros(d, d, dtype=F64), v @ v.T):
        args = [t.clone().requires_grad_() for t in (x[0] + 0.01, cov, x, y, ls, sv, nv)]
        M, V, C = gp_moments(*args)
        grads = torch.autograd.grad(M.sum() + V.sum() + C.sum(), args)
        assert all(bool(torch.isfinite(t).all()) for t in (M, V, C, *grads))


def test_zero_cov_is_the_point_prediction_and_continuous():
    """``cov = 0`` gives ``k^T beta`` and ``s^2 - k^T W k`` exactly; a tiny cov changes it continuously."""
    g = torch.Generator().manual_seed(8)
    for ls_value in (1e-2, 1e2):
        mean, _, f = _problem(g, 2, 2, 10, batch=(4,))
        f = f._replace(lengthscales=torch.full_like(f.lengthscales, ls_value), support=0.05 * f.support)
        mean = 0.05 * mean
        M, V, C = gp_moments_from_factors(mean, torch.zeros(4, 2, 2, dtype=F64), *f)
        diff = (mean[:, None, None, :] - f.support[None, None]) / f.lengthscales[None, :, None, :]
        k = f.signal_var[:, None] * torch.exp(-0.5 * diff.square().sum(-1))  # (4, E, N)
        torch.testing.assert_close(M, (k * f.beta).sum(-1), rtol=1e-12, atol=1e-12)
        latent = f.signal_var - torch.einsum("bai,aij,baj->ba", k, f.inv_kernel, k)
        torch.testing.assert_close(torch.diagonal(V, dim1=-2, dim2=-1), latent, rtol=1e-10, atol=1e-10)
        assert torch.equal(C, torch.zeros_like(C))
        M2, V2, _ = gp_moments_from_factors(mean, 1e-14 * ls_value**2 * torch.eye(2, dtype=F64), *f)
        torch.testing.assert_close((M2, V2), (M, V), rtol=1e-6, atol=1e-8)


def test_gp_factors_match_direct_solve():
    g = torch.Generator().manual_seed(9)
    x, y = _randn(g, 8, 2), _randn(g, 8, 2)
    ls = torch.tensor([[0.5, 1.0], [2.0, 0.7]], dtype=F64)
    sv, nv = torch.tensor([1.0, 2.0], dtype=F64), torch.tensor([0.1, 0.01], dtype=F64)
    f = gp_factors(x, y, ls, sv, nv)
    for a in range(2):
        diff = (x[:, None] - x[None]) / ls[a]
        K = sv[a] * torch.exp(-0.5 * diff.square().sum(-1)) + nv[a] * torch.eye(8, dtype=F64)
        torch.testing.assert_close(f.beta[a], torch.linalg.solve(K, y[:, a]))
        torch.testing.assert_close(f.inv_kernel[a], torch.linalg.inv(K))
