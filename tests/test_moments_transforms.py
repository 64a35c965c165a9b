"""Sine/trig squashing, saturating cost, affine map, state-target joint and joining: exact values,
gradients, batching and singular covariances (Monte Carlo checks are in test_moments_montecarlo.py)."""

import math

import pytest
import torch
from torch.autograd import gradcheck

from spmt_rl.moments import (
    affine_moments,
    cross_cov,
    join,
    marginal,
    sat_moments,
    saturating_cost,
    sin_moments,
    state_target_joint,
    trig_moments,
)

F64 = torch.float64


def _randn(g, *shape):
    return torch.randn(*shape, generator=g, dtype=F64)


def _spd(g, *batch, d):
    a = 0.5 * _randn(g, *batch, d, d)
    return a @ a.mT


def _weight(g, d, rank):
    b = _randn(g, d, rank)
    return b @ b.T


TRANSFORMS = {  # name -> fn(mean, cov, generator, **keywords)
    "sin": lambda m, S, g, **kw: sin_moments(m, S, [2, 0], torch.tensor([2.0, 0.5], dtype=F64), **kw),
    "sat": lambda m, S, g, **kw: sat_moments(m, S, [1, 0], torch.tensor([3.0, 0.7], dtype=F64), **kw),
    "trig": lambda m, S, g, **kw: trig_moments(m, S, [1, 2], 3.0, **kw),
    "trig_per_output": lambda m, S, g, **kw: trig_moments(m, S, [1], torch.tensor([1.0, 2.0], dtype=F64),
                                                          **kw),
    "cost": lambda m, S, g, **kw: saturating_cost(m, S, torch.tensor([0.3, -0.2, 0.1], dtype=F64),
                                                  _weight(g, 3, 2), **kw),
    "affine": lambda m, S, g, **kw: affine_moments(m, S, _randn(g, 2, 3), _randn(g, 2), **kw),
    "state_target": lambda m, S, g, **kw: state_target_joint(m, S, _randn(g, 3), _spd(g, d=3), **kw),
}


@pytest.mark.parametrize("name", list(TRANSFORMS))
@pytest.mark.parametrize("solved_cross", [False, True])
def test_gradcheck(name, solved_cross):
    g = torch.Generator().manual_seed(0)
    mean = _randn(g, 2, 3).requires_grad_()
    chol = (0.5 * _randn(g, 2, 3, 3)).requires_grad_()

    def fn(m, c):
        return TRANSFORMS[name](m, c @ c.mT, torch.Generator().manual_seed(1), solved_cross=solved_cross)
    assert gradcheck(fn, (mean, chol))


def test_gradcheck_cost_target_and_trig_scale():
    g = torch.Generator().manual_seed(1)
    mean, chol, target = _randn(g, 3), 0.5 * _randn(g, 3, 3), _randn(g, 3)
    weight = _weight(g, 3, 2)
    args = [t.requires_grad_() for t in (mean, chol, target)]
    assert gradcheck(lambda m, c, z: saturating_cost(m, c @ c.mT, z, weight), args)
    scale = torch.tensor([1.5, 0.5], dtype=F64, requires_grad=True)
    m0, c0 = mean.detach(), chol.detach()
    assert gradcheck(lambda s: trig_moments(m0, c0 @ c0.mT, [0, 2], s), (scale,))


