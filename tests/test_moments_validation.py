"""Bad inputs raise ValueError naming the offending argument; ``validate=False`` skips the checks."""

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
D, E, N = 3, 2, 5


def _good():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(D, D, generator=g, dtype=F64)
    w = torch.randn(E, N, N, generator=g, dtype=F64)
    return dict(
        mean=torch.randn(D, generator=g, dtype=F64), cov=a @ a.T,
        inputs=torch.randn(N, D, generator=g, dtype=F64), targets=torch.randn(N, E, generator=g, dtype=F64),
        lengthscales=torch.ones(E, D, dtype=F64), signal_var=torch.ones(E, dtype=F64),
        noise_var=torch.full((E,), 0.1, dtype=F64), beta=torch.randn(E, N, generator=g, dtype=F64),
        inv_kernel=w @ w.mT,
    )


def _gp(**over):
    k = _good() | over
    return gp_moments(k["mean"], k["cov"], k["inputs"], k["targets"], k["lengthscales"], k["signal_var"],
                      k["noise_var"])


def _gpf(**over):
    k = _good() | over
    return gp_moments_from_factors(k["mean"], k["cov"], k["inputs"], k["beta"], k["lengthscales"],
                                   k["signal_var"], k["inv_kernel"])


def _nonsym():
    c = torch.eye(D, dtype=F64)
    c[0, 1] = 0.5
    return c


def _indefinite():
    return torch.diag(torch.tensor([1.0, -0.5, 1.0], dtype=F64))


