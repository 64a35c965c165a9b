"""Keeping predictions under a sparse GP sound.

A sparse GP whose inducing-point kernel matrix is singular to machine precision makes moment matching
fail, or worse, return indefinite covariances and so wrong expected costs without failing.
:func:`stabilise_model` is the fallback once something has failed (a relative jitter on that matrix,
kept for the rest of the run); :func:`check_definite` is the record of every trial's predicted
covariances that makes the silent case visible.
"""

from __future__ import annotations

import warnings

import numpy as np

from spmt_rl.gp import GPModel

__all__ = ["FALLBACK_INDUCING_JITTER", "INDEFINITE_TOLERANCE", "VANISHED", "check_definite", "stabilise_model"]

#: relative jitter put on the sparse GP's inducing-point matrix once a prediction under it has failed (kept after)
FALLBACK_INDUCING_JITTER = 1e-8
#: a predicted state covariance whose smallest eigenvalue is below -this times its largest is reported
INDEFINITE_TOLERANCE = 1e-9
#: the scale, relative to the largest predicted covariance, below which one counts as vanished
VANISHED = 1e-9


def stabilise_model(model: GPModel, what: str) -> bool:
    """After ``what`` failed under ``model``: jitter the sparse GP's inducing-point matrix by
    :data:`FALLBACK_INDUCING_JITTER` (relative, see :attr:`spmt_rl.gp.GPModel.inducing_jitter`), with a
    warning; the caller repeats what failed. The jitter stays for the rest of the run and is saved with
    every checkpoint. False (nothing done) for a full GP, or when the jitter is already that large.
    """
    if not model.is_sparse or model.inducing_jitter >= FALLBACK_INDUCING_JITTER:
        return False
    warnings.warn(f"{what} failed under the sparse GP model, most likely because its inducing-point kernel "
                  "matrix is singular to machine precision. From now on that matrix is jittered by "
                  f"{FALLBACK_INDUCING_JITTER:g} relative to its diagonal; trying again", RuntimeWarning,
                  stacklevel=4)  # fmt: skip
    model.inducing_jitter = FALLBACK_INDUCING_JITTER
    return True


def check_definite(covs: np.ndarray, trial: int) -> float:
    """The smallest eigenvalue of the predicted state covariances `(..., D, D)` relative to each one's largest
    (over all targets and steps); warns if it is below ``-INDEFINITE_TOLERANCE``.

    A covariance that has all but vanished (a closed loop that holds the state at a fixed point), whose largest
    eigenvalue is below :data:`VANISHED` times the largest of all of them, is measured against that floor
    instead: its eigenvalues are round-off of the others' size, not a sign of lost definiteness."""
    eig = np.linalg.eigvalsh(covs)
    top = eig[..., -1]
    floor = max(VANISHED * float(top.max(initial=0.0)), np.finfo(np.float64).tiny)
    worst = float((eig[..., 0] / np.maximum(top, floor)).min())
    if worst < -INDEFINITE_TOLERANCE:
        warnings.warn(f"trial {trial}: a predicted state covariance is indefinite (smallest eigenvalue {worst:.1e} "
                      "times its largest): moment matching has lost precision, so the predicted costs are "
                      "unreliable. A sparse GP with a singular inducing-point matrix does this (see "
                      "GPModel.inducing_jitter)", RuntimeWarning, stacklevel=3)  # fmt: skip
    return worst
