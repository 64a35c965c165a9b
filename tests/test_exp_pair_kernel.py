"""The C++ forward of ExpPairContract: equal to the torch forward, differentiable, deterministic, optional."""

import logging
import os
import subprocess
import sys
import textwrap

import pytest
import torch
from torch.autograd import gradcheck

from spmt_rl.moments import _kernel
from spmt_rl.moments._kernel import ExpPairContract, contract, contract_autograd

F64 = torch.float64


@pytest.fixture
def ext(monkeypatch):
    """The C++ forward ``op(p, r, beta_a, beta_b, W, e, need_grad, symmetric_diagonal, f)``.

    Skips the test when the extension cannot be built here."""
    monkeypatch.delenv(_kernel.NO_EXTENSION_ENV, raising=False)
    if not _kernel.extension_available():
        pytest.skip("the C++ extension could not be built here (no compiler or ninja?); see the logged warning")
    return _kernel._extension().forward


def _inputs(k, bsz, n, d, e, symmetric=False, seed=0):
    """``p, r: (K, B, N, D + 1)``, ``beta_a, beta_b: (K, N)``, symmetric ``W: (E, N, N)``.

    ``symmetric``: ``r = p`` and ``beta_b = beta_a`` on the ``e`` diagonal pairs, so their ``Q`` are symmetric.
    """
    g = torch.Generator().manual_seed(seed)
    p = 0.4 * torch.randn(k, bsz, n, d + 1, generator=g, dtype=F64)
    r = 0.4 * torch.randn(k, bsz, n, d + 1, generator=g, dtype=F64)
    beta_a, beta_b = torch.randn(k, n, generator=g, dtype=F64), torch.randn(k, n, generator=g, dtype=F64)
    w = torch.randn(e, n, n, generator=g, dtype=F64)
    if symmetric:
        r[:e], beta_b[:e] = p[:e], beta_a[:e]
    return p, r, beta_a, beta_b, w + w.mT


def _assert_near(got, ref, rtol=1e-12):
    """``|got - ref| <= rtol * max |ref|``, elementwise (relative to the output's scale)."""
    assert got.shape == ref.shape and got.dtype == ref.dtype
    scale = ref.abs().max().clamp_min(1e-300)
    err = ((got - ref).abs().max() / scale).item()
    assert err <= rtol, f"relative error {err:.3g}"


# (K, B, N, D, E): tile edges (N = 1, 7, 129, 300 against tiles of 8 rows and 128 columns), D + 1 from 1 to 16
SHAPES = [(1, 1, 1, 6, 1), (3, 2, 7, 6, 2), (10, 2, 129, 6, 4), (6, 1, 300, 11, 3), (3, 3, 20, 0, 2),
          (3, 1, 33, 15, 2)]


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("with_w", [True, False])
@pytest.mark.parametrize("need_grad", [True, False])
@pytest.mark.parametrize("symmetric", [True, False])
def test_extension_equals_torch_forward(ext, shape, with_w, need_grad, symmetric):
    k, bsz, n, d, e = shape
    p, r, beta_a, beta_b, w = _inputs(k, bsz, n, d, e, symmetric)
    w = w if with_w else None
    ref = _kernel._forward_torch(p, r, beta_a, beta_b, w, e, need_grad, symmetric)
    got = ext(p, r, beta_a, beta_b, w, e, need_grad, symmetric, _kernel._padded(d + 1))
    for name, a, b in zip(("out1", "out2"), got[:2], ref[:2], strict=True):
        assert a.shape == b.shape, name
        _assert_near(a, b)
    if not need_grad:
        return
    _assert_near(got[2], ref[2])
    if with_w:
        _assert_near(got[3], ref[3])
    # the padding rows of each half of the products are exactly zero
    f = _kernel._padded(d + 1)
    for prods in got[2:4] if with_w else got[2:3]:
        assert torch.equal(prods[:, :, d + 1 : f], torch.zeros_like(prods[:, :, d + 1 : f]))
        assert torch.equal(prods[:, :, f + d + 1 :], torch.zeros_like(prods[:, :, f + d + 1 :]))


