"""SPMT-PILCO: one target-conditioned policy learned by PILCO for several training targets.

Algorithm 1 of the paper with the multiple-target objective (Eqs. 11-13) and target selection
(Eq. 25)::

    agent = SPMTPILCO(env, training_targets=[-1, -0.5, 0, 0.5, 1], target_cov=Xi, policy="rbf", seed=0,
                      log_dir="runs/exp1")
    agent.learn(n_trials=20)                 # random rollout, then fit GP -> policy search -> rollout
    action, _ = agent.predict(obs)           # uses obs["desired_goal"] as the target
    agent.save("runs/exp1/agent.pt"); agent = SPMTPILCO.load("runs/exp1/agent.pt", env)

With a ``log_dir``, every trial is logged to TensorBoard and checkpointed atomically there
(``checkpoint.pt``, :mod:`spmt_rl.agents.checkpoint`); ``SPMTPILCO.load`` of that checkpoint
followed by ``learn`` continues exactly where it stopped. Progress, logging and checkpoints are
callbacks (:mod:`spmt_rl.agents.callbacks`).
"""

from __future__ import annotations

import logging
import math
import os
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from spmt_rl._checks import contains_bool
from spmt_rl.data import transition_dataset
from spmt_rl.gp import GPModel
from spmt_rl.optim import minimize_lbfgs
from spmt_rl.rollout import rollout
from spmt_rl.spec import GoalEnvSpec

from .callbacks import CheckpointCallback, ProgressCallback, TensorBoardCallback
from .checkpoint import hold_run_dir, previous_checkpoint, read_checkpoint, restore_agent, save_checkpoint
from .policies import SQUASHES, Policy, PolicyFeatures, check_feedback, check_increment, make_policy
from .propagation import Propagator, Trajectory
from .workers import ObjectiveWorkers

__all__ = ["AgentConfig", "SPMTPILCO", "check_config"]

log = logging.getLogger(__name__)
_DT = torch.float64
TARGET_STRATEGIES = ("utility", "round_robin", "random")
TARGET_PROPOSALS = (None, "worst_predicted")
POLICIES = ("rbf", "affine", "feedback")
#: relative jitter put on the sparse GP's inducing-point matrix once a prediction under it has failed (kept after)
FALLBACK_INDUCING_JITTER = 1e-8
#: a predicted state covariance whose smallest eigenvalue is below -this times its largest is reported
INDEFINITE_TOLERANCE = 1e-9

Callback = Callable[["SPMTPILCO", str, dict], "bool | None"]


