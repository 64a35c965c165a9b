"""Exact moment matching of independent SE-ARD GPs at a Gaussian input (``docs/guide/moments.md``).

Conventions: ``E`` independent GPs ``f_a`` with kernels ``k_a(x, x') = s_a^2 exp(-1/2 (x - x')^T
L_a^{-1} (x - x'))``, ``L_a = diag(l_a^2)``, on ``N`` support points ``X``. The input is
``x ~ N(m, S)``. The moments are those of the latent ``f(x)`` (no observation noise).

Numerical forms (all float64, no inverse of the possibly singular ``S`` is ever formed):

* mean terms: ``B_a = I + L_a^{-1/2} S L_a^{-1/2}`` (SPD for any PSD ``S``) replaces
  ``S L_a^{-1} + I`` (same determinant) and ``(S + L_a)^{-1} = L_a^{-1/2} B_a^{-1} L_a^{-1/2}``;
* pair terms: with ``P = (L_a^{-1} + L_b^{-1})^{1/2}``, ``T = I + P S P`` (SPD) gives
  ``|R| = |T|`` and ``R^{-1} S = P^{-1} T^{-1} (P S P) P^{-1}``;
* the ``N x N`` matrix ``Q_ab`` is ``exp(alpha_i + gamma_j + P_i^T R_j)`` with all its factors
  (``k_a(X_i, m) k_b(X_j, m) |R|^{-1/2}`` included) combined in the exponent, evaluated by one GEMM
  (``alpha``/``gamma`` ride along as two extra columns) and an in-place ``exp``; that part runs in
  the custom autograd Function of :mod:`spmt_rl.moments._kernel`, the ``O(N D^2)`` rest in autograd.

The third output is ``C = cov[x, f(x)]``, or with ``solved_cross=True`` the *solved* cross-covariance
``S^{-1} C``, which equals the expected Jacobian ``E[d m(x) / dx]^T`` (Stein's lemma) and is computed
analytically, so it is well defined for singular ``S`` (see :mod:`spmt_rl.moments.joining`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from spmt_rl.moments import _kernel
from spmt_rl.moments import _validate as v
from spmt_rl.moments._kernel import (
    Pairs,
    contract,
    contract_autograd,
    contract_backward,
    contract_forward,
    pair_order,
)

__all__ = ["GPFactors", "gp_factors", "gp_moments", "gp_moments_from_factors"]

Contract = Callable[..., tuple[Tensor, Tensor]]


class GPFactors(NamedTuple):
    """What moment matching needs from a GP (the arguments of :func:`gp_moments_from_factors`).

    Attributes:
        support: `(N, D)` support points (training inputs, inducing inputs or RBF centres).
        beta: `(E, N)` weights, the posterior mean is ``m_a(x) = k_a(x, X) beta_a``.
        lengthscales: `(E, D)` SE-ARD lengthscales ``l`` (not squared, not log).
        signal_var: `(E,)` signal variances ``s^2``.
        inv_kernel: `(E, N, N)` matrices ``W_a`` with latent predictive variance
            ``s_a^2 - k_a(x)^T W_a k_a(x)``, or None for a deterministic GP / RBF network.
    """

    support: Tensor
    beta: Tensor
    lengthscales: Tensor
    signal_var: Tensor
    inv_kernel: Tensor | None


def _se_kernel(x1: Tensor, x2: Tensor, lengthscales: Tensor, signal_var: Tensor) -> Tensor:
    """SE-ARD kernel matrices ``(E, N1, N2)`` of ``x1: (N1, D)``, ``x2: (N2, D)``."""
    a = x1[None] / lengthscales[:, None, :]
    b = x2[None] / lengthscales[:, None, :]
    d2 = (a.square().sum(-1)[:, :, None] + b.square().sum(-1)[:, None, :] - 2 * a @ b.mT).clamp_min(0)
    return signal_var[:, None, None] * torch.exp(-0.5 * d2)


def gp_factors(inputs: Tensor, targets: Tensor, lengthscales: Tensor, signal_var: Tensor, noise_var: Tensor,
               *, validate: bool = True) -> GPFactors:
    """Factors of ``E`` independent exact GPs: ``beta_a = (K_a + n_a^2 I)^{-1} y_a``,
    ``W_a = (K_a + n_a^2 I)^{-1}``.

    Computed via a Cholesky factorisation in float64 and differentiable with respect to every input.

    Args:
        inputs: `(N, D)` training inputs.
        targets: `(N, E)` training targets.
        lengthscales: `(E, D)` lengthscales ``l`` (positive).
        signal_var: `(E,)` signal variances ``s^2`` (positive).
        noise_var: `(E,)` noise variances ``n^2`` (positive).
        validate: check the arguments (shapes, dtype, finiteness, positivity).

    Returns:
        :class:`GPFactors` with ``support = inputs`` and ``inv_kernel: (E, N, N)``.

    Raises:
        ValueError: on bad arguments or when a kernel matrix is not numerically positive definite.
    """
    if validate:
        _check_gp_args(inputs, targets, lengthscales, signal_var, noise_var)
    n = inputs.shape[0]
    k = _se_kernel(inputs, inputs, lengthscales, signal_var)
    k = k + noise_var[:, None, None] * torch.eye(n, dtype=k.dtype, device=k.device)
    chol, info = torch.linalg.cholesky_ex(k)
    if bool((info != 0).any()):
        raise ValueError("the kernel matrix K + noise_var * I is not positive definite "
                         f"(noise_var = {noise_var.detach().tolist()}); increase noise_var")
    beta = torch.cholesky_solve(targets.mT[..., None], chol)[..., 0]
    inv_kernel = torch.cholesky_inverse(chol)
    return GPFactors(inputs, beta, lengthscales, signal_var, 0.5 * (inv_kernel + inv_kernel.mT))


def _check_gp_args(inputs, targets, lengthscales, signal_var, noise_var) -> None:
    v.check_tensor("inputs", inputs, ndim=2)
    v.check_tensor("targets", targets, ndim=2)
    n, d = inputs.shape
    e = targets.shape[1]
    v.check_shape("targets", targets, (n, e))
    v.check_tensor("lengthscales", lengthscales, ndim=2)
    v.check_shape("lengthscales", lengthscales, (e, d))
    v.check_positive("lengthscales", lengthscales)
    for name, t in (("signal_var", signal_var), ("noise_var", noise_var)):
        v.check_tensor(name, t, ndim=1)
        v.check_shape(name, t, (e,))
        v.check_positive(name, t)


def _check_factor_args(support, beta, lengthscales, signal_var, inv_kernel, d: int) -> None:
    v.check_tensor("support", support, ndim=2)
    n = support.shape[0]
    v.check_shape("support", support, (n, d))
    v.check_tensor("beta", beta, ndim=2)
    e = beta.shape[0]
    v.check_shape("beta", beta, (e, n))
    v.check_tensor("lengthscales", lengthscales, ndim=2)
    v.check_shape("lengthscales", lengthscales, (e, d))
    v.check_positive("lengthscales", lengthscales)
    v.check_tensor("signal_var", signal_var, ndim=1)
    v.check_shape("signal_var", signal_var, (e,))
    v.check_positive("signal_var", signal_var)
    if inv_kernel is not None:
        v.check_tensor("inv_kernel", inv_kernel, ndim=3)
        v.check_shape("inv_kernel", inv_kernel, (e, n, n))
        v.check_symmetric("inv_kernel", inv_kernel)


def gp_moments(mean: Tensor, cov: Tensor, inputs: Tensor, targets: Tensor, lengthscales: Tensor,
               signal_var: Tensor, noise_var: Tensor, *, model_uncertainty: bool = True,
               solved_cross: bool = False, validate: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """Exact moment matching of ``E`` independent SE-ARD GPs at ``x ~ N(mean, cov)`` (``docs/guide/moments.md``).

    Args:
        mean: `(..., D)` input mean.
        cov: `(..., D, D)` input covariance (symmetric PSD, singular allowed; batch dims broadcast).
        inputs: `(N, D)` training inputs.
        targets: `(N, E)` training targets.
        lengthscales: `(E, D)` lengthscales ``l``.
        signal_var: `(E,)` signal variances ``s^2``.
        noise_var: `(E,)` noise variances ``n^2``.
        model_uncertainty: add the GP's own predictive variance ``s^2 - tr((K + n^2 I)^{-1} Q)``
            (full GP); False gives the deterministic GP (an RBF network with the same mean).
        solved_cross: return ``S^{-1} C`` (the expected Jacobian) instead of ``C``.
        validate: check the arguments (see :mod:`spmt_rl.moments`).

    Returns:
        ``M: (..., E)`` mean, ``V: (..., E, E)`` covariance of the latent ``f(x)`` (no noise) and
        ``C: (..., D, E) = cov[x, f(x)]`` (or ``S^{-1} C``).
    """
    mean, cov = v.check_gaussian(mean, cov, validate=validate)
    if validate:
        v.check_tensor("inputs", inputs, ndim=2)
        if inputs.shape[1] != mean.shape[-1]:
            raise ValueError(f"inputs must have shape (N, D) with D = mean.shape[-1] = {mean.shape[-1]}, "
                             f"got {tuple(inputs.shape)}")
    f = gp_factors(inputs, targets, lengthscales, signal_var, noise_var, validate=validate)
    # everything is checked by now: the factors are well-formed by construction
    return gp_moments_from_factors(mean, cov, f.support, f.beta, f.lengthscales, f.signal_var,
                                   f.inv_kernel if model_uncertainty else None,
                                   solved_cross=solved_cross, validate=False)


class PreparedGP(NamedTuple):
    """:class:`GPFactors` plus everything moment matching derives from the hyperparameters alone.

    Built once by :func:`prepare_gp` (per policy search for the dynamics model, per objective
    evaluation for an RBF policy) and reused at every step, so a propagation step does only the work
    that depends on the input Gaussian. Differentiable: the derived tensors keep their autograd
    history, so gradients still reach ``support``, ``beta``, ``lengthscales`` and ``signal_var``.

    Attributes:
        support, beta, lengthscales, signal_var, inv_kernel: as in :class:`GPFactors`.
        inv_l: `(E, D)` ``1 / l``.
        inv_l2: `(E, D)` ``1 / l^2``.
        log_sv: `(E,)` ``log s^2``.
        pairs: the ``K = E (E + 1) / 2`` output pairs ``a <= b``, the diagonal ones first
            (:func:`~spmt_rl.moments._kernel.pair_order`).
        pair_a, pair_b: `(K,)` their first and second outputs.
        beta_a, beta_b: `(K, N)` the weights of those outputs.
        pair_of: `(E, E)` index of the pair ``(min(a, b), max(a, b))``.
        pd: `(K, D)` ``P = (L_a^{-1} + L_b^{-1})^{1/2}`` (diagonal).
        pp: `(K, D, D)` ``P P^T`` entries ``pd_i pd_j``.
    """

    support: Tensor
    beta: Tensor
    lengthscales: Tensor
    signal_var: Tensor
    inv_kernel: Tensor | None
    inv_l: Tensor
    inv_l2: Tensor
    log_sv: Tensor
    pairs: Pairs
    pair_a: Tensor
    pair_b: Tensor
    beta_a: Tensor
    beta_b: Tensor
    pair_of: Tensor
    pd: Tensor
    pp: Tensor


def prepare_gp(support: Tensor, beta: Tensor, lengthscales: Tensor, signal_var: Tensor,
               inv_kernel: Tensor | None = None, *, validate: bool = True) -> PreparedGP:
    """The constants of :func:`gp_moments_prepared` (arguments as in :func:`gp_moments_from_factors`)."""
    if validate:
        _check_factor_args(support, beta, lengthscales, signal_var, inv_kernel, support.shape[-1])
    e = beta.shape[0]
    pairs = pair_order(e)
    dev = support.device
    ia = torch.tensor([a for a, _ in pairs], device=dev)
    ib = torch.tensor([b for _, b in pairs], device=dev)
    pair_of = torch.tensor([[pairs.index((min(a, b), max(a, b))) for b in range(e)] for a in range(e)],
                           device=dev)
    inv_l = 1.0 / lengthscales
    inv_l2 = inv_l.square()
    pd = torch.sqrt(inv_l2[ia] + inv_l2[ib])
    if inv_kernel is not None:  # row-major once here, not a copy at every call of the kernel
        inv_kernel = inv_kernel.contiguous()
    return PreparedGP(support, beta, lengthscales, signal_var, inv_kernel, inv_l, inv_l2, torch.log(signal_var),
                      pairs, ia, ib, beta[ia], beta[ib], pair_of, pd, pd[:, :, None] * pd[:, None, :])


def mark_support_dynamic(gp: PreparedGP) -> None:
    """Mark the support-size dimension ``N`` of every `(.., N, ..)` tensor of ``gp`` dynamic for
    ``torch.compile``, so that code compiled for one support size serves every other."""
    for t, dims in ((gp.support, (0,)), (gp.beta, (1,)), (gp.beta_a, (1,)), (gp.beta_b, (1,)),
                    (gp.inv_kernel, (1, 2))):
        if t is not None:
            for d in dims:
                torch._dynamo.mark_dynamic(t, d)


def gp_moments_prepared(mean: Tensor, cov: Tensor, gp: PreparedGP, *, solved_cross: bool = False
                        ) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`gp_moments_from_factors` with its constants prepared (:func:`prepare_gp`); no checks.

    Args:
        mean: `(..., D)` input mean.
        cov: `(..., D, D)` input covariance (only its symmetric part is used).
        gp: the prepared factors.
        solved_cross: return ``S^{-1} C`` instead of ``C``.

    Returns:
        ``M: (..., E)``, ``V: (..., E, E)``, ``C: (..., D, E)`` (or ``S^{-1} C``).
    """
    return _batched(_moments, mean, cov, gp, contract=contract, solved_cross=solved_cross)


