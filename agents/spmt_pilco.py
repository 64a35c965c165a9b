"""SPMT-PILCO: one target-conditioned policy learned by PILCO for several training targets.

Algorithm 1 of the paper with the multiple-target objective (Eqs. 11-13) and target selection
(Eq. 25)::

    agent = SPMTPILCO(env, training_targets=[-1, -0.5, 0, 0.5, 1], target_cov=Xi, policy="rbf", seed=0,
                      log_dir="runs/exp1")
    agent.learn(n_trials=20)                 # random rollout, then fit GP -> policy search -> rollout
    action, _ = agent.predict(obs)           # uses obs["desired_goal"] as the target
    agent.save("runs/exp1/agent.pt"); agent = SPMTPILCO.load("runs/exp1/agent.pt", env)

This module is the learner: the trial loop, acting, saving and loading. It composes the agent's parts,
each in its own module: the configuration and its validation (:mod:`~spmt_rl.agents.config`), the
policies and their registry (:mod:`~spmt_rl.agents.policies`), the analytic prediction
(:mod:`~spmt_rl.agents.propagation`), the policy search with its restarts and beam
(:mod:`~spmt_rl.agents.search`), target selection, the curriculum and active proposal
(:mod:`~spmt_rl.agents.targets`), and progress, logging and checkpoints as callbacks
(:mod:`~spmt_rl.agents.callbacks`, :mod:`~spmt_rl.agents.checkpoint`).

With a ``log_dir``, every trial is logged to TensorBoard and checkpointed atomically there
(``checkpoint.pt``); ``SPMTPILCO.load`` of that checkpoint followed by ``learn`` continues exactly where
it stopped.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from spmt_rl import _checks as check
from spmt_rl.checker import check_spaces
from spmt_rl.data import transition_dataset
from spmt_rl.gp import GPModel
from spmt_rl.rollout import rollout

from . import targets as tg
from .callbacks import CheckpointCallback, ProgressCallback, TensorBoardCallback
from .checkpoint import hold_run_dir, previous_checkpoint, read_checkpoint, restore_agent, save_checkpoint
from .config import AgentConfig, check_act_inputs, check_config, observation_parts, spec_of
from .model_health import check_definite, stabilise_model
from .policies import Policy, PolicyFeatures, make_policy
from .propagation import Propagator, Trajectory
from .search import search_beam
from .workers import ObjectiveWorkers

__all__ = ["SPMTPILCO", "AgentConfig"]

log = logging.getLogger(__name__)
_DT = torch.float64

Callback = Callable[["SPMTPILCO", str, dict], "bool | None"]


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
        check_spaces(env, time_limit=False)  # the contract's parts that need no reset (the horizon is checked below)
        spec = spec_of(env)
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
        #: the worker processes that share each policy search, while learn() runs with search_workers > 1
        self.workers: ObjectiveWorkers | None = None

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
        """`(H, T)` offset of the policy's aim from the target at each step, or None
        (:func:`~spmt_rl.agents.targets.approach_offsets`)."""
        return tg.approach_offsets(self.config, self.spec.target_dim)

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
        state, target = check_act_inputs(self.spec, self.config, state, target)
        s = torch.as_tensor(state, device=self.device)
        t = torch.as_tensor(self.spec.target_state(target), device=self.device)
        with torch.no_grad():
            return self.policy.act(s, t).cpu().numpy()

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """Stable-Baselines3-style: ``(action, None)`` for a ``Dict`` observation (single or batched).

        The target is read from the observation's ``desired_goal``.

        Raises:
            ValueError: an observation that is not a dict with ``observation`` and ``desired_goal`` entries, and
                every error of :meth:`act`.
        """
        state, goal = observation_parts(observation)
        action = self.act(state, self.spec.target_from_goal(goal))
        return action.astype(np.float32), None

    def predict_trajectory(self, target, start_mean=None, start_cov=None) -> dict[str, np.ndarray]:
        """Predicted state and cost distributions for one or several targets (after a model fit).

        If moment matching fails under the sparse GP, the prediction is repeated once with its inducing-point
        matrix jittered (:meth:`stabilise_model`).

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
                traj = self.propagator()(*args)
            except torch.linalg.LinAlgError:
                if not self.stabilise_model("a prediction"):
                    raise
                traj = self.propagator()(*args)
        return {
            "state_mean": traj.means.cpu().numpy(), "state_cov": traj.covs.cpu().numpy(),
            "cost_mean": traj.cost_means.cpu().numpy(), "cost_var": traj.cost_vars.cpu().numpy(),
        }  # fmt: skip

    def stabilise_model(self, what: str) -> bool:
        """After ``what`` failed under the model: :func:`~spmt_rl.agents.model_health.stabilise_model` (the
        sparse GP's inducing-point matrix jittered from now on, with a warning); the caller repeats what failed.
        False (nothing done) for a full GP, or when the jitter is already on."""
        return stabilise_model(self.model, what)

    # ----------------------------------------------------------------- learning
    def propagator(self, compile: bool = False) -> Propagator:
        """The analytic prediction of the acting policy under the current model, over the horizon (with the
        approach schedule); ``compile``: its steps through ``torch.compile`` (the policy search's)."""
        off = self.target_offsets
        if off is not None:  # target coordinates -> state space (the embedding is linear)
            off = torch.as_tensor(off @ self.spec.target_embedding.T, dtype=_DT, device=self.device)
        return Propagator(self.spec, self.policy, self.model.factors(), self.target_cov, self.config.horizon,
                          compile=compile, target_offsets=off)

    def _rollout(self, target: np.ndarray, random_actions: bool) -> dict[str, np.ndarray]:
        seed = int(self.np_rng.integers(2**31 - 1))
        if random_actions:
            F, bound = self.spec.action_dim, self.spec.action_bound

            def policy_fn(states, targets):
                return self.np_rng.uniform(-1, 1, size=(len(states), F)) * bound
        else:
            policy_fn = self.act
        ep = rollout(self.env, policy_fn, target, self.config.horizon, seed=seed, target_offsets=self.target_offsets)
        bad = ~np.isfinite(ep.costs[0])
        if bad.any():
            raise ValueError(f"the env reported no finite info['cost'] after {int(bad.sum())} of {bad.size} steps of a "
                             "rollout: every step's info must hold the saturating cost of the state "
                             "(spmt_rl.check_goal_env(env) checks an env's contract)")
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
        prop = propagator or self.propagator()
        if targets is None:
            targets = self.target_states[self.active_targets()]
        traj = prop(self.spec.start_mean, self.spec.start_cov, targets)
        return traj.cost_means.sum(-1).mean(), traj

    def active_targets(self) -> np.ndarray:
        """Indices (ascending) of the training targets the next policy search uses
        (:func:`~spmt_rl.agents.targets.active_targets`: all of them, except during the ``target_curriculum``)."""
        return tg.active_targets(self.spec, self.training_targets, self.config.target_curriculum,
                                 self.policy_trials_done)

    def emit(self, event: str, info: dict[str, Any]) -> bool:
        """Call every callback of the running :meth:`learn` with ``event``; False if one asked to stop."""
        go = True
        for cb in self._callbacks:
            if cb(self, event, info) is False:
                go = False
        return go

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
        n_trials = check.count("n_trials", n_trials, "a positive integer", lambda v: v >= 1)
        extra = [] if callback is None else list(callback) if isinstance(callback, Sequence) else [callback]
        with hold_run_dir(self.log_dir):  # one learner per run directory
            self._callbacks = self._default_callbacks() + extra
            self._clock = (n_trials, time.perf_counter(), time.perf_counter())  # total, start, last trial's end
            cfg = self.config
            if cfg.threads is not None:
                torch.set_num_threads(cfg.threads)
            most = cfg.max_training_targets if cfg.target_proposal is not None else len(cfg.training_targets)
            if cfg.search_workers > 1 and most > 1:
                self.workers = ObjectiveWorkers(min(cfg.search_workers, most), torch.get_num_threads())
            self.emit("learn_start", {"n_trials": n_trials})
            try:
                self._learn(n_trials)
            finally:
                if self.workers is not None:
                    self.workers.close()
                    self.workers = None
                self.emit("learn_end", {})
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
            if not self.emit("model_fit", rec):
                return
            t0 = time.perf_counter()
            search = search_beam(self)
            rec.update(policy_search_s=time.perf_counter() - t0, **{f"policy_{k}": v for k, v in search.items()})
            if not self.emit("policy_search", rec):
                return
            active = self.active_targets()
            pred_all = self.predict_trajectory(self.training_targets[active])
            if cfg.target_proposal is not None and len(active) == len(self.training_targets):
                self._propose(rec, pred_all)
                active = np.arange(len(self.training_targets))
            if cfg.target_curriculum:
                rec["active_targets"] = active.tolist()
            i, util = tg.select_target(cfg.target_selection, trial, pred_all["state_cov"], self.np_rng)
            k = int(active[i])
            sums = pred_all["cost_mean"].sum(-1)
            rec.update(target_index=k, utilities=None if util is None else util.tolist(),
                       predicted_cost_sums=sums.tolist(), predicted_cost_sum=float(sums.mean()),
                       predicted_cost_sum_rollout_target=float(sums[i]))  # fmt: skip
            if self.model.inducing_jitter:
                rec["inducing_jitter"] = self.model.inducing_jitter
            rec["predicted_cov_min_eig"] = check_definite(pred_all["state_cov"], trial)
            t0 = time.perf_counter()
            self.rollouts.append(self._rollout(self.training_targets[k], random_actions=False))
            rec.update(rollout_s=time.perf_counter() - t0, cost_sum=float(self.rollouts[-1]["costs"].sum()))
            self.last_prediction = {name: value[i] for name, value in pred_all.items()}
            if not self._end_trial(rec):
                return

    def _propose(self, rec: dict[str, Any], pred_all: dict[str, np.ndarray]) -> None:
        """:func:`~spmt_rl.agents.targets.propose_target` within a trial: adds the proposed target to the
        training targets, records it in ``rec`` and, if a target was added, appends
        its prediction to ``pred_all`` (in place), so that it can take this trial's rollout."""
        t0 = time.perf_counter()
        prop = tg.propose_target(self.config, self.spec, self.predict_trajectory, pred_all["cost_mean"].sum(-1))
        if prop["proposed_target"] is not None:
            targets = [*self.config.training_targets, prop["proposed_target"].tolist()]
            self.config = replace(self.config, training_targets=targets)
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
        return self.emit("rollout", rec)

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


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


