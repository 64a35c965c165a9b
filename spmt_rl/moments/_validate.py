"""Cheap input checks shared by the moment-matching functions.

Every check raises :class:`ValueError` whose message names the offending argument and reports its
shape or value. The checks run under ``torch.no_grad()`` and cost one batched Cholesky of each input
covariance (``torch.linalg.cholesky_ex``) plus a few reductions; callers can skip them with
``validate=False``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

# A covariance passes the PSD check when ``cov + _PSD_RTOL * max(diag(cov)) * I`` has a Cholesky
# factor, i.e. its smallest eigenvalue is not below about ``-1e-8`` times its scale.
_PSD_RTOL = 1e-8
# Relative tolerance on ``|cov - cov^T|`` (relative to the largest absolute entry).
_SYM_RTOL = 1e-8
# Square matrices with more rows than this get the probe-vector symmetry check.
_PROBE_MIN = 64
# Floor for the scale of an all-zero covariance (keeps the Cholesky shift positive, non-denormal).
_SCALE_FLOOR = 1e-100


def _shape(t: Tensor) -> tuple[int, ...]:
    return tuple(t.shape)


def check_tensor(name: str, t: object, ndim: int | None = None, min_ndim: int | None = None) -> Tensor:
    """Check that ``t`` is a finite float64 tensor of the given rank and return it."""
    if not isinstance(t, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype != torch.float64:
        raise ValueError(f"{name} must be float64 (got {t.dtype}, shape {_shape(t)}); cast it with .double()")
    if ndim is not None and t.dim() != ndim:
        raise ValueError(f"{name} must have {ndim} dimension(s), got shape {_shape(t)}")
    if min_ndim is not None and t.dim() < min_ndim:
        raise ValueError(f"{name} must have at least {min_ndim} dimension(s), got shape {_shape(t)}")
    if t.numel():
        with torch.no_grad():
            lo, hi = torch.aminmax(t)  # one pass, no temporary; NaN propagates
            if not bool(torch.isfinite(lo) & torch.isfinite(hi)):
                raise ValueError(f"{name} must be finite; got non-finite values (shape {_shape(t)})")
    return t


def check_shape(name: str, t: Tensor, shape: tuple[int, ...]) -> None:
    """Check ``t.shape == shape`` exactly."""
    if _shape(t) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {_shape(t)}")


def check_positive(name: str, t: Tensor) -> None:
    """Check that every entry of ``t`` is strictly positive."""
    with torch.no_grad():
        if not bool((t > 0).all()):
            raise ValueError(f"{name} must be strictly positive; min value {t.min().item():.3g} "
                             f"(shape {_shape(t)})")


def check_symmetric(name: str, t: Tensor) -> None:
    """Check that the trailing square matrices of ``t`` are symmetric to a relative 1e-8.

    Matrices up to ``_PROBE_MIN`` rows are compared entrywise with their transpose. Larger ones (the
    ``N x N`` ``inv_kernel``) are probed instead with two fixed vectors, ``|z2^T (t - t^T) z1|``
    against ``1e-8 * max|t| * |z1|_1 * |z2|_1``: two matrix-vector products and no temporary
    ``N x N`` matrix; it catches any asymmetry that is not tiny or tuned to the probes.
    """
    if t.dim() < 2 or t.shape[-1] != t.shape[-2]:
        raise ValueError(f"{name} must be a (batch of) square matrices, got shape {_shape(t)}")
    if t.numel() == 0:
        return
    with torch.no_grad():
        lo, hi = torch.aminmax(t)
        scale = torch.maximum(lo.abs(), hi.abs())
        if t.shape[-1] <= _PROBE_MIN:
            asym = (t - t.mT).abs().amax()
            bound, what = _SYM_RTOL * scale, f"max |{name} - {name}^T|"
        else:
            k = torch.arange(t.shape[-1], dtype=t.dtype, device=t.device)
            z1, z2 = torch.cos(0.7 * k + 0.1), torch.sin(1.3 * k + 0.5)
            asym = ((t @ z1) @ z2 - (t @ z2) @ z1).abs().amax()
            bound = _SYM_RTOL * scale * z1.abs().sum() * z2.abs().sum()
            what = f"|z2^T ({name} - {name}^T) z1| for fixed probes z1, z2"
        if bool(asym > bound):
            raise ValueError(f"{name} must be symmetric; {what} = {asym.item():.3g} "
                             f"(max |entry| {scale.item():.3g}, shape {_shape(t)})")


def check_psd(name: str, t: Tensor) -> None:
    """Check symmetry and (approximate) positive semi-definiteness of a batch of matrices.

    Accepts singular matrices (``cov = 0`` included); rejects a negative diagonal entry or a smallest
    eigenvalue clearly below zero (the Cholesky of ``t + 1e-8 * max(diag t) * I`` must succeed).
    """
    check_symmetric(name, t)
    if t.numel() == 0:
        return
    with torch.no_grad():
        diag = torch.diagonal(t, dim1=-2, dim2=-1)
        scale = diag.abs().amax(-1).clamp_min(_SCALE_FLOOR)
        if bool((diag < -_PSD_RTOL * scale[..., None]).any()):
            raise ValueError(f"{name} must be positive semi-definite; it has a negative diagonal entry "
                             f"(min {diag.min().item():.3g}, shape {_shape(t)})")
        eye = torch.eye(t.shape[-1], dtype=t.dtype, device=t.device)
        _, info = torch.linalg.cholesky_ex(t + (_PSD_RTOL * scale)[..., None, None] * eye)
        if bool((info != 0).any()):
            raise ValueError(f"{name} must be positive semi-definite; its smallest eigenvalue is below "
                             f"-1e-8 * its scale (shape {_shape(t)})")


def check_gaussian(mean: object, cov: object, mean_name: str = "mean", cov_name: str = "cov",
                   validate: bool = True) -> tuple[Tensor, Tensor]:
    """Check a Gaussian ``(mean (..., D), cov (..., D, D))`` and broadcast the batch dimensions.

    Returns:
        ``mean: (*batch, D)`` and ``cov: (*batch, D, D)`` with a common (broadcast) batch shape.
    """
    if validate:
        check_tensor(mean_name, mean, min_ndim=1)
        check_tensor(cov_name, cov, min_ndim=2)
    if cov.shape[-1] != cov.shape[-2] or cov.shape[-1] != mean.shape[-1]:
        raise ValueError(f"{cov_name} must have shape (..., D, D) with D = {mean_name}.shape[-1] = "
                         f"{mean.shape[-1]}; got {mean_name} {_shape(mean)}, {cov_name} {_shape(cov)}")
    try:
        batch = torch.broadcast_shapes(mean.shape[:-1], cov.shape[:-2])
    except RuntimeError:
        raise ValueError(f"batch dimensions of {mean_name} {_shape(mean)} and {cov_name} {_shape(cov)} "
                         "do not broadcast") from None
    if validate:
        check_psd(cov_name, cov)
    d = mean.shape[-1]
    return mean.expand(*batch, d), cov.expand(*batch, d, d)


def check_index(name: str, idx: Sequence[int] | Tensor, dim: int, device: torch.device) -> Tensor:
    """Turn ``idx`` into a 1-D LongTensor of indices in ``[0, dim)`` (always checked: it is cheap)."""
    try:
        t = torch.as_tensor(idx, device=device)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"{name} must be a sequence of integer indices, got {idx!r}") from None
    if t.dim() != 1 or t.numel() == 0 or t.is_floating_point() or t.is_complex() or t.dtype == torch.bool:
        raise ValueError(f"{name} must be a non-empty 1-D sequence of integer indices, got {idx!r}")
    if bool((t < 0).any()) or bool((t >= dim).any()):
        raise ValueError(f"{name} entries must lie in [0, {dim}), got {t.tolist()}")
    return t.long()


def check_broadcast(name: str, t: Tensor, shape: tuple[int, ...]) -> Tensor:
    """Broadcast ``t`` to ``shape`` or raise naming ``name``."""
    try:
        return t.expand(shape) if _shape(t) != tuple(shape) else t
    except RuntimeError:
        raise ValueError(f"{name} of shape {_shape(t)} does not broadcast to {tuple(shape)}") from None
