"""Gymnasium registration of the environments that ship with spmt-rl.

Each environment's id, entry points and episode length are stated here, once. Entry points are
strings, so this module imports neither the environments' modules nor PyBullet: ``import spmt_rl``
(which calls :func:`register_envs`) stays light, and ``gym.make("SPMTCartPole-v0")`` imports the env
on first use. ``gym.make("spmt_rl:SPMTCartPole-v0")`` works without importing :mod:`spmt_rl` first.

The time limits are the tasks' episode lengths, and the agent's default horizon. An env of your
own is registered with :func:`gymnasium.register` in your own code, like any Gymnasium env
(``docs/guide/new-task.md``); nothing here needs to change for it.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

__all__ = ["CARTPOLE_EPISODE_STEPS", "ENVIRONMENTS", "LYNX_ARM_EPISODE_STEPS", "MUJOCO_TASK_EPISODE_STEPS",
           "REACHER_EPISODE_STEPS", "register_envs"]

CARTPOLE_EPISODE_STEPS = 40  #: 4 s at 10 Hz
LYNX_ARM_EPISODE_STEPS = 10  #: 5 s at 2 Hz
#: the wrapped community tasks' own episode length (FetchReach, FetchPush: 2 s; Reacher: 1 s)
MUJOCO_TASK_EPISODE_STEPS = 50
#: Reacher-v5's 50 steps of 0.02 s, controlled at 25 Hz (two env steps per step of the adapter)
REACHER_EPISODE_STEPS = 25

#: id -> keyword arguments of :func:`gymnasium.register`.
ENVIRONMENTS: dict[str, dict] = {
    "SPMTCartPole-v0": dict(
        entry_point="spmt_rl.envs.cartpole:SPMTCartPoleEnv",
        vector_entry_point="spmt_rl.envs.cartpole:SPMTCartPoleVectorEnv",
        max_episode_steps=CARTPOLE_EPISODE_STEPS,
    ),
    "SPMTLynxArm-v0": dict(
        entry_point="spmt_rl.envs.lynx_arm:SPMTLynxArmEnv",
        max_episode_steps=LYNX_ARM_EPISODE_STEPS,
    ),
    # the community's MuJoCo tasks through the adapter (the `robotics` extra)
    **{
        env_id: dict(entry_point=f"spmt_rl.envs.robotics:{factory}", max_episode_steps=MUJOCO_TASK_EPISODE_STEPS)
        for env_id, factory in (("SPMTFetchReach-v4", "fetch_reach"), ("SPMTFetchPush-v4", "fetch_push"))
    },
    **{
        env_id: dict(entry_point=f"spmt_rl.envs.robotics:{factory}", max_episode_steps=REACHER_EPISODE_STEPS)
        for env_id, factory in (("SPMTReacher-v5", "reacher"), ("SPMTReacherJoint-v5", "reacher_joint"))
    },
}


def register_envs() -> None:
    """Register every environment of :data:`ENVIRONMENTS` that is not registered yet."""
    for env_id, kwargs in ENVIRONMENTS.items():
        if env_id not in registry:
            register(id=env_id, **kwargs)
