"""The approach schedule (``approach_offset``, ``approach_steps``): the policy aims at ``tau + o_t`` for the
first steps, in the prediction (policy input and cost centre) and in real rollouts alike."""

import numpy as np
import pytest
import torch
from helpers import SPEC, XI, rbf_policy, targets_state

from spmt_rl.agents.propagation import Propagator
from spmt_rl.rollout import rollout


def _offsets(H, k, dx):
    off = torch.zeros(H, 4, dtype=torch.float64)
    off[:k, 0] = dx
    return off


def test_prediction_aims_at_the_offset_targets_for_the_first_steps(cartpole_gp):
    """The trajectory with offsets is the step-by-step chain of :meth:`Propagator.step` with each step's
    target shifted and each reached state's cost centred on the aim that led to it."""
    H, k = 6, 2
    policy = rbf_policy()
    off = _offsets(H, k, 0.3)
    xi = targets_state([-0.5, 0.4])
    prop = Propagator(SPEC, policy, cartpole_gp.factors(), XI, H, target_offsets=off)
    with torch.no_grad():
        traj = prop(SPEC.start_mean, SPEC.start_cov, xi)
        m, S = torch.tensor(SPEC.start_mean).expand(2, 4), torch.tensor(SPEC.start_cov).expand(2, 4, 4)
        costs = []
        for t in range(H):
            m, S = prop.step(m, S, xi + off[t])
            costs.append(prop.cost(m, S, prop.cost_centre(xi + off[t]))[0])
            torch.testing.assert_close(traj.means[:, t + 1], m, rtol=1e-12, atol=1e-14)
            torch.testing.assert_close(traj.covs[:, t + 1], S, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(traj.cost_means, torch.stack(costs, 1), rtol=1e-12, atol=1e-14)
        plain = Propagator(SPEC, policy, cartpole_gp.factors(), XI, H)(SPEC.start_mean, SPEC.start_cov, xi)
        zero = Propagator(SPEC, policy, cartpole_gp.factors(), XI, H, target_offsets=0 * off)(
            SPEC.start_mean, SPEC.start_cov, xi)
    assert torch.equal(zero.means, plain.means) and torch.equal(zero.cost_means, plain.cost_means)
    assert not torch.allclose(traj.means[:, 1], plain.means[:, 1])  # the aim moved the first step
    with pytest.raises(ValueError, match=r"target_offsets must be finite, of shape \(6, 4\)"):
        Propagator(SPEC, policy, cartpole_gp.factors(), XI, H, target_offsets=off[:3])


def test_rollout_shows_the_policy_the_shifted_targets():
    import gymnasium as gym

    seen = []

    def policy_fn(states, targets):
        seen.append(targets.copy())
        return np.zeros((len(states), 1))

    env = gym.make("SPMTCartPole-v0")
    off = np.zeros((5, 1))
    off[:2] = 0.25
    ep = rollout(env, policy_fn, 0.5, 5, seed=0, target_offsets=off)
    np.testing.assert_array_equal(np.concatenate(seen)[:, 0], [0.75, 0.75, 0.5, 0.5, 0.5])
    np.testing.assert_array_equal(ep.targets, [[0.5]])
    with pytest.raises(ValueError, match=r"target_offsets must be finite, of shape \(5, 1\)"):
        rollout(env, policy_fn, 0.5, 5, seed=0, target_offsets=np.zeros((4, 1)))
    env.close()


def test_agent_applies_its_schedule(small_agent):
    agent = small_agent(approach_offset=[0.2], approach_steps=3)
    off = agent.target_offsets
    assert off.shape == (8, 1) and off[:3, 0].tolist() == [0.2] * 3 and not off[3:].any()
    assert small_agent().target_offsets is None
    agent.learn(2)  # a random rollout, then a policy trial through the shifted prediction and rollout
    h = agent.history[-1]
    assert h["kind"] == "policy" and np.isfinite(h["predicted_cost_sum"])
    seen = []
    act = agent.act
    agent.act = lambda s, t: seen.append(np.array(t)) or act(s, t)
    agent._rollout(agent.training_targets[0], random_actions=False)
    np.testing.assert_allclose(np.concatenate(seen)[:, 0], [-0.3] * 3 + [-0.5] * 5)


@pytest.mark.parametrize("kw, err, match", [
    (dict(approach_steps=2), ValueError, "go together"),
    (dict(approach_offset=[0.1]), ValueError, "go together"),
    (dict(approach_offset=[0.1], approach_steps=8), ValueError, r"approach_steps must be an integer in \[0, 8\)"),
    (dict(approach_offset=[0.1], approach_steps=True), TypeError, "approach_steps"),
    (dict(approach_offset=[0.1, 0.2], approach_steps=1), ValueError, r"approach_offset must be 1 real numbers"),
    (dict(approach_offset=[float("nan")], approach_steps=1), ValueError, "approach_offset must be 1 real numbers"),
    (dict(approach_offset=[True], approach_steps=1), TypeError, "approach_offset must be 1 real numbers"),
    (dict(approach_offset="up", approach_steps=1), TypeError, "approach_offset must be 1"),
])  # fmt: skip
def test_bad_schedules_raise(small_agent, kw, err, match):
    with pytest.raises(err, match=match):
        small_agent(**kw)