def gp_moments_from_factors(mean: Tensor, cov: Tensor, support: Tensor, beta: Tensor, lengthscales: Tensor,
                            signal_var: Tensor, inv_kernel: Tensor | None = None, *,
                            solved_cross: bool = False, validate: bool = True
                            ) -> tuple[Tensor, Tensor, Tensor]:
    """GP moment matching from precomputed factors: the hot kernel (exact, sparse GPs and RBF policies).

    The posterior mean is ``m_a(x) = sum_i beta_{a,i} k_a(x, X_i)`` and the latent predictive variance
    ``s_a^2 - k_a(x)^T W_a k_a(x)`` with ``W_a = inv_kernel[a]``. The ``N x N`` work runs through a
    custom ``torch.autograd.Function`` that keeps no ``N x N`` matrix alive for the backward pass; it
    is differentiable (first order) with respect to every tensor argument. For many calls with the
    same factors, :func:`prepare_gp` once and :func:`gp_moments_prepared` per call do the same.

    Args:
        mean: `(..., D)` input mean.
        cov: `(..., D, D)` input covariance (symmetric PSD, singular allowed; batch dims broadcast).
            Only its symmetric part is used.
        support: `(N, D)` support points ``X``.
        beta: `(E, N)` weights.
        lengthscales: `(E, D)` lengthscales ``l``.
        signal_var: `(E,)` signal variances ``s^2``.
        inv_kernel: `(E, N, N)` symmetric ``W`` (exact GP: ``(K + n^2 I)^{-1}``), or None for a
            deterministic GP (no model-uncertainty term).
        solved_cross: return ``S^{-1} C`` (the expected Jacobian) instead of ``C``.
        validate: check the arguments (see :mod:`spmt_rl.moments`).

    Returns:
        ``M: (..., E)``, ``V: (..., E, E)``, ``C: (..., D, E) = cov[x, f(x)]`` (or ``S^{-1} C``).
    """
    mean, cov = v.check_gaussian(mean, cov, validate=validate)
    if validate:
        _check_factor_args(support, beta, lengthscales, signal_var, inv_kernel, mean.shape[-1])
    gp = prepare_gp(support, beta, lengthscales, signal_var, inv_kernel, validate=False)
    return _batched(_moments, mean, cov, gp, contract=contract, solved_cross=solved_cross)


