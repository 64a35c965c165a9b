"""The cheap Gaussian transforms: sine squash, sin/cos augmentation, saturating cost, affine map, and the
state-target joint of the multiple-target policy input (formulas in ``docs/guide/moments.md``).

Each returns ``(M, V, C)`` with ``C = cov[x, y]``, or with ``solved_cross=True`` the solved cross
``S^{-1} C``, which every transform computes analytically as the expected Jacobian ``E[dy/dx]^T``
(Stein's lemma), so it exists for singular ``S`` (see :mod:`spmt_rl.moments.joining`). The kernels of
the sine, sin/cos and saturating-cost transforms have hand-written backward passes
(``torch.autograd.Function``; their plain autograd compositions are kept as ``_*_autograd`` references);
the affine map and the joint are plain autograd. Where a covariance is a difference of nearly equal
second moments (sines, cost variance) it is written with ``expm1`` so that ``cov = 0`` gives exactly zero.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from spmt_rl.moments import _validate as v

__all__ = [
    "affine_moments", "saturating_cost", "sat_moments", "sin_moments", "state_target_joint", "trig_moments",
]

Index = Sequence[int] | Tensor


def _finish(cov: Tensor, cs: Tensor, solved_cross: bool) -> Tensor:
    return cs if solved_cross else cov @ cs


def _scale(scale: float | Tensor | None, k: int, repeat: int, like: Tensor, validate: bool) -> Tensor | None:
    """``scale`` as a vector over the ``repeat * k`` outputs (None stays None).

    Accepts a scalar, one factor per input index ``(k,)`` (repeated ``repeat`` times each) or, when
    ``repeat > 1``, one factor per output ``(repeat * k,)``.
    """
    if scale is None:
        return None
    if not isinstance(scale, Tensor):
        scale = torch.as_tensor(scale, dtype=like.dtype, device=like.device)
    sizes = (k, repeat * k) if repeat > 1 else (k,)
    if validate:
        v.check_tensor("scale", scale)
    if scale.dim() > 1 or (scale.dim() == 1 and scale.shape[0] not in sizes):
        raise ValueError(f"scale must be a scalar or have shape {' or '.join(f'({n},)' for n in sizes)}, "
                         f"got {tuple(scale.shape)}")
    if scale.dim() == 0:
        return scale.expand(repeat * k)
    return scale.repeat_interleave(repeat) if scale.shape[0] == k else scale


def _angle_stats(mi: Tensor, sii: Tensor):
    """Building blocks for the moments of ``sin``/``cos`` of angles ``~ N(mi (..., K), sii (..., K, K))``.

    Returns ``e = exp(-S_ii / 2) (..., K)``, ``hp = e_i e_j expm1(S_ij) / 2``, ``hm = e_i e_j expm1(-S_ij) / 2``,
    ``dm = m_i - m_j`` and ``sm = m_i + m_j`` (all ``(..., K, K)``).

    ``hp`` and ``hm`` are formed without overflow for any variance: with ``a = (S_ii + S_jj) / 2 >= |S_ij|``
    (PSD), ``p = max(S_ij, 0)`` and ``n = min(S_ij, 0)``,
    ``e_i e_j expm1(S_ij) = exp(p - a) (-expm1(-p)) + exp(-a) expm1(n)``, where no exponent is positive
    (the plain product ``exp(-a) * expm1(S_ij)`` is ``0 * inf`` once ``S_ij > 709``, e.g. for an exploding
    policy in a line search). At ``S = 0`` both are exactly zero.
    """
    dg = torch.diagonal(sii, dim1=-2, dim2=-1)
    e = torch.exp(-0.5 * dg)
    a = 0.5 * (dg[..., :, None] + dg[..., None, :])
    p, n = sii.clamp_min(0), sii.clamp_max(0)
    ea = torch.exp(-a)
    hp = 0.5 * (torch.exp(p - a) * -torch.expm1(-p) + ea * torch.expm1(n))
    hm = 0.5 * (torch.exp(-n - a) * -torch.expm1(n) + ea * torch.expm1(-p))
    dm = mi[..., :, None] - mi[..., None, :]
    sm = mi[..., :, None] + mi[..., None, :]
    return e, hp, hm, dm, sm


def sin_core(mi: Tensor, sii: Tensor, sc: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``y = sc * sin(a)`` for ``a ~ N(mi (..., K), sii (..., K, K))``: ``M``, ``V`` and the
    diagonal ``(..., K)`` of the solved cross ``E[dy/da]`` (no checks; the kernel of :func:`sin_moments`).

    Differentiable through :class:`_SinMoments`, whose backward is written by hand (PILCO's ``gSin``
    derivatives); :func:`_sin_core_autograd` is the same forward in plain autograd."""
    return _SinMoments.apply(mi, sii, sc)


