"""The hot kernel of GP moment matching: contractions of ``exp(alpha_i + gamma_j + P_i^T R_j)`` matrices.

For each output pair ``k = (a, b)`` (``a <= b``) the second moments of GP moment matching need

    out1[k] = beta_a^T Q_k beta_b            and, on the diagonal pairs,   out2[a] = <W_a, Q_aa>,
    Q_k[i, j] = exp(alpha_k[i] + gamma_k[j] + P_k[i] . R_k[j])

(see :func:`spmt_rl.moments.gp._pair_factors` for what ``alpha``, ``gamma``, ``P``, ``R`` are). ``Q`` is
formed by ONE GEMM, ``alpha``/``gamma`` riding along as two extra columns of ``P``/``R``, and one
in-place ``exp``.

:class:`ExpBilinearContract` never keeps an ``N x N`` matrix alive beyond the pairs being processed.
Its backward needs only ``N x (D + 1)`` products of ``Q`` with the inputs: with
``H = Q * (g1 beta_a beta_b^T + g2 W)`` the gradients are ``dalpha = H 1``, ``dP = H R``,
``dgamma = H^T 1``, ``dR = H^T P``, which expand to ``g1 * beta_a * (Q [beta_b R, beta_b]) +
g2 * ((Q * W) [R, 1])`` and the transposed counterparts. Those products do not depend on the
incoming gradients ``g1``, ``g2`` (scalars per pair and batch element), so the forward computes
them while ``Q`` is at hand (``O(B K N D)`` memory) and the backward is ``O(B K N D)`` work. Only the
gradient with respect to ``inv_kernel`` (``sum_batch g2 * Q_aa``, an ``N x N`` object itself)
recomputes ``Q_aa``, one diagonal pair at a time.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

Pairs = tuple[tuple[int, int], ...]

# The N x N matrices of as many output pairs as fit in this many bytes are formed at once.
_BLOCK_BYTES = 8 * 2**20


def upper_pairs(e: int) -> Pairs:
    """The ``E(E+1)/2`` output pairs ``(a, b)`` with ``a <= b``, row by row."""
    return tuple((a, b) for a in range(e) for b in range(a, e))


def _ones_col(x: Tensor, col: Tensor | None = None) -> Tensor:
    """Append ``col: (..., N)`` (default ones) as a last column to ``x: (..., N, F)``."""
    col = x.new_ones(x.shape[:-1]) if col is None else col
    return torch.cat([x, col[..., None]], dim=-1)


class ExpBilinearContract(torch.autograd.Function):
    """``(out1, out2)`` from ``alpha, gamma: (B, K, N)``, ``P, R: (B, K, N, D)``, ``beta: (E, N)``, ``W``.

    ``out1: (B, K)`` holds ``beta_a^T Q_k beta_b`` for ``pairs[k] = (a, b)``; ``out2: (B, E)`` holds
    ``<W_a, Q_aa>`` for the diagonal pair ``(a, a)`` (zeros when ``inv_kernel`` ``W: (E, N, N)`` is
    None). ``need_grad`` tells the forward to precompute the backward's products (False for pure
    evaluation). ``symmetric_diagonal`` promises that the diagonal pairs' ``Q_aa`` are symmetric (true
    for GP moment matching; ``W`` is symmetric too), which lets one GEMM give both sides' products.

    Pairs are processed in groups whose ``N x N`` matrices fit in ``_BLOCK_BYTES`` (at least one
    pair per group), so small problems make few large calls and large ones keep one matrix alive.
    The products are formed as ``x^T Q`` (a ``(D, N) x (N, N)`` GEMM), several times faster with CPU
    BLAS than the equivalent tall-skinny ``Q x``, and saved in that transposed layout.
    """

    @staticmethod
    def forward(ctx, alpha: Tensor, gamma: Tensor, P: Tensor, R: Tensor, beta: Tensor,
                inv_kernel: Tensor | None, pairs: Pairs, need_grad: bool, symmetric_diagonal: bool = False):
        bsz, k_pairs, n, d = P.shape
        e = beta.shape[0]
        out1 = P.new_zeros(bsz, k_pairs)
        out2 = P.new_zeros(bsz, e)
        groups = _pair_groups(pairs, bsz * n * n * P.element_size(), symmetric_diagonal)
        buf = P.new_empty(max(len(ks) for ks, _ in groups) * bsz, n, n)
        # saved for the backward, transposed (columns along the last axis), each (2 (D + 1), N):
        #   per pair          uv  = [[beta_b R, beta_b]^T Q^T ; [beta_a P, beta_a]^T Q]
        #   per diagonal pair uvw = [[R, 1]^T (Q * W)^T ; [P, 1]^T (Q * W)]
        uv = P.new_empty(k_pairs, bsz, 2 * (d + 1), n) if need_grad else None
        uvw = P.new_zeros(e, bsz, 2 * (d + 1), n) if need_grad and inv_kernel is not None else None
        for ks, symmetric in groups:
            g = len(ks)
            kt = torch.tensor(ks, device=P.device)
            at = torch.tensor([pairs[k][0] for k in ks], device=P.device)
            bt = torch.tensor([pairs[k][1] for k in ks], device=P.device)
            with_w = inv_kernel is not None and pairs[ks[0]][0] == pairs[ks[0]][1]
            pk, rk = _pair_rows(P, kt), _pair_rows(R, kt)
            ba = beta[at].repeat_interleave(bsz, 0)  # (G B, N)
            bb = beta[bt].repeat_interleave(bsz, 0)
            p_aug = _ones_col(_ones_col(pk, _pair_rows(alpha, kt)))
            r_aug = _ones_col(_ones_col(rk), _pair_rows(gamma, kt))
            q = torch.bmm(p_aug, r_aug.mT, out=buf[: g * bsz]).exp_()
            if not need_grad:
                # row-vector forms (x^T Q^T rather than Q x): the fast GEMM shape, as above
                qb = torch.bmm(bb[:, None, :], q.mT)[:, 0]  # (G B, N) = Q beta_b
                out1[:, kt] = (qb * ba).sum(-1).view(g, bsz).T
                if with_w:
                    w_rows = _rows(inv_kernel, at).reshape(g, 1, n * n)
                    out2[:, at] = torch.bmm(w_rows, q.view(g, bsz, n * n).mT).view(g, bsz).T
                continue
            prods = _left_products(q, _ones_col(bb[..., None] * rk, bb), _ones_col(ba[..., None] * pk, ba),
                                   symmetric)
            uv[kt] = prods.view(g, bsz, 2 * (d + 1), n)
            out1[:, kt] = (prods[:, d] * ba).sum(-1).view(g, bsz).T
            if with_w:
                q.view(g, bsz, n, n).mul_(_rows(inv_kernel, at)[:, None])
                prods_w = _left_products(q, _ones_col(rk), _ones_col(pk), symmetric)
                uvw[at] = prods_w.view(g, bsz, 2 * (d + 1), n)
                out2[:, at] = prods_w[:, d].sum(-1).view(g, bsz).T
        ctx.pairs = pairs
        ctx.has_w = inv_kernel is not None
        if need_grad:
            ctx.save_for_backward(alpha, gamma, P, R, beta, inv_kernel, uv, uvw)
        return out1, out2

    @staticmethod
    @once_differentiable
    def backward(ctx, g1: Tensor, g2: Tensor):
        alpha, gamma, P, R, beta, inv_kernel, uv, uvw = ctx.saved_tensors
        pairs = ctx.pairs
        d = P.shape[-1]
        ia = torch.tensor([a for a, _ in pairs], device=P.device)
        ib = torch.tensor([b for _, b in pairs], device=P.device)
        # (K, B, D + 1, N) each: rows [:D] pair with P (resp. R), row D with alpha (resp. gamma)
        left = g1.mT[..., None, None] * beta[ia][:, None, None, :] * uv[:, :, : d + 1]
        right = g1.mT[..., None, None] * beta[ib][:, None, None, :] * uv[:, :, d + 1 :]
        if ctx.has_w:
            kd = torch.tensor([k for k, (a, b) in enumerate(pairs) if a == b], device=P.device)
            s2 = g2.mT[..., None, None]  # (E, B, 1, 1); the diagonal pairs come in the order a = 0..E-1
            left = left.index_add(0, kd, s2 * uvw[:, :, : d + 1])
            right = right.index_add(0, kd, s2 * uvw[:, :, d + 1 :])
        left, right = left.permute(1, 0, 3, 2), right.permute(1, 0, 3, 2)  # (B, K, N, D + 1)
        gbeta = gw = None
        if ctx.needs_input_grad[4]:
            gbeta = torch.zeros_like(beta)
            gbeta.index_add_(0, ia, (g1.mT[..., None] * uv[:, :, d]).sum(1))
            gbeta.index_add_(0, ib, (g1.mT[..., None] * uv[:, :, 2 * d + 1]).sum(1))
        if ctx.has_w and ctx.needs_input_grad[5]:
            gw = _inv_kernel_grad(alpha, gamma, P, R, g2, pairs, inv_kernel.shape)
        return left[..., d], right[..., d], left[..., :d], right[..., :d], gbeta, gw, None, None, None


def _pair_rows(t: Tensor, kt: Tensor) -> Tensor:
    """``t: (B, K, N, ...)`` restricted to the pairs ``kt`` as ``(G B, N, ...)``, pair-major."""
    return t[:, kt].transpose(0, 1).reshape(kt.numel() * t.shape[0], *t.shape[2:])


def _left_products(q: Tensor, x_right: Tensor, x_left: Tensor, symmetric: bool) -> Tensor:
    """``[x_right^T Q^T ; x_left^T Q]`` for ``q: (B, N, N)``, ``x_*: (B, N, F)`` -> ``(B, 2 F, N)``.

    With ``symmetric`` (``Q = Q^T``) both blocks come from one GEMM.
    """
    if symmetric:
        return torch.bmm(torch.cat([x_right, x_left], -1).mT, q.mT)
    return torch.cat([torch.bmm(x_right.mT, q.mT), torch.bmm(x_left.mT, q)], -2)


def _rows(t: Tensor, idx: Tensor) -> Tensor:
    """``t[idx]``, as a view (no copy of the ``N x N`` blocks) when ``idx`` is a consecutive range."""
    lo, hi = int(idx[0]), int(idx[-1]) + 1
    if hi - lo == idx.numel() and bool((idx == torch.arange(lo, hi, device=idx.device)).all()):
        return t[lo:hi]
    return t[idx]


def _pair_groups(pairs: Pairs, bytes_per_pair: int, symmetric_diagonal: bool) -> list[tuple[list[int], bool]]:
    """Split the pair indices into groups ``(indices, symmetric)``: diagonal pairs, then the others."""
    size = max(1, _BLOCK_BYTES // bytes_per_pair)
    diag = [k for k, (a, b) in enumerate(pairs) if a == b]
    off = [k for k, (a, b) in enumerate(pairs) if a != b]
    return [(ks[i : i + size], sym) for ks, sym in ((diag, symmetric_diagonal), (off, False))
            for i in range(0, len(ks), size)]


def _inv_kernel_grad(alpha: Tensor, gamma: Tensor, P: Tensor, R: Tensor, g2: Tensor, pairs: Pairs,
                     shape: torch.Size) -> Tensor:
    """``sum_batch g2[:, a] * Q_aa`` for every output ``a``, recomputing ``Q_aa`` one at a time."""
    bsz, _, n, _ = P.shape
    gw = P.new_zeros(shape)
    buf = P.new_empty(bsz, n, n)
    for k, (a, b) in enumerate(pairs):
        if a == b:
            p_aug = _ones_col(_ones_col(P[:, k], alpha[:, k]))
            r_aug = _ones_col(_ones_col(R[:, k]), gamma[:, k])
            q = torch.bmm(p_aug, r_aug.mT, out=buf).exp_()
            gw[a] = (g2[:, a] @ q.reshape(bsz, n * n)).reshape(n, n)
    return gw


def contract(alpha: Tensor, gamma: Tensor, P: Tensor, R: Tensor, beta: Tensor, inv_kernel: Tensor | None,
             pairs: Pairs, symmetric_diagonal: bool = False) -> tuple[Tensor, Tensor]:
    """Memory-lean ``(out1, out2)`` through :class:`ExpBilinearContract` (see the module docstring)."""
    tensors = (alpha, gamma, P, R, beta) + ((inv_kernel,) if inv_kernel is not None else ())
    need_grad = torch.is_grad_enabled() and any(t.requires_grad for t in tensors)
    return ExpBilinearContract.apply(alpha, gamma, P, R, beta, inv_kernel, pairs, need_grad,
                                     symmetric_diagonal)


def contract_autograd(alpha: Tensor, gamma: Tensor, P: Tensor, R: Tensor, beta: Tensor,
                      inv_kernel: Tensor | None, pairs: Pairs, symmetric_diagonal: bool = False
                      ) -> tuple[Tensor, Tensor]:
    """The same ``(out1, out2)`` with plain differentiable torch operations (reference/baseline)."""
    out1, out2 = [], {}
    for k, (a, b) in enumerate(pairs):
        q = torch.exp(alpha[:, k, :, None] + gamma[:, k, None, :] + P[:, k] @ R[:, k].mT)
        out1.append((q @ beta[b]) @ beta[a])
        if a == b and inv_kernel is not None:
            out2[a] = (q * inv_kernel[a]).sum((-2, -1))
    zeros = P.new_zeros(P.shape[0])
    return torch.stack(out1, -1), torch.stack([out2.get(a, zeros) for a in range(beta.shape[0])], -1)
