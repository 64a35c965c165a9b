"""The GP dynamics model: fit quality, hyperparameter recovery, factors, sparse model, robustness."""

import math
import warnings

import numpy as np
import pytest
import torch
from helpers import DT, SPEC, cartpole_transitions
from linear_operator.utils.errors import NotPSDError

from spmt_rl.data import gp_input_names, transition_dataset
from spmt_rl.gp import GPModel, robust_cholesky
from spmt_rl.moments import gp_moments_from_factors
from spmt_rl.moments.gp import _se_kernel


def smooth_fn(X):
    return torch.stack([torch.sin(2 * X[:, 0]) + 0.3 * X[:, 1] ** 2, torch.cos(X[:, 0] * X[:, 1])], -1)


def smooth_data(n, seed, noise=0.01):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, 2, generator=g, dtype=DT) * 4 - 2
    return X, smooth_fn(X) + noise * torch.randn(n, 2, generator=g, dtype=DT)


@pytest.fixture(scope="module")
def smooth_model():
    X, Y = smooth_data(150, 0)
    model = GPModel(2, 2)
    result = model.fit(X, Y)
    return model, result


def test_learns_a_smooth_function(smooth_model):
    model, result = smooth_model
    assert not result.sparse and result.iterations > 0 and math.isfinite(result.nll)
    Xt, _ = smooth_data(400, 1)
    mean, var = model.predict(Xt)
    rmse = ((mean - smooth_fn(Xt)) ** 2).mean(0).sqrt()
    assert (rmse < 0.03).all(), rmse  # noise std is 0.01; the functions vary by O(1)
    assert (var > 0).all()


def test_recovers_known_hyperparameters():
    """Data drawn from a GP prior with known lengthscales (0.5, 2), signal variance 1, noise 0.01."""
    g = torch.Generator().manual_seed(3)
    n, ell, noise = 300, torch.tensor([0.5, 2.0], dtype=DT), 0.01
    X = torch.rand(n, 2, generator=g, dtype=DT) * 6 - 3
    d2 = (((X[:, None] - X[None]) / ell) ** 2).sum(-1)
    K = torch.exp(-0.5 * d2) + noise * torch.eye(n, dtype=DT)
    Y = torch.linalg.cholesky(K) @ torch.randn(n, 1, generator=g, dtype=DT)
    model = GPModel(2, 1)
    model.fit(X, Y, max_iter=200)
    ratio = model.lengthscales[0] / ell
    assert ((ratio > 1 / 1.5) & (ratio < 1.5)).all(), model.lengthscales  # within a factor 1.5
    assert 1 / 2 < model.noise_var.item() / noise < 2  # within a factor 2
    assert 1 / 3 < model.signal_var.item() < 3  # one function draw: its variance is poorly identified


