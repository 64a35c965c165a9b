"""Goal-conditioned Gymnasium environments of spmt-rl (installed as ``spmt_rl.envs``).

* ``SPMTCartPole-v0`` (:mod:`spmt_rl.envs.cartpole`): cart-pole swing-up and balance over a target
  cart position, with a vectorised twin for many rollouts at once.
* ``SPMTLynxArm-v0`` (:mod:`spmt_rl.envs.lynx_arm`): a PyBullet low-cost arm stacking foam blocks,
  observed by a simulated depth camera.
* ``SPMTFetchReach-v4``, ``SPMTReacher-v5``, ``SPMTFetchPush-v4`` (:mod:`spmt_rl.envs.robotics`, the
  ``robotics`` extra): the community's MuJoCo tasks, each through
  :class:`~spmt_rl.envs.adapter.GymGoalAdapter`, which makes any Gymnasium env with ``Box`` spaces a
  goal-conditioned task.

``import spmt_rl`` registers them all (:mod:`spmt_rl.envs.registration`, where their ids, entry points and
episode lengths are stated). Each env describes itself to a
learner through ``env.unwrapped.goal_spec`` (:class:`spmt_rl.spec.GoalEnvSpec`).
"""