def test_extension_takes_the_forward(ext, monkeypatch):
    """With the extension built, ExpPairContract never calls the torch forward (and gives the same numbers)."""
    p, r, beta_a, beta_b, w = _inputs(3, 2, 15, 4, 2)
    ref = contract_autograd(p, r, beta_a, beta_b, w, 2)

    def fail(*args):
        raise AssertionError("torch forward called")
    monkeypatch.setattr(_kernel, "_forward_torch", fail)
    for out, expect in zip(contract(p, r, beta_a, beta_b, w, 2), ref, strict=True):
        _assert_near(out, expect)


def test_gradcheck_through_extension(ext):
    bsz, e, n, d = 2, 2, 9, 3
    k = len(_kernel.pair_order(e))
    p, r, beta_a, beta_b, w = _inputs(k, bsz, n, d, e, seed=1)
    args = [t.requires_grad_() for t in (p, r, beta_a, beta_b, w)]
    assert gradcheck(lambda *a: contract(*a, e), args)
    # no inv_kernel
    assert gradcheck(lambda *a: contract(*a, None, e), args[:4])


def test_bitwise_equal_for_one_and_two_threads(ext):
    p, r, beta_a, beta_b, w = _inputs(10, 3, 150, 6, 4, symmetric=True, seed=2)
    threads = torch.get_num_threads()
    results = []
    try:
        for t in (1, 2, 1, 2):
            torch.set_num_threads(t)
            for need_grad in (True, False):
                results.append((t, need_grad, ext(p, r, beta_a, beta_b, w, 4, need_grad, True, 8)))
    finally:
        torch.set_num_threads(threads)
    for need_grad in (True, False):
        outs = [o for _, ng, o in results if ng == need_grad]
        for other in outs[1:]:
            for a, b in zip(outs[0], other, strict=True):
                assert torch.equal(a, b)


def test_torch_forward_for_what_the_extension_does_not_take(ext, monkeypatch):
    """float32 or more than 16 columns go to the torch forward."""
    calls = []
    real = _kernel._forward_torch
    monkeypatch.setattr(_kernel, "_forward_torch", lambda *a: calls.append(1) or real(*a))
    p, r, beta_a, beta_b, w = _inputs(3, 1, 6, 16, 2)  # D + 1 = 17
    contract(p, r, beta_a, beta_b, w, 2)
    contract(*(t.float() for t in (p[..., :5], r[..., :5], beta_a, beta_b, w)), 2)
    assert len(calls) == 2


def test_failed_build_falls_back_with_one_warning(monkeypatch, caplog):
    """A failing build (no compiler, no ninja, ...) logs one warning and the torch forward runs."""
    from torch.utils import cpp_extension

    def broken(*args, **kwargs):
        raise RuntimeError("Ninja is required to load C++ extensions")
    monkeypatch.delenv(_kernel.NO_EXTENSION_ENV, raising=False)
    monkeypatch.setattr(_kernel, "_ext", {})
    monkeypatch.setattr(cpp_extension, "load", broken)
    p, r, beta_a, beta_b, w = _inputs(3, 2, 10, 3, 2)
    with caplog.at_level(logging.WARNING, logger=_kernel.__name__):
        for _ in range(2):
            out = ExpPairContract.apply(p, r, beta_a, beta_b, w, 2, False, False)
            assert not _kernel.extension_available()
    assert len([rec for rec in caplog.records if "C++ kernel unavailable" in rec.getMessage()]) == 1
    for a, b in zip(out, contract_autograd(p, r, beta_a, beta_b, w, 2), strict=True):
        _assert_near(a, b)