@dataclass
class AgentConfig:
    """Everything that defines an SPMT-PILCO run (saved with every checkpoint).

    Attributes:
        training_targets: `(n, T)` training targets (the user's target coordinates, e.g. cart positions).
        target_cov: `(D, D)` target covariance ``Xi`` in state space (zeros: deterministic targets).
        policy: ``"rbf"``, ``"affine"`` or ``"feedback"`` (error feedback on the cost's residual, with no offset:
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
            shared, picks the best (:meth:`SPMTPILCO.search_beam`). Each member costs a search per trial.
        beam_trials: the policy trials (counted from 0) with a beam.
        gp_iters: L-BFGS iterations per GP fit.
        target_selection: ``"utility"`` (Eq. 25), ``"round_robin"`` or ``"random"``.
        target_proposal: ``None`` (the training targets stay as given) or ``"worst_predicted"``: after
            each policy search the agent predicts, with its model, the expected cost sum of the current
            policy at candidate targets spread over the env's whole target range (Eq. 13 per target),
            and, once every training target is predicted at most ``proposal_start_cost`` per step, adds the
            worst candidate to the training targets if its predicted cost per step exceeds that of every
            training target by more than ``proposal_margin``, until there are ``max_training_targets``
            (:meth:`SPMTPILCO.propose_target`). The new
            target can take that trial's rollout, and every later search includes it; the trial budget
            stays the same.
        target_curriculum: 0 (off), or the policy trial (counted from 0) from which every training target
            is in the objective: before it, the targets join in rings of equal distance from their centre
            (the mean of the given targets, in grid-step units of the target range), nearest ring first,
            ring ``r`` of ``R`` at policy trial ``r * target_curriculum / (R - 1)``, rounded (halves up)
            (:meth:`SPMTPILCO.active_targets`). One policy learned near the centre, then stretched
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
        threads: torch threads per process, set when :meth:`SPMTPILCO.learn` starts (None: leave torch's
            setting). Saved with the configuration, so a resumed run computes as the original did.
        compile: run the policy search's propagation steps through ``torch.compile``
            (:class:`~spmt_rl.agents.propagation.Propagator`): about 0.45-0.85x the time per evaluation
            after a one-off compilation per process (50-95 s, 15-35 s from inductor's cache on disk);
            needs a C++ compiler (without one, a
            warning and the eager step). It changes the objective at rounding level, so it is part of
            the configuration. Predictions outside the search stay eager.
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


def _spec_of(env) -> GoalEnvSpec:
    spec = getattr(getattr(env, "unwrapped", env), "goal_spec", None)
    if not isinstance(spec, GoalEnvSpec):
        raise TypeError("env must expose unwrapped.goal_spec (a spmt_rl.spec.GoalEnvSpec)")
    return spec


def _count(name: str, value, minimum: int = 1, optional: bool = False) -> int | None:
    """``value`` as an int, checked to be an integer (not a bool) of at least ``minimum`` (0 or 1), or None
    where ``optional``."""
    if optional and value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        kind = "a positive integer" if minimum == 1 else "a non-negative integer"
        raise ValueError(f"{name} must be {'None or ' if optional else ''}{kind}, got {value!r}")
    return int(value)


def _non_negative_float(name: str, value, optional: bool = False, unit: str = "") -> float | None:
    if optional and value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating) \
            or not np.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be {'None or ' if optional else ''}a finite number >= 0{unit}, got {value!r}")
    return float(value)


def check_config(cfg: AgentConfig, env) -> AgentConfig:
    """The one validation of an agent's configuration for ``env``; returns it normalised (targets `(n, T)`
    lists, ``Xi`` an exactly symmetric `(D, D)` list, the horizon resolved).

    Raises:
        TypeError: ``env`` has no ``goal_spec``.
        ValueError: a setting out of range, naming it, its value and what is accepted.
    """
    spec = _spec_of(env)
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
    horizon = _count("horizon", horizon)
    if limit is not None and horizon > limit:
        raise ValueError(f"horizon {horizon} exceeds the env's time limit of {limit} steps")
    if cfg.policy not in POLICIES:
        raise ValueError(f"unknown policy {cfg.policy!r}; choose one of {POLICIES}")
    if cfg.policy == "feedback":
        check_feedback(spec)
    if cfg.squash not in SQUASHES:
        raise ValueError(f"unknown squash {cfg.squash!r}; choose one of {SQUASHES}")
    increment = check_increment(cfg.policy_increment, spec, "policy_increment")
    if cfg.target_selection not in TARGET_STRATEGIES:
        raise ValueError(f"target_selection must be one of {TARGET_STRATEGIES}, got {cfg.target_selection!r}")
    for name in ("num_basis", "policy_iters", "policy_stall_iters", "gp_iters", "sparse_threshold", "num_inducing",
                 "random_rollouts", "search_workers", "proposal_candidates", "max_training_targets", "beam_size"):
        _count(name, getattr(cfg, name))
    _count("target_curriculum", cfg.target_curriculum, minimum=0)
    if isinstance(cfg.beam_trials, bool) or not isinstance(cfg.beam_trials, int | np.integer) or cfg.beam_trials < 0 \
            or (cfg.beam_size > 1) != (cfg.beam_trials > 0):
        raise ValueError("beam_size and beam_trials go together: beam_size > 1 with beam_trials >= 1, or "
                         f"beam_size 1 with beam_trials 0; got {cfg.beam_size!r} and {cfg.beam_trials!r}")
    if cfg.beam_size > 1 and cfg.policy != "rbf":
        raise ValueError(f"beam_size > 1 needs the RBF policy: the {cfg.policy} policy starts at zero, so every member "
                         "of the beam would start, and stay, the same")
    if cfg.target_proposal not in TARGET_PROPOSALS:
        raise ValueError(f"target_proposal must be one of {TARGET_PROPOSALS}, got {cfg.target_proposal!r}")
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
    offset = cfg.approach_offset
    if isinstance(cfg.approach_steps, bool) or not isinstance(cfg.approach_steps, int | np.integer) \
            or not 0 <= cfg.approach_steps < horizon:
        raise ValueError(f"approach_steps must be an integer in [0, {horizon}) (the horizon), "
                         f"got {cfg.approach_steps!r}")
    if (offset is None) != (cfg.approach_steps == 0):
        raise ValueError("approach_offset and approach_steps go together: both set (an offset and at least one "
                         f"step) or neither; got {offset!r} and {cfg.approach_steps!r}")
    if offset is not None:
        try:
            offset = np.asarray(offset, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"approach_offset must be {spec.target_dim} real numbers, got {cfg.approach_offset!r}") \
                from None
        if offset.shape != (spec.target_dim,) or not np.all(np.isfinite(offset)) or contains_bool(cfg.approach_offset):
            raise ValueError(f"approach_offset must be {spec.target_dim} finite real numbers {spec.target_names}, "
                             f"got {cfg.approach_offset!r}")
        offset = offset.tolist()
    _count("threads", cfg.threads, optional=True)
    if not isinstance(cfg.compile, bool):
        raise ValueError(f"compile must be True or False, got {cfg.compile!r}")
    _non_negative_float("policy_stall_rtol", cfg.policy_stall_rtol, optional=True)
    _count("restart_trials", cfg.restart_trials, minimum=0, optional=True)
    _count("seed", cfg.seed, minimum=0)
    _count("policy_restarts", cfg.policy_restarts, minimum=0)
    _non_negative_float("restart_noise", cfg.restart_noise)
    return replace(cfg, training_targets=targets.tolist(), target_cov=xi.tolist(), horizon=horizon, seed=int(cfg.seed),
                   approach_offset=offset, approach_steps=int(cfg.approach_steps),
                   policy_increment=increment)


def proposal_grid(spec: GoalEnvSpec, per_coordinate: int) -> np.ndarray:
    """`(n, T)` candidate targets of ``target_proposal``: ``per_coordinate`` evenly spaced values per target
    coordinate over ``[target_low, target_high]``, every combination the env admits
    (:meth:`GoalEnvSpec.check_target`), in grid order."""
    axes = [np.linspace(lo, hi, per_coordinate) for lo, hi in zip(spec.target_low, spec.target_high, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, spec.target_dim)
    keep = []
    for g in grid:
        try:
            spec.check_target(g)
        except ValueError:
            continue
        keep.append(g)
    return np.array(keep, dtype=np.float64).reshape(-1, spec.target_dim)


def _target_scale(spec: GoalEnvSpec, steps: int = 1) -> np.ndarray:
    """`(T,)` one ``steps``-th of the target range per coordinate (1 where the range is a point): the unit in
    which the curriculum's rings and the proposal's grid measure distances between targets."""
    span = (spec.target_high - spec.target_low) / steps
    return np.where(span > 0, span, 1.0)


def target_rings(spec: GoalEnvSpec, targets: np.ndarray) -> np.ndarray:
    """`(n,)` ring index of each target for ``target_curriculum``: targets ranked by their distance from the
    targets' mean, measured per coordinate in units of the target range (``target_high - target_low``),
    equal distances (to 1e-9) sharing a ring; 0 is the nearest."""
    targets = np.asarray(targets, dtype=np.float64)
    d = np.linalg.norm((targets - targets.mean(0)) / _target_scale(spec), axis=-1)
    levels = np.unique(np.round(d, 9))
    return np.searchsorted(levels, np.round(d, 9))


class SPMTPILCO:
    """Multiple-target PILCO agent in the Stable-Baselines3 style (see the module docstring).

    Args:
        env: a goal-conditioned env exposing ``unwrapped.goal_spec`` (:class:`GoalEnvSpec`).
        training_targets: sequence of targets (scalars for 1-D targets, or `(n, T)`).
        target_cov: `(D, D)` target covariance in state space, or None for zeros.
        policy: ``"rbf"`` (default, 100 basis functions), ``"affine"`` or ``"feedback"``.
        horizon: steps per rollout and prediction (default: the env's time limit).
        seed: seed of the agent's random choices.
        log_dir: run directory for TensorBoard logs and checkpoints (None: no logging, no checkpoints).
        progress: show progress bars.
        device: where the model, the policy and the predictions live (default: the CPU; e.g. ``"cuda"``).
            Rollouts and the data they produce stay NumPy arrays, converted at the env boundary.
        **config: further :class:`AgentConfig` fields.
    """

    def __init__(
        self,
        env,
        training_targets: Sequence,
        target_cov=None,
        policy: str = "rbf",
        horizon: int | None = None,
        seed: int = 0,
        log_dir: str | os.PathLike | None = None,
        progress: bool = True,
        device: torch.device | str | None = None,
        **config,
    ):
        unknown = set(config) - set(AgentConfig.__dataclass_fields__)
        if unknown:
            raise TypeError(f"unknown agent settings {sorted(unknown)}; see AgentConfig")
        cfg = AgentConfig(training_targets=list(training_targets), target_cov=target_cov, policy=policy,
                          horizon=horizon, seed=seed, **config)  # fmt: skip
        spec = _spec_of(env)
        self.config = check_config(cfg, env)
        self.env, self.spec = env, spec
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self.progress = progress
        self.device = torch.device("cpu" if device is None else device)
        self.generator = torch.Generator(self.device).manual_seed(self.config.seed)
        self.np_rng = np.random.default_rng(self.config.seed)
        self.target_cov = torch.tensor(self.config.target_cov, dtype=_DT, device=self.device)
        self.features = PolicyFeatures(spec)
        self.model = GPModel(
            spec.state_dim + len(spec.angle_dims) + spec.action_dim, len(spec.modelled_dims),
            sparse_threshold=self.config.sparse_threshold, num_inducing=self.config.num_inducing,
            max_iter=self.config.gp_iters, generator=self.generator, device=self.device,
        )  # fmt: skip
        self.policy = self._new_policy()
        #: the beam's other policies (see ``beam_size``), empty without a beam and once it has ended
        self.beam: list[Policy] = [self._new_policy() for _ in range(self.config.beam_size - 1)]
        self.rollouts: list[dict[str, np.ndarray]] = []  # states, actions, next_states, costs, target
        self.history: list[dict[str, Any]] = []
        #: predicted state and cost distributions of the last rollout's target (None after a random one)
        self.last_prediction: dict[str, np.ndarray] | None = None
        self._callbacks: list[Callback] = []
        self._clock = (0, 0.0, 0.0)
        self._workers: ObjectiveWorkers | None = None  # while learn() runs with search_workers > 1

    @classmethod
    def from_config(cls, env, config: AgentConfig, **kwargs) -> SPMTPILCO:
        """An agent from an :class:`AgentConfig` (``kwargs``: ``log_dir``, ``progress``, ``device``)."""
        cfg = {k: getattr(config, k) for k in AgentConfig.__dataclass_fields__}
        return cls(env, cfg.pop("training_targets"), cfg.pop("target_cov"), **cfg, **kwargs)

    # ----------------------------------------------------------------- construction helpers
    @property
    def training_targets(self) -> np.ndarray:
        """`(n, T)` training targets."""
        return np.asarray(self.config.training_targets, dtype=np.float64)

    @property
    def policy_trials_done(self) -> int:
        """Policy trials in :attr:`history` (the count the restarts, the curriculum and the beam go by)."""
        return sum(1 for h in self.history if h["kind"] == "policy")

    @property
    def target_offsets(self) -> np.ndarray | None:
        """`(H, T)` offset of the policy's aim from the target at each step (the approach schedule of
        :class:`AgentConfig`), or None without one."""
        cfg = self.config
        if cfg.approach_offset is None:
            return None
        off = np.zeros((cfg.horizon, self.spec.target_dim))
        off[: cfg.approach_steps] = cfg.approach_offset
        return off

    @property
    def target_states(self) -> torch.Tensor:
        """`(n, D)` state-space images of the training targets."""
        return torch.as_tensor(self.spec.target_state(self.training_targets), dtype=_DT, device=self.device)

    def _new_policy(self) -> Policy:
        cfg, spec = self.config, self.spec
        n = max(cfg.num_basis, 1) * 4
        x0 = torch.as_tensor(np.random.default_rng(cfg.seed).multivariate_normal(
            spec.start_mean, spec.start_cov, size=n), dtype=_DT, device=self.device)  # fmt: skip
        idx = torch.randint(len(self.training_targets), (n,), generator=self.generator, device=self.device)
        samples = self.features(x0, self.target_states[idx])
        return make_policy(cfg.policy, self.features, num_basis=cfg.num_basis, centre_samples=samples,
                           generator=self.generator, squash=cfg.squash, increment=cfg.policy_increment,
                           device=self.device)  # fmt: skip

    # ----------------------------------------------------------------- acting
    def act(self, state, target) -> np.ndarray:
        """Deterministic action `(F,)` (or `(B, F)`) for states `(D,)`/`(B, D)` and targets `(T,)`/`(B, T)`.

        A target may lie beyond the env's range by up to the approach offset (rollouts show the policy its
        approach aims, ``target + approach_offset``).

        Raises:
            ValueError: a state or target of the wrong size, with NaN/inf, or a target out of range.
        """
        state, target = self._checked_inputs(state, target)
        s = torch.as_tensor(state, device=self.device)
        t = torch.as_tensor(self.spec.target_state(target), device=self.device)
        with torch.no_grad():
            return self.policy.act(s, t).cpu().numpy()

    def _checked_inputs(self, state, target) -> tuple[np.ndarray, np.ndarray]:
        spec = self.spec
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
        off = np.zeros(spec.target_dim) if self.config.approach_offset is None else \
            np.array(self.config.approach_offset)
        lo, hi = spec.target_low + np.minimum(off, 0), spec.target_high + np.maximum(off, 0)
        if not np.all(np.isfinite(t)) or np.any(t < lo) or np.any(t > hi):
            raise ValueError(f"target must be finite and within [{lo.tolist()}, {hi.tolist()}], got "
                             f"{t.tolist() if t.size < 20 else '...'}")
        return x, t

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """Stable-Baselines3-style: ``(action, None)`` for a ``Dict`` observation (single or batched).

        The target is read from the observation's ``desired_goal``.
        """
        goal = np.asarray(observation["desired_goal"], dtype=np.float64)
        action = self.act(observation["observation"], self.spec.target_from_goal(goal))
        return action.astype(np.float32), None

    def predict_trajectory(self, target, start_mean=None, start_cov=None) -> dict[str, np.ndarray]:
        """Predicted state and cost distributions for one or several targets (after a model fit).

        If moment matching fails under the sparse GP, the prediction is repeated once with its inducing-point
        matrix jittered (:meth:`_stabilise_model`).

        Returns:
            ``state_mean (B, H + 1, D)``, ``state_cov (B, H + 1, D, D)``, ``cost_mean (B, H)``, ``cost_var (B, H)``.
        """
        t = np.asarray(target, dtype=np.float64).reshape(-1, self.spec.target_dim)
        for ti in t:
            self.spec.check_target(ti)
        args = (self.spec.start_mean if start_mean is None else start_mean,
                self.spec.start_cov if start_cov is None else start_cov,
                torch.as_tensor(self.spec.target_state(t), dtype=_DT, device=self.device))  # fmt: skip
        with torch.no_grad():
            try:
                traj = self._propagator()(*args)
            except torch.linalg.LinAlgError:
                if not self._stabilise_model("a prediction"):
                    raise
                traj = self._propagator()(*args)
        return {
            "state_mean": traj.means.cpu().numpy(), "state_cov": traj.covs.cpu().numpy(),
            "cost_mean": traj.cost_means.cpu().numpy(), "cost_var": traj.cost_vars.cpu().numpy(),
        }  # fmt: skip

    # ----------------------------------------------------------------- learning
    def _propagator(self, compile: bool = False) -> Propagator:
        off = self.target_offsets
        if off is not None:  # target coordinates -> state space (the embedding is linear)
            off = torch.as_tensor(off @ self.spec.target_embedding.T, dtype=_DT, device=self.device)
        return Propagator(self.spec, self.policy, self.model.factors(), self.target_cov, self.config.horizon,
                          compile=compile, target_offsets=off)

    def _stabilise_model(self, what: str) -> bool:
        """After ``what`` failed under the model: jitter the sparse GP's inducing-point matrix by
        :data:`FALLBACK_INDUCING_JITTER` (relative, see :attr:`spmt_rl.gp.GPModel.inducing_jitter`), with a
        warning; the caller repeats what failed. The jitter stays for the rest of the run and is saved with
        every checkpoint. False (nothing done) for a full GP, or when the jitter is already that large.
        """
        m = self.model
        if not m.is_sparse or m.inducing_jitter >= FALLBACK_INDUCING_JITTER:
            return False
        warnings.warn(f"{what} failed under the sparse GP model, most likely because its inducing-point kernel "
                      "matrix is singular to machine precision. From now on that matrix is jittered by "
                      f"{FALLBACK_INDUCING_JITTER:g} relative to its diagonal; trying again", RuntimeWarning,
                      stacklevel=3)  # fmt: skip
        m.inducing_jitter = FALLBACK_INDUCING_JITTER
        return True

    def _rollout(self, target: np.ndarray, random_actions: bool) -> dict[str, np.ndarray]:
        seed = int(self.np_rng.integers(2**31 - 1))
        if random_actions:
            F, bound = self.spec.action_dim, self.spec.action_bound

            def policy_fn(states, targets):
                return self.np_rng.uniform(-1, 1, size=(len(states), F)) * bound
        else:
            policy_fn = self.act
        ep = rollout(self.env, policy_fn, target, self.config.horizon, seed=seed, target_offsets=self.target_offsets)
        return {
            "states": ep.states[0], "actions": ep.actions[0], "next_states": ep.next_states[0],
            "costs": ep.costs[0], "target": np.asarray(target, dtype=np.float64),
        }  # fmt: skip

    def _dataset(self):
        S = np.concatenate([r["states"] for r in self.rollouts])
        A = np.concatenate([r["actions"] for r in self.rollouts])
        S1 = np.concatenate([r["next_states"] for r in self.rollouts])
        return transition_dataset(S, A, S1, self.spec)

    def objective(self, propagator: Propagator | None = None, targets: torch.Tensor | None = None
                  ) -> tuple[torch.Tensor, Trajectory]:
        """``E_tau[J(theta)]`` (Eq. 13): mean over training targets of the summed expected costs.

        Args:
            propagator: the prediction to use (default: a new eager one).
            targets: `(n, D)` state-space targets (default: those of :meth:`active_targets`).
        """
        prop = propagator or self._propagator()
        if targets is None:
            targets = self.target_states[self.active_targets()]
        traj = prop(self.spec.start_mean, self.spec.start_cov, targets)
        return traj.cost_means.sum(-1).mean(), traj

    def active_targets(self) -> np.ndarray:
        """Indices (ascending) of the training targets the next policy search uses: all of them, except
        during the ``target_curriculum`` (see :class:`AgentConfig`), which counts the policy trials in
        :attr:`history`."""
        n, c = len(self.training_targets), self.config.target_curriculum
        j = self.policy_trials_done
        if c == 0 or j >= c or n == 1:
            return np.arange(n)
        ring = target_rings(self.spec, self.training_targets)
        rings = ring.max() + 1
        if rings == 1:
            return np.arange(n)
        joins = np.floor(np.arange(rings) * c / (rings - 1) + 0.5)  # halves round up
        return np.flatnonzero(joins[ring] <= j)

    def _emit(self, event: str, info: dict[str, Any]) -> bool:
        """Call every callback; False if one asked to stop."""
        go = True
        for cb in self._callbacks:
            if cb(self, event, info) is False:
                go = False
        return go

    def optimize_policy(self, max_iter: int | None = None, label: str = "policy search") -> dict[str, Any]:
        """Minimise the objective over the policy parameters with L-BFGS (strong Wolfe).

        A non-finite loss or gradient, or a failed factorisation in the prediction (a line-search trial
        point far outside the sensible range), restores the best parameters seen and ends the search
        with a warning (:func:`spmt_rl.optim.minimize_lbfgs`). If that happens at the starting point under
        the sparse GP, the search is repeated once with its inducing-point matrix jittered
        (:meth:`_stabilise_model`); ``evaluations`` then counts both searches.

        Returns the best ``objective``, the ``iterations`` and ``evaluations`` (line-search points
        included) and ``trace``, the best objective after each iteration, from iteration 0 (the starting
        point; how fast the search converged).
        """
        prop = self._propagator(compile=self.config.compile)
        params = [p for p in self.policy.parameters() if p.requires_grad]
        targets = self.target_states[self.active_targets()]
        if self._workers is not None:
            self._workers.setup(prop, self.spec.start_mean, self.spec.start_cov, targets)

            def loss_fn():
                return self._workers.objective(params)
        else:

            def loss_fn():
                return self.objective(prop, targets)[0]

        max_iter = max_iter or self.config.policy_iters
        self._emit("search_start", {"max_iter": max_iter, "label": label})

        def on_eval(iteration: int, best: float) -> None:
            self._emit("search_step", {"iteration": iteration, "max_iter": max_iter, "objective": best})

        res = minimize_lbfgs(
            params, loss_fn, max_iter=max_iter, tolerance_grad=1e-6,
            tolerance_change=1e-9, catch=(torch.linalg.LinAlgError,),
            catch_reason="linear algebra failed in the prediction", name="policy search", on_eval=on_eval,
            stall_rtol=self.config.policy_stall_rtol, stall_iters=self.config.policy_stall_iters,
        )  # fmt: skip
        out = {"objective": res.loss, "iterations": res.iterations, "evaluations": res.evaluations,
               "trace": list(res.trace)}
        self._emit("search_end", out)
        if not math.isfinite(res.loss) and self._stabilise_model(f"the starting point of the {label}"):
            retry = self.optimize_policy(max_iter, label)
            retry["evaluations"] += res.evaluations
            return retry
        return out

    def search_policy(self) -> dict[str, Any]:
        """:meth:`optimize_policy`, then ``policy_restarts`` more searches from perturbed copies of the best
        parameters so far (perturbations drawn from the agent's generator); keeps the best.

        Past the first ``restart_trials`` policy trials the restarts are skipped, their perturbations
        drawn all the same (see :class:`AgentConfig`).

        Returns the summed ``iterations`` and ``evaluations``, the best ``objective``, ``search_traces``
        (each search's ``trace``, see :meth:`optimize_policy`) and, with restarts, ``restart_objectives``
        (the first search's objective, then each restart's).
        """
        out = self.optimize_policy()
        out["search_traces"] = [out.pop("trace")]
        cfg = self.config
        if cfg.policy_restarts <= 0:
            return out
        done = self.policy_trials_done
        run = cfg.restart_trials is None or done < cfg.restart_trials
        params = [p for p in self.policy.parameters() if p.requires_grad]
        best = [p.detach().clone() for p in params]
        objectives = [out["objective"]]
        for k in range(cfg.policy_restarts):
            noise = [cfg.restart_noise * torch.randn(v.shape, generator=self.generator, dtype=v.dtype, device=v.device)
                     for v in best]
            if not run:
                continue
            _assign(params, [v + e for v, e in zip(best, noise, strict=True)])
            res = self.optimize_policy(label=f"restart {k + 1}/{cfg.policy_restarts}")
            objectives.append(res["objective"])
            out["search_traces"].append(res["trace"])
            out["iterations"] += res["iterations"]
            out["evaluations"] += res["evaluations"]
            if res["objective"] < out["objective"]:
                out["objective"] = res["objective"]
                best = [p.detach().clone() for p in params]
        _assign(params, best)
        if run:
            out["restart_objectives"] = objectives
        return out

    def search_beam(self) -> dict[str, Any]:
        """:meth:`search_policy` for the acting policy and, within ``beam_trials``, for every other member of
        the beam; the member with the best objective becomes :attr:`policy`. Past ``beam_trials`` the beam
        is dropped first, leaving the acting policy alone.

        Returns :meth:`search_policy`'s record of the winner, its ``iterations`` and ``evaluations`` summed
        over the members and, with a beam, ``beam_objectives`` (the acting policy's first, then the
        others') and ``beam_winner`` (the index into that list).
        """
        done = self.policy_trials_done
        if done >= self.config.beam_trials:
            self.beam = []
        if not self.beam:
            return self.search_policy()
        members = [self.policy, *self.beam]
        results = []
        for k, member in enumerate(members):
            self.policy = member
            results.append(self.search_policy())
            log.info("beam member %d/%d: objective %.4f", k + 1, len(members), results[-1]["objective"])
        objectives = [r["objective"] for r in results]
        best = int(np.argmin(objectives))
        self.policy, self.beam = members[best], members[:best] + members[best + 1 :]
        out = dict(results[best])
        out["iterations"] = sum(r["iterations"] for r in results)
        out["evaluations"] = sum(r["evaluations"] for r in results)
        out.update(beam_objectives=objectives, beam_winner=best)
        return out

    def target_utilities(self, state_covs: np.ndarray | None = None) -> np.ndarray:
        """Eq. 25: ``U(tau_i) = sum_t |Sigma_t | tau_i|`` over the predicted trajectory, `(n,)`.

        Args:
            state_covs: `(n, H + 1, D, D)` predicted state covariances of the training targets
                (computed when None).
        """
        if state_covs is None:
            state_covs = self.predict_trajectory(self.training_targets)["state_cov"]
        return np.clip(np.linalg.det(state_covs[:, 1:]), 0, None).sum(-1)

    def select_target(self, trial: int, state_covs: np.ndarray | None = None) -> tuple[int, np.ndarray | None]:
        """Index of the training target for the next rollout, and the utilities (``"utility"`` only).

        With ``state_covs`` `(n, H + 1, D, D)` the choice is among those ``n`` targets (the active ones during
        a curriculum) and the index is into them.
        """
        n = len(self.training_targets) if state_covs is None else len(state_covs)
        rule = self.config.target_selection
        if rule == "round_robin":
            return trial % n, None
        if rule == "random":
            return int(self.np_rng.integers(n)), None
        u = self.target_utilities(state_covs)
        total = u.sum()
        probs = u / total if total > 0 and np.isfinite(total) else np.full(n, 1.0 / n)
        return int(self.np_rng.choice(n, p=probs)), u

    def propose_target(self, train_cost_sums: np.ndarray) -> dict[str, Any]:
        """Active target proposal (``target_proposal="worst_predicted"``): score the candidate targets
        (:func:`proposal_grid`) by the current policy's predicted expected cost sum under the current
        model, and add the worst one to the training targets if every training target is predicted at most
        ``proposal_start_cost`` per step, the candidate's predicted cost per step exceeds the worst training
        target's by more than ``proposal_margin``, it lies off the training targets (by at least half a grid
        step in some coordinate) and there is room (``max_training_targets``).

        Args:
            train_cost_sums: `(n,)` predicted cost sums at the training targets.

        Returns:
            ``proposal_candidates`` `(m, T)`, ``proposal_cost_sums`` `(m,)`, ``proposed_target`` (the added
            target, `(T,)`, or None) and ``proposal_prediction``, the candidates' predicted trajectories
            (:meth:`predict_trajectory`).
        """
        cfg, spec = self.config, self.spec
        candidates = proposal_grid(spec, cfg.proposal_candidates)
        pred = self.predict_trajectory(candidates)
        sums = pred["cost_mean"].sum(-1)
        step = _target_scale(spec, cfg.proposal_candidates - 1)
        gap = np.abs(candidates[:, None, :] - self.training_targets[None]) / step  # (m, n, T) in grid steps
        off = (gap.max(-1) >= 0.5).all(-1)  # (m,)
        out: dict[str, Any] = {"proposal_candidates": candidates, "proposal_cost_sums": sums,
                               "proposed_target": None, "proposal_prediction": pred}
        worst_train = np.max(train_cost_sums) / cfg.horizon
        if not off.any() or len(self.training_targets) >= cfg.max_training_targets \
                or worst_train > cfg.proposal_start_cost:
            return out
        j = int(np.flatnonzero(off)[np.argmax(sums[off])])
        if sums[j] / cfg.horizon - worst_train > cfg.proposal_margin:
            targets = [*self.config.training_targets, candidates[j].tolist()]
            self.config = replace(self.config, training_targets=targets)
            out["proposed_target"] = candidates[j]
            out["proposed_index"] = j
        return out

    def _default_callbacks(self) -> list[Callback]:
        cbs: list[Callback] = [ProgressCallback()] if self.progress else []
        if self.log_dir is not None:
            cbs += [TensorBoardCallback(self.log_dir), CheckpointCallback(self.log_dir / "checkpoint.pt")]
        return cbs

    def learn(self, n_trials: int, callback: Callback | Sequence[Callback] | None = None) -> SPMTPILCO:
        """Run trials until ``n_trials`` have been done in total (random rollouts count as trials).

        Each trial: fit the GP on all data, search the policy, pick a target, roll out, record.
        ``callback(agent, event, info)`` (one or a list; see :mod:`spmt_rl.agents.callbacks` for the
        events) runs after the agent's own progress, TensorBoard and checkpoint callbacks; returning
        False after ``"model_fit"``, ``"policy_search"`` or ``"rollout"`` stops learning. Returns ``self``.

        Raises:
            RunDirectoryInUse: another process is learning in ``log_dir`` (:func:`~.checkpoint.hold_run_dir`).
        """
        n_trials = _count("n_trials", n_trials)
        extra = [] if callback is None else list(callback) if isinstance(callback, Sequence) else [callback]
        with hold_run_dir(self.log_dir):  # one learner per run directory
            self._callbacks = self._default_callbacks() + extra
            self._clock = (n_trials, time.perf_counter(), time.perf_counter())  # total, start, last trial's end
            cfg = self.config
            if cfg.threads is not None:
                torch.set_num_threads(cfg.threads)
            most = cfg.max_training_targets if cfg.target_proposal is not None else len(cfg.training_targets)
            if cfg.search_workers > 1 and most > 1:
                self._workers = ObjectiveWorkers(min(cfg.search_workers, most), torch.get_num_threads())
            self._emit("learn_start", {"n_trials": n_trials})
            try:
                self._learn(n_trials)
            finally:
                if self._workers is not None:
                    self._workers.close()
                    self._workers = None
                self._emit("learn_end", {})
                self._callbacks = []
        return self

    def _learn(self, n_trials: int) -> None:
        cfg = self.config
        while len(self.rollouts) < min(cfg.random_rollouts, n_trials):
            k = len(self.rollouts) % len(self.training_targets)
            t0 = time.perf_counter()
            self.rollouts.append(self._rollout(self.training_targets[k], random_actions=True))
            rec = {"trial": len(self.rollouts) - 1, "kind": "random", "target_index": k,
                   "rollout_s": time.perf_counter() - t0, "cost_sum": float(self.rollouts[-1]["costs"].sum())}
            self.last_prediction = None
            if not self._end_trial(rec):
                return
        while len(self.rollouts) < n_trials:
            trial = len(self.rollouts)
            rec: dict[str, Any] = {"trial": trial, "kind": "policy"}
            t0 = time.perf_counter()
            fit = self.model.fit(*self._dataset())
            rec.update(model_fit_s=time.perf_counter() - t0, nll=fit.nll, gp_iterations=fit.iterations,
                       sparse=fit.sparse, num_data=fit.num_data)  # fmt: skip
            if not self._emit("model_fit", rec):
                return
            t0 = time.perf_counter()
            search = self.search_beam()
            rec.update(policy_search_s=time.perf_counter() - t0, **{f"policy_{k}": v for k, v in search.items()})
            if not self._emit("policy_search", rec):
                return
            active = self.active_targets()
            pred_all = self.predict_trajectory(self.training_targets[active])
            if cfg.target_proposal is not None and len(active) == len(self.training_targets):
                self._propose(rec, pred_all)
                active = np.arange(len(self.training_targets))
            if cfg.target_curriculum:
                rec["active_targets"] = active.tolist()
            i, util = self.select_target(trial, pred_all["state_cov"])
            k = int(active[i])
            sums = pred_all["cost_mean"].sum(-1)
            rec.update(target_index=k, utilities=None if util is None else util.tolist(),
                       predicted_cost_sums=sums.tolist(), predicted_cost_sum=float(sums.mean()),
                       predicted_cost_sum_rollout_target=float(sums[i]))  # fmt: skip
            if self.model.inducing_jitter:
                rec["inducing_jitter"] = self.model.inducing_jitter
            rec["predicted_cov_min_eig"] = _check_definite(pred_all["state_cov"], trial)
            t0 = time.perf_counter()
            self.rollouts.append(self._rollout(self.training_targets[k], random_actions=False))
            rec.update(rollout_s=time.perf_counter() - t0, cost_sum=float(self.rollouts[-1]["costs"].sum()))
            self.last_prediction = {name: value[i] for name, value in pred_all.items()}
            if not self._end_trial(rec):
                return

    def _propose(self, rec: dict[str, Any], pred_all: dict[str, np.ndarray]) -> None:
        """:meth:`propose_target` within a trial: records it in ``rec`` and, if a target was added, appends
        its prediction to ``pred_all`` (in place), so that it can take this trial's rollout."""
        t0 = time.perf_counter()
        prop = self.propose_target(pred_all["cost_mean"].sum(-1))
        rec.update(proposal_s=time.perf_counter() - t0, proposal_candidates=prop["proposal_candidates"].tolist(),
                   proposal_cost_sums=prop["proposal_cost_sums"].tolist(),
                   proposed_target=None if prop["proposed_target"] is None else prop["proposed_target"].tolist(),
                   num_training_targets=len(self.training_targets))  # fmt: skip
        if prop["proposed_target"] is not None:
            j = prop["proposed_index"]
            for name, value in prop["proposal_prediction"].items():
                pred_all[name] = np.concatenate([pred_all[name], value[j : j + 1]])
            log.info("trial %d: training target %s added (predicted cost sum %.2f, worst of %d candidates); "
                     "%d training targets", rec["trial"], prop["proposed_target"].tolist(),
                     prop["proposal_cost_sums"][j], len(prop["proposal_candidates"]), len(self.training_targets))

    def _end_trial(self, rec: dict[str, Any]) -> bool:
        rec["target"] = self.training_targets[rec["target_index"]].tolist()
        self.history.append(rec)
        n, start, last = self._clock
        now = time.perf_counter()
        self._clock = (n, start, now)
        log.info("trial %d (%s), %d/%d done: cost sum %.3f; %.0f s, %s elapsed", rec["trial"], rec["kind"],
                 rec["trial"] + 1, n, rec["cost_sum"], now - last, _hms(now - start))
        return self._emit("rollout", rec)

    # ----------------------------------------------------------------- persistence
    def save(self, path: str | os.PathLike) -> None:
        """Write a checkpoint atomically (:func:`spmt_rl.agents.checkpoint.save_checkpoint`)."""
        save_checkpoint(self, path)

    @classmethod
    def load(cls, path: str | os.PathLike, env=None, **kwargs) -> SPMTPILCO:
        """Restore an agent from :meth:`save` (or a run's ``checkpoint.pt``); ``env`` is needed to act/learn.

        Loading uses ``torch.load(weights_only=True)``: a checkpoint cannot execute code.
        ``kwargs``: ``log_dir``, ``progress``, ``device`` (tensors are loaded to the CPU first, so a checkpoint
        written on a GPU loads on a machine without one; resuming exactly needs the same device type, whose
        random generator the checkpoint holds).

        Raises:
            ValueError: the file is corrupt (its zip CRCs or SHA-256 digest fail), truncated, not a checkpoint, of
                an unknown format, written by a newer spmt-rl, for another environment, or holds a configuration
                or tensors that do not validate. Where the previous checkpoint (``checkpoint.prev.pt`` beside a
                run's ``checkpoint.pt``) exists, the message says how to resume from it.
        """
        if env is None:
            raise ValueError("SPMTPILCO.load needs the env (its goal_spec defines the agent's layout)")
        try:
            state = read_checkpoint(path, AgentConfig)
            try:
                agent = cls.from_config(env, state["config"], **kwargs)
            except (TypeError, ValueError) as e:
                raise ValueError(f"checkpoint {path} holds a configuration that does not validate: {e}") from None
            restore_agent(agent, state)
        except ValueError as e:
            prev = previous_checkpoint(path)
            if not prev.exists():
                raise
            raise ValueError(f"{e}. The checkpoint before it, {prev}, is kept: copy it over {path} to resume "
                             "from one trial earlier") from None
        return agent


def _check_definite(covs: np.ndarray, trial: int) -> float:
    """The smallest eigenvalue of the predicted state covariances `(..., D, D)` relative to each one's largest
    (over all targets and steps); warns if it is below ``-INDEFINITE_TOLERANCE``."""
    eig = np.linalg.eigvalsh(covs)
    worst = float((eig[..., 0] / np.maximum(eig[..., -1], np.finfo(np.float64).tiny)).min())
    if worst < -INDEFINITE_TOLERANCE:
        warnings.warn(f"trial {trial}: a predicted state covariance is indefinite (smallest eigenvalue {worst:.1e} "
                      "times its largest): moment matching has lost precision, so the predicted costs are "
                      "unreliable. A sparse GP with a singular inducing-point matrix does this (see "
                      "GPModel.inducing_jitter)", RuntimeWarning, stacklevel=3)  # fmt: skip
    return worst


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def _assign(params: list[torch.Tensor], values: list[torch.Tensor]) -> None:
    """Copy ``values`` into the parameters ``params`` (outside autograd)."""
    with torch.no_grad():
        for p, v in zip(params, values, strict=True):
            p.copy_(v)
