"""Analytic moment matching: Gaussian in, Gaussian out (formulas in ``docs/guide/moments.md``).

Every transform takes a Gaussian ``mean: (..., D)``, ``cov: (..., D, D)`` with any leading batch
dimensions (broadcast between the two) and returns ``(M, V, C)``: the output mean ``(..., E)``, the
output covariance ``(..., E, E)`` and the input-output cross-covariance ``C = cov[x, y]: (..., D, E)``.
With ``solved_cross=True`` the third output is ``S^{-1} C`` instead (the expected Jacobian, computed
analytically, also for singular ``S``); :func:`join` uses it to append an output to a larger Gaussian
(see :mod:`spmt_rl.moments.joining`).

Conventions:
    * float64 only: every tensor argument must be ``torch.float64`` (a ``ValueError`` otherwise; no
      silent casts). Python scalars are accepted where a scalar is documented.
    * ``validate=True`` (default) checks shapes, dtype, finiteness, positivity of lengthscales and
      variances, symmetry and (cheaply, with one batched ``cholesky_ex``) positive semi-definiteness
      of covariances; each failure raises ``ValueError`` naming the argument. ``validate=False``
      skips all but the shape checks needed to run.
    * Only the symmetric part of an input covariance is used by the GP kernel.
"""

from spmt_rl.moments.gp import (
    GPFactors,
    PreparedGP,
    gp_factors,
    gp_moments,
    gp_moments_from_factors,
    gp_moments_prepared,
    prepare_gp,
)
from spmt_rl.moments.joining import cross_cov, join, marginal
from spmt_rl.moments.transforms import (
    affine_moments,
    sat_moments,
    saturating_cost,
    sin_moments,
    state_target_joint,
    trig_moments,
)

__all__ = [
    "GPFactors",
    "PreparedGP",
    "affine_moments",
    "cross_cov",
    "gp_factors",
    "gp_moments",
    "gp_moments_from_factors",
    "gp_moments_prepared",
    "join",
    "marginal",
    "prepare_gp",
    "saturating_cost",
    "sat_moments",
    "sin_moments",
    "state_target_joint",
    "trig_moments",
]