def _gp_moments_autograd(mean: Tensor, cov: Tensor, support: Tensor, beta: Tensor, lengthscales: Tensor,
                         signal_var: Tensor, inv_kernel: Tensor | None = None, *, solved_cross: bool = False
                         ) -> tuple[Tensor, Tensor, Tensor]:
    """Reference: :func:`gp_moments_from_factors` with the ``N x N`` work in plain autograd (no checks).

    Same formulas, same pair loop; autograd keeps every pair's ``N x N`` intermediates for the backward.
    Used to cross-check values and gradients and as the benchmark's baseline.
    """
    mean, cov = v.check_gaussian(mean, cov, validate=False)
    gp = prepare_gp(support, beta, lengthscales, signal_var, inv_kernel, validate=False)
    return _batched(_moments, mean, cov, gp, contract=contract_autograd, solved_cross=solved_cross)


def _batched(fn, mean: Tensor, cov: Tensor, *args, contract: Contract, solved_cross: bool):
    """Flatten the batch dims, call ``fn(m (B, D), S (B, D, D), *args)`` and restore them."""
    if mean.shape[:-1] != cov.shape[:-2]:
        mean, cov = v.check_gaussian(mean, cov, validate=False)
    batch, d = mean.shape[:-1], mean.shape[-1]
    m = mean.reshape(-1, d)
    s = cov.reshape(-1, d, d)
    s = 0.5 * (s + s.mT)
    mu, var, cs = fn(m, s, *args, contract=contract)
    cross = cs if solved_cross else s @ cs
    e = mu.shape[-1]
    return mu.reshape(*batch, e), var.reshape(*batch, e, e), cross.reshape(*batch, d, e)