def _sin_forward(mi: Tensor, sii: Tensor, sc: Tensor):
    """The forward of :func:`sin_core` and the blocks the backward reuses."""
    e, hp, hm, dm, sm = _angle_stats(mi, sii)
    cd, cs_ = torch.cos(dm), torch.cos(sm)
    sin_m, cos_m = torch.sin(mi), torch.cos(mi)
    w = hp * cd - hm * cs_
    out = (sc * e * sin_m, (sc[:, None] * sc[None, :]) * w, sc * e * cos_m)
    return out, (e, hp, hm, cd, cs_, w, sin_m, cos_m, dm, sm)


def _sin_core_autograd(mi: Tensor, sii: Tensor, sc: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`sin_core` with gradients from autograd (the reference of its hand-written backward)."""
    return _sin_forward(mi, sii, sc)[0]


def sat_core(mi: Tensor, sii: Tensor, sc: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``y = sc * (9 sin(a) + sin(3 a)) / 8`` (PILCO's ``gSat``) for ``a ~ N(mi (..., K), sii (..., K, K))``:
    ``M``, ``V`` and the diagonal ``(..., K)`` of the solved cross ``E[dy/da]`` (no checks; the kernel of
    :func:`sat_moments`).

    ``y`` is the sum of the two halves of ``sc' * sin(w)`` with ``w = [a, 3 a]`` (Gaussian, covariance
    ``[[S, 3 S], [3 S, 9 S]]``) and ``sc' = [9 sc / 8, sc / 8]``, so it reuses :func:`sin_core`.
    """
    k = mi.shape[-1]
    w = torch.cat([mi, 3 * mi], -1)
    sw = torch.cat([torch.cat([sii, 3 * sii], -1), torch.cat([3 * sii, 9 * sii], -1)], -2)
    mu2, var2, jac2 = sin_core(w, sw, torch.cat([sc * 9 / 8, sc / 8]))
    v4 = var2.unflatten(-1, (2, k)).unflatten(-3, (2, k))  # (..., 2, K, 2, K)
    return mu2[..., :k] + mu2[..., k:], v4.sum((-4, -2)), jac2[..., :k] + 3 * jac2[..., k:]


def trig_core(mi: Tensor, sii: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``y = [sin a_1, cos a_1, ...]`` for ``a ~ N(mi (..., K), sii (..., K, K))``: ``M (..., 2K)``,
    ``V (..., 2K, 2K)`` and ``jac (..., 2K)``, the nonzero entries of the solved cross ``E[dy/da]``
    (``y_2k`` and ``y_2k+1`` depend on ``a_k`` only). No checks; the kernel of :func:`trig_moments`.

    Differentiable through :class:`_TrigMoments` (hand-written backward, PILCO's ``gTrigd``);
    :func:`_trig_core_autograd` is the same forward in plain autograd."""
    return _TrigMoments.apply(mi, sii)


def _trig_forward(mi: Tensor, sii: Tensor):
    """The forward of :func:`trig_core` and the blocks the backward reuses."""
    e, hp, hm, dm, sm = _angle_stats(mi, sii)
    cd, cs_, sd, ss = torch.cos(dm), torch.cos(sm), torch.sin(dm), torch.sin(sm)
    v_ss = hp * cd - hm * cs_
    v_cc = hp * cd + hm * cs_
    v_sc = hm * ss + hp * sd  # cov[sin x_i, cos x_j]
    v_cs = hm * ss - hp * sd  # cov[cos x_i, sin x_j]
    # blocks[..., i, u, j, v] = cov[out(i, u), out(j, v)], u, v = 0 (sin) / 1 (cos)
    blocks = torch.stack([torch.stack([v_ss, v_sc], -1), torch.stack([v_cs, v_cc], -1)], -3)
    batch, k = mi.shape[:-1], mi.shape[-1]
    var = blocks.reshape(*batch, 2 * k, 2 * k)
    sin_m, cos_m = torch.sin(mi), torch.cos(mi)
    es, ec = e * sin_m, e * cos_m
    mu = torch.stack([es, ec], -1).reshape(*batch, 2 * k)
    jac = torch.stack([ec, -es], -1).reshape(*batch, 2 * k)
    return (mu, var, jac), (e, hp, hm, cd, cs_, sd, ss, sin_m, cos_m)


def _trig_core_autograd(mi: Tensor, sii: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`trig_core` with gradients from autograd (the reference of its hand-written backward)."""
    return _trig_forward(mi, sii)[0]


def _angle_backward(sii: Tensor, e: Tensor, hp: Tensor, hm: Tensor, g_hp: Tensor, g_hm: Tensor, g_dm: Tensor,
                    g_sm: Tensor, g_e: Tensor) -> tuple[Tensor, Tensor]:
    """``(d/d mi, d/d sii)`` from the gradients of :func:`_angle_stats`'s outputs ``hp, hm, dm, sm, e``.

    ``sii`` is read entry by entry, as the forward reads it: ``S_ij`` in ``hp_ij, hm_ij``, and the
    diagonal in ``e``. With ``a = (S_ii + S_jj) / 2``, ``d hp_ij / d S_ij = exp(S_ij - a) / 2`` and
    ``d hm_ij / d S_ij = -exp(-S_ij - a) / 2`` (no positive exponent for PSD ``S``), and
    ``d e_i / d S_ii = -e_i / 2`` reaches ``hp`` and ``hm`` through both of their indices.
    """
    dg = torch.diagonal(sii, dim1=-2, dim2=-1)
    a = 0.5 * (dg[..., :, None] + dg[..., None, :])
    g_s = 0.5 * (g_hp * torch.exp(sii - a) - g_hm * torch.exp(-sii - a))
    t = g_hp * hp + g_hm * hm
    g_diag = -0.5 * (e * g_e + t.sum(-1) + t.sum(-2))
    g_s = g_s + torch.diag_embed(g_diag)
    g_m = (g_dm - g_dm.mT).sum(-1) + (g_sm + g_sm.mT).sum(-1)
    return g_m, g_s


class _SinMoments(torch.autograd.Function):
    """:func:`sin_core` with the backward written by hand (checked against :func:`_sin_core_autograd`)."""

    @staticmethod
    def forward(ctx, mi: Tensor, sii: Tensor, sc: Tensor):
        out, saved = _sin_forward(mi, sii, sc)
        ctx.save_for_backward(sii, sc, *saved)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g_mu: Tensor, g_var: Tensor, g_jac: Tensor):
        sii, sc, e, hp, hm, cd, cs_, w, sin_m, cos_m, dm, sm = ctx.saved_tensors
        g = g_var * (sc[:, None] * sc[None, :])
        a_mu, a_jac = g_mu * sc, g_jac * sc
        g_e = a_mu * sin_m + a_jac * cos_m
        g_m, g_s = _angle_backward(sii, e, hp, hm, g * cd, -g * cs_, -(g * hp) * torch.sin(dm),
                                   (g * hm) * torch.sin(sm), g_e)  # fmt: skip
        g_m = g_m + e * (a_mu * cos_m - a_jac * sin_m)
        g_sc = None
        if ctx.needs_input_grad[2]:
            gw = g_var * w
            g_sc = e * (g_mu * sin_m + g_jac * cos_m) + (gw * sc[None, :]).sum(-1) + (gw * sc[:, None]).sum(-2)
            g_sc = _unbroadcast(g_sc, sc.shape)
        return g_m, g_s, g_sc


class _TrigMoments(torch.autograd.Function):
    """:func:`trig_core` with the backward written by hand (checked against :func:`_trig_core_autograd`)."""

    @staticmethod
    def forward(ctx, mi: Tensor, sii: Tensor):
        out, saved = _trig_forward(mi, sii)
        ctx.save_for_backward(sii, *saved)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g_mu: Tensor, g_var: Tensor, g_jac: Tensor):
        sii, e, hp, hm, cd, cs_, sd, ss, sin_m, cos_m = ctx.saved_tensors
        batch, k = sii.shape[:-2], sii.shape[-1]
        gb = g_var.reshape(*batch, k, 2, k, 2)
        g_ss, g_sc, g_cs, g_cc = gb[..., :, 0, :, 0], gb[..., :, 0, :, 1], gb[..., :, 1, :, 0], gb[..., :, 1, :, 1]
        g_hp = (g_ss + g_cc) * cd + (g_sc - g_cs) * sd
        g_hm = (g_cc - g_ss) * cs_ + (g_sc + g_cs) * ss
        g_dm = (g_sc - g_cs) * hp * cd - (g_ss + g_cc) * hp * sd
        g_sm = (g_sc + g_cs) * hm * cs_ - (g_cc - g_ss) * hm * ss
        gm2, gj2 = g_mu.reshape(*batch, k, 2), g_jac.reshape(*batch, k, 2)
        g_es = gm2[..., 0] - gj2[..., 1]  # es enters mu (sin slot) and jac (cos slot, negated)
        g_ec = gm2[..., 1] + gj2[..., 0]
        g_e = g_es * sin_m + g_ec * cos_m
        g_m, g_s = _angle_backward(sii, e, hp, hm, g_hp, g_hm, g_dm, g_sm, g_e)
        return g_m + e * (g_es * cos_m - g_ec * sin_m), g_s


def _selector(idx: Tensor, d: int, like: Tensor) -> Tensor:
    """One-hot ``(D, K)`` matrix with ``1`` at ``(idx[k], k)``."""
    return torch.nn.functional.one_hot(idx, d).to(like).mT


def sin_moments(mean: Tensor, cov: Tensor, idx: Index, scale: float | Tensor = 1.0, *,
                solved_cross: bool = False, validate: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of ``y_k = scale_k * sin(x[idx_k])`` for ``x ~ N(mean, cov)`` (``docs/guide/moments.md``).

    Args:
        mean: `(..., D)` input mean.
        cov: `(..., D, D)` input covariance.
        idx: `K` indices into the ``D`` input dimensions.
        scale: scalar or `(K,)` amplitudes (``u_max``).
        solved_cross: return ``S^{-1} C`` (the expected Jacobian) instead of ``C``.
        validate: check the arguments.

    Returns:
        ``M: (..., K)``, ``V: (..., K, K)``, ``C: (..., D, K) = cov[x, y]`` (or ``S^{-1} C``).
    """
    return _elementwise(sin_core, mean, cov, idx, scale, solved_cross, validate)


def sat_moments(mean: Tensor, cov: Tensor, idx: Index, scale: float | Tensor = 1.0, *,
                solved_cross: bool = False, validate: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of ``y_k = scale_k * (9 sin(x[idx_k]) + sin(3 x[idx_k])) / 8`` for ``x ~ N(mean, cov)``.

    PILCO's default squash ``gSat`` (``docs/guide/moments.md``, built from the same identities as
    :func:`sin_moments`): bounded by ``scale`` like the plain sine but flatter near its peaks, so a
    bang-bang control needs a less precise pre-squash value. Arguments and returns as in :func:`sin_moments`.
    """
    return _elementwise(sat_core, mean, cov, idx, scale, solved_cross, validate)


def _elementwise(core, mean: Tensor, cov: Tensor, idx: Index, scale, solved_cross: bool, validate: bool):
    """A transform ``y_k = g(x[idx_k])`` from its kernel ``core(mi, sii, scale) -> (M, V, diag E[dy/dx])``."""
    mean, cov = v.check_gaussian(mean, cov, validate=validate)
    d = mean.shape[-1]
    idx = v.check_index("idx", idx, d, mean.device)
    sc = _scale(scale, idx.numel(), 1, mean, validate)
    mu, var, jac = core(mean[..., idx], cov[..., idx, :][..., idx], sc)
    cs = _selector(idx, d, mean) * jac[..., None, :]
    return mu, var, _finish(cov, cs, solved_cross)


def trig_moments(mean: Tensor, cov: Tensor, idx: Index, scale: float | Tensor | None = None, *,
                 solved_cross: bool = False, validate: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of ``y = [sin x_i1, cos x_i1, sin x_i2, cos x_i2, ...]`` for ``x ~ N(mean, cov)`` (section 3).

    Args:
        mean: `(..., D)` input mean.
        cov: `(..., D, D)` input covariance.
        idx: `K` indices of the angles among the ``D`` input dimensions.
        scale: None, a scalar, `(K,)` (one factor per angle, for its sin and cos) or `(2K,)` (per output).
        solved_cross: return ``S^{-1} C`` (the expected Jacobian) instead of ``C``.
        validate: check the arguments.

    Returns:
        ``M: (..., 2K)``, ``V: (..., 2K, 2K)`` (full joint covariance),
        ``C: (..., D, 2K) = cov[x, y]`` (or ``S^{-1} C``).
    """
    mean, cov = v.check_gaussian(mean, cov, validate=validate)
    d = mean.shape[-1]
    idx = v.check_index("idx", idx, d, mean.device)
    k = idx.numel()
    sc = _scale(scale, k, 2, mean, validate)
    mu, var, jac = trig_core(mean[..., idx], cov[..., idx, :][..., idx])
    cs = _selector(idx.repeat_interleave(2), d, mean) * jac[..., None, :]
    if sc is not None:
        mu, var, cs = sc * mu, (sc[:, None] * sc[None, :]) * var, sc * cs
    return mu, var, _finish(cov, cs, solved_cross)


def saturating_cost(mean: Tensor, cov: Tensor, target: Tensor, weight: Tensor, *, solved_cross: bool = False,
                    validate: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of the saturating cost ``c = 1 - exp(-1/2 (x - z)^T W (x - z))``, ``x ~ N(mean, cov)`` (§4):
    the package's one cost (:func:`spmt_rl.cost.saturating`) with its width folded into ``W``
    (:func:`spmt_rl.cost.cost_matrix`).

    Uses LU solves with ``I + S W`` (its eigenvalues are ``>= 1`` for PSD ``S``, ``W``), so singular
    ``S`` and rank-deficient ``W`` are fine.

    Args:
        mean: `(..., D)` state mean.
        cov: `(..., D, D)` state covariance.
        target: `(..., D)` cost centre ``z`` (broadcastable against ``mean``).
        weight: `(D, D)` symmetric PSD ``W`` (any ``1 / width^2`` factor included; may be singular).
        solved_cross: return ``S^{-1} cov[x, c]`` (``= E[dc/dx]``) instead of ``cov[x, c]``.
        validate: check the arguments.

    Returns:
        ``expected_cost: (...)``, ``variance: (...)`` and ``cross: (..., D) = cov[x, c]`` (or solved).
    """
    if validate:
        v.check_tensor("target", target, min_ndim=1)
        v.check_tensor("weight", weight, min_ndim=2)
    mean, cov = v.check_gaussian(mean, cov, validate=validate)
    d = mean.shape[-1]
    if target.shape[-1] != d:
        raise ValueError(f"target must have shape (..., {d}) for D = mean.shape[-1]; "
                         f"got {tuple(target.shape)}")
    if tuple(weight.shape[-2:]) != (d, d):
        raise ValueError(f"weight must have shape ({d}, {d}) for D = mean.shape[-1]; "
                         f"got {tuple(weight.shape)}")
    if validate:
        v.check_psd("weight", weight)
    return _saturating_core(mean, cov, target, weight, solved_cross)


def _saturating_core(mean: Tensor, cov: Tensor, target: Tensor, weight: Tensor, solved_cross: bool):
    """:func:`saturating_cost` without checks. Both moments ``log E[exp(-c/2 (x - z)^T W (x - z))]``
    (``c = 1, 2``) come from one batched LU solve with ``A_c = I + c S W``.

    Differentiable through :class:`_SaturatingCost` (hand-written backward, PILCO's ``lossSat``
    derivatives) when ``weight`` needs no gradient, else through plain autograd
    (:func:`_saturating_core_autograd`)."""
    if weight.requires_grad:
        return _saturating_core_autograd(mean, cov, target, weight, solved_cross)
    ec, variance, cs = _SaturatingCost.apply(mean, cov, target, weight)
    return ec, variance, cs if solved_cross else (cov @ cs[..., None])[..., 0]


def _saturating_forward(mean: Tensor, cov: Tensor, target: Tensor, weight: Tensor):
    """``(1 - g1, g2 - g1^2, S^{-1} cov[x, c])`` and the LU factors, ``W A_c^{-1} delta`` and ``log g_c``."""
    d = mean.shape[-1]
    delta = (mean - target)[..., None]  # (..., D, 1)
    eye = torch.eye(d, dtype=mean.dtype, device=mean.device)
    sw = cov @ weight
    c = torch.tensor([1.0, 2.0], dtype=mean.dtype, device=mean.device).view(2, *([1] * sw.dim()))
    batch = torch.broadcast_shapes(delta.shape[:-2], sw.shape[:-2])
    a = (eye + c * sw).expand(2, *batch, d, d)
    lu, piv = torch.linalg.lu_factor(a)
    wy = weight @ torch.linalg.lu_solve(lu, piv, delta.expand(2, *batch, d, 1))  # (2, ..., D, 1)
    logdet = torch.log(torch.diagonal(lu, dim1=-2, dim2=-1).abs()).sum(-1)  # |A_c| > 0
    log_g = -0.5 * logdet - 0.5 * c[..., 0, 0] * (delta * wy).sum((-2, -1))
    log_g1, log_g2 = log_g[0], log_g[1]
    g1 = torch.exp(log_g1)
    # g2 - g1^2 with g2 >= g1^2 (Jensen): no overflow and exactly zero at S = 0
    variance = torch.exp(log_g2) * -torch.expm1((2 * log_g1 - log_g2).clamp_max(0))
    cs = g1[..., None] * wy[0, ..., 0]
    return (1 - g1, variance, cs), (delta, lu, piv, wy, log_g)


def _saturating_core_autograd(mean: Tensor, cov: Tensor, target: Tensor, weight: Tensor, solved_cross: bool):
    """:func:`_saturating_core` with gradients from autograd (the reference of its hand-written backward)."""
    ec, variance, cs = _saturating_forward(mean, cov, target, weight)[0]
    return ec, variance, cs if solved_cross else (cov @ cs[..., None])[..., 0]


def _unbroadcast(grad: Tensor, shape: torch.Size) -> Tensor:
    """``grad`` summed over the dimensions that broadcasting added to or expanded in ``shape``."""
    while grad.dim() > len(shape):
        grad = grad.sum(0)
    dims = [i for i, n in enumerate(shape) if n == 1 and grad.shape[i] != 1]
    return grad.sum(dims, keepdim=True) if dims else grad


class _SaturatingCost(torch.autograd.Function):
    """``(E[c], V[c], S^{-1} cov[x, c])`` of the saturating cost with the backward written by hand.

    With ``A_c = I + c S W``, ``Phi_c = W A_c^{-1}``, ``delta = m - z``, ``wy_c = Phi_c delta``,
    ``u_c = Phi_c^T delta`` and ``log g_c = -1/2 log|A_c| - c/2 delta^T Phi_c delta``:
    ``d log g_c / d delta = -c/2 (wy_c + u_c)``, ``d log g_c / d S = -c/2 Phi_c^T + c^2/2 u_c wy_c^T``, and
    through ``cs = g_1 wy_1``, ``d wy_1 = Phi_1 d delta - Phi_1 dS wy_1``. ``W`` is a constant here.
    """

    @staticmethod
    def forward(ctx, mean: Tensor, cov: Tensor, target: Tensor, weight: Tensor):
        out, (delta, lu, piv, wy, log_g) = _saturating_forward(mean, cov, target, weight)
        ctx.save_for_backward(mean, cov, target, weight, delta, lu, piv, wy, log_g)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g_ec: Tensor, g_var: Tensor, g_cs: Tensor):
        mean, cov, target, weight, delta, lu, piv, wy, log_g = ctx.saved_tensors
        g = torch.exp(log_g)  # (2, ...): g1, g2
        g1, g2 = g[0], g[1]
        wy1 = wy[0, ..., 0]  # (..., D)
        # d/d g1 and d/d g2, then d/d log g_c
        d_g1 = -g_ec - 2 * g1 * g_var + (g_cs * wy1).sum(-1)
        d_log = torch.stack([d_g1 * g1, g_var * g2])  # (2, ...)
        c = torch.tensor([1.0, 2.0], dtype=mean.dtype, device=mean.device).view(2, *([1] * (d_log.dim() - 1)))
        # Phi_c^T = A_c^{-T} W^T, and u_c = Phi_c^T delta
        phi_t = torch.linalg.lu_solve(lu, piv, weight.mT.expand(lu.shape), adjoint=True)  # (2, ..., D, D)
        u = (phi_t @ delta)[..., 0]  # (2, ..., D)
        w = wy[..., 0]
        k = (d_log * c)[..., None]  # (2, ..., 1)
        g_wy1 = g_cs * g1[..., None]  # (..., D)
        pg = (phi_t[0] @ g_wy1[..., None])[..., 0]  # Phi_1^T g_wy1
        g_delta = (-0.5 * k * (w + u)).sum(0) + pg
        uw = u[..., :, None] * w[..., None, :]  # (2, ..., D, D)
        g_cov = (-0.5 * k[..., None] * phi_t + 0.5 * (k * c[..., None])[..., None] * uw).sum(0)
        g_cov = g_cov - pg[..., :, None] * wy1[..., None, :]
        g_mean = _unbroadcast(g_delta, mean.shape) if ctx.needs_input_grad[0] else None
        g_target = _unbroadcast(-g_delta, target.shape) if ctx.needs_input_grad[2] else None
        return g_mean, _unbroadcast(g_cov, cov.shape), g_target, None


def affine_moments(mean: Tensor, cov: Tensor, A: Tensor, b: Tensor, *, solved_cross: bool = False,
                   validate: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of ``y = A x + b`` (section 5): ``M = A m + b``, ``V = A S A^T``, ``C = S A^T``.

    Args:
        mean: `(..., D)` input mean.
        cov: `(..., D, D)` input covariance.
        A: `(E, D)` or batched `(..., E, D)` matrix.
        b: `(E,)` or batched `(..., E)` offset.
        solved_cross: return ``S^{-1} C = A^T`` instead of ``C``.
        validate: check the arguments.

    Returns:
        ``M: (..., E)``, ``V: (..., E, E)``, ``C: (..., D, E)`` (or ``A^T`` broadcast).
    """
    if validate:
        v.check_tensor("A", A, min_ndim=2)
        v.check_tensor("b", b, min_ndim=1)
    mean, cov = v.check_gaussian(mean, cov, validate=validate)
    if A.shape[-1] != mean.shape[-1]:
        raise ValueError(f"A must have shape (..., E, {mean.shape[-1]}) for D = mean.shape[-1]; "
                         f"got {tuple(A.shape)}")
    if b.shape[-1] != A.shape[-2]:
        raise ValueError(f"b must have shape (..., {A.shape[-2]}) for E = A.shape[-2]; got {tuple(b.shape)}")
    mu = (A @ mean[..., None])[..., 0] + b
    sa = cov @ A.mT  # (..., D, E)
    var = A @ sa
    var = 0.5 * (var + var.mT)
    cross = A.mT.expand(*mu.shape[:-1], *A.mT.shape[-2:]) if solved_cross else sa
    return mu, var, cross


def state_target_joint(mean: Tensor, cov: Tensor, target_mean: Tensor, target_cov: Tensor, *,
                       solved_cross: bool = False, validate: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """The policy input ``y = [x; tau - x]`` (Eq. 11, section 6) for independent ``x``, ``tau``.

    ``x ~ N(m, S)`` is the state and ``tau ~ N(xi, Xi)`` the target, both in state space.

    Args:
        mean: `(..., D)` state mean ``m``.
        cov: `(..., D, D)` state covariance ``S``.
        target_mean: `(..., D)` target mean ``xi`` (in state space; broadcastable).
        target_cov: `(..., D, D)` target covariance ``Xi`` (zero allowed; broadcastable).
        solved_cross: return ``S^{-1} C = [I, -I]`` instead of ``C``.
        validate: check the arguments.

    Returns:
        ``M = [m; xi - m]: (..., 2D)``, ``V = [[S, -S], [-S, S + Xi]]: (..., 2D, 2D)`` and
        ``C = cov[x, y] = [S, -S]: (..., D, 2D)`` (or ``[I, -I]``).
    """
    mean, cov = v.check_gaussian(mean, cov, validate=validate)
    target_mean, target_cov = v.check_gaussian(target_mean, target_cov, "target_mean", "target_cov", validate)
    if target_mean.shape[-1] != mean.shape[-1]:
        raise ValueError(f"target_mean must have D = mean.shape[-1] = {mean.shape[-1]} entries, "
                         f"got shape {tuple(target_mean.shape)}")
    batch = torch.broadcast_shapes(mean.shape[:-1], target_mean.shape[:-1])
    d = mean.shape[-1]
    mean, cov = mean.expand(*batch, d), cov.expand(*batch, d, d)
    mu = torch.cat([mean, target_mean - mean], -1)
    var = torch.cat([torch.cat([cov, -cov], -1), torch.cat([-cov, cov + target_cov], -1)], -2)
    if solved_cross:
        eye = torch.eye(d, dtype=mean.dtype, device=mean.device)
        return mu, var, torch.cat([eye, -eye], -1).expand(*batch, d, 2 * d)
    return mu, var, torch.cat([cov, -cov], -1)
