"""The compiled propagation (``Propagator(compile=True)``, the agent's ``compile``): the C++ operators' shape
functions against their kernels, the compiled trajectory and gradient against the eager ones, one compilation
for every support size and policy object, and the eager fallback."""

import logging

import helpers
import pytest
import torch
from helpers import SPEC, XI, targets_state
from torch.utils._python_dispatch import TorchDispatchMode

from spmt_rl.agents.policies import AffinePolicy, PolicyFeatures
from spmt_rl.agents.propagation import Propagator
from spmt_rl.moments import _kernel
from spmt_rl.moments import gp as G

F64 = torch.float64


@pytest.fixture
def ext(monkeypatch):
    monkeypatch.delenv(_kernel.NO_EXTENSION_ENV, raising=False)
    if not _kernel.extension_available():
        pytest.skip("the C++ extension could not be built here (no compiler or ninja?)")
    return _kernel._extension()


class _Record(TorchDispatchMode):
    """Every call of a ``spmt_rl_exp_pair`` operator, with its arguments."""

    def __init__(self):
        super().__init__()
        self.calls = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func.namespace == "spmt_rl_exp_pair":
            self.calls.append((func, args, kwargs or {}))
        return func(*args, **(kwargs or {}))


def test_shape_functions_agree_with_the_kernels(ext):
    """``torch.library.opcheck`` (schema, fake tensors) on real calls of all five operators, with and without
    ``W`` and with and without the backward's products."""
    g = torch.Generator().manual_seed(0)
    n, d, e, bsz = 23, 5, 3, 2
    x = torch.randn(n, d, generator=g, dtype=F64)
    w = torch.randn(e, n, n, generator=g, dtype=F64)
    gp = G.prepare_gp(x, torch.randn(e, n, generator=g, dtype=F64), 0.5 + torch.rand(e, d, generator=g, dtype=F64),
                      0.5 + torch.rand(e, generator=g, dtype=F64), 1e-2 * (w + w.mT))
    m = (0.3 * torch.randn(bsz, d, generator=g, dtype=F64)).requires_grad_()
    a = 0.3 * torch.randn(bsz, d, d, generator=g, dtype=F64)
    s = (a @ a.mT).requires_grad_()
    rec = _Record()
    with rec:
        M, V, C = G.gp_moments_prepared(m, s, gp, solved_cross=True)
        (M.sum() + V.sum() + C.sum()).backward()
        G.gp_moments_prepared(m.detach(), s.detach(), gp._replace(inv_kernel=None))
    names = {f._schema.name.split("::")[1] for f, _, _ in rec.calls}
    assert names == {"forward", "pair_rows", "pair_rows_backward", "mean_rows", "mean_rows_backward"}
    for func, args, kwargs in rec.calls:
        torch.library.opcheck(func, args, kwargs, test_utils=("test_schema", "test_faketensor"))


@pytest.fixture(scope="module")
def cartpole_gp_small():
    """A GP fitted to 80 random transitions (another support size than ``cartpole_gp``'s 120)."""
    return helpers.cartpole_gp(2, 1)


def _affine(seed):
    return AffinePolicy(PolicyFeatures(SPEC), init_scale=0.1, generator=torch.Generator().manual_seed(seed))


def _run(prop, policy, taus=(-0.5, 0.0, 0.5)):
    policy.zero_grad()
    traj = prop(SPEC.start_mean, SPEC.start_cov, targets_state(list(taus)))
    loss = traj.cost_means.sum(-1).mean()
    loss.backward()
    return traj.detach(), [p.grad.clone() for p in policy.parameters()]


@pytest.mark.slow  # three targets compile graphs of their own; the default suite compiles the single-target ones
def test_compiled_propagation_equals_eager(ext, cartpole_gp, cartpole_gp_small):
    """Trajectory, costs and gradient: the compiled step agrees with the eager one to rounding, amplified as
    in ``test_propagation_batched_equals_looped`` (the model-uncertainty term's cancellation); then a model
    with another support size and a new policy object run on the same compiled graphs (no recompilation)."""
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    H = 6
    for k, gp in enumerate((cartpole_gp, cartpole_gp_small)):
        policy = _affine(k)
        ref, gref = _run(Propagator(SPEC, policy, gp.factors(), XI, H), policy)
        got, ggot = _run(Propagator(SPEC, policy, gp.factors(), XI, H, compile=True), policy)
        torch.testing.assert_close(got.means, ref.means, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(got.covs, ref.covs, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(got.cost_means, ref.cost_means, rtol=1e-4, atol=1e-5)
        for a, b in zip(ggot, gref, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    # two graphs (the first step has no cost) for both models and both policies
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 2


@pytest.mark.parametrize("policy_kind", [pytest.param("affine", marks=pytest.mark.slow), "rbf"])
def test_a_single_target_compiles_to_the_eager_gradient(ext, cartpole_gp, cartpole_gp_small, policy_kind):
    """One target, both policies: the compiled step's trajectory and gradient agree with the eager ones.

    With one target the compiled backward used to save several views of one buffer (the contraction's
    products), reuse that memory for its outputs and write gradients over each other: an RBF policy's
    gradient was off by a third of its norm. The propagator compiles with ``recompute_views``, so only
    whole tensors are saved. Tolerances as in ``test_propagation_batched_equals_looped``: the
    model-uncertainty term's cancellation (an amplification of ~3e10 with this fixture, estimated there) turns
    the compiled kernels' other rounding into differences of about 1e-6 in the means (1.2e-6 measured on an
    AVX2 CPU), against errors of order one that this guards.
    Then a model of another support size and a new policy object run on the same compiled graphs (the support
    size is dynamic: one compilation serves a whole run)."""
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    for k, gp in enumerate((cartpole_gp, cartpole_gp_small)):
        policy = _affine(k) if policy_kind == "affine" else helpers.rbf_policy(num_basis=20, seed=k)
        ref, gref = _run(Propagator(SPEC, policy, gp.factors(), XI, 4), policy, taus=(0.3,))
        got, ggot = _run(Propagator(SPEC, policy, gp.factors(), XI, 4, compile=True), policy, taus=(0.3,))
        torch.testing.assert_close(got.means, ref.means, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(got.cost_means, ref.cost_means, rtol=1e-4, atol=1e-5)
        for a, b in zip(ggot, gref, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 2  # the first step has no cost


def test_failed_compilation_falls_back_to_the_eager_step(cartpole_gp, monkeypatch, caplog):
    """A compiler that fails (here: a broken backend) gives one warning and the eager results."""
    from spmt_rl.agents import propagation as P

    def broken(*args, **kwargs):
        raise RuntimeError("no C++ compiler")

    policy = _affine(0)
    ref, gref = _run(Propagator(SPEC, policy, cartpole_gp.factors(), XI, 4), policy)
    fallback = P._GuardedCompile(broken)
    monkeypatch.setattr(P, "_compiled_step", lambda: fallback)
    with caplog.at_level(logging.WARNING):
        got, ggot = _run(Propagator(SPEC, policy, cartpole_gp.factors(), XI, 4, compile=True), policy)
    assert fallback.failed
    assert sum("compiling the propagation step failed" in r.message for r in caplog.records) == 1
    assert torch.equal(got.means, ref.means) and torch.equal(got.covs, ref.covs)
    assert all(torch.equal(a, b) for a, b in zip(ggot, gref, strict=True))
