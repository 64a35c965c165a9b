"""Which targets a policy search sees, and which one the next rollout goes to.

* :func:`select_target`: the rollout's target, by Eq. 25's utility (the predicted state uncertainty,
  :func:`target_utilities`), in turn, or at random.
* :func:`active_targets`: the training targets of the next search; all of them, except during a
  curriculum (:func:`target_rings`: the targets join in rings from their centre outwards).
* :func:`approach_offsets`: where the policy aims, step by step, during an approach schedule.
* :func:`propose_target`: active target proposal: the worst-predicted target of a grid over the env's
  range (:func:`proposal_grid`) joins the training targets.

Pure functions of the configuration, the spec and the predictions; the learner
(:class:`~spmt_rl.agents.SPMTPILCO`) calls them and keeps the state.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from spmt_rl.spec import GoalEnvSpec

__all__ = ["active_targets", "approach_offsets", "proposal_grid", "propose_target", "select_target", "target_rings",
           "target_scale", "target_utilities"]

#: ``predict(targets (m, T)) -> {"cost_mean": (m, H), ...}``: the current policy's predicted trajectories
Predict = Callable[[np.ndarray], dict[str, np.ndarray]]


def proposal_grid(spec: GoalEnvSpec, per_coordinate: int) -> np.ndarray:
    """`(n, T)` candidate targets of ``target_proposal``: ``per_coordinate`` evenly spaced values per target
    coordinate over ``[target_low, target_high]``, every combination the env admits, in grid order
    (:meth:`GoalEnvSpec.target_grid <spmt_rl.spec.GoalEnvSpec.target_grid>`)."""
    return spec.target_grid(per_coordinate)


def target_scale(spec: GoalEnvSpec, steps: int = 1) -> np.ndarray:
    """`(T,)` one ``steps``-th of the target range per coordinate (1 where the range is a point): the unit in
    which the curriculum's rings and the proposal's grid measure distances between targets."""
    span = (spec.target_high - spec.target_low) / steps
    return np.where(span > 0, span, 1.0)


def target_rings(spec: GoalEnvSpec, targets: np.ndarray) -> np.ndarray:
    """`(n,)` ring index of each target for ``target_curriculum``: targets ranked by their distance from the
    targets' mean, measured per coordinate in units of the target range (``target_high - target_low``),
    equal distances (to 1e-9) sharing a ring; 0 is the nearest."""
    targets = np.asarray(targets, dtype=np.float64)
    d = np.linalg.norm((targets - targets.mean(0)) / target_scale(spec), axis=-1)
    levels = np.unique(np.round(d, 9))
    return np.searchsorted(levels, np.round(d, 9))


def active_targets(spec: GoalEnvSpec, targets: np.ndarray, curriculum: int, policy_trials_done: int) -> np.ndarray:
    """Indices (ascending) of the training targets `(n, T)` the next policy search uses: all of them, except
    during a ``curriculum`` (the agent's ``target_curriculum``, before that many policy trials are done):
    ring ``r`` of ``R`` (:func:`target_rings`) joins at policy trial ``r * curriculum / (R - 1)``, rounded
    (halves up)."""
    n = len(targets)
    if curriculum == 0 or policy_trials_done >= curriculum or n == 1:
        return np.arange(n)
    ring = target_rings(spec, targets)
    rings = ring.max() + 1
    if rings == 1:
        return np.arange(n)
    joins = np.floor(np.arange(rings) * curriculum / (rings - 1) + 0.5)  # halves round up
    return np.flatnonzero(joins[ring] <= policy_trials_done)


def approach_offsets(config, target_dim: int) -> np.ndarray | None:
    """`(H, T)` offset of the policy's aim from the target at each step of the horizon: the configuration's
    ``approach_offset`` for its first ``approach_steps`` steps, 0 after; None without an approach schedule."""
    if config.approach_offset is None:
        return None
    off = np.zeros((config.horizon, target_dim))
    off[: config.approach_steps] = config.approach_offset
    return off


def target_utilities(state_covs: np.ndarray) -> np.ndarray:
    """Eq. 25: ``U(tau_i) = sum_t |Sigma_t | tau_i|`` over a predicted trajectory, `(n,)`.

    Args:
        state_covs: `(n, H + 1, D, D)` predicted state covariances of ``n`` targets (the start's first).
    """
    return np.clip(np.linalg.det(state_covs[:, 1:]), 0, None).sum(-1)


def select_target(rule: str, trial: int, state_covs: np.ndarray, rng: np.random.Generator
                  ) -> tuple[int, np.ndarray | None]:
    """Index (into the ``n`` targets of ``state_covs`` `(n, H + 1, D, D)`) of the next rollout's target, and
    the utilities (``"utility"`` only): ``"utility"`` draws it with probabilities proportional to
    :func:`target_utilities` (uniform where they are all zero), ``"round_robin"`` takes ``trial % n``,
    ``"random"`` draws it uniformly; the draws come from ``rng``."""
    n = len(state_covs)
    if rule == "round_robin":
        return trial % n, None
    if rule == "random":
        return int(rng.integers(n)), None
    u = target_utilities(state_covs)
    total = u.sum()
    probs = u / total if total > 0 and np.isfinite(total) else np.full(n, 1.0 / n)
    return int(rng.choice(n, p=probs)), u


def propose_target(config, spec: GoalEnvSpec, predict: Predict, train_cost_sums: np.ndarray) -> dict[str, Any]:
    """Active target proposal (``target_proposal="worst_predicted"``): score the candidate targets
    (:func:`proposal_grid`) by the current policy's predicted expected cost sum, and propose the worst one
    if every training target is predicted at most ``proposal_start_cost`` per step, the candidate's
    predicted cost per step exceeds the worst training target's by more than ``proposal_margin``, it lies
    off the training targets (by at least half a grid step in some coordinate) and there is room
    (``max_training_targets``).

    Args:
        config: the agent's :class:`~spmt_rl.agents.AgentConfig`.
        predict: the current policy's predicted trajectories at given targets, under the current model.
        train_cost_sums: `(n,)` predicted cost sums at the training targets.

    Returns:
        ``proposal_candidates`` `(m, T)`, ``proposal_cost_sums`` `(m,)`, ``proposed_target`` (the target to
        add, `(T,)`, or None; then also ``proposed_index`` into the candidates) and ``proposal_prediction``,
        the candidates' predicted trajectories.
    """
    training = np.asarray(config.training_targets, dtype=np.float64)
    candidates = proposal_grid(spec, config.proposal_candidates)
    pred = predict(candidates)
    sums = pred["cost_mean"].sum(-1)
    step = target_scale(spec, config.proposal_candidates - 1)
    gap = np.abs(candidates[:, None, :] - training[None]) / step  # (m, n, T) in grid steps
    off = (gap.max(-1) >= 0.5).all(-1)  # (m,)
    out: dict[str, Any] = {"proposal_candidates": candidates, "proposal_cost_sums": sums,
                           "proposed_target": None, "proposal_prediction": pred}
    worst_train = np.max(train_cost_sums) / config.horizon
    if not off.any() or len(training) >= config.max_training_targets or worst_train > config.proposal_start_cost:
        return out
    j = int(np.flatnonzero(off)[np.argmax(sums[off])])
    if sums[j] / config.horizon - worst_train > config.proposal_margin:
        out["proposed_target"] = candidates[j]
        out["proposed_index"] = j
    return out