def _moments(m: Tensor, s: Tensor, gp: PreparedGP, *, contract: Contract) -> tuple[Tensor, Tensor, Tensor]:
    """Core: ``m (B, D)``, ``s (B, D, D)`` -> ``M (B, E)``, ``V (B, E, E)``, ``S^{-1}C (B, D, E)``.

    With the memory-lean contraction and constant factors (a dynamics model during policy search) this
    is :class:`_GPMoments`, whose backward is written by hand; otherwise (factors that need gradients,
    as an RBF policy's, or the autograd reference) the composition :func:`_moments_composed`."""
    wants_grad = torch.is_grad_enabled() and (m.requires_grad or s.requires_grad)
    if wants_grad and contract is _kernel.contract and not any(isinstance(t, Tensor) and t.requires_grad
                                                               for t in gp):
        return _GPMoments.apply(m, s, gp)
    return _moments_composed(m, s, gp, contract=contract)


def _moments_composed(m: Tensor, s: Tensor, gp: PreparedGP, *, contract: Contract
                      ) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`_moments` as a composition of differentiable operations (gradients from autograd)."""
    nu = gp.support[None] - m[:, None, :]  # (B, N, D)
    mu, cs = _mean_terms(nu, s, gp.beta, gp.inv_l, gp.log_sv)
    p, r = _pair_factors(nu, s, gp)
    out1, out2 = contract(p, r, gp.beta_a, gp.beta_b, gp.inv_kernel, gp.beta.shape[0], symmetric_diagonal=True)
    return mu, _variance(out1, out2, mu, gp), cs


def _variance(out1: Tensor, out2: Tensor, mu: Tensor, gp: PreparedGP) -> Tensor:
    """``V (B, E, E) = E[f f^T] - M M^T`` (plus ``diag(s^2 - out2)`` with model uncertainty) from the
    contraction's ``out1 (K, B)``, ``out2 (E, B)`` and the mean ``mu (B, E)``."""
    var = out1.mT[:, gp.pair_of] - mu[:, :, None] * mu[:, None, :]
    if gp.inv_kernel is not None:
        var = var + torch.diag_embed(gp.signal_var - out2.mT)
    return var


