"""The named experiments: the paper's settings, and every preset builds a valid agent."""

from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

from spmt_rl.agents import SPMTPILCO, AgentConfig
from spmt_rl.envs.lynx_kinematics import BLOCK_SIZE
from spmt_rl.experiments.presets import PRESETS, TEST_BLOCKS, TOWER_XY, TRAIN_BLOCKS, block_goal, make_env


def test_cartpole_presets_are_the_papers_experiments_with_one_search_setting():
    """Experiments 1-3 (paper section 5.1): the same five targets and budgets as the paper, Xi only in
    Experiment 1, and one policy-search setting for all three, so that their comparison is fair (the
    single-target controllers keep their restarts in every trial, where those still win, and have no beam:
    their search has no split optimum to leave)."""
    e1, e2, e3 = (PRESETS[f"cartpole-exp{k}"] for k in (1, 2, 3))
    for p in (e1, e2, e3):
        assert p.env_id == "SPMTCartPole-v0" and p.agent.policy == "rbf" and p.agent.horizon is None
        assert sorted(p.agent.training_targets) == [[-1.0], [-0.5], [0.0], [0.5], [1.0]]
        # only Xi differs, and the restarts, the stall test and the beam (a single target keeps restarts in
        # every trial, runs every search to its cap and has no beam)
        loose = dict(target_cov=None, restart_trials=None, policy_stall_rtol=None, beam_size=1, beam_trials=0)
        assert replace(p.agent, **loose) == replace(e1.agent, **loose)
        assert p.env_kwargs == {}
    np.testing.assert_array_equal(e1.agent.target_cov, np.diag([0.1**2, 0.0, 0.0, 0.0]))
    np.testing.assert_array_equal(e2.agent.target_cov, np.zeros((4, 4)))
    np.testing.assert_array_equal(e3.agent.target_cov, np.zeros((4, 4)))
    assert (e1.trials, e2.trials, e3.trials) == (20, 20, 10)
    assert not e1.independent and not e2.independent and e3.independent
    # the search setting: 150 L-BFGS iterations and one restart (five targets: in the first four policy
    # trials only, and a beam of three policies in the first eight), each search shared by two one-thread
    # processes, its steps compiled; everything else the agent's defaults
    assert e1.agent == AgentConfig(e1.agent.training_targets, e1.agent.target_cov, policy_iters=150,
                                   policy_restarts=1, restart_trials=4, policy_stall_rtol=1e-4, beam_size=3,
                                   beam_trials=8, search_workers=2, threads=1, compile=True)  # fmt: skip
    assert all(PRESETS[k].agent.compile for k in ("cartpole-single", "cartpole-exp2", "cartpole-exp3"))
    assert e3.agent.policy_restarts == 1 and e3.agent.restart_trials is None and e3.agent.policy_stall_rtol is None
    assert e3.agent.beam_size == 1 and (e2.agent.beam_size, e2.agent.beam_trials) == (3, 8)
    # the horizon is the env's time limit, 40 steps = 4 s, as in the paper
    assert SPMTPILCO.from_config(make_env(e1.env_id), e1.agent, progress=False).config.horizon == 40


def test_arm_presets_are_the_papers_setting():
    p = PRESETS["arm-stack"]
    assert p.env_id == "SPMTLynxArm-v0" and p.agent.policy == "affine" and p.trials == 16
    assert p.agent.horizon is None and gym.spec(p.env_id).max_episode_steps == 10
    assert [round(t[2] / BLOCK_SIZE - 0.5) + 1 for t in p.agent.training_targets] == list(TRAIN_BLOCKS)
    np.testing.assert_allclose(p.agent.target_cov, np.eye(3) * BLOCK_SIZE**2 / 4, rtol=0, atol=0)
    narrow = PRESETS["arm-stack-narrow"]
    assert narrow.agent == p.agent and narrow.env_kwargs == {"cost_width": BLOCK_SIZE}
    tower, release = PRESETS["arm-tower"], PRESETS["arm-stack-release"]
    assert tower.env_kwargs == {**release.env_kwargs, "observe_command": True, "level_weight": BLOCK_SIZE}
    assert tower.trials == release.trials
    xi = np.zeros((7, 7))
    xi[:3, :3] = release.agent.target_cov
    assert tower.agent == replace(release.agent, target_cov=xi.tolist(), approach_offset=[0.0, 0.0, 0.03],
                                  approach_steps=2)
    for j in TEST_BLOCKS:  # the per-block baseline
        b = PRESETS[f"arm-block{j}"]
        assert b.agent.training_targets == [list(block_goal(j))] and b.trials == 10
        np.testing.assert_array_equal(b.agent.target_cov, np.zeros((3, 3)))
        assert b.agent.policy == "affine" and b.agent.policy_iters == p.agent.policy_iters


def test_block_goals_sit_on_the_tower():
    np.testing.assert_allclose(block_goal(2), (*TOWER_XY, 1.5 * BLOCK_SIZE), rtol=0, atol=1e-15)
    np.testing.assert_allclose(block_goal(6), (*TOWER_XY, 5.5 * BLOCK_SIZE), rtol=0, atol=1e-15)
    assert set(TRAIN_BLOCKS) < set(TEST_BLOCKS) and {3, 6} == set(TEST_BLOCKS) - set(TRAIN_BLOCKS)
    with pytest.raises(ValueError, match="block must be >= 2"):
        block_goal(1)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_builds_a_valid_agent(name):
    """The agent's own validation accepts every preset; its horizon is None or within the time limit."""
    p = PRESETS[name]
    env = make_env(p.env_id, **p.env_kwargs)  # an id "module:EnvId" registers its env by importing the module
    limit = env.spec.max_episode_steps
    assert p.agent.horizon is None or 1 <= p.agent.horizon <= limit
    assert p.trials >= 1 and p.description
    try:
        agent = SPMTPILCO.from_config(env, p.agent, progress=False)
        assert agent.config.horizon == (p.agent.horizon or limit)
        assert agent.config.training_targets == [list(map(float, t)) for t in p.agent.training_targets]
        np.testing.assert_array_equal(agent.target_cov, p.agent.target_cov)
        for k, v in p.env_kwargs.items():  # the env took the setting, and the agent's spec shows it
            if k == "max_episode_steps":  # gym.make's own
                assert limit == v
                continue
            assert getattr(env.unwrapped, k) == v
            if k == "action_repeat":  # the adapter's: its control period
                assert agent.spec.dt == pytest.approx(env.unwrapped.env.unwrapped.dt * v)
            elif k == "release_height":
                np.testing.assert_array_equal(agent.spec.target_offset[:3], [0.0, 0.0, v])
            elif k == "observe_command":
                assert len(agent.spec.command_names) == (4 if v else 0)
            elif k == "level_weight":
                assert agent.spec.cost_weight[4, 4] == pytest.approx((v * 0.3 * np.pi) ** 2)
            else:
                assert getattr(agent.spec, k) == v
    finally:
        env.close()