def test_environment_variable_disables_extension():
    """``SPMT_RL_NO_EXTENSION=1``: no build is attempted and the torch forward runs (fresh process)."""
    code = textwrap.dedent("""
        import torch
        from torch.utils import cpp_extension
        from spmt_rl.moments import _kernel
        def no_build(*a, **k):
            raise AssertionError("build attempted")
        cpp_extension.load = no_build
        calls = []
        real = _kernel._forward_torch
        _kernel._forward_torch = lambda *a: calls.append(1) or real(*a)
        p = 0.3 * torch.randn(3, 2, 10, 4, dtype=torch.float64)
        b = torch.randn(3, 10, dtype=torch.float64)
        w = torch.randn(2, 10, 10, dtype=torch.float64)
        out = _kernel.contract(p, p, b, b, w + w.mT, 2)
        ref = _kernel.contract_autograd(p, p, b, b, w + w.mT, 2)
        assert not _kernel.extension_available() and calls == [1] and "op" not in _kernel._ext
        torch.testing.assert_close(out, ref, rtol=1e-12, atol=0)
        print("ok")
    """)
    env = {**os.environ, _kernel.NO_EXTENSION_ENV: "1"}
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr


def test_exp2_accuracy_and_special_values(ext):
    """With ``D = 0``, ``N = 1`` and ``gamma = 0`` both forwards take ``exp2`` of the same exponent
    ``y = log2(e) alpha``: the C++ ``exp2`` is within 2 ulp of torch's, over the fast range, beyond it
    (subnormal results, overflow to inf) and for NaN."""
    g = torch.Generator().manual_seed(3)
    y = torch.cat([torch.linspace(-1030.0, 1030.0, 4001, dtype=F64), 40 * torch.randn(4000, generator=g, dtype=F64),
                   torch.tensor([0.0, -0.0, 1e-300, -1e-300, 0.5, -0.5, 1 / 32, 1023.9, -1070.0, -1074.5, -1076.0,
                                 -2000.0, 2000.0, float("nan"), float("inf"), -float("inf")], dtype=F64)])
    alpha = y / _kernel.LOG2E
    p = torch.stack([alpha, torch.zeros_like(alpha)], -1)[None, :, None, :1]  # (1, B, 1, 1)
    r = torch.zeros_like(p)
    ones = torch.ones(1, 1, dtype=F64)
    got = ext(p, r, ones, ones, None, 0, False, False, 4)[0][0]
    ref = _kernel._forward_torch(p, r, ones, ones, None, 0, False, False)[0][0]
    y_used = alpha * _kernel.LOG2E
    torch.testing.assert_close(ref, torch.exp2(y_used), rtol=0, atol=0, equal_nan=True)
    assert torch.equal(torch.isnan(got), torch.isnan(ref)) and torch.equal(torch.isinf(got), torch.isinf(ref))
    ok = torch.isfinite(ref)
    tiny = torch.finfo(F64).tiny
    err = (got[ok] - ref[ok]).abs() / ref[ok].clamp_min(tiny)  # relative, absolute in ulps of tiny below
    assert err.max().item() <= 4.5e-16, err.max().item()


# ----------------------------------------------------------------------------- the rows of GP moment matching
def _rows_inputs(n, d, e, bsz, seed=0):
    """A prepared GP (``E`` outputs on ``N`` points in ``D`` dims), means ``(B, D)``, ``G`` and ``log|T|``."""
    from spmt_rl.moments import gp as G

    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, d, generator=g, dtype=F64)
    beta = torch.randn(e, n, generator=g, dtype=F64)
    gp = G.prepare_gp(x, beta, 0.5 + torch.rand(e, d, generator=g, dtype=F64),
                      0.5 + torch.rand(e, generator=g, dtype=F64), None)  # fmt: skip
    m = 0.3 * torch.randn(bsz, d, generator=g, dtype=F64)
    a = 0.4 * torch.randn(bsz, d, d, generator=g, dtype=F64)
    gm, logdet = G._pair_matrices(a @ a.mT, gp)
    return gp, m, gm, logdet, g


ROW_SHAPES = [(1, 1, 1, 1), (7, 3, 2, 2), (40, 6, 4, 3), (9, 15, 3, 1)]  # (N, D, E, B); D + 1 up to 16


