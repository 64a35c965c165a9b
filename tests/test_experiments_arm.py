"""The block-stacking test protocol (paper section 5.2): goals, evaluation outputs, the affine policy's reach."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import ScriptedPlacer

from spmt_rl.agents import SPMTPILCO
from spmt_rl.envs.lynx_kinematics import BLOCK_SIZE
from spmt_rl.experiments.arm import affine_extrapolation, block_of, evaluate_arm, tower_test
from spmt_rl.experiments.presets import TEST_BLOCKS, TRAIN_BLOCKS, block_goal


@pytest.fixture(scope="module")
def env():
    e = gym.make("SPMTLynxArm-v0")
    yield e
    e.close()


def test_block_goals_are_the_environments_goals(env):
    for j in TEST_BLOCKS:
        obs, _ = env.reset(seed=j, options={"n_blocks": j - 1})
        np.testing.assert_allclose(obs["desired_goal"], block_goal(j), atol=1e-12)
        assert block_of(block_goal(j)) == j
    with pytest.raises(ValueError, match="block"):
        block_goal(1)


def test_evaluate_arm_writes_results_and_figures(env, tmp_path):
    """An untrained agent (affine, theta = 0: the arm holds its home configuration) evaluated with 2
    rollouts per block: distances are the true geometry, per block and step, and files are written."""
    agent = SPMTPILCO(env, [block_goal(j) for j in TRAIN_BLOCKS], np.eye(3) * BLOCK_SIZE**2 / 4, policy="affine",
                      horizon=10, seed=0, progress=False)
    res = evaluate_arm(tmp_path, agent, env, preset=None, rollouts=2, seed=12345)
    assert set(res["blocks"]) == {f"block{j}" for j in TEST_BLOCKS}
    for j in TEST_BLOCKS:
        r = res["blocks"][f"block{j}"]
        assert r["trained"] == (j in TRAIN_BLOCKS)
        assert len(r["distance_mean"]) == 11 and r["rollouts"] == 2
        # theta = 0 holds the home configuration (block near (0.187, 0, 0.135)): far from every goal
        home = np.array([0.187, 0.0, 0.135])
        assert r["final_true_distance"] == pytest.approx(np.linalg.norm(home - block_goal(j)), abs=0.03)
        assert 0 <= r["stacked"] <= 2
        assert r["final_aim_distance"] == r["final_distance"]  # no release height: the aim is the goal
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["blocks"]["block3"]["final_distance"] == res["blocks"]["block3"]["final_distance"]
    assert (tmp_path / "figures" / "distance.png").stat().st_size > 1000
    assert (tmp_path / "figures" / "true_distance.png").stat().st_size > 1000
    # the tower test: the home configuration drops block 2 beside the tower, so no tower gets a block
    assert res["towers"] == saved["towers"]
    assert res["towers"]["towers"] == 2 and res["towers"]["heights"] == [0, 0] and res["towers"]["complete"] == 0
    assert (tmp_path / "figures" / "tower_filmstrip.png").stat().st_size > 1000


def test_tower_test_builds_towers_block_after_block(env):
    summary, strip = tower_test(ScriptedPlacer(), env, towers=1, seed=0, blocks=(2, 3, 4))
    assert summary["heights"] == [3] and summary["complete"] == 1
    assert summary["stacked_per_block"] == {"block2": 1, "block3": 1, "block4": 1}
    assert strip.shape == (240, 3 * 320, 3) and strip.dtype == np.uint8
    with pytest.raises(ValueError, match="consecutive from 2"):
        tower_test(ScriptedPlacer(), env, towers=1, seed=0, blocks=(3, 4))


def test_single_target_run_is_evaluated_on_its_own_block(env, tmp_path):
    """The per-block baseline: a controller trained for one block is tested on that block only."""
    agent = SPMTPILCO(env, [block_goal(3)], None, policy="affine", horizon=10, seed=0, progress=False)
    res = evaluate_arm(tmp_path, agent, env, preset=None, rollouts=1, seed=12345)
    assert list(res["blocks"]) == ["block3"] and res["blocks"]["block3"]["trained"]


def test_affine_policy_class_cannot_reach_block_6_from_blocks_2_4_5():
    """Every exact fit of the affine policy's fixed-point command to blocks 2, 4, 5 misses block 6 by more
    than 2 cm with ideal servos (docs/results/arm.md), and the simulator agrees with the kinematics the
    analysis uses: that command puts the block where FK says."""
    errors, params = affine_extrapolation(starts=40, seed=1)
    assert len(errors) >= 3
    assert np.abs(errors[:, [0, 2, 3]]).max() < 1e-4  # blocks 2, 4, 5: exact
    assert errors[:, 4].min() > 0.02  # block 6
    best = params[np.argmin(errors[:, 4])]
    env = gym.make("SPMTLynxArm-v0", servo_noise=False, depth_noise=False)
    for block, expected in ((4, 0.0), (6, errors[:, 4].min())):
        goal = np.array(block_goal(block))
        u = np.sin(best[:4] * goal[2] + best[4:]).astype(np.float32)
        env.reset(seed=0, options={"target": goal})
        for _ in range(6):
            _, _, _, _, info = env.step(u)
        assert abs(info["true_distance"] - expected) < 1e-3
    env.close()


def test_arm_report_pools_seeds_per_block_and_towers(tmp_path):
    """``spmt-rl report`` on arm runs: the table pools seeds per experiment and block, and the figure (Figure 6
    over seeds) is written; cart-pole and arm runs together are refused."""
    from spmt_rl.experiments.cli import report

    def run(seed, d2, d6, stacked, complete, preset="arm-tower", aim=None):
        blocks = {f"block{j}": {"final_distance": d, "stacked": stacked, "rollouts": 10, "trained": j == 2,
                                "distance_mean": [0.2, d, d]}
                  for j, d in ((2, d2), (6, d6))}  # fmt: skip
        if aim is not None:
            for b in blocks.values():
                b["final_aim_distance"] = b["final_distance"] - aim
        r = {"preset": preset, "seed": seed, "config": {}, "time": [0.0, 0.5, 1.0], "blocks": blocks,
             "towers": {"complete": complete, "towers": 10}}
        (tmp_path / f"s{seed}").mkdir()
        (tmp_path / f"s{seed}" / "results.json").write_text(json.dumps(r))

    run(0, 0.010, 0.020, 8, 3)
    run(1, 0.006, 0.010, 6, 1)
    run(2, 0.012, 0.016, 7, 0, preset="arm-stack-release", aim=0.004)  # with the distance to the aim
    run(3, 0.010, 0.012, 9, 1, preset="arm-stack-release", aim=0.004)
    table = report([tmp_path], tmp_path / "fig.png")
    assert "| arm-tower | 0, 1 | 0.80 cm, 14/20 | 1.50 cm, 14/20 | 4/20 |" in table
    assert "| arm-stack-release | 2, 3 | 1.10 cm (aim 0.70 cm), 16/20 | 1.40 cm (aim 1.00 cm), 16/20 | 1/20 |" in table
    assert (tmp_path / "fig.png").stat().st_size > 0
    with pytest.raises(ValueError, match="the arm protocol's report takes no covered"):
        report([tmp_path], covered=1.5)
    (tmp_path / "cp").mkdir()
    (tmp_path / "cp" / "results.json").write_text(json.dumps({"preset": "cartpole-exp1", "seed": 0}))
    with pytest.raises(ValueError, match=r"one protocol at a time: these directories hold \['arm', 'cartpole'\] runs"):
        report([tmp_path])


def test_feedback_agent_on_the_arm_rests_at_an_unseen_block_and_survives_a_checkpoint(tmp_path):
    """The tower preset's policy class on the real arm spec: the feedback policy moving the last command holds
    still where the block is at its target and the gripper level (u_1 + u_2 + u_3 = 0), at the unseen block 6
    as at a training block, for any gains; it moves elsewhere; a checkpoint gives the same actions."""
    env = gym.make("SPMTLynxArm-v0", observe_command=True, level_weight=BLOCK_SIZE)
    try:
        agent = SPMTPILCO(env, [block_goal(j) for j in TRAIN_BLOCKS], None, policy="feedback", policy_increment=1.0,
                          horizon=10, seed=0, progress=False)  # fmt: skip
        assert agent.policy.residual_dim == 4
        with torch.no_grad():
            agent.policy.K.copy_(torch.randn(4, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64))
        level = np.array([0.1, 0.3, -0.5, 0.2])
        for j in (2, 6):
            state = np.r_[block_goal(j), level]
            np.testing.assert_allclose(agent.act(state, block_goal(j)), level, rtol=0, atol=1e-12)
            assert np.abs(agent.act(state + np.r_[0.0, 0.0, 0.01, 0, 0, 0, 0], block_goal(j)) - level).max() > 1e-3
        tilted = np.r_[block_goal(6), level + np.r_[0.0, 0.0, 0.0, 0.1]]
        assert np.abs(agent.act(tilted, block_goal(6)) - tilted[3:]).max() > 1e-3
        agent.save(tmp_path / "a.pt")
        loaded = SPMTPILCO.load(tmp_path / "a.pt", env, progress=False)
        assert type(loaded.policy).__name__ == "FeedbackPolicy" and loaded.config == agent.config
        x = np.r_[0.2, -0.02, 0.1, 0.2, -0.1, -0.3, 0.4]
        np.testing.assert_array_equal(agent.act(x, block_goal(4)), loaded.act(x, block_goal(4)))
    finally:
        env.close()
