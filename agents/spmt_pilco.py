"""SPMT-PILCO: one target-conditioned policy learned by PILCO for several training targets.

Algorithm 1 of the paper with the multiple-target objective (Eqs. 11-13) and target selection
(Eq. 25)::

    agent = SPMTPILCO(env, training_targets=[-1, -0.5, 0, 0.5, 1], target_cov=Xi, policy="rbf", seed=0,
                      log_dir="runs/exp1")
    agent.learn(n_trials=20)                 # random rollout, then fit GP -> policy search -> rollout
    action, _ = agent.predict(obs)           # uses obs["desired_goal"] as the target
    agent.save("runs/exp1/agent.pt"); agent = SPMTPILCO.load("runs/exp1/agent.pt", env)

Every trial is checkpointed atomically into ``log_dir`` (``checkpoint.pt``); ``SPMTPILCO.load`` of a
checkpoint followed by ``learn`` continues exactly where it stopped.
"""

from __future__ import annotations

import logging
import math
import os
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from spmt_rl import __version__
from spmt_rl.data import transition_dataset
from spmt_rl.gp import GPModel
from spmt_rl.spec import GoalEnvSpec

from .policies import Policy, PolicyFeatures, RBFPolicy, make_policy
from .propagation import Propagator, Trajectory

__all__ = ["AgentConfig", "SPMTPILCO"]

log = logging.getLogger(__name__)
_DT = torch.float64
CHECKPOINT_FORMAT = 1
TARGET_STRATEGIES = ("utility", "round_robin", "random")


@dataclass
class AgentConfig:
    """Everything that defines an SPMT-PILCO run (saved with every checkpoint).

    Attributes:
        training_targets: `(n, T)` training targets (the user's target coordinates, e.g. cart positions).
        target_cov: `(D, D)` target covariance ``Xi`` in state space (zeros: deterministic targets).
        policy: ``"rbf"`` or ``"affine"``.
        squash: the bounded output map, ``"sin"`` (MATH section 2) or ``"sat"`` (PILCO's ``gSat``).
        num_basis: RBF basis functions.
        horizon: prediction and rollout length in steps.
        seed: seeds every random choice of the agent (not global RNGs).
        policy_iters: L-BFGS iterations per policy search.
        policy_restarts: further searches per trial, each from the best parameters so far plus
            ``restart_noise * N(0, 1)`` on every parameter; the best objective wins (PILCO's local optima).
        restart_noise: standard deviation of those perturbations (in the parameters' own units).
        gp_iters: L-BFGS iterations per GP fit.
        target_selection: ``"utility"`` (Eq. 25), ``"round_robin"`` or ``"random"``.
        sparse_threshold, num_inducing: when and how the GP goes sparse.
        random_rollouts: rollouts with uniformly random actions before the first policy search.
    """

    training_targets: list[list[float]]
    target_cov: list[list[float]]
    policy: str = "rbf"
    squash: str = "sin"
    num_basis: int = 100
    horizon: int = 40
    seed: int = 0
    policy_iters: int = 50
    policy_restarts: int = 0
    restart_noise: float = 0.1
    gp_iters: int = 100
    target_selection: str = "utility"
    sparse_threshold: int = 300
    num_inducing: int = 300
    random_rollouts: int = 1
    extra: dict[str, Any] = field(default_factory=dict)


