"""``check_goal_env``: does an env keep the goal-conditioned contract a learner relies on?

In the spirit of Gymnasium's ``check_env``, for the contract of ``docs/guide/new-task.md``:

* ``env.unwrapped.goal_spec`` is a :class:`~spmt_rl.spec.GoalEnvSpec`;
* the observation space is a ``Dict`` with ``observation`` `(D,)` and ``desired_goal`` `(G,)` boxes;
* the action space is a ``Box`` of shape `(F,)` whose bounds are ``[-action_bound, action_bound]``;
* a time limit is set (``gym.make(..., max_episode_steps=...)`` or the registration's);
* ``reset(options={"target": tau})`` honours the target: the observed ``desired_goal`` maps back to it;
* every step reports a finite ``info["cost"]`` that agrees with ``spec.cost`` of the state (the env's
  ``info["state"]`` where it reports its true state beside a noisy observation, else the observation).

Each of these, broken, would make a learner fail silently (a NaN cost sum, a policy trained for the wrong
target, actions clipped where the model thinks they are not). :func:`check_spaces` is the part that needs
no reset or step; the agent runs it when it is made.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from spmt_rl.spec import GoalEnvSpec

__all__ = ["GoalEnvError", "check_goal_env", "check_spaces", "spec_of"]


class GoalEnvError(ValueError):
    """An env breaks the goal-conditioned contract; the message lists every problem found."""


def spec_of(env) -> GoalEnvSpec:
    """The env's :class:`~spmt_rl.spec.GoalEnvSpec` (``env.unwrapped.goal_spec``); ``TypeError`` without one."""
    spec = getattr(getattr(env, "unwrapped", env), "goal_spec", None)
    if not isinstance(spec, GoalEnvSpec):
        raise TypeError("env must expose unwrapped.goal_spec (a spmt_rl.spec.GoalEnvSpec); found "
                        f"{type(spec).__name__}")
    return spec


def _raise_if(problems: list[str]) -> None:
    if problems:
        raise GoalEnvError("the env breaks the goal-conditioned contract:\n- " + "\n- ".join(problems))


def _space_problems(env, spec: GoalEnvSpec, time_limit: bool = True) -> list[str]:
    problems = []
    obs = env.observation_space
    if not isinstance(obs, spaces.Dict):
        problems.append(f"the observation space must be a gymnasium.spaces.Dict with 'observation' and "
                        f"'desired_goal' entries, got {type(obs).__name__}")
    else:
        for key, size, what in (("observation", spec.state_dim, f"the state {spec.state_names}"),
                                ("desired_goal", spec.goal_dim, "the goal (goal_to_target's columns)")):
            box = obs.spaces.get(key)
            if box is None:
                problems.append(f"the observation space has no {key!r} entry (keys: {sorted(obs.spaces)})")
            elif not isinstance(box, spaces.Box) or box.shape != (size,):
                problems.append(f"observation_space[{key!r}] must be a Box of shape ({size},), {what}; got {box}")
    act = env.action_space
    bound = spec.action_bound
    if not isinstance(act, spaces.Box) or act.shape != (spec.action_dim,):
        problems.append(f"the action space must be a Box of shape ({spec.action_dim},) for the actions "
                        f"{spec.action_names}, got {act}")
    elif not (np.allclose(act.high, bound, rtol=1e-6, atol=0) and np.allclose(act.low, -bound, rtol=1e-6, atol=0)):
        problems.append(f"the action space's bounds [{np.asarray(act.low).tolist()}, {np.asarray(act.high).tolist()}] "
                        f"disagree with the spec's action_bound {bound.tolist()}: the learner plans with actions "
                        "in [-action_bound, action_bound], which the env would clip or never see")
    if time_limit and getattr(getattr(env, "spec", None), "max_episode_steps", None) is None:
        problems.append("no time limit: make the env with gym.make(...) from a registration that sets "
                        "max_episode_steps, or pass max_episode_steps= (the episode length is the agent's horizon)")
    return problems


