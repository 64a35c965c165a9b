"""The one rollout loop, on the single and the vectorised cart-pole."""

import gymnasium as gym
import numpy as np
import pytest
from helpers import pd_policy

import spmt_rl  # noqa: F401  (registers the environments)
from spmt_rl.envs.cartpole import SPMTCartPoleVectorEnv
from spmt_rl.rollout import rollout


def manual(env, seed, target, steps, dtype=np.float32):
    """The loop written out; the single env is passed float32 actions, a vector env float64 ones."""
    obs, info = env.reset(seed=seed, options={"target": target})
    S, A, S1, C, D = [], [], [], [], [info["tip_distance"]]
    for _ in range(steps):
        u = pd_policy(obs["observation"][None], np.array([[target]]))[0].astype(dtype)
        S.append(obs["observation"])
        obs, _, term, trunc, info = env.step(u)
        A.append(u)
        S1.append(obs["observation"])
        C.append(info["cost"])
        D.append(info["tip_distance"])
        if term or trunc:
            break
    return np.array(S), np.array(A), np.array(S1), np.array(C), np.array(D)


def test_single_env_rollout_equals_a_hand_written_loop():
    env = gym.make("SPMTCartPole-v0", cost_width=2.0)
    ep = rollout(env, pd_policy, 0.4, 12, seed=5, info_keys=("tip_distance",))
    S, A, S1, C, D = manual(gym.make("SPMTCartPole-v0", cost_width=2.0), 5, 0.4, 12)
    assert ep.states.shape == (1, 12, 4) and ep.actions.shape == (1, 12, 1) and ep.costs.shape == (1, 12)
    np.testing.assert_array_equal(ep.states[0], S)
    np.testing.assert_array_equal(ep.next_states[0], S1)
    np.testing.assert_array_equal(ep.actions[0].astype(np.float32), A)
    np.testing.assert_array_equal(ep.costs[0], C)
    np.testing.assert_array_equal(ep.info["tip_distance"][0], D)
    np.testing.assert_array_equal(ep.targets, [[0.4]])
    assert ep.final_info["cost"] == C[-1] and ep.frames == []
    np.testing.assert_array_equal(ep.states[0, 1:], ep.next_states[0, :-1])  # one trajectory


def test_single_env_rollout_stops_at_the_time_limit():
    env = gym.make("SPMTCartPole-v0", max_episode_steps=3)
    ep = rollout(env, pd_policy, 0.0, 5, seed=1)
    assert ep.states.shape == (1, 3, 4) and ep.costs.shape == (1, 3)


def test_vector_env_rollout_equals_single_env_rollouts():
    targets = np.array([-1.0, -1.0, 0.3, 1.2])
    venv = SPMTCartPoleVectorEnv(num_envs=4, max_episode_steps=10, cost_width=2.0)
    ep = rollout(venv, pd_policy, targets, 10, seed=7, info_keys=("tip_distance",))
    assert ep.states.shape == (4, 10, 4) and ep.info["tip_distance"].shape == (4, 11)
    env = gym.make("SPMTCartPole-v0", cost_width=2.0)
    for i, tau in enumerate(targets):  # sub-env i is seeded 7 + i
        S, _, S1, C, D = manual(env, 7 + i, float(tau), 10, dtype=np.float64)
        np.testing.assert_allclose(ep.states[i], S, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ep.next_states[i], S1, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ep.costs[i], C, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ep.info["tip_distance"][i], D, rtol=0, atol=1e-9)
    assert np.abs(ep.costs[0] - ep.costs[1]).max() > 1e-4  # same target, other start


def test_frames_are_recorded_at_the_reset_and_after_every_step():
    env = gym.make("SPMTCartPole-v0", render_mode="rgb_array")
    ep = rollout(env, pd_policy, 0.5, 3, seed=0, render=True)
    assert len(ep.frames) == 4 and ep.frames[0].shape == (400, 600, 3) and ep.frames[0].dtype == np.uint8
    assert np.abs(ep.frames[0].astype(int) - ep.frames[3].astype(int)).max() > 0


def test_bad_arguments_and_early_vector_ends_raise():
    venv = SPMTCartPoleVectorEnv(num_envs=2, max_episode_steps=3)
    with pytest.raises(RuntimeError, match="ended after 3 < 5 steps"):
        rollout(venv, pd_policy, [0.0, 0.5], 5, seed=0)
    with pytest.raises(ValueError, match="sub-environments"):
        rollout(venv, pd_policy, [0.0, 0.5, 1.0], 2, seed=0)
    with pytest.raises(ValueError, match="horizon"):
        rollout(gym.make("SPMTCartPole-v0"), pd_policy, 0.0, 0, seed=0)