def _mean_terms(nu: Tensor, s: Tensor, beta: Tensor, inv_l: Tensor, log_sv: Tensor) -> tuple[Tensor, Tensor]:
    """Mean ``(B, E)`` and solved cross-covariance ``S^{-1} C`` ``(B, D, E)``.

    ``q_ai = s_a^2 |B_a|^{-1/2} exp(-1/2 |L^{-1} nut_ai|^2)`` with
    ``B_a = L L^T = I + L_a^{-1/2} S L_a^{-1/2}`` and ``nut_ai = L_a^{-1/2} nu_i``;
    ``S^{-1} C_a = L_a^{-1/2} B_a^{-1} sum_i beta_ai q_ai nut_ai``.
    """
    mu, ct, *_ = _mean_parts(nu, s, beta, inv_l, log_sv)
    return mu, (ct * inv_l).mT


def _mean_parts(nu: Tensor, s: Tensor, beta: Tensor, inv_l: Tensor, log_sv: Tensor):
    """:func:`_mean_terms` with what its backward reuses: ``(mu (B, E), ct (B, E, D) = B_a^{-1} t_a,
    chol (B, E, D, D), nut (B, E, N, D), bq (B, E, N), t (B, E, D))``; ``S^{-1} C = (ct L_a^{-1/2})^T``."""
    chol = _mean_chol(s, inv_l)
    mu, t, nut, bq = _mean_rows(nu, chol, beta, inv_l, log_sv)
    return mu, torch.cholesky_solve(t[..., None], chol)[..., 0], chol, nut, bq, t


def _mean_chol(s: Tensor, inv_l: Tensor) -> Tensor:
    """The lower Cholesky factors `(B, E, D, D)` of ``B_a = I + L_a^{-1/2} S L_a^{-1/2}``."""
    eye = torch.eye(s.shape[-1], dtype=s.dtype, device=s.device)
    return torch.linalg.cholesky(eye + s[:, None] * (inv_l[:, :, None] * inv_l[:, None, :]))