def _offdiag_indefinite():  # positive diagonal, negative eigenvalue
    return torch.tensor([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=F64)


def _nan_mean():
    m = torch.zeros(D, dtype=F64)
    m[1] = float("nan")
    return m


GP_CASES = [
    (dict(mean=torch.zeros(D)), "mean"),  # float32
    (dict(mean=_nan_mean()), "mean"),
    (dict(cov=_nonsym()), "cov"),
    (dict(cov=_indefinite()), "cov"),
    (dict(cov=_offdiag_indefinite()), "cov"),
    (dict(cov=torch.eye(D + 1, dtype=F64)), "cov"),
    (dict(cov=torch.full((D, D), float("inf"), dtype=F64)), "cov"),
    (dict(mean=torch.zeros(2, D, dtype=F64), cov=torch.eye(D, dtype=F64).expand(3, D, D)), "mean"),
    (dict(lengthscales=-torch.ones(E, D, dtype=F64)), "lengthscales"),
    (dict(lengthscales=torch.zeros(E, D, dtype=F64)), "lengthscales"),
    (dict(lengthscales=torch.ones(E, D + 1, dtype=F64)), "lengthscales"),
    (dict(signal_var=torch.tensor([1.0, 0.0], dtype=F64)), "signal_var"),
    (dict(signal_var=torch.ones(E + 1, dtype=F64)), "signal_var"),
]


@pytest.mark.parametrize("over, name", GP_CASES + [
    (dict(inputs=torch.zeros(N, D + 1, dtype=F64)), "inputs"),
    (dict(targets=torch.zeros(N + 1, E, dtype=F64)), "targets"),
    (dict(noise_var=torch.tensor([0.1, -1.0], dtype=F64)), "noise_var"),
    (dict(noise_var=torch.tensor([0.1, float("nan")], dtype=F64)), "noise_var"),
])
def test_gp_moments_rejects(over, name):
    with pytest.raises(ValueError, match=name):
        _gp(**over)


@pytest.mark.parametrize("over, name", GP_CASES + [
    (dict(inputs=torch.zeros(N, D + 1, dtype=F64)), "support"),
    (dict(beta=torch.zeros(E, N + 1, dtype=F64)), "beta"),
    (dict(inv_kernel=torch.zeros(E, N, N + 1, dtype=F64)), "inv_kernel"),
    (dict(inv_kernel=torch.randn(E, N, N, dtype=F64)), "inv_kernel"),
])
def test_gp_moments_from_factors_rejects(over, name):
    with pytest.raises(ValueError, match=name):
        _gpf(**over)


def test_large_asymmetric_inv_kernel_is_caught_by_the_probe_check():
    g = torch.Generator().manual_seed(2)
    n = 80  # above the size where the symmetry check switches to probe vectors
    w = torch.randn(E, n, n, generator=g, dtype=F64)
    w = w @ w.mT
    args = (torch.zeros(D, dtype=F64), torch.eye(D, dtype=F64), torch.randn(n, D, generator=g, dtype=F64),
            torch.randn(E, n, generator=g, dtype=F64), torch.ones(E, D, dtype=F64), torch.ones(E, dtype=F64))
    gp_moments_from_factors(*args, w)
    w[1, 3, 7] += 1e-2 * w.abs().max()
    with pytest.raises(ValueError, match="inv_kernel must be symmetric"):
        gp_moments_from_factors(*args, w)


def test_gp_factors_rejects_non_pd_kernel():
    k = _good()
    x = torch.zeros(N, D, dtype=F64)  # duplicated inputs and a negligible noise: K singular
    with pytest.raises(ValueError, match="noise_var"):
        gp_factors(x, k["targets"], k["lengthscales"], k["signal_var"], torch.full((E,), 1e-300, dtype=F64))


def test_rejects_non_tensor():
    with pytest.raises(ValueError, match="mean"):
        _gp(mean=[0.0, 0.0, 0.0])


def _m():
    return torch.zeros(D, dtype=F64)


def _eye():
    return torch.eye(D, dtype=F64)


@pytest.mark.parametrize("call, name", [
    (lambda: sin_moments(_m(), _eye(), [3]), "idx"),
    (lambda: sin_moments(_m(), _eye(), [0.5]), "idx"),
    (lambda: sin_moments(_m(), _eye(), []), "idx"),
    (lambda: sin_moments(_m(), _eye(), [0, 1], torch.ones(3, dtype=F64)), "scale"),
    (lambda: sin_moments(_m(), _nonsym(), [0]), "cov"),
    (lambda: sat_moments(_m(), _eye(), [3]), "idx"),
    (lambda: sat_moments(_m(), _eye(), [0, 1], torch.ones(3, dtype=F64)), "scale"),
    (lambda: trig_moments(_m(), _eye(), [-1]), "idx"),
    (lambda: trig_moments(_m(), _eye(), [0], torch.ones(3, dtype=F64)), "scale"),
    (lambda: trig_moments(_m(), _indefinite(), [0]), "cov"),
    (lambda: saturating_cost(_m(), _eye(), torch.zeros(D + 1, dtype=F64), _eye()), "target"),
    (lambda: saturating_cost(_m(), _eye(), _m(), -_eye()), "weight"),
    (lambda: saturating_cost(_m(), _eye(), _m(), _nonsym()), "weight"),
    (lambda: saturating_cost(_m(), _eye(), _m(), torch.eye(D + 1, dtype=F64)), "weight"),
    (lambda: saturating_cost(_m().float(), _eye(), _m(), _eye()), "mean"),
    (lambda: affine_moments(_m(), _eye(), torch.ones(2, D + 1, dtype=F64), torch.ones(2, dtype=F64)), "A"),
    (lambda: affine_moments(_m(), _eye(), torch.ones(2, D, dtype=F64), torch.ones(3, dtype=F64)), "b"),
    (lambda: affine_moments(_m(), _eye(), torch.ones(2, D), torch.ones(2, dtype=F64)), "A"),
    (lambda: state_target_joint(_m(), _eye(), _m(), _indefinite()), "target_cov"),
    (lambda: state_target_joint(_m(), _eye(), torch.zeros(D + 1, dtype=F64), torch.eye(D + 1, dtype=F64)),
     "target_mean"),
    (lambda: state_target_joint(_m(), _eye(), _nan_mean(), _eye()), "target_mean"),
    (lambda: join(_m(), _eye(), torch.zeros(2, dtype=F64), _eye(), torch.zeros(D, 2, dtype=F64)), "V"),
    (lambda: join(_m(), _eye(), _m()[:2], _nonsym()[:2, :2], torch.zeros(D, 2, dtype=F64)), "V"),
    (lambda: join(_m(), _eye(), _m()[:2], _eye()[:2, :2], torch.zeros(2, 2, dtype=F64)), "solved_cross"),
    (lambda: cross_cov(_eye(), torch.zeros(2, 2, dtype=F64), [0, 5]), "idx"),
    (lambda: marginal(_m(), _eye(), [D]), "idx"),
])
def test_transforms_reject(call, name):
    with pytest.raises(ValueError, match=name):
        call()


def test_validate_false_skips_value_checks():
    k = _good()
    # a slightly asymmetric covariance would be rejected; with validate=False only its symmetric part is used
    cov = k["cov"].clone()
    cov[0, 1] += 1e-3
    out = gp_moments_from_factors(k["mean"], cov, k["inputs"], k["beta"], k["lengthscales"], k["signal_var"],
                                  k["inv_kernel"], validate=False)
    ref = gp_moments_from_factors(k["mean"], 0.5 * (cov + cov.T), k["inputs"], k["beta"], k["lengthscales"],
                                  k["signal_var"], k["inv_kernel"])
    torch.testing.assert_close(out[:2], ref[:2])
    with pytest.raises(ValueError, match="cov"):
        gp_moments_from_factors(k["mean"], cov, k["inputs"], k["beta"], k["lengthscales"], k["signal_var"])


def test_tiny_negative_eigenvalue_from_round_off_is_accepted():
    g = torch.Generator().manual_seed(1)
    v = torch.randn(D, 2, generator=g, dtype=F64)
    cov = v @ v.T  # rank 2: smallest eigenvalue is round-off, possibly slightly negative
    sin_moments(_m(), cov - 1e-12 * _eye(), [0])
