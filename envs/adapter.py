"""A Gymnasium env that someone else wrote, seen as a goal-conditioned task.

:class:`GymGoalAdapter` wraps any env with ``Box`` spaces (a flat ``Box`` observation, or a ``Dict`` of
boxes such as a Gymnasium-Robotics ``GoalEnv``'s ``observation`` / ``achieved_goal`` /
``desired_goal``) and presents it under the contract of ``docs/guide/new-task.md``: a
:class:`~spmt_rl.spec.GoalEnvSpec` as ``goal_spec``, a ``Dict`` observation of the state and the
target, ``reset(options={"target": tau})``, and the saturating cost as ``info["cost"]``. You state:

* **the state**: which entries of the env's observation vector it is (indices), or a function of the
  env and its observation, for a state the observation holds only in another form;
* **the angles** among the state entries (they enter the model and policy as sin/cos);
* **the target**: the ``desired_goal`` of a ``GoalEnv``, entries of the observation vector, or a
  function, and its **embedding** in the state (which state entry each target coordinate sets);
* **the cost**: its weight on the augmented state, and its width;
* **how a target is set at reset**: a hook ``set_target(env, target) -> observation``, called after the
  env's own reset, or the name of a reset option the env reads.

What it cannot state is estimated from the env itself, where not given: the start-state distribution
and the target range from ``probe_resets`` resets of the env (with seeds of their own), and the control
period from the env's ``dt``. The env's own reward (for a ``GoalEnv``, its ``compute_reward``) is kept
as ``info["env_reward"]``, and its ``info["is_success"]`` passes through; the evaluation counts it.
``info["distance"]`` is the cost's distance, or the task's own measure where one is given (``distance``:
say, the fingertip's distance from its goal in metres, for a target stated in joint angles); the
evaluation reports it after the last step.

Every mistake in these statements is a ``ValueError`` when the adapter is made, not a wrong answer later.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from spmt_rl.spec import GoalEnvSpec

__all__ = ["GymGoalAdapter"]

#: how many resets estimate the start distribution and the target range, where they are not given
PROBE_RESETS = 50
#: the variance added to every start-state dimension (the estimated covariance may be singular)
START_VARIANCE_FLOOR = 1e-8

Observation = Any  # the wrapped env's raw observation: an array, or a dict of arrays


def _vector(obs: Observation) -> np.ndarray:
    """The observation vector: a flat observation, or a ``Dict`` observation's ``observation`` entry."""
    if isinstance(obs, Mapping):
        return np.asarray(obs["observation"], dtype=np.float64).reshape(-1)
    return np.asarray(obs, dtype=np.float64).reshape(-1)


def _indices(name: str, idx, size: int) -> tuple[int, ...]:
    try:
        out = tuple(int(i) for i in idx)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a sequence of indices, a function or a name, got {idx!r}") from None
    if any(isinstance(i, bool) for i in idx) or not out:
        raise ValueError(f"{name} must be a non-empty sequence of integer indices, got {idx!r}")
    bad = [i for i in out if not 0 <= i < size]
    if bad:
        raise ValueError(f"{name} {list(bad)} out of range: the observation vector has {size} entries (0..{size - 1})")
    if len(set(out)) != len(out):
        raise ValueError(f"{name} repeats an index: {list(out)}")
    return out


def _box(space, what: str) -> spaces.Box:
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"the env's {what} must be a one-dimensional gymnasium.spaces.Box, got {space}")
    return space


