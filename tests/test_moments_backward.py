"""The hand-written backward passes of the cheap transforms' kernels (sin, sin/cos, saturating cost):
equal to autograd of the plain composition, gradchecked, batched equal to looped, right where autograd
of the composition is not (a covariance entry exactly zero)."""

import pytest
import torch
from torch.autograd import gradcheck
from torch.autograd.gradcheck import GradcheckError

from spmt_rl.moments import transforms as T

F64 = torch.float64


def _gaussian(g, *batch, k, symmetric=True, scale=0.5):
    m = torch.randn(*batch, k, generator=g, dtype=F64)
    a = scale * torch.randn(*batch, k, k, generator=g, dtype=F64)
    s = a @ a.mT
    if not symmetric:  # entry-by-entry gradients, as the kernels read their input
        s = s + 0.05 * torch.randn(*batch, k, k, generator=g, dtype=F64)
    return m, s


def _weight(g, d):
    b = torch.randn(d, d - 1, generator=g, dtype=F64)
    return b @ b.T


def _cost(m, s, z, w):
    return T._saturating_core(m, s, z, w, True)


def _cost_autograd(m, s, z, w):
    return T._saturating_core_autograd(m, s, z, w, True)


KERNELS = {  # name -> (hand-written, autograd reference, extra constant args)
    "sin": (T.sin_core, T._sin_core_autograd),
    "trig": (T.trig_core, T._trig_core_autograd),
    "cost": (_cost, _cost_autograd),
}


def _args(name, g, *batch, k=3, symmetric=True):
    m, s = _gaussian(g, *batch, k=k, symmetric=symmetric)
    if name == "sin":
        return [m, s, 0.5 + torch.rand(k, generator=g, dtype=F64)]
    if name == "cost":
        return [m, s, torch.randn(k, generator=g, dtype=F64), _weight(g, k)]
    return [m, s]


def _grads(fn, args, weights):
    leaves = [a.detach().clone().requires_grad_() for a in args[:3]]
    inputs = leaves + list(args[3:])
    outs = fn(*inputs)
    loss = sum((w * o).sum() for w, o in zip(weights, outs, strict=True))
    return [o.detach() for o in outs], torch.autograd.grad(loss, leaves)


