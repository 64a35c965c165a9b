"""Goal-conditioned Gymnasium environments of spmt-rl (installed as ``spmt_rl.envs``).

Importing :mod:`spmt_rl` registers them, so ``gym.make("SPMTCartPole-v0")`` works after
``import spmt_rl`` and ``gym.make("spmt_rl:SPMTCartPole-v0")`` works without it. Entry points are
strings, so registering imports neither the physics nor PyBullet.
"""

from gymnasium.envs.registration import register, registry

_ENVS = {
    "SPMTCartPole-v0": dict(
        entry_point="spmt_rl.envs.cartpole:SPMTCartPoleEnv",
        vector_entry_point="spmt_rl.envs.cartpole:SPMTCartPoleVectorEnv",
        max_episode_steps=40,  # 4 s at 10 Hz (paper section 5.1)
    ),
    "SPMTLynxArm-v0": dict(
        entry_point="spmt_rl.envs.lynx_arm:SPMTLynxArmEnv",
        max_episode_steps=10,  # 5 s at 2 Hz (paper section 5.2)
    ),
}

for _id, _kwargs in _ENVS.items():
    if _id not in registry:
        register(id=_id, **_kwargs)