def _mean_rows(nu: Tensor, chol: Tensor, beta: Tensor, inv_l: Tensor, log_sv: Tensor):
    """``(mu (B, E), t (B, E, D), nut (B, E, N, D), bq (B, E, N))`` of :func:`_mean_parts` from the factors
    ``chol`` (:func:`_mean_chol`); the C++ ``mean_rows`` (:func:`~spmt_rl.moments._kernel.gp_rows_extension`)
    computes ``mu``, ``t`` and ``bq`` the same way."""
    nut = nu[:, None] * inv_l[None, :, None, :]  # (B, E, N, D)
    w = torch.linalg.solve_triangular(chol, nut.mT, upper=False)  # (B, E, D, N)
    half_logdet = torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)  # (B, E)
    bq = beta * torch.exp(log_sv[:, None] - half_logdet[..., None] - 0.5 * w.square().sum(-2))  # (B, E, N)
    t = (bq[..., None, :] @ nut)[..., 0, :]  # (B, E, D)
    return bq.sum(-1), t, nut, bq


def _mean_rows_backward(nut: Tensor, ci: Tensor, bq: Tensor, g_t: Tensor, g_mu: Tensor, inv_l: Tensor):
    """The ``N``-sums of :func:`_mean_rows`' backward for the gradients ``g_t (B, E, D)`` of ``t`` and ``g_mu
    (B, E)`` of ``mu``, with ``ci = B_a^{-1}`` and ``g_logq_i = bq_i (nut_i . g_t + g_mu)``: ``(sum_i (bq_i g_t -
    g_logq_i ci nut_i) L_a^{-1/2} (B, E, D), sum_i g_logq_i nut_i nut_i^T (B, E, D, D), sum_i g_logq_i (B, E))``."""
    g_logq = ((nut @ g_t[..., None])[..., 0] + g_mu[..., None]) * bq  # (B, E, N)
    g_nut = bq.sum(-1)[..., None] * g_t - (g_logq[..., None, :] @ (nut @ ci))[..., 0, :]
    return g_nut * inv_l, (g_logq[..., None] * nut).mT @ nut, g_logq.sum(-1)


def _pair_factors(nu: Tensor, s: Tensor, gp: PreparedGP) -> tuple[Tensor, Tensor]:
    """Rows with ``log Q_k[i, j] = p_k[i] . r_k[j]`` for ``gp.pairs[k] = (a, b)``, pair-major.

    ``log Q_ab,ij = log k_a(X_i, m) + log k_b(X_j, m) - 1/2 log|T| + 1/2 z^T G z`` with
    ``z = u_ai + u_bj``, ``u_a = L_a^{-1} nu``, ``G = R^{-1} S = P^{-1} T^{-1} (P S P) P^{-1}``, so that
    ``alpha_i = log k_a(X_i, m) - 1/2 log|T| + 1/2 u_ai^T G u_ai``, ``gamma_j`` likewise for ``b``
    (without the determinant), ``P_i = G u_ai`` and ``R_j = u_bj``.

    Returns:
        ``p = [P, alpha]``, ``r = [R, gamma]``: `(K, B, N, D + 1)`.
    """
    return _pair_rows(nu, *_pair_matrices(s, gp), gp)[:2]


def _pair_matrices(s: Tensor, gp: PreparedGP) -> tuple[Tensor, Tensor]:
    """``G_k = R^{-1} S`` `(K, B, D, D)`, exactly symmetric, and ``log|T_k|`` `(K, B)` (see :func:`_pair_factors`)."""
    d = s.shape[-1]
    eye = torch.eye(d, dtype=s.dtype, device=s.device)
    psp = s * gp.pp[:, None]  # (K, B, D, D)
    chol = torch.linalg.cholesky(eye + psp)
    logdet = 2 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)  # (K, B)
    gt = torch.cholesky_solve(psp, chol)  # T^{-1} P S P
    return 0.5 * (gt + gt.mT) / gp.pp[:, None], logdet


def _pair_rows(nu: Tensor, g: Tensor, logdet: Tensor, gp: PreparedGP):
    """The rows ``p = [G u_a, alpha]``, ``r = [u_b, gamma]`` `(K, B, N, D + 1)` of :func:`_pair_factors` from
    ``G`` and ``log|T|`` (:func:`_pair_matrices`), with ``u_a = L_a^{-1} nu``, ``log k_a = log s_a^2 -
    1/2 nu^T u_a``, ``alpha = log k_a - 1/2 log|T| + 1/2 u_a^T G u_a``, ``gamma = log k_b + 1/2 u_b^T G u_b``.

    Returns ``(p, r, u (E, B, N, D), ua, ub, uag = ua G, ubg = ub G)`` (the last four `(K, B, N, D)`); the C++
    ``pair_rows`` (:func:`~spmt_rl.moments._kernel.gp_rows_extension`) computes the first two the same way."""
    ia, ib = gp.pair_a, gp.pair_b
    u = nu * gp.inv_l2[:, None, None, :]  # (E, B, N, D)
    logk = gp.log_sv[:, None, None] - 0.5 * (nu * u).sum(-1)  # (E, B, N)
    ua, ub = u[ia], u[ib]
    uag, ubg = ua @ g, ub @ g
    alpha = logk[ia] + 0.5 * (uag * ua).sum(-1) - 0.5 * logdet[..., None]
    gamma = logk[ib] + 0.5 * (ubg * ub).sum(-1)
    p = torch.cat([uag, alpha[..., None]], -1)
    r = torch.cat([ub, gamma[..., None]], -1)
    return p, r, u, ua, ub, uag, ubg


