"""``check_goal_env`` catches each silent mistake of a goal-conditioned env, one deliberately broken env per
mistake; the shipped envs pass; the agent runs the cheap part when it is made, and a rollout without costs
is an error, not a NaN in the log."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

import spmt_rl
from spmt_rl import GoalEnvError, check_goal_env
from spmt_rl.agents import SPMTPILCO
from spmt_rl.envs.cartpole import SPMTCartPoleEnv


class NoCost(gym.Wrapper):
    """Forgets ``info["cost"]``."""

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        return obs, r, term, trunc, {k: v for k, v in info.items() if k != "cost"}


class IgnoresTarget(gym.Wrapper):
    """Resets at a target of its own, whatever is asked."""

    def reset(self, *, seed=None, options=None):
        return self.env.reset(seed=seed, options={"target": 1.2})


class WideActions(gym.Wrapper):
    """Declares actions in [-2, 2] while the spec says [-1, 1]."""

    def __init__(self, env):
        super().__init__(env)
        self.action_space = spaces.Box(-2.0, 2.0, shape=(1,), dtype=np.float32)


class RenamedGoal(gym.ObservationWrapper):
    """Calls the goal ``goal`` instead of ``desired_goal``."""

    def __init__(self, env):
        super().__init__(env)
        s = dict(env.observation_space.spaces)
        s["goal"] = s.pop("desired_goal")
        self.observation_space = spaces.Dict(s)

    def observation(self, obs):
        obs = dict(obs)
        obs["goal"] = obs.pop("desired_goal")
        return obs


class HalfCost(gym.Wrapper):
    """Reports half the cost the spec computes."""

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        return obs, r / 2, term, trunc, {**info, "cost": info["cost"] / 2}


def cartpole(**kw):
    return gym.make("SPMTCartPole-v0", **kw)


def test_the_shipped_cartpole_passes_noisy_or_not():
    check_goal_env(cartpole())  # the true state in info["state"] is what its cost is of
    check_goal_env(cartpole(obs_noise_std=0.0, cost_width=1.0), steps=20, targets=3, seed=4)


@pytest.mark.parametrize("make, fragment", [
    (lambda: NoCost(cartpole()), r"info\['cost'\] is missing or not finite after 20 of 20 steps"),
    (lambda: IgnoresTarget(cartpole()), r"does not honour the target"),
    (lambda: WideActions(cartpole()), r"bounds \[\[-2.0\], \[2.0\]\] disagree with the spec's action_bound \[1.0\]"),
    (lambda: RenamedGoal(cartpole()), r"no 'desired_goal' entry"),
    (lambda: SPMTCartPoleEnv(), r"no time limit"),
    (lambda: HalfCost(cartpole()), r"info\['cost'\] disagrees with spec.cost of the state by up to 0\.\d+"),
])  # fmt: skip
def test_each_silent_mistake_is_caught(make, fragment):
    with pytest.raises(GoalEnvError, match=fragment):
        check_goal_env(make())


def test_an_env_without_a_spec_is_a_type_error_and_problems_are_listed_together():
    with pytest.raises(TypeError, match="goal_spec"):
        check_goal_env(gym.make("CartPole-v1"))
    with pytest.raises(GoalEnvError) as e:
        check_goal_env(WideActions(RenamedGoal(SPMTCartPoleEnv())))
    assert str(e.value).count("\n- ") == 3  # keys, action bounds and time limit, in one message


def test_a_cost_that_differs_on_purpose_can_be_exempted():
    check_goal_env(HalfCost(cartpole()), check_cost=False)
    with pytest.raises(GoalEnvError, match="missing"):
        check_goal_env(NoCost(cartpole()), check_cost=False)  # but it must still be there


def test_the_agent_checks_the_spaces_when_made_and_refuses_a_rollout_without_costs():
    with pytest.raises(GoalEnvError, match="disagree with the spec's action_bound"):
        SPMTPILCO(WideActions(cartpole()), [0.0], progress=False)
    with pytest.raises(GoalEnvError, match="no 'desired_goal' entry"):
        SPMTPILCO(RenamedGoal(cartpole()), [0.0], progress=False)
    SPMTPILCO(SPMTCartPoleEnv(), [0.0], horizon=5, progress=False)  # no time limit: fine with a horizon
    agent = SPMTPILCO(NoCost(cartpole()), [0.0], horizon=5, progress=False)
    with pytest.raises(ValueError, match=r"no finite info\['cost'\] after 5 of 5 steps"):
        agent.learn(1)


def test_the_arm_passes():
    env = gym.make("SPMTLynxArm-v0")
    try:
        check_goal_env(env, steps=2, targets=1)
    finally:
        env.close()


def test_check_goal_env_is_exported_at_the_top():
    assert spmt_rl.check_goal_env is check_goal_env