class SPMTPILCO:
    """Multiple-target PILCO agent in the Stable-Baselines3 style (see the module docstring).

    Args:
        env: a goal-conditioned env exposing ``unwrapped.goal_spec`` (:class:`GoalEnvSpec`).
        training_targets: sequence of targets (scalars for 1-D targets, or `(n, T)`).
        target_cov: `(D, D)` target covariance in state space, or None for zeros.
        policy: ``"rbf"`` (default, 100 basis functions) or ``"affine"``.
        horizon: steps per rollout and prediction (default: the env's time limit, else 40).
        seed: seed of the agent's random choices.
        log_dir: run directory for TensorBoard logs and checkpoints (None: no logging, no checkpoints).
        progress: show progress bars.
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
        **config,
    ):
        spec = self._spec_of(env)
        if len(training_targets) == 0:
            raise ValueError("training_targets must not be empty")
        raw = np.asarray(training_targets, dtype=np.float64).reshape(len(training_targets), -1)
        targets = np.array([spec.check_target(t) for t in raw])
        D = spec.state_dim
        xi = np.zeros((D, D)) if target_cov is None else np.asarray(target_cov, dtype=np.float64)
        if xi.shape != (D, D) or not np.allclose(xi, xi.T) or np.linalg.eigvalsh(xi).min() < -1e-12:
            raise ValueError(f"target_cov must be a symmetric PSD ({D}, {D}) matrix in state space")
        if horizon is None:
            horizon = getattr(getattr(env, "spec", None), "max_episode_steps", None) or 40
        self.config = AgentConfig(
            training_targets=targets.tolist(), target_cov=xi.tolist(), policy=policy, horizon=int(horizon),
            seed=int(seed), **config,
        )  # fmt: skip
        if self.config.target_selection not in TARGET_STRATEGIES:
            raise ValueError(f"target_selection must be one of {TARGET_STRATEGIES}")
        if self.config.policy_restarts < 0 or not self.config.restart_noise >= 0:
            raise ValueError("policy_restarts and restart_noise must be >= 0, got "
                             f"{self.config.policy_restarts} and {self.config.restart_noise}")
        self.env, self.spec = env, spec
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self.progress = progress
        self.generator = torch.Generator().manual_seed(self.config.seed)
        self.np_rng = np.random.default_rng(self.config.seed)
        self.features = PolicyFeatures(spec)
        self.model = GPModel(
            spec.state_dim + len(spec.angle_dims) + spec.action_dim, spec.state_dim,
            sparse_threshold=self.config.sparse_threshold, num_inducing=self.config.num_inducing,
            max_iter=self.config.gp_iters, generator=self.generator,
        )  # fmt: skip
        self.policy = self._new_policy()
        self.rollouts: list[dict[str, np.ndarray]] = []  # states, actions, next_states, costs, target
        self.history: list[dict[str, Any]] = []
        self._writer = None

    # ----------------------------------------------------------------- construction helpers
    @staticmethod
    def _spec_of(env) -> GoalEnvSpec:
        spec = getattr(getattr(env, "unwrapped", env), "goal_spec", None)
        if not isinstance(spec, GoalEnvSpec):
            raise TypeError("env must expose unwrapped.goal_spec (a spmt_rl.spec.GoalEnvSpec)")
        return spec

    @property
    def training_targets(self) -> np.ndarray:
        """`(n, T)` training targets."""
        return np.asarray(self.config.training_targets, dtype=np.float64)

    @property
    def target_states(self) -> torch.Tensor:
        """`(n, D)` state-space images of the training targets."""
        return torch.as_tensor(self.spec.target_state(self.training_targets), dtype=_DT)

    def _new_policy(self) -> Policy:
        cfg, spec = self.config, self.spec
        n = max(cfg.num_basis, 1) * 4
        x0 = torch.as_tensor(np.random.default_rng(cfg.seed).multivariate_normal(
            spec.start_mean, spec.start_cov, size=n), dtype=_DT)  # fmt: skip
        idx = torch.randint(len(self.training_targets), (n,), generator=self.generator)
        samples = self.features(x0, self.target_states[idx])
        return make_policy(
            cfg.policy,
            self.features,
            num_basis=cfg.num_basis,
            centre_samples=samples,
            generator=self.generator,
            squash=cfg.squash,
        )

    # ----------------------------------------------------------------- acting
    def act(self, state, target) -> np.ndarray:
        """Deterministic action `(F,)` (or `(B, F)`) for states `(D,)`/`(B, D)` and targets `(T,)`/`(B, T)`."""
        s = torch.as_tensor(np.asarray(state, dtype=np.float64))
        t = torch.as_tensor(self.spec.target_state(np.asarray(target, dtype=np.float64)))
        with torch.no_grad():
            return self.policy.act(s, t).numpy()

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """Stable-Baselines3-style: ``(action, None)`` for a ``Dict`` observation (single or batched).

        The target is read from the observation's ``desired_goal``.
        """
        goal = np.asarray(observation["desired_goal"], dtype=np.float64)
        action = self.act(observation["observation"], self.spec.target_from_goal(goal))
        return action.astype(np.float32), None

    def predict_trajectory(self, target, start_mean=None, start_cov=None) -> dict[str, np.ndarray]:
        """Predicted state and cost distributions for one or several targets (after a model fit).

        Returns:
            ``state_mean (B, H + 1, D)``, ``state_cov (B, H + 1, D, D)``, ``cost_mean (B, H)``, ``cost_var (B, H)``.
        """
        t = np.asarray(target, dtype=np.float64).reshape(-1, self.spec.target_dim)
        for ti in t:
            self.spec.check_target(ti)
        with torch.no_grad():
            traj = self._propagator()(
                self.spec.start_mean if start_mean is None else start_mean,
                self.spec.start_cov if start_cov is None else start_cov,
                torch.as_tensor(self.spec.target_state(t), dtype=_DT),
            )
        return {
            "state_mean": traj.means.numpy(), "state_cov": traj.covs.numpy(),
            "cost_mean": traj.cost_means.numpy(), "cost_var": traj.cost_vars.numpy(),
        }  # fmt: skip

    # ----------------------------------------------------------------- learning
    def _propagator(self) -> Propagator:
        return Propagator(
            self.spec,
            self.policy,
            self.model.factors(),
            torch.tensor(self.config.target_cov),
            self.config.horizon,
        )

    def _rollout(self, target: np.ndarray, random_actions: bool) -> dict[str, np.ndarray]:
        env, F = self.env, self.spec.action_dim
        seed = int(self.np_rng.integers(2**31 - 1))
        obs, _ = env.reset(seed=seed, options={"target": target if len(target) > 1 else float(target[0])})
        states, actions, nexts, costs = [], [], [], []
        for _ in range(self.config.horizon):
            x = obs["observation"]
            if random_actions:
                u = self.np_rng.uniform(-1, 1, size=F) * self.spec.action_bound
            else:
                u = self.act(x, target)
            obs, _, terminated, truncated, info = env.step(u.astype(np.float32))
            states.append(x)
            actions.append(u)
            nexts.append(obs["observation"])
            costs.append(info.get("cost", np.nan))
            if terminated or truncated:
                break
        return {
            "states": np.array(states), "actions": np.array(actions), "next_states": np.array(nexts),
            "costs": np.array(costs, dtype=np.float64), "target": np.asarray(target, dtype=np.float64),
        }  # fmt: skip

    def _dataset(self):
        S = np.concatenate([r["states"] for r in self.rollouts])
        A = np.concatenate([r["actions"] for r in self.rollouts])
        S1 = np.concatenate([r["next_states"] for r in self.rollouts])
        return transition_dataset(S, A, S1, self.spec)

    def objective(self, propagator: Propagator | None = None) -> tuple[torch.Tensor, Trajectory]:
        """``E_tau[J(theta)]`` (Eq. 13): mean over training targets of the summed expected costs."""
        prop = propagator or self._propagator()
        traj = prop(self.spec.start_mean, self.spec.start_cov, self.target_states)
        return traj.cost_means.sum(-1).mean(), traj

    def optimize_policy(self, max_iter: int | None = None) -> dict[str, Any]:
        """Minimise the objective over the policy parameters with L-BFGS (strong Wolfe).

        A non-finite loss or gradient, or a failed factorisation in the prediction (a line-search trial
        point far outside the sensible range), restores the best parameters seen and ends the search
        with a warning.
        """
        prop = self._propagator()
        params = [p for p in self.policy.parameters() if p.requires_grad]
        max_iter = max_iter or self.config.policy_iters
        opt = torch.optim.LBFGS(
            params,
            lr=1.0,
            max_iter=max_iter,
            line_search_fn="strong_wolfe",
            tolerance_grad=1e-6,
            tolerance_change=1e-9,
            history_size=20,
        )
        best = {"loss": math.inf, "state": [p.detach().clone() for p in params], "evals": 0}
        bar = _progress(self.progress, total=max_iter, desc="policy search", leave=False)

        class _Stop(Exception):
            pass

        def closure():
            opt.zero_grad()
            best["evals"] += 1
            try:
                loss, _ = self.objective(prop)
                if not torch.isfinite(loss):
                    raise _Stop(f"non-finite objective {loss.item()}")
                loss.backward()
            except torch.linalg.LinAlgError as e:  # e.g. a covariance no longer PD at an extreme trial point
                raise _Stop(f"linear algebra failed in the prediction ({e})") from None
            if not all(torch.isfinite(p.grad).all() for p in params):
                raise _Stop("non-finite gradient")
            if loss.item() < best["loss"]:
                best["loss"], best["state"] = loss.item(), [p.detach().clone() for p in params]
            if bar is not None:
                bar.n = opt.state[opt._params[0]].get("n_iter", 0)
                bar.set_postfix(J=f"{best['loss']:.3f}")
                bar.refresh()
            return loss

        try:
            opt.step(closure)
        except _Stop as e:
            warnings.warn(
                f"policy search stopped early: {e}; restored the best parameters",
                RuntimeWarning,
                stacklevel=2,
            )
        finally:
            if bar is not None:
                bar.close()
        _assign(params, best["state"])
        iters = int(opt.state[opt._params[0]].get("n_iter", 0))
        return {"objective": best["loss"], "iterations": iters, "evaluations": best["evals"]}

    def search_policy(self) -> dict[str, Any]:
        """:meth:`optimize_policy`, then ``policy_restarts`` more searches from perturbed copies of the best
        parameters so far (perturbations drawn from the agent's generator); keeps the best.

        Returns the summed ``iterations`` and ``evaluations``, the best ``objective`` and, with restarts,
        ``restart_objectives`` (the first search's objective, then each restart's).
        """
        out = self.optimize_policy()
        cfg = self.config
        if cfg.policy_restarts <= 0:
            return out
        params = [p for p in self.policy.parameters() if p.requires_grad]
        best = [p.detach().clone() for p in params]
        objectives = [out["objective"]]
        for _ in range(cfg.policy_restarts):
            noise = [cfg.restart_noise * torch.randn(v.shape, generator=self.generator, dtype=v.dtype) for v in best]
            _assign(params, [v + e for v, e in zip(best, noise, strict=True)])
            res = self.optimize_policy()
            objectives.append(res["objective"])
            out["iterations"] += res["iterations"]
            out["evaluations"] += res["evaluations"]
            if res["objective"] < out["objective"]:
                out["objective"] = res["objective"]
                best = [p.detach().clone() for p in params]
        _assign(params, best)
        out["restart_objectives"] = objectives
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

    def select_target(
        self, trial: int, state_covs: np.ndarray | None = None
    ) -> tuple[int, np.ndarray | None]:
        """Index of the training target for the next rollout, and the utilities (``"utility"`` only)."""
        n = len(self.training_targets)
        rule = self.config.target_selection
        if rule == "round_robin":
            return trial % n, None
        if rule == "random":
            return int(self.np_rng.integers(n)), None
        u = self.target_utilities(state_covs)
        total = u.sum()
        probs = u / total if total > 0 and np.isfinite(total) else np.full(n, 1.0 / n)
        return int(self.np_rng.choice(n, p=probs)), u

    def learn(self, n_trials: int, callback: Callable[[SPMTPILCO, str, dict], bool | None] | None = None):
        """Run trials until ``n_trials`` have been done in total (random rollouts count as trials).

        Each trial: fit the GP on all data, search the policy, pick a target, roll out, log, checkpoint.
        ``callback(agent, event, info)`` is called after ``"model_fit"``, ``"policy_search"`` and
        ``"rollout"``; returning False stops learning. Returns ``self``.
        """
        cfg = self.config
        bar = _progress(
            self.progress, total=n_trials, desc="trials", initial=min(len(self.rollouts), n_trials)
        )
        try:
            while len(self.rollouts) < min(cfg.random_rollouts, n_trials):
                k = len(self.rollouts) % len(self.training_targets)
                t0 = time.perf_counter()
                self.rollouts.append(self._rollout(self.training_targets[k], random_actions=True))
                rec = {
                    "trial": len(self.rollouts) - 1,
                    "kind": "random",
                    "target_index": k,
                    "rollout_s": time.perf_counter() - t0,
                    "cost_sum": float(self.rollouts[-1]["costs"].sum()),
                }
                self._end_trial(rec, predicted=None)
                if bar is not None:
                    bar.update(1)
                if callback is not None and callback(self, "rollout", rec) is False:
                    return self
            while len(self.rollouts) < n_trials:
                trial = len(self.rollouts)
                rec: dict[str, Any] = {"trial": trial, "kind": "policy"}
                t0 = time.perf_counter()
                X, Y = self._dataset()
                fit = self.model.fit(X, Y)
                rec.update(
                    model_fit_s=time.perf_counter() - t0,
                    nll=fit.nll,
                    gp_iterations=fit.iterations,
                    sparse=fit.sparse,
                    num_data=fit.num_data,
                )
                if callback is not None and callback(self, "model_fit", rec) is False:
                    return self
                t0 = time.perf_counter()
                search = self.search_policy()
                rec.update(
                    policy_search_s=time.perf_counter() - t0, **{f"policy_{k}": v for k, v in search.items()}
                )
                if callback is not None and callback(self, "policy_search", rec) is False:
                    return self
                pred_all = self.predict_trajectory(self.training_targets)
                k, util = self.select_target(trial, pred_all["state_cov"])
                predicted = {name: value[k] for name, value in pred_all.items()}
                sums = pred_all["cost_mean"].sum(-1)
                rec.update(
                    target_index=k,
                    utilities=None if util is None else util.tolist(),
                    predicted_cost_sums=sums.tolist(),
                    predicted_cost_sum=float(sums.mean()),
                    predicted_cost_sum_rollout_target=float(sums[k]),
                )
                t0 = time.perf_counter()
                self.rollouts.append(self._rollout(self.training_targets[k], random_actions=False))
                rec.update(
                    rollout_s=time.perf_counter() - t0, cost_sum=float(self.rollouts[-1]["costs"].sum())
                )
                self._end_trial(rec, predicted)
                if bar is not None:
                    bar.update(1)
                if callback is not None and callback(self, "rollout", rec) is False:
                    return self
        finally:
            if bar is not None:
                bar.close()
            if self._writer is not None:
                self._writer.flush()
        return self

    # ----------------------------------------------------------------- logging and checkpoints
    def _end_trial(self, rec: dict[str, Any], predicted: dict[str, np.ndarray] | None) -> None:
        rec["target"] = self.training_targets[rec["target_index"]].tolist()
        self.history.append(rec)
        log.info("trial %d (%s): cost sum %.3f", rec["trial"], rec["kind"], rec["cost_sum"])
        if self.log_dir is None:
            return
        from .logging import log_trial

        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self.log_dir.mkdir(parents=True, exist_ok=True)
            self._writer = SummaryWriter(str(self.log_dir))
            if rec["trial"] == 0:
                self._writer.add_text("config", _config_markdown(self.config), 0)
        log_trial(self._writer, self, rec, predicted)
        self.save(self.log_dir / "checkpoint.pt")

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: config, data, GP and policy state, RNG states, history."""
        return {
            "format": CHECKPOINT_FORMAT,
            "package_version": __version__,
            "config": asdict(self.config),
            "spec_state_names": list(self.spec.state_names),
            "rollouts": [{k: torch.as_tensor(v) for k, v in r.items()} for r in self.rollouts],
            "model": self.model.state_dict() if self.model.num_data else None,
            "policy": {k: v.detach().clone() for k, v in self.policy.state_dict().items()},
            "torch_rng": self.generator.get_state(),
            "numpy_rng": _np_rng_state(self.np_rng),
            "history": [_plain(h) for h in self.history],
        }

    def save(self, path: str | os.PathLike) -> None:
        """Write a checkpoint atomically (temporary file, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(self.state_dict(), tmp)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike, env=None, **kwargs) -> SPMTPILCO:
        """Restore an agent from :meth:`save` (or a run's ``checkpoint.pt``); ``env`` is needed to act/learn.

        Loading uses ``torch.load(weights_only=True)``: a checkpoint cannot execute code.

        Raises:
            ValueError: the file is corrupt, not a checkpoint, or of an incompatible format or environment.
        """
        try:
            state = torch.load(path, weights_only=True)
        except Exception as e:  # noqa: BLE001 - torch raises many types for corrupt files
            raise ValueError(f"cannot read checkpoint {path}: {e}") from e
        if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
            found = state.get("format") if isinstance(state, dict) else type(state).__name__
            raise ValueError(
                f"{path} is not an spmt-rl checkpoint of format {CHECKPOINT_FORMAT} (found {found})"
            )
        if env is None:
            raise ValueError("SPMTPILCO.load needs the env (its goal_spec defines the agent's layout)")
        spec = cls._spec_of(env)
        if list(spec.state_names) != list(state["spec_state_names"]):
            raise ValueError(
                f"checkpoint is for states {state['spec_state_names']}, env has {spec.state_names}"
            )
        cfg = dict(state["config"])
        targets, xi = cfg.pop("training_targets"), cfg.pop("target_cov")
        policy, horizon, seed = cfg.pop("policy"), cfg.pop("horizon"), cfg.pop("seed")
        agent = cls(env, targets, xi, policy=policy, horizon=horizon, seed=seed, **cfg, **kwargs)
        agent.rollouts = [{k: v.numpy() for k, v in r.items()} for r in state["rollouts"]]
        if state["model"] is not None:
            agent.model.load_state_dict(state["model"])
        if isinstance(agent.policy, RBFPolicy):
            agent.policy.centres.data = torch.zeros_like(state["policy"]["centres"])
            agent.policy.targets.data = torch.zeros_like(state["policy"]["targets"])
        agent.policy.load_state_dict(state["policy"])
        agent.generator.set_state(state["torch_rng"])
        agent.np_rng.bit_generator.state = _np_rng_from_state(state["numpy_rng"])
        agent.history = list(state["history"])
        return agent


# --------------------------------------------------------------------------------- helpers
def _assign(params: list[torch.Tensor], values: list[torch.Tensor]) -> None:
    """Copy ``values`` into the parameters ``params`` (outside autograd)."""
    with torch.no_grad():
        for p, v in zip(params, values, strict=True):
            p.copy_(v)


def _progress(enabled: bool, **kwargs):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(**kwargs)


def _np_rng_state(rng: np.random.Generator) -> dict:
    st = rng.bit_generator.state
    return {
        "bit_generator": st["bit_generator"],
        "state": str(st["state"]["state"]),
        "inc": str(st["state"]["inc"]),
        "has_uint32": int(st["has_uint32"]),
        "uinteger": int(st["uinteger"]),
    }


def _np_rng_from_state(d: dict) -> dict:
    return {
        "bit_generator": d["bit_generator"],
        "state": {"state": int(d["state"]), "inc": int(d["inc"])},
        "has_uint32": d["has_uint32"],
        "uinteger": d["uinteger"],
    }


def _plain(x):
    """Recursively convert numpy scalars/arrays to plain Python (for weights_only checkpoints)."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x


def _config_markdown(cfg: AgentConfig) -> str:
    rows = "\n".join(f"| {k} | `{v}` |" for k, v in asdict(cfg).items())
    return f"| option | value |\n|---|---|\n{rows}"