class _GPMoments(torch.autograd.Function):
    """:func:`_moments_composed` for constant factors, with the backward to ``m`` and ``s`` written by hand.

    ``s`` must be symmetric (:func:`_batched` symmetrises it); the gradient returned for it is symmetric.
    Notation as in :func:`_mean_terms` and :func:`_pair_factors`, per output ``a`` and pair ``k = (a, b)``:

    * mean terms: ``B_a = I + L_a^{-1/2} S L_a^{-1/2}``, ``C_a = B_a^{-1}``, ``log q_ai = log s_a^2 -
      1/2 log|B_a| - 1/2 nut_ai^T C_a nut_ai``, ``M_a = sum_i beta_ai q_ai``, ``S^{-1} C = L_a^{-1/2} C_a t_a``
      with ``t_a = sum_i beta_ai q_ai nut_ai``; so ``dC_a = -C_a dB_a C_a`` and ``d log|B_a| = tr(C_a dB_a)``;
    * pair factors: ``T_k = I + P S P`` (``P = diag(pd_k)``), ``G_k = P^{-1} (I - T_k^{-1}) P^{-1}``, so
      ``dG_k = A_k dS A_k^T`` with ``A_k = I - G_k P^2``, and ``d log|T_k| = tr(P T_k^{-1} P dS)`` with
      ``P T_k^{-1} P = P^2 - P^2 G_k P^2``; ``alpha = log k_a - 1/2 log|T_k| + 1/2 u_a^T G_k u_a``,
      ``gamma = log k_b + 1/2 u_b^T G_k u_b``, ``p = [G_k u_a, alpha]``, ``r = [u_b, gamma]``;
    * the contraction's backward gives ``d/dp`` and ``d/dr`` (:func:`~spmt_rl.moments._kernel.contract_backward`).
    """

    @staticmethod
    def forward(ctx, m: Tensor, s: Tensor, gp: PreparedGP):
        chol = _mean_chol(s, gp.inv_l)
        g, logdet = _pair_matrices(s, gp)
        ops = _kernel.gp_rows_extension(m.shape[-1], m, s, gp.support, gp.beta)
        if ops is not None:  # the O(N D^2) rows in C++: they recompute nu from m, the backward from p
            m = m.contiguous()
            mu, t, bq = ops.mean_rows(gp.support, m, gp.inv_l, gp.log_sv, gp.beta, chol)
            p, r = ops.pair_rows(gp.support, m, gp.inv_l2, gp.log_sv, g, logdet, gp.pair_a, gp.pair_b)
            rows_saved = (m, p)
        else:
            nu = gp.support[None] - m[:, None, :]  # (B, N, D)
            mu, t, nut, bq = _mean_rows(nu, chol, gp.beta, gp.inv_l, gp.log_sv)
            p, r, *pair_saved = _pair_rows(nu, g, logdet, gp)
            rows_saved = (nut, *pair_saved)
        ct = torch.cholesky_solve(t[..., None], chol)[..., 0]
        out1, out2, uv, uvw, f = contract_forward(p, r, gp.beta_a, gp.beta_b, gp.inv_kernel, gp.beta.shape[0],
                                                  True, True)  # fmt: skip
        ctx.f, ctx.gp, ctx.ops = f, gp, ops
        ctx.save_for_backward(chol, bq, t, mu, g, uv, uvw, *rows_saved)
        return mu, _variance(out1, out2, mu, gp), (ct * gp.inv_l).mT

    @staticmethod
    @once_differentiable
    def backward(ctx, g_mu: Tensor, g_var: Tensor, g_cs: Tensor):
        chol, bq, t, mu, g, uv, uvw, *rows_saved = ctx.saved_tensors
        gp, ops, f = ctx.gp, ctx.ops, ctx.f
        bsz, e, d = t.shape
        k_pairs = gp.beta_a.shape[0]
        il = gp.inv_l
        # V = E[f f^T] - M M^T (+ diag(s^2 - out2))
        g_out1 = g_var.new_zeros(bsz, k_pairs).index_add_(1, gp.pair_of.reshape(-1), g_var.reshape(bsz, e * e))
        g_mu = g_mu - ((g_var + g_var.mT) @ mu[..., None])[..., 0]
        g_out2 = -torch.diagonal(g_var, dim1=-2, dim2=-1).mT if gp.inv_kernel is not None else None
        # S^{-1} C = L_a^{-1/2} B_a^{-1} t_a
        ci = torch.cholesky_inverse(chol)  # (B, E, D, D)
        h = il * g_cs.mT  # (B, E, D)
        g_t = (ci @ h[..., None])[..., 0]
        if ops is not None:
            m, p = rows_saved
            g_nu_pair, g_g, g_logdet = ops.pair_rows_backward(
                gp.support, m, gp.inv_l2, g, p, g_out1.mT.contiguous(),
                None if g_out2 is None else g_out2.contiguous(), gp.beta_a, gp.beta_b, uv, uvw, gp.pair_a,
                gp.pair_b, e, f)  # fmt: skip
            g_m = -g_nu_pair.sum(0)  # (B, D)
            g_nut, g_nn, g_logq = ops.mean_rows_backward(gp.support, m, il, ci, bq, g_t.contiguous(),
                                                         g_mu.contiguous())  # fmt: skip
        else:
            nut, *pair_saved = rows_saved
            g_m, g_g, g_logdet = _pair_rows_backward(g_out1, g_out2, uv, uvw, g, *pair_saved, gp, e, f, d)
            g_nut, g_nn, g_logq = _mean_rows_backward(nut, ci, bq, g_t, g_mu, il)
        g_m = g_m - g_nut.sum(1)  # nu = X - m
        # pair matrices
        pd2 = gp.pd.square()[:, None, None, :]  # (K, 1, 1, D): P^2 on the right
        eye = torch.eye(d, dtype=g.dtype, device=g.device)
        a_k = eye - g * pd2
        g_s = a_k.mT @ (0.5 * (g_g + g_g.mT)) @ a_k
        g_s = g_s + g_logdet[..., None, None] * (torch.diag_embed(pd2[..., 0, :].expand_as(g[..., 0, :]))
                                                  - pd2.mT * g * pd2)  # fmt: skip
        g_s = g_s.sum(0)  # (B, D, D)
        # mean terms' matrices
        g_ci = h[..., :, None] * t[..., None, :] - 0.5 * g_nn
        g_ci = 0.5 * (g_ci + g_ci.mT)
        g_ba = -ci @ g_ci @ ci - 0.5 * g_logq[..., None, None] * ci
        g_s = g_s + (g_ba * (il[:, :, None] * il[:, None, :])).sum(1)
        g_s = 0.5 * (g_s + g_s.mT)
        return g_m, g_s, None


