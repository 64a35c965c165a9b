"""The SPMT-PILCO agent: learning, target selection, restarts, failed searches, its configuration."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import DT, SPEC, XI

from spmt_rl.agents import SPMTPILCO, AgentConfig
from spmt_rl.agents.search import optimize_policy, search_policy
from spmt_rl.agents.targets import select_target, target_utilities


def test_learn_collects_data_and_history(learned):
    agent, _ = learned
    assert len(agent.rollouts) == 3 and [h["kind"] for h in agent.history] == ["random", "policy", "policy"]
    assert all(r["states"].shape == (8, 4) and r["actions"].shape == (8, 1) for r in agent.rollouts)
    assert all(np.abs(r["actions"]).max() <= 1 for r in agent.rollouts)
    h = agent.history[-1]
    assert len(h["utilities"]) == 3 and len(h["predicted_cost_sums"]) == 3


def test_last_prediction_is_the_rollout_targets_prediction(learned):
    """After a policy trial, ``last_prediction`` is the predicted trajectory of the target rolled out."""
    agent, _ = learned
    h = agent.history[-1]
    pred = agent.last_prediction
    assert pred["state_mean"].shape == (9, 4) and pred["cost_mean"].shape == (8,)
    assert pred["cost_mean"].sum() == pytest.approx(h["predicted_cost_sum_rollout_target"], rel=1e-12)
    assert pred["cost_mean"].sum() == pytest.approx(h["predicted_cost_sums"][h["target_index"]], rel=1e-12)
    np.testing.assert_allclose(pred["state_mean"][0], SPEC.start_mean, rtol=0, atol=1e-15)


def test_target_selection_strategies(learned, small_agent):
    agent, _ = learned
    covs = agent.predict_trajectory(agent.training_targets)["state_cov"]
    u = target_utilities(covs)
    np.testing.assert_allclose(u, np.linalg.det(covs[:, 1:]).sum(-1))
    counts = np.zeros(3)
    for _ in range(3000):
        counts[select_target("utility", 0, covs, agent.np_rng)[0]] += 1
    np.testing.assert_allclose(counts / 3000, u / u.sum(), atol=0.04)
    assert [select_target("round_robin", t, covs, agent.np_rng)[0] for t in range(4)] == [0, 1, 2, 0]
    assert small_agent(target_selection="round_robin").config.target_selection == "round_robin"


def test_restarts_keep_the_best_search(learned):
    """``policy_restarts`` perturbs the best parameters, searches again and keeps the lowest objective."""
    agent, _ = learned
    state = {k: v.clone() for k, v in agent.policy.state_dict().items()}
    saved = agent.config.policy_restarts, agent.config.restart_noise, agent.config.policy_iters
    agent.config.policy_restarts, agent.config.restart_noise, agent.config.policy_iters = 2, 0.3, 3
    try:
        out = search_policy(agent)
        objs = out["restart_objectives"]
        assert len(objs) == 3 and out["objective"] == min(objs)
        with torch.no_grad():
            now = agent.objective()[0].item()
        assert now == pytest.approx(out["objective"], rel=1e-9)  # no-grad path: other summation order
        assert out["iterations"] <= 9 and out["evaluations"] >= 3
    finally:
        agent.config.policy_restarts, agent.config.restart_noise, agent.config.policy_iters = saved
        agent.policy.load_state_dict(state)


def test_skipped_restarts_leave_a_run_as_if_they_had_lost(small_agent):
    """Past ``restart_trials`` the restarts are not run, but their perturbations are drawn: a run whose
    restarts all lose is the same, bit for bit, with the restarts cut."""
    kw = dict(policy_restarts=1, restart_noise=30.0, policy_iters=3)  # perturbations this large always lose
    full = small_agent(**kw).learn(4)
    cut = small_agent(**kw, restart_trials=1).learn(4)
    objs = [h["policy_restart_objectives"] for h in full.history if h["kind"] == "policy"]
    assert len(objs) == 3 and all(r[1] > r[0] for r in objs)  # the restarts lost
    assert "policy_restart_objectives" in cut.history[1]
    assert all("policy_restart_objectives" not in h for h in cut.history[2:])
    evaluations = [sum(h["policy_evaluations"] for h in a.history[2:]) for a in (cut, full)]
    assert evaluations[0] < evaluations[1]
    for r1, r2 in zip(full.rollouts, cut.rollouts, strict=True):
        for k in r1:
            np.testing.assert_array_equal(r1[k], r2[k])
    for p1, p2 in zip(full.policy.parameters(), cut.policy.parameters(), strict=True):
        assert torch.equal(p1, p2)
    assert torch.equal(full.generator.get_state(), cut.generator.get_state())


def test_non_finite_objective_restores_parameters(learned, monkeypatch):
    agent, _ = learned
    before = [p.detach().clone() for p in agent.policy.parameters()]
    calls = {"n": 0}
    original = SPMTPILCO.objective

    def flaky(self, prop=None, targets=None):
        calls["n"] += 1
        loss, traj = original(self, prop, targets)
        return (loss * float("nan") if calls["n"] > 1 else loss), traj

    monkeypatch.setattr(SPMTPILCO, "objective", flaky)
    with pytest.warns(RuntimeWarning, match="non-finite"):
        optimize_policy(agent, max_iter=3)
    for p, q in zip(agent.policy.parameters(), before, strict=True):
        torch.testing.assert_close(p.detach(), q)


def test_failed_factorisation_in_search_restores_parameters(learned, monkeypatch):
    """A line-search trial point whose prediction breaks a Cholesky ends the search cleanly (seen on the
    arm: an exploding affine policy), like a non-finite objective."""
    agent, _ = learned
    before = [p.detach().clone() for p in agent.policy.parameters()]
    calls = {"n": 0}
    original = SPMTPILCO.objective

    def breaking(self, prop=None, targets=None):
        calls["n"] += 1
        if calls["n"] > 1:
            torch.linalg.cholesky(-torch.eye(2, dtype=DT))
        return original(self, prop, targets)

    monkeypatch.setattr(SPMTPILCO, "objective", breaking)
    with pytest.warns(RuntimeWarning, match="linear algebra failed"):
        out = optimize_policy(agent, max_iter=3)
    assert out["evaluations"] == 2
    for p, q in zip(agent.policy.parameters(), before, strict=True):
        torch.testing.assert_close(p.detach(), q)


def test_sat_squash_reaches_the_policy_and_acts_within_bounds():
    """``squash="sat"`` (PILCO's gSat) reaches the config and the policy (the checkpoint keeps it too)."""
    env = gym.make("SPMTCartPole-v0")
    agent = SPMTPILCO(env, [0.0], policy="affine", horizon=5, squash="sat", progress=False)
    assert agent.config.squash == "sat" and agent.policy.squash == "sat"
    with torch.no_grad():
        agent.policy.b.fill_(math.pi / 2)
    u = agent.act(np.zeros(4), np.array([0.0]))
    np.testing.assert_allclose(u, [SPEC.action_bound[0]])


def test_config_is_normalised_and_the_horizon_defaults_to_the_time_limit():
    """``training_targets`` become `(n, T)` lists, ``Xi`` an exactly symmetric list (None: zeros), and
    ``horizon=None`` the env's time limit (40 steps); ``from_config`` builds the same agent."""
    env = gym.make("SPMTCartPole-v0")
    agent = SPMTPILCO(env, [-0.5, 0.5], None, num_basis=5, progress=False)
    assert agent.config.training_targets == [[-0.5], [0.5]] and agent.config.horizon == 40
    assert agent.config.target_cov == np.zeros((4, 4)).tolist()
    xi = np.diag([0.01, 0.01, 0.0, 0.0])
    xi[0, 1], xi[1, 0] = 1e-3, 1e-3 + 1e-12  # symmetric to round-off
    cfg = SPMTPILCO(env, [0.0], xi, horizon=7, num_basis=5, progress=False).config
    sym = np.array(cfg.target_cov)
    assert cfg.horizon == 7 and sym[0, 1] == sym[1, 0] == 0.5 * (xi[0, 1] + xi[1, 0])
    np.testing.assert_array_equal(SPMTPILCO(env, [0.0], XI.numpy(), num_basis=5, progress=False).target_cov, XI)
    again = SPMTPILCO.from_config(env, AgentConfig([[-0.5], [0.5]], None, num_basis=5), progress=False)
    assert again.config == agent.config
    for p, q in zip(again.policy.parameters(), agent.policy.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)  # the seed fixes the initial policy


@pytest.mark.parametrize(
    "kw, err, match",
    [
        (dict(training_targets=[2.0]), ValueError, r"\[-1.5"),
        (dict(training_targets=[]), ValueError, "empty"),
        (dict(target_cov=np.eye(3)), ValueError, "target_cov"),
        (dict(target_cov=-np.eye(4)), ValueError, "positive semi-definite"),
        (dict(target_selection="best"), ValueError, "target_selection"),
        (dict(policy="mlp"), ValueError, "unknown policy"),
        (dict(policy="feedback"), ValueError, "without angles"),
        (dict(squash="tanh"), ValueError, "squash"),
        (dict(policy_restarts=-1), ValueError, "policy_restarts"),
        (dict(horizon=41), ValueError, "time limit of 40"),
        (dict(horizon=0), ValueError, "horizon"),
        (dict(seed=-1), ValueError, "seed"),
        (dict(num_basis=0), ValueError, "num_basis"),
        (dict(policy_itrs=3), TypeError, "unknown agent settings"),
    ],
)
def test_bad_agent_arguments(small_agent, kw, err, match):
    with pytest.raises(err, match=match):
        small_agent(**kw)


def test_learn_rejects_a_bad_number_of_trials(small_agent):
    with pytest.raises(ValueError, match="n_trials"):
        small_agent().learn(n_trials=0)