@pytest.mark.parametrize("shape", ROW_SHAPES)
def test_pair_rows_equal_the_torch_rows(ext, shape):
    from spmt_rl.moments import gp as G

    n, d, e, bsz = shape
    gp, m, gm, logdet, _ = _rows_inputs(n, d, e, bsz)
    rows = _kernel.gp_rows_extension(d, m).pair_rows
    p, r = rows(gp.support, m, gp.inv_l2, gp.log_sv, gm, logdet, gp.pair_a, gp.pair_b)
    p_ref, r_ref, *_ = G._pair_rows(gp.support[None] - m[:, None], gm, logdet, gp)
    _assert_near(p, p_ref, 1e-14)
    _assert_near(r, r_ref, 1e-14)


@pytest.mark.parametrize("shape", ROW_SHAPES)
@pytest.mark.parametrize("with_w", [True, False])
def test_pair_rows_backward_equals_the_torch_backward(ext, shape, with_w):
    """The C++ backward of the rows and the contraction against the torch one, for arbitrary incoming
    gradients and products (the backward is linear in both)."""
    from spmt_rl.moments import gp as G

    n, d, e, bsz = shape
    gp, m, gm, logdet, g = _rows_inputs(n, d, e, bsz, seed=1)
    k = gp.beta_a.shape[0]
    f = _kernel._padded(d + 1)
    g_out1 = torch.randn(bsz, k, generator=g, dtype=F64)
    g_out2 = torch.randn(e, bsz, generator=g, dtype=F64) if with_w else None
    uv = torch.randn(k, bsz, 2 * f, n, generator=g, dtype=F64)
    uvw = torch.randn(e, bsz, 2 * f, n, generator=g, dtype=F64) if with_w else None
    ops = _kernel.gp_rows_extension(d, m)
    rows, backward = ops.pair_rows, ops.pair_rows_backward
    p, _ = rows(gp.support, m, gp.inv_l2, gp.log_sv, gm, logdet, gp.pair_a, gp.pair_b)
    gnu, g_g, g_ld = backward(gp.support, m, gp.inv_l2, gm, p, g_out1.mT.contiguous(), g_out2, gp.beta_a,
                              gp.beta_b, uv, uvw, gp.pair_a, gp.pair_b, e, f)  # fmt: skip
    _, _, *saved = G._pair_rows(gp.support[None] - m[:, None], gm, logdet, gp)
    ref_m, ref_g, ref_ld = G._pair_rows_backward(g_out1, g_out2, uv, uvw, gm, *saved, gp, e, f, d)
    _assert_near(-gnu.sum(0), ref_m, 1e-13)
    _assert_near(g_g, ref_g, 1e-13)
    _assert_near(g_ld, ref_ld, 1e-13)


@pytest.mark.parametrize("shape", ROW_SHAPES)
def test_mean_rows_and_their_backward_equal_the_torch_ones(ext, shape):
    from spmt_rl.moments import gp as G

    n, d, e, bsz = shape
    gp, m, _, _, g = _rows_inputs(n, d, e, bsz, seed=4)
    a = 0.4 * torch.randn(bsz, d, d, generator=g, dtype=F64)
    chol = G._mean_chol(a @ a.mT, gp.inv_l)
    ops = _kernel.gp_rows_extension(d, m)
    mu, t, bq = ops.mean_rows(gp.support, m, gp.inv_l, gp.log_sv, gp.beta, chol)
    mu_ref, t_ref, nut, bq_ref = G._mean_rows(gp.support[None] - m[:, None], chol, gp.beta, gp.inv_l, gp.log_sv)
    for got, ref in ((mu, mu_ref), (t, t_ref), (bq, bq_ref)):
        _assert_near(got, ref, 1e-13)
    ci = torch.cholesky_inverse(chol)
    g_t, g_mu = torch.randn(bsz, e, d, generator=g, dtype=F64), torch.randn(bsz, e, generator=g, dtype=F64)
    got = ops.mean_rows_backward(gp.support, m, gp.inv_l, ci, bq, g_t, g_mu)
    for a_, b_ in zip(got, G._mean_rows_backward(nut, ci, bq, g_t, g_mu, gp.inv_l), strict=True):
        _assert_near(a_, b_, 1e-13)