def test_factors_at_zero_input_covariance_reproduce_gpytorch(smooth_model):
    model, _ = smooth_model
    Xt, _ = smooth_data(50, 2)
    F = model.factors()
    M, V, _ = gp_moments_from_factors(Xt, torch.zeros(50, 2, 2, dtype=DT), *F)
    mean, var = model.gpytorch_posterior(Xt)
    sf2 = model.signal_var
    np.testing.assert_allclose(M, mean, rtol=0, atol=1e-8)
    # relative to the signal variance: var = s^2 - k^T W k cancels, with error ~ cond(K) * eps * s^2
    np.testing.assert_allclose(V.diagonal(dim1=-2, dim2=-1) / sf2, var / sf2, rtol=0, atol=1e-7)
    pm, pv = model.predict(Xt)
    np.testing.assert_allclose(pm, mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(pv / sf2, var / sf2, rtol=0, atol=1e-7)


def test_factors_reproduce_gpytorch_to_1e8_on_a_well_conditioned_model():
    X, Y = smooth_data(60, 4, noise=0.1)
    model = GPModel(2, 2)
    model.set_data(X, Y)  # initial hyperparameters: noise = var(y) / 100
    Xt, _ = smooth_data(30, 5)
    M, V, _ = gp_moments_from_factors(Xt, torch.zeros(30, 2, 2, dtype=DT), *model.factors())
    mean, var = model.gpytorch_posterior(Xt)
    np.testing.assert_allclose(M, mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(V.diagonal(dim1=-2, dim2=-1), var, rtol=0, atol=1e-8)


def test_factors_are_cached_and_invalidated(smooth_model):
    model, _ = smooth_model
    F1 = model.factors()
    assert model.factors() is F1
    clone = GPModel(2, 2)
    clone.load_state_dict(model.state_dict())
    F2 = clone.factors()
    assert F2 is not F1
    Xt, _ = smooth_data(20, 6)
    torch.testing.assert_close(clone.predict(Xt), model.predict(Xt), rtol=0, atol=1e-12)
    X, Y = smooth_data(40, 7)
    clone.set_data(X, Y)
    assert clone.factors() is not F2 and clone.factors().support.shape == (40, 2)


def test_warm_start_keeps_hyperparameters(smooth_model):
    model, _ = smooth_model
    clone = GPModel(2, 2)
    clone.load_state_dict(model.state_dict())
    X, Y = smooth_data(170, 8)
    clone.set_data(X, Y)
    torch.testing.assert_close(clone.lengthscales, model.lengthscales)
    result = clone.fit()
    assert result.iterations < 60  # starts near the optimum


def test_sparse_model_matches_full_and_uses_m_support_points():
    X, Y = smooth_data(400, 9)
    full = GPModel(2, 2, sparse_threshold=1000)
    full.fit(X, Y)
    sparse = GPModel(2, 2, sparse_threshold=300, num_inducing=80)
    result = sparse.fit(X, Y)
    assert result.sparse and sparse.is_sparse
    F = sparse.factors()
    assert F.support.shape == (80, 2) and F.beta.shape == (2, 80) and F.inv_kernel.shape == (2, 80, 80)
    Xt, _ = smooth_data(300, 10)
    mf, vf = full.predict(Xt)
    ms, vs = sparse.predict(Xt)
    # documented bound: sparse means within 0.02 of the full GP's, variances within 1e-3, on O(1) functions
    assert (ms - mf).abs().max() < 0.02
    assert (vs - vf).abs().max() < 1e-3
    truth = smooth_fn(Xt)
    assert (((ms - truth) ** 2).mean(0).sqrt() < 0.03).all()


def test_sparse_factors_match_gpytorch_dtc_mean():
    import gpytorch

    X, Y = smooth_data(200, 11, noise=0.1)
    sparse = GPModel(2, 2, sparse_threshold=100, num_inducing=30)
    sparse.set_data(X, Y)
    Xt, _ = smooth_data(40, 12)
    with gpytorch.settings.sgpr_diagonal_correction(False):
        mean, _ = sparse.gpytorch_posterior(Xt)
    pm, _ = sparse.predict(Xt)
    np.testing.assert_allclose(pm, mean, rtol=0, atol=1e-8)


def test_cartpole_one_step_predictions_are_accurate_and_calibrated():
    spec = SPEC
    assert gp_input_names(spec) == ("x", "x_dot", "theta_dot", "sin(theta)", "cos(theta)", "force")
    X, Y = transition_dataset(*cartpole_transitions(7, 0), spec)  # 280 transitions: full GP
    Xt, Yt = transition_dataset(*cartpole_transitions(3, 1), spec)
    model = GPModel(6, 4)
    model.fit(X, Y)
    mean, var = model.predict(Xt)
    err = Yt - mean
    # documented bound: one-step RMSE below 15% of each difference's spread (observation noise 0.01)
    assert ((err**2).mean(0).sqrt() < 0.15 * Yt.std(0)).all(), (err**2).mean(0).sqrt() / Yt.std(0)
    z = err / (var + model.noise_var).sqrt()
    zvar = z.var(0)
    assert ((zvar > 0.5) & (zvar < 2.0)).all(), zvar


# ----------------------------------------------------------------------------- robustness
def test_nan_rows_are_named():
    X, Y = smooth_data(20, 0)
    X[3, 1] = float("nan")
    Y[7, 0] = float("inf")
    with pytest.raises(ValueError, match=r"inputs contain NaN/inf in rows \[3\]"):
        GPModel(2, 2).set_data(X, Y)
    X[3, 1] = 0.0
    with pytest.raises(ValueError, match=r"targets contain NaN/inf in rows \[7\]"):
        GPModel(2, 2).fit(X, Y)


@pytest.mark.parametrize(
    "X, Y, match",
    [
        (torch.zeros(10, 3), torch.zeros(10, 2), r"inputs \(N, 2\)"),
        (torch.zeros(10, 2), torch.zeros(9, 2), "targets"),
        (torch.zeros(1, 2), torch.zeros(1, 2), "at least 2"),
    ],
)
def test_bad_shapes_raise(X, Y, match):
    with pytest.raises(ValueError, match=match):
        GPModel(2, 2).set_data(X, Y)


def test_no_data_raises():
    with pytest.raises(RuntimeError, match="no data"):
        GPModel(2, 2).factors()


def test_duplicate_inputs_work():
    X, Y = smooth_data(60, 13)
    X2, Y2 = torch.cat([X, X, X]), torch.cat([Y, Y, Y])
    model = GPModel(2, 2)
    model.fit(X2, Y2)
    mean, var = model.predict(X[:5])
    assert torch.isfinite(mean).all() and torch.isfinite(var).all()
    assert (mean - Y[:5]).abs().max() < 0.05


def test_robust_cholesky_jitters_with_a_warning_and_raises_when_hopeless():
    v = torch.randn(5, 1, dtype=DT)
    singular = v @ v.T  # rank one
    with pytest.warns(RuntimeWarning, match="jitter"):
        L = robust_cholesky(singular)
    assert torch.isfinite(L).all()
    with pytest.raises(NotPSDError):
        robust_cholesky(-torch.eye(3, dtype=DT))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        robust_cholesky(torch.eye(3, dtype=DT))  # no warning when not needed


def test_fit_survives_a_nan_kernel_matrix(monkeypatch):
    """A line-search step to extreme hyperparameters can make GPyTorch's Cholesky see NaN."""
    from linear_operator.utils.errors import NanError

    X, Y = smooth_data(40, 14)
    model = GPModel(2, 2)
    model.set_data(X, Y)
    calls = {"n": 0}
    original = GPModel._nll

    def flaky(self):
        calls["n"] += 1
        if calls["n"] == 3:
            raise NanError("cholesky_cpu: NaN")
        return original(self)

    monkeypatch.setattr(GPModel, "_nll", flaky)
    with pytest.warns(RuntimeWarning, match="Cholesky failed"):
        result = model.fit()
    assert math.isfinite(result.nll) and torch.isfinite(model.lengthscales).all()


def _sparse_model(jitter=0.0):
    X, Y = smooth_data(200, 11, noise=0.1)
    model = GPModel(2, 2, sparse_threshold=100, num_inducing=30, inducing_jitter=jitter)
    model.set_data(X, Y)
    return model, X, Y


def test_inducing_jitter_gives_the_sgpr_factors_of_the_jittered_inducing_matrix():
    model, X, Y = _sparse_model()
    F0 = model.factors()
    model.inducing_jitter = 1e-3
    F = model.factors()
    assert F is not F0  # setting the jitter drops the cache
    # the textbook (unstable) SGPR formulas, fine at this size and conditioning
    Z, ell, sf2, sn2 = F.support, model.lengthscales, model.signal_var, model.noise_var
    eye = torch.eye(30, dtype=DT)
    Kmm = _se_kernel(Z, Z, ell, sf2)
    Kmm = Kmm + 1e-3 * Kmm.diagonal(dim1=-2, dim2=-1).mean(-1)[:, None, None] * eye
    Kmn = _se_kernel(Z, X, ell, sf2)
    Sigma = torch.linalg.inv(Kmm + Kmn @ Kmn.transpose(-1, -2) / sn2[:, None, None])
    beta = (Sigma @ Kmn @ Y.T.unsqueeze(-1)).squeeze(-1) / sn2[:, None]
    W = torch.linalg.inv(Kmm) - Sigma
    # the textbook forms lose cond(K_mm + K_mn K_nm / n^2) * eps, about 1e-7 relative here
    torch.testing.assert_close(F.beta, beta, rtol=1e-5, atol=1e-6 * beta.abs().max().item())
    torch.testing.assert_close(F.inv_kernel, W, rtol=1e-5, atol=1e-6 * W.abs().max().item())
    assert not torch.allclose(F.inv_kernel, F0.inv_kernel, rtol=1e-3, atol=0)  # the jitter is really used
    # back to 0: the very factors of a model that never had a jitter
    model.inducing_jitter = 0
    plain, _, _ = _sparse_model()
    for a, b in zip(model.factors(), plain.factors(), strict=True):
        assert torch.equal(a, b)


def test_inducing_jitter_is_saved_and_old_states_load_without_it():
    model, _, _ = _sparse_model(jitter=1e-6)
    state = model.state_dict()
    clone = GPModel(2, 2, sparse_threshold=100, num_inducing=30)
    clone.load_state_dict(state)
    assert clone.inducing_jitter == 1e-6
    for a, b in zip(model.factors(), clone.factors(), strict=True):
        assert torch.equal(a, b)
    del state["inducing_jitter"]  # a state saved before the jitter existed
    clone.load_state_dict(state)
    assert clone.inducing_jitter == 0.0


@pytest.mark.parametrize("bad, exc", [(-1e-8, ValueError), (1.0, ValueError), (float("nan"), ValueError),
                                      (float("inf"), ValueError), (True, TypeError), ("1e-8", TypeError),
                                      (None, TypeError)])
def test_inducing_jitter_rejects_bad_values(bad, exc):
    with pytest.raises(exc, match=r"inducing_jitter must be a number in \[0, 1\)"):
        GPModel(2, 2, inducing_jitter=bad)
    model = GPModel(2, 2)
    with pytest.raises(exc, match="inducing_jitter"):
        model.inducing_jitter = bad
    assert model.inducing_jitter == 0.0
    model.inducing_jitter = np.float32(1e-6)  # numpy numbers are numbers
    assert model.inducing_jitter == pytest.approx(1e-6) and isinstance(model.inducing_jitter, float)
