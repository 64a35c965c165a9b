"""Joining a transform's output to the Gaussian it was computed from (``docs/guide/moments.md``).

Design: the *solved* cross-covariance.
    Every transform can return, instead of ``C = cov[x, y]`` (``(..., D, E)``), the solved cross
    ``J = S^{-1} C`` (``solved_cross=True``). It is computed analytically and equals the expected
    Jacobian ``E[dy/dx]^T`` (Stein's lemma ``cov[x, g(x)] = S E[dg/dx]^T``), so no covariance is ever
    inverted and ``J`` is well defined when ``S`` is singular (``cov = 0`` at the start of a rollout,
    perfectly correlated variables after a join, a deterministic target).

    When ``y = g(z_idx)`` reads only the subset ``idx`` of a larger Gaussian vector ``z``, its
    cross-covariance with all of ``z`` is ``cov[z, y] = S_{z,idx} J`` (exact under the moment-matched
    linear-Gaussian relation, and exactly Stein's lemma again since ``z`` is jointly Gaussian with
    ``z_idx``). :func:`cross_cov` computes that product and :func:`join` appends ``y`` to ``z``.

Typical use::

    m_i, S_i = marginal(m, S, idx)
    M, V, J = gp_moments(m_i, S_i, ..., solved_cross=True)
    m, S = join(m, S, M, V, J, idx)   # the Gaussian of [z; y]
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from spmt_rl.moments import _validate as v

__all__ = ["cross_cov", "join", "marginal"]

Index = Sequence[int] | Tensor | None


def marginal(mean: Tensor, cov: Tensor, idx: Sequence[int] | Tensor) -> tuple[Tensor, Tensor]:
    """The marginal Gaussian of ``z[idx]``.

    Args:
        mean: `(..., D)` mean of ``z``.
        cov: `(..., D, D)` covariance of ``z``.
        idx: `K` indices into ``z``.

    Returns:
        ``mean: (..., K)`` and ``cov: (..., K, K)``.
    """
    idx = v.check_index("idx", idx, mean.shape[-1], mean.device)
    return mean[..., idx], cov[..., idx, :][..., idx]


def cross_cov(cov: Tensor, solved_cross: Tensor, idx: Index = None) -> Tensor:
    """``cov[z, y] = S_{z,idx} J`` from the solved cross ``J = S_{idx,idx}^{-1} cov[z_idx, y]``.

    Args:
        cov: `(..., D, D)` covariance of ``z``.
        solved_cross: `(..., K, E)` solved cross ``J`` of a transform that read ``z[idx]``
            (``K = D`` when ``idx`` is None).
        idx: `K` indices of the variables the transform read, or None for all of ``z``.

    Returns:
        `(..., D, E)` cross-covariance of ``z`` with the transform's output.
    """
    if idx is not None:
        idx = v.check_index("idx", idx, cov.shape[-1], cov.device)
        cov = cov[..., idx]
    if solved_cross.shape[-2] != cov.shape[-1]:
        raise ValueError(f"solved_cross must have shape (..., {cov.shape[-1]}, E) to match idx/cov, "
                         f"got {tuple(solved_cross.shape)}")
    return cov @ solved_cross


def join(mean: Tensor, cov: Tensor, M: Tensor, V: Tensor, solved_cross: Tensor, idx: Index = None, *,
         validate: bool = True) -> tuple[Tensor, Tensor]:
    """The joint Gaussian of ``[z; y]`` given ``z ~ N(mean, cov)`` and a transform's output of ``z[idx]``.

    Args:
        mean: `(..., D)` mean of ``z``.
        cov: `(..., D, D)` covariance of ``z``.
        M: `(..., E)` output mean.
        V: `(..., E, E)` output covariance.
        solved_cross: `(..., K, E)` the transform's solved cross ``S^{-1} C`` (``solved_cross=True``).
        idx: `K` indices the transform read, or None when it read all of ``z``.
        validate: check the arguments.

    Returns:
        ``mean: (..., D + E)`` and ``cov: (..., D + E, D + E)`` (symmetrised) of ``[z; y]``.
    """
    mean, cov = v.check_gaussian(mean, cov, validate=validate)
    if validate:
        v.check_tensor("M", M, min_ndim=1)
        v.check_tensor("V", V, min_ndim=2)
        v.check_tensor("solved_cross", solved_cross, min_ndim=2)
        e = M.shape[-1]
        if tuple(V.shape[-2:]) != (e, e) or solved_cross.shape[-1] != e:
            raise ValueError(f"V must be (..., {e}, {e}) and solved_cross (..., K, {e}) for E = M.shape[-1]; "
                             f"got V {tuple(V.shape)}, solved_cross {tuple(solved_cross.shape)}")
        v.check_symmetric("V", V)
    c = cross_cov(cov, solved_cross, idx)
    batch = torch.broadcast_shapes(mean.shape[:-1], M.shape[:-1], V.shape[:-2], c.shape[:-2])
    d, e = mean.shape[-1], M.shape[-1]
    c = c.expand(*batch, d, e)
    joint_mean = torch.cat([mean.expand(*batch, d), M.expand(*batch, e)], -1)
    vs = 0.5 * (V + V.mT)
    joint_cov = torch.cat([torch.cat([cov.expand(*batch, d, d), c], -1),
                           torch.cat([c.mT, vs.expand(*batch, e, e)], -1)], -2)
    return joint_mean, joint_cov
