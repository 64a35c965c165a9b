"""The one rollout loop: a policy acting in a goal-conditioned env, single or vectorised.

A *policy function* maps a batch of states and targets to actions::

    policy_fn(states (B, D), targets (B, T)) -> actions (B, F)      # numpy, float64

The loop feeds it the env's ``observation`` (noisy, as a real controller would see it) and the
target each rollout was reset with (plus, with ``target_offsets``, that step's offset: an approach
schedule, where the policy aims elsewhere for the first steps while the env's goal stays put).
A single Gymnasium env is a batch of one: ``B = 1``, the action
is passed as a float32 ``(F,)`` array, and the rollout ends early if the env terminates or
truncates. A vector env (``gymnasium.vector.VectorEnv``) runs ``B = num_envs`` rollouts in lock
step; it must run the whole horizon without any sub-environment ending.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from gymnasium.vector import VectorEnv

__all__ = ["Episodes", "PolicyFn", "rollout"]

PolicyFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass
class Episodes:
    """``B`` rollouts of ``H`` steps (``H`` may be shorter than asked for a single env that ended).

    Attributes:
        states: `(B, H, D)` observed states before each step.
        actions: `(B, H, F)` actions taken.
        next_states: `(B, H, D)` observed states after each step.
        costs: `(B, H)` ``info["cost"]`` after each step (NaN where the env reports none).
        targets: `(B, T)` the targets.
        info: for each requested info key, `(B, H + 1)` values: at the reset, then after each step.
        final_info: the env's ``info`` after the last step (for a single env, as returned).
        frames: rendered frames at the reset and after each step (with ``render=True``), else empty.
    """

    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    costs: np.ndarray
    targets: np.ndarray
    info: dict[str, np.ndarray] = field(default_factory=dict)
    final_info: dict[str, Any] = field(default_factory=dict)
    frames: list[Any] = field(default_factory=list)


def rollout(
    env,
    policy_fn: PolicyFn,
    targets,
    horizon: int,
    *,
    seed: int | None = None,
    info_keys: Sequence[str] = (),
    render: bool = False,
    reset_options: dict | None = None,
    target_offsets=None,
) -> Episodes:
    """Roll ``policy_fn`` out for ``horizon`` steps.

    Args:
        env: a Gymnasium env with ``Dict`` observations (``observation``, ``desired_goal``) and a
            ``reset(options={"target": ...})`` option, or a vector env of such.
        policy_fn: ``(states (B, D), targets (B, T)) -> actions (B, F)``.
        targets: single env: `(T,)` (or a scalar for ``T = 1``); vector env: `(B,)` or `(B, T)`.
        horizon: steps ``H``.
        seed: the reset's seed (a vector env seeds sub-environment ``i`` with ``seed + i``).
        info_keys: ``info`` entries to record at the reset and after every step.
        render: record ``env.render()`` at the reset and after every step.
        reset_options: further ``reset`` options beside the target (for example the arm's
            ``continue_tower``).
        target_offsets: `(horizon, T)` offsets added to the targets the policy sees at each step (the
            env is reset with the targets themselves), or None.

    Returns:
        :class:`Episodes`.

    Raises:
        ValueError: a horizon below 1, or targets or target offsets of the wrong size.
        RuntimeError: a sub-environment of a vector env ended before ``horizon`` steps.
    """
    H = int(horizon)
    if H < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    vector = isinstance(env, VectorEnv)
    tg = np.asarray(targets, dtype=np.float64)
    if vector:
        B = env.num_envs
        if tg.size == 0 or tg.size % B:
            raise ValueError(f"a vector env of {B} sub-environments needs ({B},) or ({B}, T) targets, got {tg.shape}")
        tg = tg.reshape(B, -1)
        option = tg[:, 0] if tg.shape[1] == 1 else tg
    else:
        tg = tg.reshape(1, -1)
        if tg.shape[1] == 0:
            raise ValueError("need a target")
        option = float(tg[0, 0]) if tg.shape[1] == 1 else tg[0]
    if target_offsets is None:
        aims = np.zeros((H, tg.shape[1]))
    else:
        aims = np.asarray(target_offsets, dtype=np.float64)
        if aims.shape != (H, tg.shape[1]) or not np.all(np.isfinite(aims)):
            raise ValueError(f"target_offsets must be finite, of shape ({H}, {tg.shape[1]}); got {aims.shape}")
    obs, info = env.reset(seed=seed, options={**(reset_options or {}), "target": option})
    trace = {k: [np.atleast_1d(np.asarray(info[k], dtype=np.float64))] for k in info_keys}
    frames = [env.render()] if render else []
    states, actions, nexts, costs = [], [], [], []
    for t in range(H):
        x = np.asarray(obs["observation"])
        xb = x if vector else x[None]
        u = np.asarray(policy_fn(xb, tg + aims[t]))
        obs, _, terminated, truncated, info = env.step(u.reshape(B, -1) if vector else u.reshape(-1).astype(np.float32))
        states.append(xb)
        actions.append(u.reshape(len(xb), -1))
        nexts.append(np.asarray(obs["observation"]) if vector else np.asarray(obs["observation"])[None])
        costs.append(np.broadcast_to(np.asarray(info.get("cost", np.nan), dtype=np.float64), (len(xb),)))
        for k in info_keys:
            trace[k].append(np.atleast_1d(np.asarray(info[k], dtype=np.float64)))
        if render:
            frames.append(env.render())
        ended = np.any(terminated) or np.any(truncated)
        if ended and vector and t < H - 1:
            raise RuntimeError(f"a sub-environment ended after {t + 1} < {H} steps")
        if ended and not vector:
            break
    return Episodes(
        states=np.stack(states, 1), actions=np.stack(actions, 1), next_states=np.stack(nexts, 1),
        costs=np.stack(costs, 1), targets=tg, info={k: np.stack(v, 1) for k, v in trace.items()},
        final_info=dict(info), frames=frames,
    )  # fmt: skip