@pytest.mark.parametrize("name", list(TRANSFORMS))
def test_batched_equals_looped(name):
    g = torch.Generator().manual_seed(2)
    mean, cov = _randn(g, 2, 3, 3), _spd(g, 2, 3, d=3)
    outs = TRANSFORMS[name](mean, cov, torch.Generator().manual_seed(9))
    for i in range(2):
        for j in range(3):
            single = TRANSFORMS[name](mean[i, j], cov[i, j], torch.Generator().manual_seed(9))
            for o, s in zip(outs, single, strict=True):
                torch.testing.assert_close(o[i, j], s, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("name", list(TRANSFORMS))
def test_solved_cross_times_cov_is_cross(name):
    g = torch.Generator().manual_seed(3)
    mean, cov = _randn(g, 3), _spd(g, d=3)
    *_, C = TRANSFORMS[name](mean, cov, torch.Generator().manual_seed(4))
    *_, J = TRANSFORMS[name](mean, cov, torch.Generator().manual_seed(4), solved_cross=True)
    if name == "cost":
        C, J = C[:, None], J[:, None]
    torch.testing.assert_close(cov @ J, C)
    torch.testing.assert_close(J, torch.linalg.solve(cov, C))


def test_zero_cov_gives_point_values():
    m = torch.tensor([0.3, -1.2, 2.0], dtype=F64)
    zero = torch.zeros(3, 3, dtype=F64)
    M, V, C = sin_moments(m, zero, [0, 2], 2.0)
    torch.testing.assert_close(M, 2.0 * torch.sin(m[[0, 2]]))
    assert torch.equal(V, torch.zeros(2, 2, dtype=F64)) and torch.equal(C, torch.zeros(3, 2, dtype=F64))
    _, _, J = sin_moments(m, zero, [0, 2], 2.0, solved_cross=True)
    torch.testing.assert_close(J[[0, 2], [0, 1]], 2.0 * torch.cos(m[[0, 2]]))
    M, V, C = sat_moments(m, zero, [0, 2], 2.0)
    torch.testing.assert_close(M, 2.0 * (9 * torch.sin(m[[0, 2]]) + torch.sin(3 * m[[0, 2]])) / 8)
    assert torch.equal(V, torch.zeros(2, 2, dtype=F64)) and torch.equal(C, torch.zeros(3, 2, dtype=F64))
    _, _, J = sat_moments(m, zero, [0, 2], 2.0, solved_cross=True)
    torch.testing.assert_close(J[[0, 2], [0, 1]], 2.0 * (9 * torch.cos(m[[0, 2]]) + 3 * torch.cos(3 * m[[0, 2]])) / 8)
    M, V, C = trig_moments(m, zero, [1])
    torch.testing.assert_close(M, torch.stack([torch.sin(m[1]), torch.cos(m[1])]))
    assert torch.equal(V, torch.zeros(2, 2, dtype=F64))
    z, w = torch.tensor([0.0, -1.0, 1.0], dtype=F64), torch.diag(torch.tensor([1.0, 0.0, 4.0], dtype=F64))
    cost, var, cross = saturating_cost(m, zero, z, w)
    torch.testing.assert_close(cost, 1 - torch.exp(-0.5 * (m - z) @ w @ (m - z)))
    assert var.item() == 0.0 and torch.equal(cross, torch.zeros(3, dtype=F64))
    _, _, grad = saturating_cost(m, zero, z, w, solved_cross=True)
    torch.testing.assert_close(grad, (1 - cost) * w @ (m - z))


def test_cost_known_values():
    """1-D cost: closed form with s^2, and the variance formula at a large covariance."""
    m, s2, z, w = 0.4, 0.3, -0.1, 2.0
    cost, var, cross = saturating_cost(torch.tensor([m], dtype=F64), torch.tensor([[s2]], dtype=F64),
                                       torch.tensor([z], dtype=F64), torch.tensor([[w]], dtype=F64))
    e1 = (1 + s2 * w) ** -0.5 * math.exp(-0.5 * w * (m - z) ** 2 / (1 + s2 * w))
    e2 = (1 + 2 * s2 * w) ** -0.5 * math.exp(-w * (m - z) ** 2 / (1 + 2 * s2 * w))
    assert cost.item() == pytest.approx(1 - e1, rel=1e-13)
    assert var.item() == pytest.approx(e2 - e1**2, rel=1e-12)
    assert cross.item() == pytest.approx(s2 * e1 * w * (m - z) / (1 + s2 * w), rel=1e-12)


def test_affine_and_state_target_values():
    g = torch.Generator().manual_seed(5)
    m, S = _randn(g, 4, 3), _spd(g, 4, d=3)
    A, b = _randn(g, 4, 2, 3), _randn(g, 2)  # batched A
    M, V, C = affine_moments(m, S, A, b)
    torch.testing.assert_close(M, (A @ m[..., None])[..., 0] + b)
    torch.testing.assert_close(V, A @ S @ A.mT)
    torch.testing.assert_close(C, S @ A.mT)
    torch.testing.assert_close(affine_moments(m, S, A, b, solved_cross=True)[2], A.mT)
    xi, Xi = _randn(g, 3), torch.zeros(3, 3, dtype=F64)
    M, V, C = state_target_joint(m, S, xi, Xi)
    torch.testing.assert_close(M, torch.cat([m, xi - m], -1))
    torch.testing.assert_close(V, torch.cat([torch.cat([S, -S], -1), torch.cat([-S, S], -1)], -2))
    torch.testing.assert_close(C, torch.cat([S, -S], -1))
    _, _, J = state_target_joint(m, S, xi, Xi, solved_cross=True)
    torch.testing.assert_close(S @ J, C)


def test_join_with_zero_covariance():
    """At ``cov = 0`` (start of a rollout) joining is exact: zero cross, output moments appended."""
    m = torch.tensor([0.5, 1.0, -0.3], dtype=F64)
    zero = torch.zeros(3, 3, dtype=F64)
    mi, si = marginal(m, zero, [1])
    M, V, J = trig_moments(mi, si, [0], solved_cross=True)
    jm, jc = join(m, zero, M, V, J, [1])
    torch.testing.assert_close(jm, torch.cat([m, torch.stack([torch.sin(m[1]), torch.cos(m[1])])]))
    assert torch.equal(jc, torch.zeros(5, 5, dtype=F64))


def test_join_singular_subset_matches_direct_transform():
    """Joining a transform of a subset equals the same transform applied to all of ``z`` with ``idx``."""
    g = torch.Generator().manual_seed(6)
    a = _randn(g, 4, 2)  # rank-2 covariance of a 4-vector: every 3-subset is singular
    m, S = _randn(g, 4), a @ a.T
    idx = [3, 1, 0]
    mi, si = marginal(m, S, idx)
    M, V, J = sin_moments(mi, si, [0, 1, 2], solved_cross=True)
    jm, jc = join(m, S, M, V, J, idx)
    Md, Vd, Cd = sin_moments(m, S, idx)
    torch.testing.assert_close(jm[4:], Md)
    torch.testing.assert_close(jc[4:, 4:], Vd)
    torch.testing.assert_close(jc[:4, 4:], Cd)
    torch.testing.assert_close(jc, jc.mT)
    # and the joint stays PSD up to round-off
    assert torch.linalg.eigvalsh(jc).min() > -1e-10


def test_cross_cov_without_index_and_batched_join():
    g = torch.Generator().manual_seed(7)
    m, S = _randn(g, 5, 3), _spd(g, 5, d=3)
    A, b = _randn(g, 2, 3), _randn(g, 2)
    M, V, J = affine_moments(m, S, A, b, solved_cross=True)
    torch.testing.assert_close(cross_cov(S, J), affine_moments(m, S, A, b)[2])
    jm, jc = join(m, S, M, V, J)
    assert jm.shape == (5, 5) and jc.shape == (5, 5, 5)
    torch.testing.assert_close(jc[:, 3:, 3:], V)
    torch.testing.assert_close(jc[:, :3, 3:], S @ A.T)


@pytest.mark.parametrize("var", [1e3, 1e5])
def test_huge_angle_variances_give_the_uniform_limits(var):
    """Angles with variances far past exp's range (an exploding policy in a line search): the moments
    tend to those of a uniform angle (sin, cos: mean 0, variance 1/2, uncorrelated) and stay finite,
    gradients included; the plain ``exp(-S_ii/2) ... expm1(S_ij)`` form gives 0 * inf = NaN here."""
    r = torch.tensor([[1.0, 0.9], [0.9, 1.0]], dtype=F64)  # strongly correlated angles
    cov = (var * r).requires_grad_()
    mean = torch.tensor([0.3, -1.2], dtype=F64, requires_grad=True)
    M, V, C = trig_moments(mean, cov, [0, 1])
    Ms, Vs, _ = sin_moments(mean, cov, [0, 1], 10.0)
    torch.testing.assert_close(M, torch.zeros(4, dtype=F64), atol=1e-12, rtol=0)
    # var(sin x) = (1 - e^{-2S}) / 2, var(cos x) = (1 + e^{-2S} cos 2m) / 2 -> 1/2; cross terms decay like
    # exp(-(S_ii + S_jj - 2 S_ij) / 2) = exp(-0.1 var) -> 0
    torch.testing.assert_close(torch.diagonal(V), torch.full((4,), 0.5, dtype=F64), atol=1e-12, rtol=0)
    torch.testing.assert_close(V - torch.diag(torch.diagonal(V)), torch.zeros(4, 4, dtype=F64), atol=1e-12, rtol=0)
    torch.testing.assert_close(Vs, 50.0 * torch.eye(2, dtype=F64), atol=1e-10, rtol=0)
    grads = torch.autograd.grad(M.sum() + V.sum() + C.sum() + Vs.sum(), (mean, cov))
    assert all(bool(torch.isfinite(g).all()) for g in grads)


def test_cost_variance_far_from_the_target_is_finite():
    """E[c] -> 1 far away: ``log g2 - 2 log g1 ~ 0.17 |x - z|^2`` (here ~1700) overflows ``exp`` in the
    form ``g1^2 expm1(log g2 - 2 log g1)``, which gave 0 * inf = NaN."""
    w = torch.eye(2, dtype=F64)
    mean = torch.tensor([100.0, 0.0], dtype=F64)
    cov = torch.diag(torch.tensor([0.7, 1e-3], dtype=F64))
    ec, vc, _ = saturating_cost(mean, cov, torch.zeros(2, dtype=F64), w)
    assert torch.isfinite(vc) and 0 <= vc.item() < 1e-8 and ec.item() == pytest.approx(1.0)


def test_sat_is_bounded_and_flat_at_its_peak():
    """gSat reaches exactly the bound at pi/2 and stays closer to it than the plain sine nearby."""
    m = torch.tensor([math.pi / 2, math.pi / 2 + 0.5], dtype=F64)
    zero = torch.zeros(2, 2, dtype=F64)
    M, _, _ = sat_moments(m, zero, [0, 1], 10.0)
    torch.testing.assert_close(M[0], torch.tensor(10.0, dtype=F64))
    assert 9.7 < M[1].item() < 10.0 and M[1].item() > 10 * math.sin(m[1].item()) + 0.9