def check_spaces(env, time_limit: bool = True) -> None:
    """The checks of :func:`check_goal_env` that need no reset or step: the spec, the spaces and (with
    ``time_limit``) the time limit.

    Raises:
        TypeError: the env has no ``goal_spec``.
        GoalEnvError: a problem, listed.
    """
    _raise_if(_space_problems(env, spec_of(env), time_limit))


def check_goal_env(env, *, steps: int = 10, targets: int = 2, seed: int = 0, check_cost: bool = True,
                   cost_atol: float = 1e-6) -> None:
    """Check that ``env`` keeps the goal-conditioned contract (see the module docstring).

    It resets the env ``targets`` times at targets drawn from the spec's range and takes ``steps`` random
    actions after each reset (so it changes the env's state: check a fresh env, or reset it after).

    Args:
        env: the env, made with ``gym.make``.
        steps: random steps after each reset.
        targets: resets, each at its own target.
        seed: seeds the targets, the resets and the actions.
        check_cost: compare ``info["cost"]`` with ``spec.cost``; False for an env whose learner cost differs
            from its reported cost on purpose (then only its presence and finiteness are checked).
        cost_atol: the largest difference allowed between the two costs.

    Raises:
        TypeError: the env has no ``goal_spec``.
        GoalEnvError: every problem found, listed (spaces first; the reset and step checks run only where
            the spaces are right).
    """
    spec = spec_of(env)
    problems = _space_problems(env, spec)
    _raise_if(problems or _episode_problems(env, spec, steps, targets, seed, check_cost, cost_atol))


def _episode_problems(env, spec: GoalEnvSpec, steps: int, n_targets: int, seed: int, check_cost: bool,
                      cost_atol: float) -> list[str]:
    problems: list[str] = []
    rng = np.random.default_rng(seed)
    try:
        chosen = spec.sample_targets(n_targets, rng)
    except ValueError as e:
        return [str(e)]
    worst_goal, worst_cost, missing, steps_done = 0.0, 0.0, 0, 0
    for tau in chosen:
        option = float(tau[0]) if spec.target_dim == 1 else tau
        obs, info = env.reset(seed=int(rng.integers(2**31 - 1)), options={"target": option})
        seen = spec.target_from_goal(np.asarray(obs["desired_goal"], dtype=np.float64))
        gap = float(np.max(np.abs(seen - tau)))
        if not gap <= 1e-6 * max(1.0, float(np.max(np.abs(tau)))):
            worst_goal = max(worst_goal, gap if np.isfinite(gap) else np.inf)
        for _ in range(steps):
            action = (rng.uniform(-1, 1, spec.action_dim) * spec.action_bound).astype(env.action_space.dtype)
            obs, _, terminated, truncated, info = env.step(action)
            steps_done += 1
            cost = info.get("cost")
            if cost is None or not np.isfinite(np.asarray(cost, dtype=np.float64)).all():
                missing += 1
            elif check_cost:
                state = np.asarray(info.get("state", obs["observation"]), dtype=np.float64)
                worst_cost = max(worst_cost, float(np.max(np.abs(spec.cost(state, tau) - float(cost)))))
            if terminated or truncated:
                break
    if worst_goal > 0:
        problems.append(f"reset(options={{'target': tau}}) does not honour the target: the observed desired_goal "
                        f"maps (goal_to_target) to a target up to {worst_goal:.3g} away from the one asked for")
    if missing:
        problems.append(f"info['cost'] is missing or not finite after {missing} of {steps_done} steps: the learner "
                        "reads each step's cost from info['cost'] (spmt_rl.cost.saturating of the state)")
    if worst_cost > cost_atol:
        problems.append(f"info['cost'] disagrees with spec.cost of the state by up to {worst_cost:.3g} (allowed "
                        f"{cost_atol:g}): the cost the learner minimises is not the cost the env reports (report "
                        "the true state as info['state'] where the observation is noisy, or pass check_cost=False "
                        "where the two differ on purpose)")
    return problems
