"""A task of one's own: a pendulum swung up to, and held at, a target angle.

The worked example of ``docs/guide/new-task.md``. A rod of mass 1 kg and length 1 m hangs from a motor
whose torque is bounded by 2.5 N m, too weak to lift it straight up: it must swing up. The target
``tau`` is an angle near the top (``pi`` is upright), in ``[pi - 0.4, pi + 0.4]`` rad; holding the rod
off the vertical takes a steady torque, so each target needs its own controller, and one policy
``u = pi(x, tau - x)`` learns them all.

Importing this module registers ``GoalPendulum-v0`` with Gymnasium; ``gym.make(
"examples.goal_pendulum:GoalPendulum-v0")`` imports it first (from the repository's root).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from spmt_rl.cost import saturating
from spmt_rl.spec import GoalEnvSpec

LENGTH, MASS, GRAVITY, FRICTION, MAX_TORQUE, DT = 1.0, 1.0, 9.81, 0.01, 2.5, 0.1
TARGET_LOW, TARGET_HIGH = np.pi - 0.4, np.pi + 0.4


def pendulum_spec(cost_width: float = 0.5) -> GoalEnvSpec:
    """How the pendulum describes itself to a learner: state ``(theta, theta_dot)``, ``theta`` an angle, the
    target an angle, and the cost the saturating cost of the tip's distance from the target's tip."""
    # augmented state (theta, theta_dot, sin theta, cos theta); the tip is LENGTH (sin theta, -cos theta), so
    # the squared tip distance is LENGTH^2 ((sin - sin tau)^2 + (cos - cos tau)^2)
    W = np.diag([0.0, 0.0, LENGTH**2, LENGTH**2])
    return GoalEnvSpec(
        state_names=("theta", "theta_dot"), angle_names=("theta",), action_names=("torque",),
        action_bound=[MAX_TORQUE], target_names=("theta_target",), target_embedding=[[1.0], [0.0]],
        target_offset=[0.0, 0.0], goal_to_target=[[1.0]], cost_weight=W, cost_width=cost_width, dt=DT,
        start_mean=[0.0, 0.0], start_cov=0.1**2 * np.eye(2), target_low=[TARGET_LOW], target_high=[TARGET_HIGH],
    )  # fmt: skip


def _derivatives(s: np.ndarray, u: float) -> np.ndarray:
    theta, omega = s
    inertia = MASS * LENGTH**2 / 3
    return np.array([omega, (u - FRICTION * omega - MASS * GRAVITY * LENGTH / 2 * np.sin(theta)) / inertia])


class GoalPendulumEnv(gym.Env):
    """The pendulum as a goal-conditioned Gymnasium env (see the module docstring).

    Observation: ``observation`` ``(theta, theta_dot)``, ``desired_goal`` ``(tau,)``, ``achieved_goal``
    ``(theta,)``. Action: the torque, ``Box(-2.5, 2.5, (1,))``. ``info["cost"]``: the saturating cost
    of the tip's distance from the target's tip. ``reset(options={"target": tau})`` sets the target;
    without it, it is drawn uniformly from the target range.
    """

    metadata = {"render_modes": []}

    def __init__(self, cost_width: float = 0.5):
        self.goal_spec = pendulum_spec(cost_width)
        self.observation_space = spaces.Dict({
            "observation": spaces.Box(-np.inf, np.inf, (2,), np.float64),
            "achieved_goal": spaces.Box(-np.inf, np.inf, (1,), np.float64),
            "desired_goal": spaces.Box(TARGET_LOW, TARGET_HIGH, (1,), np.float64),
        })  # fmt: skip
        self.action_space = spaces.Box(-MAX_TORQUE, MAX_TORQUE, (1,), np.float32)
        self.state = np.zeros(2)
        self.target = np.pi

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        target = (options or {}).get("target")
        if target is None:
            self.target = float(self.np_random.uniform(TARGET_LOW, TARGET_HIGH))
        else:
            self.target = float(self.goal_spec.check_target(target)[0])
        spec = self.goal_spec
        self.state = self.np_random.multivariate_normal(spec.start_mean, spec.start_cov)
        return self._obs(), self._info()

    def step(self, action):
        u = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -MAX_TORQUE, MAX_TORQUE))
        h = DT / 10  # classical Runge-Kutta, 10 substeps, the torque held over the step
        s = self.state
        for _ in range(10):
            k1 = _derivatives(s, u)
            k2 = _derivatives(s + h / 2 * k1, u)
            k3 = _derivatives(s + h / 2 * k2, u)
            k4 = _derivatives(s + h * k3, u)
            s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.state = s
        info = self._info()
        return self._obs(), -info["cost"], False, False, info

    def _obs(self):
        return {"observation": self.state.copy(), "achieved_goal": self.state[:1].copy(),
                "desired_goal": np.array([self.target])}

    def _info(self):
        theta, tau = self.state[0], self.target
        tip = LENGTH * np.array([np.sin(theta), -np.cos(theta)])
        goal = LENGTH * np.array([np.sin(tau), -np.cos(tau)])
        return {"cost": float(saturating(np.sum((tip - goal) ** 2), self.goal_spec.cost_width)), "target": tau}


if "GoalPendulum-v0" not in gym.registry:
    gym.register(id="GoalPendulum-v0", entry_point=GoalPendulumEnv, max_episode_steps=40)  # 4 s at 10 Hz
