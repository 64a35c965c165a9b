"""The configuration of an SPMT-PILCO run and its one validation.

:class:`AgentConfig` is everything that defines a run; it is saved with every checkpoint.
:func:`check_config` validates it against an env, once, at the agent's boundary, and returns it
normalised; :func:`check_act_inputs` is the one check of what the agent is asked to act on.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from spmt_rl import _checks as check
from spmt_rl.checker import spec_of
from spmt_rl.spec import GoalEnvSpec

from .policies import SQUASHES, check_increment, policy_class
from .targets import proposal_grid

__all__ = ["TARGET_PROPOSALS", "TARGET_STRATEGIES", "AgentConfig", "check_act_inputs", "check_config",
           "observation_parts", "spec_of"]

TARGET_STRATEGIES = ("utility", "round_robin", "random")
TARGET_PROPOSALS = (None, "worst_predicted")


@dataclass
class AgentConfig:
    """Everything that defines an SPMT-PILCO run (saved with every checkpoint).

    Attributes:
        training_targets: `(n, T)` training targets (the user's target coordinates, e.g. cart positions).
        target_cov: `(D, D)` target covariance ``Xi`` in state space (zeros: deterministic targets).
        policy: a name of :data:`~spmt_rl.agents.policies.POLICY_ALIASES`: ``"rbf"``, ``"affine"`` or
            ``"feedback"`` (error feedback on the cost's residual, with no offset:
            with ``policy_increment`` an integral controller that rests exactly at every target; a state
            without angles; :class:`~spmt_rl.agents.policies.FeedbackPolicy`).
        squash: the bounded output map, ``"sin"`` (the default) or ``"sat"`` (PILCO's ``gSat``).
        policy_increment: None (the policy sets the control) or ``s > 0``: the policy moves the last command,
            ``u = c + s u_max squash(v)``, which needs the command in the state (the spec's ``command_names``).
            It holds still where ``v = 0``, so it can reach targets past the training ones exactly
            (see :class:`~spmt_rl.agents.policies.Policy`).
        num_basis: RBF basis functions.
        horizon: prediction and rollout length in steps; None: the env's time limit.
        seed: seeds every random choice of the agent (not global RNGs).
        policy_iters: L-BFGS iterations per policy search.
        policy_stall_rtol: end a policy search early once its best objective has improved by less than
            this relative amount over the last ``policy_stall_iters`` iterations (None: always run
            ``policy_iters``). Past the first trials a warm-started search mostly polishes the previous
            policy, and this stops it once it does so by less than the model changes from trial to trial.
        policy_stall_iters: the window of that test, in L-BFGS iterations.
        policy_restarts: further searches per trial, each from the best parameters so far plus
            ``restart_noise * N(0, 1)`` on every parameter; the best objective wins (PILCO's local optima).
        restart_noise: standard deviation of those perturbations (in the parameters' own units).
        restart_trials: run the restarts only in the first ``restart_trials`` policy trials (None: in
            every trial). Later, the perturbations are still drawn, so the run's random stream, and
            with it every later choice, is what it would have been had the restarts run and lost.
        beam_size: policies carried through the first ``beam_trials`` policy trials (1: one, no beam). Each
            is searched from its own parameters in every trial (restarts included), under the same model,
            and the one with the best objective acts for that trial's rollout; after ``beam_trials`` the
            best is kept and the others dropped. PILCO's search is local, and which swing-up it settles
            in is decided in the first trials; policies started apart settle apart, and the model,
            shared, picks the best (:func:`~spmt_rl.agents.search.search_beam`). Each member costs a search per trial.
        beam_trials: the policy trials (counted from 0) with a beam.
        gp_iters: L-BFGS iterations per GP fit.
        target_selection: ``"utility"`` (Eq. 25), ``"round_robin"`` or ``"random"``.
        target_proposal: ``None`` (the training targets stay as given) or ``"worst_predicted"``: after
            each policy search the agent predicts, with its model, the expected cost sum of the current
            policy at candidate targets spread over the env's whole target range (Eq. 13 per target),
            and, once every training target is predicted at most ``proposal_start_cost`` per step, adds the
            worst candidate to the training targets if its predicted cost per step exceeds that of every
            training target by more than ``proposal_margin``, until there are ``max_training_targets``
            (:func:`~spmt_rl.agents.targets.propose_target`). The new
            target can take that trial's rollout, and every later search includes it; the trial budget
            stays the same.
        target_curriculum: 0 (off), or the policy trial (counted from 0) from which every training target
            is in the objective: before it, the targets join in rings of equal distance from their centre
            (the mean of the given targets, in grid-step units of the target range), nearest ring first,
            ring ``r`` of ``R`` at policy trial ``r * target_curriculum / (R - 1)``, rounded (halves up)
            (:func:`~spmt_rl.agents.targets.active_targets`). One policy learned near the centre, then stretched
            outwards, keeps one swing-up direction across the targets. Rollouts go to the active targets;
            ``target_proposal`` starts once all are in.
        approach_offset: `(T,)` offset in target coordinates that the policy aims at, on top of the target,
            for the first ``approach_steps`` steps of every rollout and prediction (an approach schedule:
            the arm holds the block above the tower before it places it, so that the first, coarsest move
            cannot press it into the tower); None: no schedule. The cost of the state a step reaches is
            measured from that step's aim, so the objective asks for the approach too. The shifted aims
            need not be targets the env admits (they are never reset targets).
        approach_steps: steps aimed at ``target + approach_offset`` (0: none; fewer than the horizon).
        proposal_candidates: candidate targets per target coordinate (a grid over the target range, the
            points the env admits; ``proposal_candidates ** T`` predictions per trial).
        max_training_targets: the most training targets ``target_proposal`` may grow the list to.
        proposal_start_cost: the predicted cost per step (the cost sum over the horizon) that every
            training target must be at or below before a target is proposed: the range is extended once the
            policy has learned its present targets, not while it still fails at them.
        proposal_margin: how much worse, in predicted cost per step, the worst candidate must be than the
            worst training target to be added.
        sparse_threshold, num_inducing: when and how the GP goes sparse.
        random_rollouts: rollouts with uniformly random actions before the first policy search.
        search_workers: processes that share each policy search's objective, the training targets cut
            into that many chunks (:mod:`spmt_rl.agents.workers`; 1: the agent's process alone). Two on
            a two-core machine, with ``threads=1``. The result depends on it at rounding level, so it is
            part of the configuration.
        threads: torch threads per process, set when :meth:`~spmt_rl.agents.SPMTPILCO.learn` starts (None: leave torch's
            setting). Saved with the configuration, so a resumed run computes as the original did.
        compile: run the policy search's propagation steps through ``torch.compile``
            (:class:`~spmt_rl.agents.propagation.Propagator`): faster per evaluation after a one-off
            compilation per process (measured in ``docs/results/benchmarks.md``); needs a C++ compiler
            (without one, a warning and the eager step). It changes the objective at rounding level, so
            it is part of the configuration. Predictions outside the search stay eager.
        extra: free-form notes carried with the run (not used by the agent).
    """

    training_targets: list[list[float]]
    target_cov: list[list[float]] | None = None
    policy: str = "rbf"
    squash: str = "sin"
    policy_increment: float | None = None
    num_basis: int = 100
    horizon: int | None = None
    seed: int = 0
    policy_iters: int = 50
    policy_stall_rtol: float | None = None
    policy_stall_iters: int = 10
    policy_restarts: int = 0
    restart_noise: float = 0.1
    restart_trials: int | None = None
    beam_size: int = 1
    beam_trials: int = 0
    gp_iters: int = 100
    target_selection: str = "utility"
    target_curriculum: int = 0
    target_proposal: str | None = None
    approach_offset: list[float] | None = None
    approach_steps: int = 0
    proposal_candidates: int = 13
    max_training_targets: int = 8
    proposal_start_cost: float = 0.3
    proposal_margin: float = 0.05
    sparse_threshold: int = 300
    num_inducing: int = 300
    random_rollouts: int = 1
    search_workers: int = 1
    threads: int | None = None
    compile: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


def _positive(name: str, value) -> int:
    return check.count(name, value, "a positive integer", lambda v: v >= 1)


def _non_negative(name: str, value, optional: bool = False) -> int | None:
    if optional and value is None:
        return None
    return check.count(name, value, f"{'None or ' if optional else ''}a non-negative integer", lambda v: v >= 0)


def _non_negative_float(name: str, value, optional: bool = False, unit: str = "") -> float | None:
    if optional and value is None:
        return None
    return float(check.real(name, value, f"{'None or ' if optional else ''}a finite number >= 0{unit}",
                            lambda v: v >= 0))


def check_config(cfg: AgentConfig, env) -> AgentConfig:
    """The one validation of an agent's configuration for ``env``; returns it normalised (targets `(n, T)`
    lists, ``Xi`` an exactly symmetric `(D, D)` list, the horizon resolved).

    Raises:
        TypeError: ``env`` has no ``goal_spec``; a setting of the wrong type (a count that is no integer, a
            number that is a string or a bool), naming it.
        ValueError: a setting out of range, naming it, its value and what is accepted.
    """
    spec = spec_of(env)
    if len(cfg.training_targets) == 0:
        raise ValueError("training_targets must not be empty")
    targets = []
    for i, t in enumerate(cfg.training_targets):  # each as given: a bool or a string is no target
        try:
            targets.append(spec.check_target(t))
        except (TypeError, ValueError) as e:
            raise type(e)(f"training_targets[{i}]: {e}") from None
    targets = np.array(targets)
    xi = spec.check_target_cov(cfg.target_cov)
    limit = getattr(getattr(env, "spec", None), "max_episode_steps", None)
    horizon = cfg.horizon if cfg.horizon is not None else limit
    if horizon is None:
        raise ValueError("horizon: the env has no time limit (make it with gym.make), so pass horizon=")
    horizon = _positive("horizon", horizon)
    if limit is not None and horizon > limit:
        raise ValueError(f"horizon {horizon} exceeds the env's time limit of {limit} steps")
    policy = policy_class(cfg.policy)
    policy.check_spec(spec)
    check.choice("squash", cfg.squash, SQUASHES)
    increment = check_increment(cfg.policy_increment, spec, "policy_increment")
    check.choice("target_selection", cfg.target_selection, TARGET_STRATEGIES)
    for name in ("num_basis", "policy_iters", "policy_stall_iters", "gp_iters", "sparse_threshold", "num_inducing",
                 "random_rollouts", "search_workers", "proposal_candidates", "max_training_targets", "beam_size"):
        _positive(name, getattr(cfg, name))
    _non_negative("target_curriculum", cfg.target_curriculum)
    _non_negative("beam_trials", cfg.beam_trials)
    if (cfg.beam_size > 1) != (cfg.beam_trials > 0):
        raise ValueError("beam_size and beam_trials go together: beam_size > 1 with beam_trials >= 1, or "
                         f"beam_size 1 with beam_trials 0; got {cfg.beam_size!r} and {cfg.beam_trials!r}")
    if cfg.beam_size > 1 and not policy.random_start:
        raise ValueError(f"beam_size > 1 needs a policy that starts at random, such as the RBF policy: every new "
                         f"{cfg.policy} policy is the same, so every member of the beam would start, and stay, alike")
    check.choice("target_proposal", cfg.target_proposal, [p for p in TARGET_PROPOSALS if p], allow_none=True)
    if cfg.target_proposal is not None:
        if cfg.proposal_candidates < 2:
            raise ValueError(f"proposal_candidates must be at least 2, got {cfg.proposal_candidates}")
        if len(targets) > cfg.max_training_targets:
            raise ValueError(f"max_training_targets ({cfg.max_training_targets}) is below the "
                             f"{len(targets)} training targets given")
        for name in ("proposal_start_cost", "proposal_margin"):
            _non_negative_float(name, getattr(cfg, name), unit=" (cost per step)")
        if len(proposal_grid(spec, cfg.proposal_candidates)) == 0:
            raise ValueError(f"target_proposal: none of the {cfg.proposal_candidates}-point grid's targets over "
                             f"[{spec.target_low.tolist()}, {spec.target_high.tolist()}] is admissible in this env")
    steps = check.count("approach_steps", cfg.approach_steps, f"an integer in [0, {horizon}) (the horizon)",
                        lambda v: 0 <= v < horizon)
    offset = cfg.approach_offset
    if (offset is None) != (steps == 0):
        raise ValueError("approach_offset and approach_steps go together: both set (an offset and at least one "
                         f"step) or neither; got {offset!r} and {cfg.approach_steps!r}")
    if offset is not None:
        offset = check.real_array("approach_offset", offset, f"{spec.target_dim} real numbers {spec.target_names}",
                                  lambda s: int(np.prod(s)) == spec.target_dim).reshape(-1).tolist()
    if cfg.threads is not None:
        _positive("threads", cfg.threads)
    compile_ = check.flag("compile", cfg.compile)
    _non_negative_float("policy_stall_rtol", cfg.policy_stall_rtol, optional=True)
    _non_negative("restart_trials", cfg.restart_trials, optional=True)
    _non_negative("seed", cfg.seed)
    _non_negative("policy_restarts", cfg.policy_restarts)
    _non_negative_float("restart_noise", cfg.restart_noise)
    return replace(cfg, training_targets=targets.tolist(), target_cov=xi.tolist(), horizon=horizon, seed=int(cfg.seed),
                   approach_offset=offset, approach_steps=steps, policy_increment=increment, compile=compile_)


def check_act_inputs(spec: GoalEnvSpec, cfg: AgentConfig, state, target) -> tuple[np.ndarray, np.ndarray]:
    """The agent's acting inputs, checked: states `(D,)`/`(B, D)` and targets `(T,)`/`(B, T)` as float64, finite,
    the targets within the env's range widened by the approach offset (``cfg.approach_offset``: rollouts show
    the policy its approach aims). ``ValueError`` otherwise."""
    try:
        x = np.asarray(state, dtype=np.float64)
        t = np.asarray(target, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"state and target must be arrays of numbers, got {state!r} and {target!r}") from None
    if x.shape[-1:] != (spec.state_dim,) or t.shape[-1:] != (spec.target_dim,) or x.ndim > 2 or t.ndim > 2:
        raise ValueError(f"state must be ({spec.state_dim},) or (B, {spec.state_dim}) and target "
                         f"({spec.target_dim},) or (B, {spec.target_dim}); got {x.shape} and {t.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"state (the observation) holds NaN or inf: {x.tolist() if x.size < 20 else '...'}")
    off = np.zeros(spec.target_dim) if cfg.approach_offset is None else np.array(cfg.approach_offset)
    lo, hi = spec.target_low + np.minimum(off, 0), spec.target_high + np.maximum(off, 0)
    if not np.all(np.isfinite(t)) or np.any(t < lo) or np.any(t > hi):
        raise ValueError(f"target must be finite and within [{lo.tolist()}, {hi.tolist()}], got "
                         f"{t.tolist() if t.size < 20 else '...'}")
    return x, t


def observation_parts(observation) -> tuple[object, np.ndarray]:
    """``(state, desired_goal)`` of a ``Dict`` observation (single or batched), the goal as float64; ``ValueError``
    naming the missing entries and the ones given, for anything else."""
    is_dict = isinstance(observation, Mapping)
    missing = [k for k in ("observation", "desired_goal") if not is_dict or k not in observation]
    if missing:
        given = sorted(map(str, observation)) if is_dict else type(observation).__name__
        raise ValueError(f"predict needs a dict observation with 'observation' and 'desired_goal' entries; "
                         f"missing {missing}, given {given}")
    return observation["observation"], np.asarray(observation["desired_goal"], dtype=np.float64)
