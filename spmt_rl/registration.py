"""Gymnasium registration of the spmt-rl environments.

Entry points are strings, so registering imports neither the environments' modules nor PyBullet:
``import spmt_rl`` stays light, and ``gym.make("SPMTCartPole-v0")`` imports the env on first use.
``gym.make("spmt_rl:SPMTCartPole-v0")`` works without importing :mod:`spmt_rl` first.

The time limits set here are the tasks' episode lengths, and the agent's default horizon.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

__all__ = ["ENVIRONMENTS", "register_envs"]

#: id -> keyword arguments of :func:`gymnasium.register`.
ENVIRONMENTS: dict[str, dict] = {
    "SPMTCartPole-v0": dict(
        entry_point="spmt_rl.envs.cartpole:SPMTCartPoleEnv",
        vector_entry_point="spmt_rl.envs.cartpole:SPMTCartPoleVectorEnv",
        max_episode_steps=40,  # 4 s at 10 Hz
    ),
    "SPMTLynxArm-v0": dict(
        entry_point="spmt_rl.envs.lynx_arm:SPMTLynxArmEnv",
        max_episode_steps=10,  # 5 s at 2 Hz
    ),
}


def register_envs() -> None:
    """Register every environment of :data:`ENVIRONMENTS` that is not registered yet."""
    for env_id, kwargs in ENVIRONMENTS.items():
        if env_id not in registry:
            register(id=env_id, **kwargs)
