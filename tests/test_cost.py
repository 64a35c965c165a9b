"""The one saturating cost: its value, the spec's cost through it, the envs' ``info["cost"]`` through it, and
the analytic expected cost as its expectation (Monte Carlo)."""

import gymnasium as gym
import numpy as np
import torch

import spmt_rl  # noqa: F401  (registers the envs)
from spmt_rl.cost import cost_matrix, saturating
from spmt_rl.moments import saturating_cost
from spmt_rl.spec import GoalEnvSpec


def test_saturating_values():
    expected = 1 - np.exp(-0.5 * np.array([0, 1.0, 4.0]))
    np.testing.assert_allclose(saturating([0.0, 0.25, 1.0], 0.5), expected, rtol=1e-15)
    assert saturating(np.inf, 1.0) == 1.0
    np.testing.assert_array_equal(cost_matrix(np.eye(2), 0.5), 4 * np.eye(2))


def _point_spec() -> GoalEnvSpec:
    W = np.diag([1.0, 0.5])
    return GoalEnvSpec(
        state_names=("x", "y"), angle_names=(), action_names=("ux", "uy"), action_bound=[1.0, 1.0],
        target_names=("x", "y"), target_embedding=np.eye(2), target_offset=np.zeros(2), goal_to_target=np.eye(2),
        cost_weight=W, cost_width=0.3, dt=0.1, start_mean=np.zeros(2), start_cov=np.eye(2),
        target_low=[-1, -1], target_high=[1, 1],
    )  # fmt: skip


def test_spec_cost_is_the_saturating_cost_of_its_quadratic_form():
    spec = _point_spec()
    x, tau = np.array([[0.2, -0.1], [0.0, 0.5]]), np.array([0.1, 0.3])
    d = x - tau
    q = np.einsum("bi,ij,bj->b", d, spec.cost_weight, d)
    np.testing.assert_array_equal(spec.cost(x, tau), saturating(q, spec.cost_width))
    np.testing.assert_array_equal(spec.cost_matrix, spec.cost_weight / spec.cost_width**2)


def test_expected_cost_is_the_expectation_of_the_spec_cost():
    spec = _point_spec()
    mean, tau = np.array([0.1, -0.2]), np.array([0.3, 0.1])
    A = np.array([[0.3, 0.05], [-0.1, 0.2]])
    cov = A @ A.T
    x = np.random.default_rng(0).multivariate_normal(mean, cov, size=400_000)
    mc = spec.cost(x, tau)
    t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    ec, var, _ = saturating_cost(t(mean), t(cov), t(spec.target_state(tau)), t(spec.cost_matrix))
    assert abs(ec.item() - mc.mean()) < 4 * mc.std() / np.sqrt(len(mc))
    np.testing.assert_allclose(var.item(), mc.var(), rtol=2e-2)


def test_the_cartpole_reports_the_spec_cost_of_its_state():
    env = gym.make("SPMTCartPole-v0", obs_noise_std=0.0, cost_width=1.5)  # wide: the costs vary
    spec = env.unwrapped.goal_spec
    obs, info = env.reset(seed=3, options={"target": 0.4})
    rng = np.random.default_rng(0)
    costs, ours = [info["cost"]], [spec.cost(obs["observation"], [0.4])]
    for _ in range(15):
        obs, reward, *_, info = env.step(rng.uniform(-1, 1, 1).astype(np.float32))
        costs.append(info["cost"])
        ours.append(spec.cost(obs["observation"], [0.4]))
        assert reward == -info["cost"]
    np.testing.assert_allclose(costs, ours, rtol=1e-12, atol=1e-14)
    assert max(costs) - min(costs) > 0.05  # the steps moved the pole: not a trivial agreement
