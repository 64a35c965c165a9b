"""The guide's task of one's own (``examples/goal_pendulum.py``, ``docs/guide/new-task.md``) in a small
configuration: its env keeps the contract, and ``spmt-rl train`` (by preset and by ``--env``), ``spmt-rl
evaluate`` (the goal-conditioned protocol) and ``spmt-rl report`` run it as written in the guide."""

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from spmt_rl import check_goal_env
from spmt_rl.experiments.cli import main
from spmt_rl.experiments.presets import PRESETS, make_env

REPO = Path(__file__).resolve().parents[1]
ENV_ID = "examples.goal_pendulum:GoalPendulum-v0"


@pytest.fixture
def at_root(monkeypatch):
    monkeypatch.chdir(REPO)  # where the guide runs its commands: `examples` imports from here


def test_the_pendulum_keeps_the_contract_and_its_cost_is_the_specs(at_root):
    env = make_env(ENV_ID)
    check_goal_env(env, steps=40, targets=3)
    spec = env.unwrapped.goal_spec
    obs, _ = env.reset(seed=0, options={"target": np.pi + 0.2})
    assert obs["desired_goal"].tolist() == [np.pi + 0.2] and env.spec.max_episode_steps == 40
    assert gym.spec("GoalPendulum-v0").max_episode_steps == 40
    # hanging, the tip is 2 l from an upright target's: the cost is that of (2 l)^2
    np.testing.assert_allclose(spec.cost(np.array([0.0, 0.0]), [np.pi]), 1 - np.exp(-0.5 * 4 / 0.5**2))


def test_train_and_evaluate_the_preset_as_the_guide_does(at_root, tmp_path):
    run = tmp_path / "pendulum"
    assert PRESETS["pendulum-swingup"].env_id == ENV_ID
    assert main(["train", "--preset", "pendulum-swingup", "--trials", "2", "--policy-iters", "2", "--run-dir",
                 str(run), "--no-progress"]) == 0
    assert main(["evaluate", str(run), "--rollouts", "2"]) == 0
    res = json.loads((run / "results.json").read_text())
    assert res["protocol"] == "goal-conditioned" and res["preset"] == "pendulum-swingup"
    assert len(res["split"]["train"]) == 3 and len(res["split"]["test"]) == 10
    test = np.array(res["split"]["test"])
    assert ((test >= np.pi - 0.4) & (test <= np.pi + 0.4)).all()
    assert not np.isin(test, res["split"]["train"]).any()
    assert all(0 <= r["mean_cost_per_step"] <= 1 and r["rollouts"] == 2 for r in res["test_targets"])
    assert (run / "figures" / "cost_per_target.png").stat().st_size > 0
    # evaluated again: the same numbers (seeded)
    assert main(["evaluate", str(run), "--rollouts", "2"]) == 0
    assert json.loads((run / "results.json").read_text())["test_targets"] == res["test_targets"]


def test_train_by_env_id_and_report(at_root, tmp_path, capsys):
    run = tmp_path / "by-id"
    assert main(["train", "--env", ENV_ID, "--targets", "3.0", "3.3", "--trials", "2", "--policy-iters", "2",
                 "--run-dir", str(run), "--no-progress"]) == 0
    preset = json.loads((run / "preset.json").read_text())
    assert preset["name"] == "env-GoalPendulum-v0" and preset["agent"]["training_targets"] == [[3.0], [3.3]]
    assert main(["evaluate", str(run), "--rollouts", "2"]) == 0
    capsys.readouterr()
    assert main(["report", str(run)]) == 0
    table = capsys.readouterr().out
    assert "by-id" in table and "test cost/step" in table
    assert main(["evaluate", str(run), "--generalisation"]) == 2  # a cart-pole option: refused, not ignored
    assert "takes no generalisation" in capsys.readouterr().err


def test_train_by_env_id_needs_targets(at_root, capsys):
    assert main(["train", "--env", ENV_ID]) == 2
    assert "--env needs --targets" in capsys.readouterr().err
    assert main(["train", "--preset", "cartpole-tiny", "--targets", "0.5"]) == 2
    assert "go with --env" in capsys.readouterr().err
