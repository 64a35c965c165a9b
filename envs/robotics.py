"""The community's MuJoCo tasks as goal-conditioned tasks, each a few statements to :class:`GymGoalAdapter`.

* ``SPMTFetchReach-v4``: Gymnasium-Robotics' ``FetchReach-v4``. The state is the gripper's position, the
  action its displacement (the gripper's own opening is held), the target the env's ``desired_goal``.
* ``SPMTReacher-v5``: Gymnasium's ``Reacher-v5``, a torque-driven two-link arm. The state is the two joint
  angles, their velocities and the fingertip's position; the target is the fingertip's goal, set by
  moving the env's target body. The torques change at 25 Hz, every other step of the env.
* ``SPMTFetchPush-v4``: Gymnasium-Robotics' ``FetchPush-v4``. The state is the gripper's and the block's
  positions, the target the block's goal; the cost weighs the block's distance from its goal and,
  less, the gripper's distance from the block (the gripper has to reach the block before it can push).

They need the optional extra: ``pip install 'spmt-rl[robotics]'`` (``gymnasium-robotics``, ``mujoco``).
Each cost is the saturating cost of a distance in metres; ``distance`` in every step's ``info`` is it.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from .adapter import GymGoalAdapter

__all__ = ["REACHER_RADIUS", "fetch_push", "fetch_reach", "reacher", "reacher_rule"]

_EXTRA = "pip install 'spmt-rl[robotics]'"
#: Reacher-v5 draws its goals uniformly in the disc of this radius (m) about the arm's base
REACHER_RADIUS = 0.2


def _make(env_id: str, **kwargs) -> gym.Env:
    """``gym.make`` of a community task, with a one-line message naming the extra where it is missing."""
    try:
        import mujoco  # noqa: F401
    except ImportError:
        raise ImportError(f"{env_id} needs MuJoCo: {_EXTRA}") from None
    if env_id.startswith("Fetch"):
        try:
            import gymnasium_robotics
        except ImportError:
            raise ImportError(f"{env_id} needs gymnasium-robotics: {_EXTRA}") from None
        gym.register_envs(gymnasium_robotics)
    return gym.make(env_id, **kwargs)


def _fetch_goal(env, target: np.ndarray):
    """Put the goal of a Fetch env in place after its reset; its observation then shows it."""
    env.goal = np.array(target, dtype=np.float64)
    return env._get_obs()


_XYZ = ("x", "y", "z")


def fetch_reach(cost_width: float = 0.1, **kwargs) -> GymGoalAdapter:
    """``FetchReach-v4`` through the adapter (see the module docstring); ``kwargs`` go to ``gym.make``.

    The target range is the env's own: the gripper's start position, ``target_range`` (0.15 m) either way.
    """
    env = _make("FetchReach-v4", **kwargs)
    home, reach = env.unwrapped.initial_gripper_xpos[:3], env.unwrapped.target_range
    return GymGoalAdapter(
        env, state=[0, 1, 2], state_names=[f"grip_{a}" for a in _XYZ], target_names=[f"goal_{a}" for a in _XYZ],
        target_embedding={f"grip_{a}": f"goal_{a}" for a in _XYZ}, cost_weight={f"grip_{a}": 1.0 for a in _XYZ},
        cost_width=cost_width, set_target=_fetch_goal, actions=[0, 1, 2],
        target_low=home - reach, target_high=home + reach,
    )  # fmt: skip


def reacher_rule(target: np.ndarray) -> str | None:
    """Reacher-v5's goals lie inside the disc of radius :data:`REACHER_RADIUS` about the base."""
    if float(np.hypot(*target)) >= REACHER_RADIUS:
        return f"target {target.tolist()} is not inside the Reacher's disc of radius {REACHER_RADIUS} m"
    return None


def _reacher_state(env, obs) -> np.ndarray:
    """Joint angles (unwrapped, as MuJoCo integrates them), joint velocities, and the fingertip's (x, y)."""
    return np.concatenate([env.data.qpos[:2], env.data.qvel[:2], env.get_body_com("fingertip")[:2]])


def _reacher_goal(env, target: np.ndarray):
    """Move Reacher-v5's target body to ``target`` (it is a pair of slide joints), at rest."""
    qpos, qvel = env.data.qpos.copy(), env.data.qvel.copy()
    qpos[2:4], qvel[2:4] = target, 0.0
    env.set_state(qpos, qvel)
    return env._get_obs()


def reacher(cost_width: float = 0.05, action_repeat: int = 2, **kwargs) -> GymGoalAdapter:
    """``Reacher-v5`` through the adapter (see the module docstring); ``kwargs`` go to ``gym.make``.

    The target is read from the observation's target entries (4, 5); the cost is the saturating cost of the
    fingertip's distance from it. The torque is set every ``action_repeat`` env steps (25 Hz by default, so the
    registration's 25 steps are the env's 50); with another ``action_repeat`` pass ``max_episode_steps=50 //
    action_repeat`` to ``gym.make`` too.
    """
    env = _make("Reacher-v5", **kwargs)
    names = ("q1", "q2", "q1_dot", "q2_dot", "tip_x", "tip_y")
    return GymGoalAdapter(
        env, state=_reacher_state, state_names=names, angles=("q1", "q2"),
        target=[4, 5], target_names=("goal_x", "goal_y"), target_embedding={"tip_x": "goal_x", "tip_y": "goal_y"},
        cost_weight={"tip_x": 1.0, "tip_y": 1.0}, cost_width=cost_width, set_target=_reacher_goal,
        action_repeat=action_repeat,
        target_low=[-REACHER_RADIUS] * 2, target_high=[REACHER_RADIUS] * 2, target_rule=reacher_rule,
    )  # fmt: skip


def fetch_push(cost_width: float = 0.1, approach_weight: float = 0.25, **kwargs) -> GymGoalAdapter:
    """``FetchPush-v4`` through the adapter (see the module docstring); ``kwargs`` go to ``gym.make``.

    The cost weighs ``|block - goal|^2 + approach_weight |gripper - block|^2``: the target state puts both the
    gripper and the block at the goal, and the second term, a weight on their difference, is blind to where
    both are.
    """
    env = _make("FetchPush-v4", **kwargs)
    u = env.unwrapped
    grip, block, goal = ([f"{part}_{a}" for a in _XYZ] for part in ("grip", "block", "goal"))
    rel = np.block([[np.eye(3), -np.eye(3)], [-np.eye(3), np.eye(3)]])
    W = np.diag([0.0] * 3 + [1.0] * 3) + approach_weight * rel
    centre = u.initial_gripper_xpos[:3] + u.target_offset
    low = centre - u.target_range
    high = centre + u.target_range
    low[2] = high[2] = u.height_offset
    return GymGoalAdapter(
        env, state=[0, 1, 2, 3, 4, 5], state_names=grip + block, target_names=goal,
        target_embedding={**dict(zip(grip, goal, strict=True)), **dict(zip(block, goal, strict=True))},
        cost_weight=W, cost_width=cost_width, set_target=_fetch_goal, actions=[0, 1, 2],
        target_low=low, target_high=high,
    )  # fmt: skip