def _pair_rows_backward(g_out1, g_out2, uv, uvw, g, u, ua, ub, uag, ubg, gp, e, f, d):
    """The torch backward of :func:`_pair_rows` composed with the contraction's, from the gradients ``g_out1
    (B, K)``, ``g_out2 (E, B)`` (or None): ``(d/dm (B, D), d/dG (K, B, D, D), d/dlog|T| (K, B))``."""
    ia, ib = gp.pair_a, gp.pair_b
    gpp, grr = contract_backward(g_out1.mT, g_out2, gp.beta_a, gp.beta_b, uv, uvw, e, f, d)
    g_uag, g_alpha = gpp[..., :d], gpp[..., d]
    g_ub, g_gamma = grr[..., :d], grr[..., d]
    g_uag = g_uag + 0.5 * g_alpha[..., None] * ua
    g_ua = g_uag @ g + 0.5 * g_alpha[..., None] * uag  # G symmetric
    g_ub = g_ub + g_gamma[..., None] * ubg
    g_g = ua.mT @ g_uag + 0.5 * (ub * g_gamma[..., None]).mT @ ub  # (K, B, D, D)
    g_logdet = -0.5 * g_alpha.sum(-1)  # (K, B)
    g_u = torch.zeros_like(u).index_add_(0, ia, g_ua).index_add_(0, ib, g_ub)
    g_logk = u.new_zeros(u.shape[:-1]).index_add_(0, ia, g_alpha).index_add_(0, ib, g_gamma)
    g_nu = (g_u * gp.inv_l2[:, None, None, :] - g_logk[..., None] * u).sum(0)  # (B, N, D)
    return -g_nu.sum(1), g_g, g_logdet