def test_gp_moments_with_the_c_rows_equal_the_torch_rows(ext, monkeypatch):
    """GP moment matching and its gradient, with the rows in C++ and in torch."""
    from spmt_rl.moments import gp as G

    gp, m, _, _, g = _rows_inputs(30, 6, 4, 3, seed=2)
    gp = G.prepare_gp(gp.support, gp.beta, gp.lengthscales, gp.signal_var,
                      0.01 * torch.eye(30, dtype=F64).expand(4, 30, 30).contiguous())  # fmt: skip
    a = 0.3 * torch.randn(3, 6, 6, generator=g, dtype=F64)
    s = a @ a.mT
    weights = [torch.randn(sh, generator=g, dtype=F64) for sh in ((3, 4), (3, 4, 4), (3, 6, 4))]

    def run():
        mm, ss = m.clone().requires_grad_(), s.clone().requires_grad_()
        outs = G.gp_moments_prepared(mm, ss, gp, solved_cross=True)
        sum((w * o).sum() for w, o in zip(weights, outs, strict=True)).backward()
        return [o.detach() for o in outs] + [mm.grad, ss.grad]

    with_c = run()
    monkeypatch.setattr(_kernel, "gp_rows_extension", lambda *a: None)
    with_torch = run()
    for a, b in zip(with_c, with_torch, strict=True):
        _assert_near(a, b, 1e-13)


def test_pair_rows_bitwise_equal_for_one_and_two_threads(ext):
    gp, m, gm, logdet, g = _rows_inputs(50, 6, 4, 3, seed=3)
    k, f = gp.beta_a.shape[0], _kernel._padded(7)
    g1, g2 = torch.randn(k, 3, generator=g, dtype=F64), torch.randn(4, 3, generator=g, dtype=F64)
    uv, uvw = torch.randn(k, 3, 2 * f, 50, generator=g, dtype=F64), torch.randn(4, 3, 2 * f, 50, generator=g, dtype=F64)
    ops = _kernel.gp_rows_extension(6, m)
    rows, backward = ops.pair_rows, ops.pair_rows_backward
    threads = torch.get_num_threads()
    results = []
    try:
        for t in (1, 2, 1, 2):
            torch.set_num_threads(t)
            p, r = rows(gp.support, m, gp.inv_l2, gp.log_sv, gm, logdet, gp.pair_a, gp.pair_b)
            results.append((p, r, *backward(gp.support, m, gp.inv_l2, gm, p, g1, g2, gp.beta_a, gp.beta_b, uv, uvw,
                                             gp.pair_a, gp.pair_b, 4, f)))  # fmt: skip
    finally:
        torch.set_num_threads(threads)
    for other in results[1:]:
        for a, b in zip(results[0], other, strict=True):
            assert torch.equal(a, b)


def test_pair_rows_reject_bad_inputs(ext):
    gp, m, gm, logdet, _ = _rows_inputs(5, 3, 2, 2)
    rows = _kernel.gp_rows_extension(3, m).pair_rows
    with pytest.raises(RuntimeError, match="pair index out of range"):
        rows(gp.support, m, gp.inv_l2, gp.log_sv, gm, logdet, gp.pair_a, gp.pair_b + 5)
    with pytest.raises(RuntimeError, match=r"g must be \(K, B, D, D\)"):
        rows(gp.support, m, gp.inv_l2, gp.log_sv, gm[:, :1], logdet, gp.pair_a, gp.pair_b)
    with pytest.raises(RuntimeError, match="float64"):
        rows(gp.support.float(), m, gp.inv_l2, gp.log_sv, gm, logdet, gp.pair_a, gp.pair_b)
    # what the C++ rows do not take goes to the torch rows
    assert _kernel.gp_rows_extension(3, m.float()) is None and _kernel.gp_rows_extension(15, m) is not None
    assert _kernel.gp_rows_extension(16, m) is None
