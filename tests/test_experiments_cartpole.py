"""The cart-pole test protocol (paper section 5.1): test targets, vectorised rollouts, policies, numbers."""

import json

import gymnasium as gym
import numpy as np
import pytest
from helpers import FakeAgent, pd_policy, zero_policy

from spmt_rl.envs.cartpole import SPMTCartPoleEnv
from spmt_rl.experiments.cartpole import (
    TEST_TARGETS,
    agent_policy,
    covered_mask,
    evaluate_generalisation,
    nearest_controller_policy,
    rollout_costs,
    swing_up_times,
    target_masks,
)

TARGETS = np.array([-1.0, 0.3, 1.2])
R, H, SEED = 4, 10, 7


def single_env_costs(policy_fn, seed, target, steps, env=None):
    env = env or gym.make("SPMTCartPole-v0")
    obs, _ = env.reset(seed=seed, options={"target": float(target)})
    costs = []
    for _ in range(steps):
        u = policy_fn(obs["observation"][None], np.array([[target]]))[0]
        obs, reward, *_, info = env.step(u)
        assert reward == -info["cost"]
        costs.append(info["cost"])
    return np.array(costs)


# ----------------------------------------------------------------------------- constants
def test_test_targets():
    assert TEST_TARGETS.shape == (31,)
    assert TEST_TARGETS[0] == -1.5 and TEST_TARGETS[-1] == 1.5 and TEST_TARGETS[15] == 0.0
    np.testing.assert_allclose(np.diff(TEST_TARGETS), 0.1, atol=1e-12)
    assert {-1.0, -0.5, 0.0, 0.5, 1.0} <= set(TEST_TARGETS.tolist())  # the training targets are tested


def test_target_masks_cover_1p2_and_the_gaps_between_training_targets():
    covered, between = target_masks(TEST_TARGETS, [-1.0, -0.5, 0.0, 0.5, 1.0])
    assert covered.sum() == 25 and TEST_TARGETS[covered].min() == -1.2 and TEST_TARGETS[covered].max() == 1.2
    gaps = [-0.9, -0.8, -0.7, -0.6, -0.4, -0.3, -0.2, -0.1, 0.1, 0.2, 0.3, 0.4, 0.6, 0.7, 0.8, 0.9]
    np.testing.assert_allclose(TEST_TARGETS[between], gaps, atol=1e-12)
    _, single = target_masks(TEST_TARGETS, [0.0])  # one training target: nothing lies between
    assert not single.any()
    # the judged range on its own, edges included despite the grid's rounding (1.5 is 31 steps of 0.1 from -1.5)
    assert covered_mask(TEST_TARGETS, 1.5).all() and covered_mask(TEST_TARGETS, 1.2).tolist() == covered.tolist()
    assert covered_mask(TEST_TARGETS, 0.05).sum() == 1


# ----------------------------------------------------------------------------- rollouts
@pytest.mark.parametrize(
    "policy_fn, cost_width",
    [(zero_policy, 0.25), (pd_policy, 0.25), (zero_policy, 2.0), (pd_policy, 2.0)],
)
def test_rollout_costs_equal_single_env_rollouts(policy_fn, cost_width):
    # the default width 0.25 saturates the cost at ~1 while the pole hangs; width 2 keeps it informative
    costs = rollout_costs(policy_fn, TARGETS, R, H, SEED, env_kwargs={"cost_width": cost_width})
    assert costs.shape == (len(TARGETS), R, H)
    assert np.all((costs >= 0) & (costs <= 1))
    env = gym.make("SPMTCartPole-v0", cost_width=cost_width)
    for k in (0, 5, 11):  # sub-env k = i * R + r runs rollout r at TARGETS[i], seeded SEED + k
        i, r = divmod(k, R)
        ref = single_env_costs(policy_fn, SEED + k, TARGETS[i], H, env=env)
        np.testing.assert_allclose(costs[i, r], ref, rtol=0, atol=1e-9)
    if cost_width == 2.0:
        assert np.abs(costs[0, 0] - costs[0, 1]).max() > 1e-4  # different rollouts start differently
        assert np.abs(costs[0, 0] - costs[2, 0]).max() > 1e-2  # and the target matters


def test_rollout_costs_pass_per_env_targets_and_observations():
    seen = []

    def recording(states, targets):
        seen.append((states.copy(), targets.copy()))
        return np.zeros((len(states), 1))

    rollout_costs(recording, TARGETS, R, 3, SEED)
    assert len(seen) == 3
    for states, targets in seen:
        assert states.shape == (len(TARGETS) * R, 4)
        np.testing.assert_array_equal(targets, np.repeat(TARGETS, R)[:, None])  # (M, T)
    env = SPMTCartPoleEnv()
    obs, _ = env.reset(seed=SEED + 6, options={"target": TARGETS[1]})
    np.testing.assert_allclose(seen[0][0][6], obs["observation"], rtol=0, atol=1e-12)


