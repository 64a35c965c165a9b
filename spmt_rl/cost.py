"""The saturating cost, defined once.

Every cost in the package, an env's ``info["cost"]``, :meth:`GoalEnvSpec.cost
<spmt_rl.spec.GoalEnvSpec.cost>` and the expected cost the policy search minimises, is

    c = 1 - exp(-q / (2 w^2)),        q = (z - z*)^T W (z - z*) >= 0,

a squared distance ``q`` of the augmented state ``z`` from the target's ``z*``, weighed by ``W``
(the spec's ``cost_weight``), and the width ``w`` (``cost_width``). :func:`saturating` is its value,
for any ``q`` an env computes (a tip distance, a block's offset); :func:`cost_matrix` is the ``W / w^2``
that the analytic moments :func:`spmt_rl.moments.saturating_cost` take, so that the expected cost of a
Gaussian state is the expectation of exactly this function (checked against Monte Carlo in the tests).
"""

from __future__ import annotations

import numpy as np

__all__ = ["cost_matrix", "saturating"]


def saturating(sq_distance, width: float) -> np.ndarray:
    """The saturating cost ``1 - exp(-q / (2 w^2))`` of squared distances ``q`` `(...)` (numpy, broadcasting)."""
    return 1.0 - np.exp(-0.5 * np.asarray(sq_distance, dtype=np.float64) / width**2)


def cost_matrix(weight: np.ndarray, width: float) -> np.ndarray:
    """``W / w^2`` `(E, E)`: the weight of the cost's exponent, ``c = 1 - exp(-(z - z*)^T (W / w^2) (z - z*) / 2)``,
    as :func:`spmt_rl.moments.saturating_cost` takes it."""
    return np.asarray(weight, dtype=np.float64) / width**2