class GymGoalAdapter(gym.Env):
    """A Gymnasium env as a goal-conditioned task (see the module docstring).

    Args:
        env: the env to wrap, made with ``gym.make`` (its time limit is the episode length).
        state: the state: indices into the observation vector (the ``observation`` entry of a ``Dict``
            observation, else the observation itself), or ``state(env, observation) -> (D,)`` with ``env``
            the unwrapped env.
        state_names: names of the ``D`` state entries (default ``obs[i]`` for index ``i``; required for a
            function).
        angles: the state entries that are angles, by name.
        target: ``"desired_goal"`` (a ``GoalEnv``'s goal), indices into the observation vector, or
            ``target(env, observation) -> (T,)``.
        target_names: names of the ``T`` target coordinates (default ``goal[j]``).
        target_embedding: how a target embeds in the state: a ``(D, T)`` matrix, or ``{state_name:
            target_name}`` (that state entry equals that target coordinate when the task is solved).
        target_offset: ``(D,)`` the rest of the solved state (default zeros).
        cost_weight: the cost's weight on the augmented state (the state, then sin/cos of every angle): a
            ``(D + 2A, D + 2A)`` positive semi-definite matrix, or ``{augmented_name: weight}`` for a diagonal.
        cost_width: the saturating cost's width, in the units of the weighted distance.
        set_target: how a target is set at reset: ``set_target(env, target) -> observation``, called with the
            unwrapped env after its own reset and returning its observation with the target in place; or the
            name of a reset option the env reads (``reset(options={name: target})``); or None, where the env
            cannot be told a target (then ``reset`` with a target raises, and only its own goals are tested).
        actions: the env's action entries the learner drives (default all); the others are held at
            ``action_fill``. Their bounds must be symmetric, ``[-u_max, u_max]``.
        action_fill: the value of the action entries the learner does not drive.
        target_low, target_high: ``(T,)`` the admissible target range (default: the box of the targets the env
            draws in ``probe_resets`` resets).
        target_rule: the env's rule within that range (:attr:`GoalEnvSpec.target_rule`), or None.
        start_mean, start_cov: the start-state distribution (default: estimated from ``probe_resets`` resets,
            with :data:`START_VARIANCE_FLOOR` added to the variances).
        dt: the env's step in seconds (default: the env's ``dt``).
        action_repeat: env steps per step of the adapter, each with the same action (a slower controller: the
            control period is ``action_repeat * dt``, and a horizon covers that many more env steps). The
            registration's time limit counts the adapter's steps.
        probe_resets: resets that estimate what is not given; seeded ``probe_seed``, ``probe_seed + 1``, ...
        probe_seed: see ``probe_resets``.
        distance: ``distance(env, observation, target) -> float``, the distance ``info["distance"]`` reports
            (the task's own measure, in its own units), with ``env`` the unwrapped env; default: the cost's,
            :meth:`GoalEnvSpec.distance <spmt_rl.spec.GoalEnvSpec.distance>` of the state from the target.

    Raises:
        ValueError: a state index out of range, an angle that is not a state entry, a target embedding of the
            wrong shape, a cost weight that is not positive semi-definite, an env without ``Box`` spaces (or a
            ``Dict`` of them), asymmetric action bounds, a missing ``dt``, and every other statement that
            contradicts the env.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        env: gym.Env,
        *,
        state: Sequence[int] | Callable[[gym.Env, Observation], np.ndarray],
        state_names: Sequence[str] | None = None,
        angles: Sequence[str] = (),
        target: str | Sequence[int] | Callable[[gym.Env, Observation], np.ndarray] = "desired_goal",
        target_names: Sequence[str] | None = None,
        target_embedding: np.ndarray | Mapping[str, str],
        target_offset: np.ndarray | None = None,
        cost_weight: np.ndarray | Mapping[str, float],
        cost_width: float,
        set_target: str | Callable[[gym.Env, np.ndarray], Observation] | None = None,
        actions: Sequence[int] | None = None,
        action_fill: float = 0.0,
        target_low: Sequence[float] | None = None,
        target_high: Sequence[float] | None = None,
        target_rule: Callable[[np.ndarray], str | None] | None = None,
        start_mean: Sequence[float] | None = None,
        start_cov: np.ndarray | None = None,
        dt: float | None = None,
        action_repeat: int = 1,
        probe_resets: int = PROBE_RESETS,
        probe_seed: int = 0,
        distance: Callable[[gym.Env, Observation, np.ndarray], float] | None = None,
    ):
        if not isinstance(env, gym.Env):
            raise ValueError(f"env must be a gymnasium.Env, got {type(env).__name__}")
        self.env = env
        self.metadata = dict(getattr(env, "metadata", {}) or {})
        self.render_mode = getattr(env, "render_mode", None)
        raw = env.observation_space
        self._goal_env = isinstance(raw, spaces.Dict)
        if self._goal_env:
            if "observation" not in raw.spaces:
                raise ValueError(f"a Dict observation space needs an 'observation' entry, got keys "
                                 f"{sorted(raw.spaces)}")
            vec = _box(raw.spaces["observation"], "observation_space['observation']")
        else:
            vec = _box(raw, "observation space")
        size = vec.shape[0]

        # --- the state
        if callable(state):
            if state_names is None:
                raise ValueError("state_names: a state given as a function needs the names of its entries")
            self._state_fn = state
        else:
            idx = _indices("state", state, size)
            self._state_fn = lambda _env, obs, idx=list(idx): _vector(obs)[idx]
            state_names = [f"obs[{i}]" for i in idx] if state_names is None else state_names
        state_names = tuple(str(n) for n in state_names)
        D = len(state_names)
        if not callable(state) and D != len(tuple(state)):
            raise ValueError(f"state_names names {D} entries, the state has {len(tuple(state))}")
        unknown = [a for a in angles if a not in state_names]
        if unknown:
            raise ValueError(f"angles {unknown} are not state entries; the state is {state_names}")

        # --- the target
        if isinstance(target, str):
            if target != "desired_goal":
                raise ValueError(f"target must be 'desired_goal', indices or a function, got {target!r}")
            if not (self._goal_env and "desired_goal" in raw.spaces):
                raise ValueError("target='desired_goal' needs a GoalEnv: a Dict observation with a 'desired_goal' "
                                 "entry; give the target's indices in the observation vector instead")
            T = _box(raw.spaces["desired_goal"], "observation_space['desired_goal']").shape[0]
            self._target_fn = lambda _env, obs: np.asarray(obs["desired_goal"], dtype=np.float64).reshape(-1)
        elif callable(target):
            if target_names is None:
                raise ValueError("target_names: a target given as a function needs the names of its coordinates")
            T = len(target_names)
            self._target_fn = target
        else:
            tidx = _indices("target", target, size)
            T = len(tidx)
            self._target_fn = lambda _env, obs, tidx=list(tidx): _vector(obs)[tidx]
        target_names = tuple(f"goal[{j}]" for j in range(T)) if target_names is None else tuple(map(str, target_names))
        if len(target_names) != T:
            raise ValueError(f"target_names names {len(target_names)} coordinates, the target has {T}")

        if isinstance(target_embedding, Mapping):
            E = np.zeros((D, T))
            for s, t in target_embedding.items():
                if s not in state_names:
                    raise ValueError(f"target_embedding: {s!r} is not a state entry; the state is {state_names}")
                if t not in target_names:
                    raise ValueError(f"target_embedding: {t!r} is not a target coordinate; the target is "
                                     f"{target_names}")
                E[state_names.index(s), target_names.index(t)] = 1.0
        else:
            E = np.asarray(target_embedding, dtype=np.float64)
            if E.shape != (D, T):
                raise ValueError(f"target_embedding must be a ({D}, {T}) matrix (state {state_names} by target "
                                 f"{target_names}), got shape {E.shape}")

        # --- the actions
        act = _box(env.action_space, "action space")
        self._actions = tuple(range(act.shape[0])) if actions is None else _indices("actions", actions, act.shape[0])
        driven = list(self._actions)
        low, high = np.asarray(act.low, np.float64)[driven], np.asarray(act.high, np.float64)[driven]
        if not (np.all(np.isfinite(high)) and np.allclose(low, -high) and np.all(high > 0)):
            raise ValueError(f"the driven action entries {list(self._actions)} must have finite symmetric bounds "
                             f"[-u_max, u_max], got [{low.tolist()}, {high.tolist()}]")
        held = [i for i in range(act.shape[0]) if i not in self._actions]
        fill = float(action_fill)
        if not np.isfinite(fill) or any(not act.low[i] <= fill <= act.high[i] for i in held):
            raise ValueError(f"action_fill must be finite and within the bounds of the held action entries {held}, "
                             f"got {action_fill}")
        self._action_template = np.full(act.shape, fill, dtype=act.dtype)

        # --- how a target is set
        if set_target is not None and not (callable(set_target) or isinstance(set_target, str)):
            raise ValueError(f"set_target must be a function, the name of a reset option, or None; "
                             f"got {set_target!r}")
        self._set_target = set_target
        if distance is not None and not callable(distance):
            raise ValueError(f"distance must be a function distance(env, observation, target) or None, got "
                             f"{distance!r}")
        self._distance_fn = distance

        # --- what the env itself tells: dt, start distribution, target range
        if dt is None:
            dt = getattr(env.unwrapped, "dt", None)
            if dt is None:
                raise ValueError("dt: the env has no dt attribute; state its step in seconds")
        if isinstance(action_repeat, bool) or not isinstance(action_repeat, int) or action_repeat < 1:
            raise ValueError(f"action_repeat must be a positive integer, got {action_repeat!r}")
        self.action_repeat = action_repeat
        need_probe = start_mean is None or start_cov is None or target_low is None or target_high is None
        if need_probe:
            if int(probe_resets) < 2:
                raise ValueError(f"probe_resets must be at least 2, got {probe_resets}")
            states, goals = self._resets(int(probe_resets), int(probe_seed))
            if start_mean is None:
                start_mean = states.mean(0)
            if start_cov is None:
                start_cov = np.cov(states.T).reshape(D, D) + START_VARIANCE_FLOOR * np.eye(D)
            target_low = goals.min(0) if target_low is None else target_low
            target_high = goals.max(0) if target_high is None else target_high

        A = len(angles)
        names = state_names + tuple(f"{f}({a})" for a in angles for f in ("sin", "cos"))
        if isinstance(cost_weight, Mapping):
            W = np.zeros((D + 2 * A, D + 2 * A))
            for n, w in cost_weight.items():
                if n not in names:
                    raise ValueError(f"cost_weight: {n!r} is not an entry of the augmented state {names}")
                W[names.index(n), names.index(n)] = float(w)
        else:
            W = np.asarray(cost_weight, dtype=np.float64)
            if W.shape != (D + 2 * A, D + 2 * A):
                raise ValueError(f"cost_weight must be a ({D + 2 * A}, {D + 2 * A}) matrix on the augmented state "
                                 f"{names}, got shape {W.shape}")

        self.goal_spec = GoalEnvSpec(
            state_names=state_names, angle_names=tuple(angles),
            action_names=tuple(f"action[{i}]" for i in self._actions), action_bound=high,
            target_names=target_names, target_embedding=E,
            target_offset=np.zeros(D) if target_offset is None else target_offset,
            goal_to_target=np.eye(T), cost_weight=W, cost_width=float(cost_width), dt=float(dt) * action_repeat,
            start_mean=start_mean, start_cov=start_cov, target_low=target_low, target_high=target_high,
            target_rule=target_rule,
        )  # fmt: skip
        self.observation_space = spaces.Dict({
            "observation": spaces.Box(-np.inf, np.inf, (D,), np.float64),
            "desired_goal": spaces.Box(-np.inf, np.inf, (T,), np.float64),
        })  # fmt: skip
        bound = high.astype(act.dtype)
        self.action_space = spaces.Box(-bound, bound, (len(self._actions),), act.dtype)
        self.target = np.zeros(T)

    # ----------------------------------------------------------------- reading the env
    def _state(self, obs: Observation) -> np.ndarray:
        return np.asarray(self._state_fn(self.env.unwrapped, obs), dtype=np.float64).reshape(-1)

    def _target(self, obs: Observation) -> np.ndarray:
        return np.asarray(self._target_fn(self.env.unwrapped, obs), dtype=np.float64).reshape(-1)

    def _resets(self, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """The states `(n, D)` and targets `(n, T)` the wrapped env starts from at ``n`` resets seeded ``seed``,
        ``seed + 1``, ..."""
        states, targets = [], []
        for k in range(n):  # read at once: an env may reuse its observation's arrays
            obs, _ = self.env.reset(seed=seed + k)
            states.append(self._state(obs))
            targets.append(self._target(obs))
        return np.array(states), np.array(targets)

    @property
    def spec(self):
        """The wrapped env's registration (its time limit is the episode length), unless made from one of its own."""
        own = self.__dict__.get("_own_spec")
        return own if own is not None else self.env.spec

    @spec.setter
    def spec(self, value) -> None:  # gym.make sets the spec of the env it makes
        self.__dict__["_own_spec"] = value

    # ----------------------------------------------------------------- the Gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset the env; with ``options={"target": tau}``, for that target (through ``set_target``), else for the
        goal the env draws itself. Other options pass through to the env."""
        super().reset(seed=seed)
        options = dict(options or {})
        tau = options.pop("target", None)
        if tau is not None:
            tau = self.goal_spec.check_target(tau)
            if self._set_target is None:
                raise ValueError("this env cannot be told a target (no set_target was given to the adapter); "
                                 "reset it without one to test the goals it draws itself")
            if isinstance(self._set_target, str):
                options[self._set_target] = tau.copy()
        obs, info = self.env.reset(seed=seed, options=options or None)
        if tau is not None and callable(self._set_target):
            obs = self._set_target(self.env.unwrapped, tau.copy())
        self.target = self._target(obs) if tau is None else tau
        if tau is not None and not np.allclose(self._target(obs), tau, rtol=1e-6, atol=1e-9):
            raise ValueError(f"set_target did not set the target: the env's observation shows "
                             f"{self._target(obs).tolist()} for the target {tau.tolist()}")
        return self._obs(obs), self._info(obs, dict(info))

    def step(self, action):
        """One control period: ``action_repeat`` env steps with ``action`` (fewer where the env's episode ends
        first); ``info["env_reward"]`` is the env's reward summed over them, the rest of ``info`` the last one's."""
        a = self._action_template.copy()
        a[list(self._actions)] = np.asarray(action, dtype=a.dtype).reshape(-1)
        total = 0.0
        for _ in range(self.action_repeat):
            obs, reward, terminated, truncated, info = self.env.step(a)
            total += float(reward)
            if terminated or truncated:
                break
        info = self._info(obs, dict(info))
        info["env_reward"] = total
        return self._obs(obs), -info["cost"], terminated, truncated, info

    def render(self):
        return self.env.render()

    def close(self):
        self.env.close()

    def _obs(self, obs: Observation) -> dict[str, np.ndarray]:
        return {"observation": self._state(obs), "desired_goal": self.target.copy()}

    def _info(self, obs: Observation, info: dict) -> dict:
        x = self._state(obs)
        d = (self.goal_spec.distance(x, self.target) if self._distance_fn is None
             else self._distance_fn(self.env.unwrapped, obs, self.target.copy()))
        info.update(state=x, target=self.target.copy(), cost=float(self.goal_spec.cost(x, self.target)),
                    distance=float(d))
        return info

    # ----------------------------------------------------------------- the env's own goals
    def draw_targets(self, n: int, seed: int) -> np.ndarray:
        """`(n, T)` the targets the env draws itself, at ``n`` resets seeded ``seed``, ``seed + 1``, ...
        (the goal-conditioned protocol tests on these, where an env offers them)."""
        return self._resets(int(n), int(seed))[1].reshape(int(n), self.goal_spec.target_dim)