def test_rollout_costs_longer_than_time_limit_do_not_autoreset():
    steps = 45  # the registered limit is 40; the vector env is built with the horizon as its limit
    costs = rollout_costs(pd_policy, [0.5], 1, steps, SEED)
    ref = single_env_costs(pd_policy, SEED, 0.5, steps, env=SPMTCartPoleEnv())
    np.testing.assert_allclose(costs[0, 0], ref, rtol=0, atol=1e-9)


def test_rollout_costs_rejects_bad_targets():
    with pytest.raises(ValueError):
        rollout_costs(zero_policy, [2.0], 1, 2, 0)


# ----------------------------------------------------------------------------- policies
def test_nearest_controller_policy_routes_rows_to_nearest_agent():
    agents = [FakeAgent(-1.0, 10.0), FakeAgent(0.0, 20.0), FakeAgent(1.0, 30.0)]
    policy_fn = nearest_controller_policy(agents)
    targets = np.array([-1.4, -0.4, 0.6, 0.2, 1.5, -0.6, 0.49])
    u = policy_fn(np.zeros((len(targets), 4)), targets)
    np.testing.assert_array_equal(u[:, 0], [10, 20, 30, 20, 30, 10, 20])
    assert [len(a.calls) for a in agents] == [1, 1, 1]  # one call per agent, rows grouped
    np.testing.assert_array_equal(agents[0].calls[0], [[-1.0], [-1.0]])  # own training target by default
    np.testing.assert_array_equal(agents[2].calls[0], [[1.0], [1.0]])


def test_nearest_controller_policy_with_test_target_input():
    agents = [FakeAgent(-1.0, 1.0), FakeAgent(1.0, 2.0)]
    policy_fn = nearest_controller_policy(agents, use_test_target=True)
    u = policy_fn(np.zeros((3, 4)), np.array([0.7, -0.2, -1.5]))
    np.testing.assert_array_equal(u[:, 0], [2, 1, 1])
    np.testing.assert_array_equal(agents[0].calls[0], [[-0.2], [-1.5]])
    np.testing.assert_array_equal(agents[1].calls[0], [[0.7]])


def test_nearest_controller_policy_needs_single_target_agents():
    bad = FakeAgent(0.0, 1.0)
    bad.training_targets = np.array([[0.0], [0.5]])
    with pytest.raises(ValueError, match="one per agent"):
        nearest_controller_policy([bad])


def test_agent_policy_matches_agent_act():
    from spmt_rl.agents import SPMTPILCO

    agent = SPMTPILCO(gym.make("SPMTCartPole-v0"), [-0.5, 0.5], num_basis=5, progress=False, seed=3)
    rng = np.random.default_rng(0)
    states, targets = rng.normal(size=(6, 4)), rng.uniform(-1.5, 1.5, size=6)
    u = agent_policy(agent)(states, targets)
    assert u.shape == (6, 1)
    np.testing.assert_array_equal(u, agent.act(states, targets[:, None]))
    np.testing.assert_allclose(u[2], agent.act(states[2], targets[2:3]), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(agent_policy(agent)(states, targets[:, None]), u)  # (M, 1) targets, as rollouts pass


# ----------------------------------------------------------------------------- numbers
def test_evaluate_generalisation_equals_direct_computation():
    res = evaluate_generalisation(pd_policy, TARGETS, R, H, SEED, last_steps=4)
    costs = rollout_costs(pd_policy, TARGETS, R, H, SEED)
    per_rollout = costs.mean(2)
    np.testing.assert_allclose(res["targets"], TARGETS)
    np.testing.assert_allclose(res["mean_cost_per_step"], costs.mean((1, 2)), rtol=1e-12)
    np.testing.assert_allclose(res["stderr95"], 1.96 * per_rollout.std(1, ddof=1) / np.sqrt(R), rtol=1e-12)
    np.testing.assert_allclose(res["mean_cost_last_2s"], costs[:, :, -4:].mean((1, 2)), rtol=1e-12)
    np.testing.assert_allclose(res["cost_curve"], costs.mean(1), rtol=1e-12)
    assert (res["rollouts"], res["horizon"], res["seed"], res["last_steps"]) == (R, H, SEED, 4)
    json.dumps(res)  # plain floats and lists
    # default final phase: the last 2 s = 20 steps, clipped to the horizon
    res_default = evaluate_generalisation(pd_policy, TARGETS[:1], 2, 5, SEED)
    assert res_default["last_steps"] == 5
    np.testing.assert_allclose(res_default["mean_cost_last_2s"], res_default["mean_cost_per_step"], rtol=1e-12)


def test_swing_up_times_are_the_first_step_below_threshold():
    costs = np.array([[1.0, 0.9, 0.4, 0.6, 0.1], [1.0, 1.0, 1.0, 1.0, 0.7], [0.2, 1.0, 1.0, 1.0, 1.0]])
    np.testing.assert_allclose(swing_up_times(costs), [0.3, np.inf, 0.1])
    assert swing_up_times(costs[None]).shape == (1, 3)
