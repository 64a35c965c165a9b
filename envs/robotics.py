"""The community's MuJoCo tasks as goal-conditioned tasks, each a few statements to :class:`GymGoalAdapter`.

* ``SPMTFetchReach-v4``: Gymnasium-Robotics' ``FetchReach-v4``. The state is the gripper's position, the
  action its displacement (the gripper's own opening is held), the target the env's ``desired_goal``.
* ``SPMTReacher-v5``: Gymnasium's ``Reacher-v5``, a torque-driven two-link arm. The state is the two joint
  angles, their velocities and the fingertip's position; the target is the fingertip's goal, set by
  moving the env's target body. The torques change at 25 Hz, every other step of the env.
* ``SPMTReacherJoint-v5``: the same arm and goals, the target stated in joint angles instead: the
  angles that put the fingertip on the goal (the arm's inverse kinematics, elbow bent one way), with the
  state the joint angles and velocities. The cost is on the joint angles; ``info["distance"]`` is still
  the fingertip's distance from the goal in metres. Given the kinematics, the learner is left only the
  dynamics, which in joint space are nearly linear.
* ``SPMTFetchPush-v4``: Gymnasium-Robotics' ``FetchPush-v4``. The state is the gripper's and the block's
  positions, the target the block's goal; the cost weighs the block's distance from its goal and,
  less, the gripper's distance from the block (the gripper has to reach the block before it can push).

They need the optional extra: ``pip install 'spmt-rl[robotics]'`` (``gymnasium-robotics``, ``mujoco``).
Each cost but the joint-space Reacher's is the saturating cost of a distance in metres; ``distance`` in every
step's ``info`` is that distance (for the joint-space Reacher, the fingertip's, in metres).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from .adapter import GymGoalAdapter

__all__ = ["REACHER_RADIUS", "fetch_push", "fetch_reach", "reacher", "reacher_fk", "reacher_ik", "reacher_joint",
           "reacher_rule"]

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


def _reacher_joints(env, obs) -> np.ndarray:
    """Joint angles (unwrapped, as MuJoCo integrates them) and joint velocities."""
    return np.concatenate([env.data.qpos[:2], env.data.qvel[:2]])


def _reacher_state(env, obs) -> np.ndarray:
    """:func:`_reacher_joints` and the fingertip's (x, y)."""
    return np.concatenate([_reacher_joints(env, obs), env.get_body_com("fingertip")[:2]])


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


#: Reacher-v5's upper arm and forearm (to the fingertip) and its elbow's range (m, m, rad), as its model states
REACHER_LINKS = (0.1, 0.11, 3.0)


def reacher_ik(goal, links=REACHER_LINKS) -> np.ndarray:
    """The joint angles ``(q1, q2)`` `(..., 2)` that put Reacher's fingertip on ``goal`` `(..., 2)` (m), the elbow
    bent positively (``0 <= q2 <= q2_max``); ``q1`` in ``(-pi, pi]``. A goal out of reach (nearer the base than
    the folded arm, or beyond the stretched one) gets the angles of the nearest point in reach on its ray."""
    l1, l2, q2_max = links
    g = np.asarray(goal, dtype=np.float64)
    c = np.clip((np.square(g).sum(-1) - l1**2 - l2**2) / (2 * l1 * l2), np.cos(q2_max), 1.0)
    q2 = np.arccos(c)
    q1 = np.arctan2(g[..., 1], g[..., 0]) - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2))
    return np.stack([np.angle(np.exp(1j * q1)), q2], -1)


def reacher_fk(q, links=REACHER_LINKS) -> np.ndarray:
    """The fingertip's position `(..., 2)` (m) at joint angles ``q`` `(..., 2)`."""
    l1, l2, _ = links
    q = np.asarray(q, dtype=np.float64)
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    return np.stack([l1 * np.cos(q1) + l2 * np.cos(q12), l1 * np.sin(q1) + l2 * np.sin(q12)], -1)


def _links(env) -> tuple[float, float, float]:
    m = env.model
    return float(m.body("body1").pos[0]), float(m.body("fingertip").pos[0]), float(m.joint("joint1").range[1])


def _fingertip_distance(env, obs, target) -> float:
    """The fingertip's distance from the target body (m), as Reacher-v5 measures it."""
    return float(np.linalg.norm(env.get_body_com("fingertip")[:2] - env.get_body_com("target")[:2]))


def reacher_joint(cost_width: float = 1.0, velocity_weight: float = 0.01, action_repeat: int = 2,
                  **kwargs) -> GymGoalAdapter:
    """``Reacher-v5`` with the target in joint angles (see the module docstring); ``kwargs`` go to ``gym.make``.

    The target is :func:`reacher_ik` of the env's goal (the link lengths read from its model), and setting
    one puts the goal at :func:`reacher_fk` of it. The cost weighs the joint angles' error (rad) and, by
    ``velocity_weight``, the joint velocities (rad/s): the arm is to rest at the target. The width is wide
    (1 rad) because the goals lie up to pi rad from the start: a narrower cost is flat, with no gradient, at
    the arm's start for most of them. ``info["distance"]`` is the fingertip's distance from the goal in
    metres. ``action_repeat`` as in :func:`reacher`. The arm's geometry is checked against
    :data:`REACHER_LINKS` (a Reacher of other links needs its own kinematics).
    """
    env = _make("Reacher-v5", **kwargs)
    links = _links(env.unwrapped)
    if not np.allclose(links, REACHER_LINKS):
        raise ValueError(f"this Reacher's links {links} are not Reacher-v5's {REACHER_LINKS}")

    def set_goal(env, target):
        return _reacher_goal(env, reacher_fk(target, links))

    names = ("q1", "q2", "q1_dot", "q2_dot")
    return GymGoalAdapter(
        env, state=_reacher_joints, state_names=names,
        target=lambda env, obs: reacher_ik(obs[4:6], links), target_names=("goal_q1", "goal_q2"),
        target_embedding={"q1": "goal_q1", "q2": "goal_q2"},
        cost_weight={"q1": 1.0, "q2": 1.0, "q1_dot": velocity_weight, "q2_dot": velocity_weight},
        cost_width=cost_width, set_target=set_goal, action_repeat=action_repeat, distance=_fingertip_distance,
        target_low=[-np.pi, 0.0], target_high=[np.pi, links[2]],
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