@pytest.mark.parametrize("name", list(KERNELS))
@pytest.mark.parametrize("symmetric", [True, False])
def test_hand_written_backward_equals_autograd_of_the_composition(name, symmetric):
    g = torch.Generator().manual_seed(0)
    args = _args(name, g, 4, 2, symmetric=symmetric)
    fast, ref = KERNELS[name]
    outs = ref(*args)
    weights = [torch.randn(o.shape, generator=g, dtype=F64) for o in outs]
    o1, g1 = _grads(fast, args, weights)
    o2, g2 = _grads(ref, args, weights)
    for a, b in zip(o1, o2, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)  # the same forward
    for a, b in zip(g1, g2, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("name", list(KERNELS))
def test_hand_written_backward_passes_gradcheck(name):
    g = torch.Generator().manual_seed(1)
    args = _args(name, g, 2, k=3)
    fast, _ = KERNELS[name]
    leaves = [a.requires_grad_() for a in args[:3]]
    assert gradcheck(lambda *a: fast(*a, *args[3:]), leaves)


@pytest.mark.parametrize("name", list(KERNELS))
def test_batched_backward_equals_looped(name):
    g = torch.Generator().manual_seed(2)
    args = _args(name, g, 5, k=2)
    fast, _ = KERNELS[name]
    outs = fast(*args)
    weights = [torch.randn(o.shape, generator=g, dtype=F64) for o in outs]
    _, batched = _grads(fast, args, weights)
    m_grads, s_grads = [], []
    for i in range(5):
        one = [args[0][i], args[1][i]] + list(args[2:])
        _, gi = _grads(fast, one, [w[i] for w in weights])
        m_grads.append(gi[0])
        s_grads.append(gi[1])
    torch.testing.assert_close(batched[0], torch.stack(m_grads), rtol=1e-13, atol=1e-15)
    torch.testing.assert_close(batched[1], torch.stack(s_grads), rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("core", [T.trig_core, lambda m, s: T.sin_core(m, s, torch.ones(2, dtype=F64))])
def test_backward_is_right_at_a_covariance_entry_exactly_zero(core):
    """Independent angles (``S_ij = 0``): the forward's overflow-safe split at 0 (``clamp_min``/``clamp_max``)
    gives autograd of the composition both branches' slopes there, twice the derivative; the hand-written
    backward has the true one."""
    g = torch.Generator().manual_seed(3)
    m = torch.randn(1, 2, generator=g, dtype=F64).requires_grad_()
    s = torch.diag_embed(0.2 + torch.rand(1, 2, generator=g, dtype=F64)).requires_grad_()
    assert gradcheck(core, (m, s))
    with pytest.raises(GradcheckError):
        gradcheck(T._trig_core_autograd, (m, s))


def test_cost_gradient_reaches_a_broadcast_target_and_mean():
    g = torch.Generator().manual_seed(4)
    m, s = _gaussian(g, 3, k=3)
    z = torch.randn(3, generator=g, dtype=F64)
    w = _weight(g, 3)
    leaves = [m.requires_grad_(), s.requires_grad_(), z.requires_grad_()]
    assert gradcheck(lambda *a: _cost(*a, w), leaves)
    one_mean = m[:1].detach().clone().requires_grad_()
    assert gradcheck(lambda mm, ss: _cost(mm, ss, z.detach(), w), (one_mean, s))  # (1, D) mean, (3, D, D) cov


def test_a_weight_that_needs_gradients_goes_through_autograd():
    g = torch.Generator().manual_seed(5)
    m, s = _gaussian(g, 2, k=3)
    z = torch.randn(3, generator=g, dtype=F64)
    w = _weight(g, 3).requires_grad_()
    assert gradcheck(lambda ww: _cost(m, s, z, ww @ ww.mT * 0.5)[0], (w,))


# ----------------------------------------------------------------------------- GP moment matching
def _prepared_gp(g, n=12, d=3, e=2, with_w=True):
    from spmt_rl.moments import gp_factors, prepare_gp

    x = torch.randn(n, d, generator=g, dtype=F64)
    y = torch.randn(n, e, generator=g, dtype=F64)
    ls = 0.5 + torch.rand(e, d, generator=g, dtype=F64)
    sv = 0.5 + torch.rand(e, generator=g, dtype=F64)
    f = gp_factors(x, y, ls, sv, 0.1 * torch.ones(e, dtype=F64))
    return prepare_gp(f.support, f.beta, f.lengthscales, f.signal_var, f.inv_kernel if with_w else None)


def _gp_composed(m, s, gp, solved_cross):
    from spmt_rl.moments import gp as G

    return G._batched(G._moments_composed, m, s, gp, contract=G.contract, solved_cross=solved_cross)


@pytest.mark.parametrize("with_w", [True, False])
@pytest.mark.parametrize("solved_cross", [True, False])
@pytest.mark.parametrize("rows", ["c++ if built", "torch"])
def test_gp_moments_backward_equals_autograd_of_the_composition(with_w, solved_cross, rows, monkeypatch):
    from spmt_rl.moments import _kernel, gp_moments_prepared

    if rows == "torch":
        monkeypatch.setattr(_kernel, "gp_rows_extension", lambda *a: None)

    g = torch.Generator().manual_seed(6)
    gp = _prepared_gp(g, with_w=with_w)
    m, s = _gaussian(g, 4, k=3, scale=0.4)
    outs = _gp_composed(m, s, gp, solved_cross)
    weights = [torch.randn(o.shape, generator=g, dtype=F64) for o in outs]
    o1, g1 = _grads(lambda a, b: gp_moments_prepared(a, b, gp, solved_cross=solved_cross), [m, s], weights)
    o2, g2 = _grads(lambda a, b: _gp_composed(a, b, gp, solved_cross), [m, s], weights)
    for a, b in zip(o1, o2, strict=True):  # the same formulas; the C++ rows (if built) round differently,
        # and V = E[f f^T] - M M^T cancels
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13 * b.abs().max().item())
    for a, b in zip(g1, g2, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14 * b.abs().max().item())


def test_gp_moments_backward_passes_gradcheck_and_batches():
    from spmt_rl.moments import gp_moments_prepared

    g = torch.Generator().manual_seed(7)
    gp = _prepared_gp(g, n=8)
    m, chol = _gaussian(g, 2, k=3, scale=0.4)
    m.requires_grad_()
    chol.requires_grad_()
    assert gradcheck(lambda a, c: gp_moments_prepared(a, c @ c.mT, gp), (m, chol))
    m5, s5 = _gaussian(g, 5, k=3, scale=0.4)
    outs = gp_moments_prepared(m5, s5, gp)
    weights = [torch.randn(o.shape, generator=g, dtype=F64) for o in outs]
    _, batched = _grads(lambda a, b: gp_moments_prepared(a, b, gp), [m5, s5], weights)
    for i in range(5):
        _, one = _grads(lambda a, b: gp_moments_prepared(a, b, gp), [m5[i], s5[i]], [w[i] for w in weights])
        torch.testing.assert_close(batched[0][i], one[0], rtol=1e-12, atol=1e-15)
        torch.testing.assert_close(batched[1][i], one[1], rtol=1e-12, atol=1e-15)


def test_gp_factors_that_need_gradients_get_them_through_the_composition():
    """An RBF policy's factors are parameters: the gradient reaches them (the hand-written backward is only
    used for constant factors)."""
    from spmt_rl.moments import gp_moments_from_factors

    g = torch.Generator().manual_seed(8)
    gp = _prepared_gp(g, n=6, with_w=False)
    beta = gp.beta.clone().requires_grad_()
    m, s = _gaussian(g, 2, k=3, scale=0.4)
    assert gradcheck(lambda b: gp_moments_from_factors(m, s, gp.support, b, gp.lengthscales, gp.signal_var)[0],
                     (beta,))  # fmt: skip
