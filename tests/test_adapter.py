"""GymGoalAdapter: a Gymnasium env someone else wrote, made a goal-conditioned task by stating its layout.

A small point-mass env of the tests' own (a flat Box observation with the goal in it, and a GoalEnv
twin with a Dict observation) covers the adapter without MuJoCo; the community tasks are checked on the
real FetchReach-v4 and Reacher-v5 where the `robotics` extra is installed, and skip cleanly without it.
"""

import builtins
import importlib.util

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

import spmt_rl  # noqa: F401  (registers the envs)
from spmt_rl import GoalEnvError, check_goal_env
from spmt_rl.agents import SPMTPILCO
from spmt_rl.envs.adapter import START_VARIANCE_FLOOR, GymGoalAdapter
from spmt_rl.experiments.generic import agent_policy
from spmt_rl.rollout import rollout

ROBOTICS = importlib.util.find_spec("gymnasium_robotics") is not None and importlib.util.find_spec("mujoco") is not None
needs_robotics = pytest.mark.skipif(not ROBOTICS, reason="needs the robotics extra: pip install 'spmt-rl[robotics]'")


class PointMass(gym.Env):
    """A 2-D point mass pushed by a bounded force; observation ``(x, y, vx, vy, gx, gy)``, the goal drawn at
    reset from the env's generator, or set by ``reset(options={"goal": g})``."""

    dt = 0.1

    def __init__(self, goal_env: bool = False):
        self.goal_env = goal_env
        box = spaces.Box(-np.inf, np.inf, (4 if goal_env else 6,), np.float64)
        self.observation_space = (spaces.Dict({"observation": box, "achieved_goal": spaces.Box(-5, 5, (2,)),
                                               "desired_goal": spaces.Box(-5, 5, (2,))}) if goal_env else box)
        self.action_space = spaces.Box(-1.0, 1.0, (3,), np.float32)  # the third entry does nothing

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = np.concatenate([self.np_random.normal(0, 0.1, 2), [0.0, 0.0]])
        goal = (options or {}).get("goal")
        self.goal = self.np_random.uniform(-1, 1, 2) if goal is None else np.array(goal)
        return self._obs(), {}

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64), -1, 1)
        self.s = self.s + self.dt * np.concatenate([self.s[2:], a[:2]])
        d = np.linalg.norm(self.s[:2] - self.goal)
        return self._obs(), -d, False, False, {"is_success": float(d < 0.05)} if self.goal_env else {}

    def _obs(self):
        if self.goal_env:
            return {"observation": self.s.copy(), "achieved_goal": self.s[:2].copy(), "desired_goal": self.goal.copy()}
        return np.concatenate([self.s, self.goal])


if "AdapterTestPointMass-v0" not in gym.registry:
    gym.register("AdapterTestPointMass-v0", entry_point=PointMass, max_episode_steps=20)


def point_mass(goal_env: bool = False, **overrides) -> GymGoalAdapter:
    env = gym.make("AdapterTestPointMass-v0", goal_env=goal_env, disable_env_checker=True)
    names = ("x", "y", "vx", "vy")
    kwargs = dict(state=[0, 1, 2, 3], state_names=names, target_names=("gx", "gy"),
                  target_embedding={"x": "gx", "y": "gy"}, cost_weight={"x": 1.0, "y": 1.0}, cost_width=0.5,
                  set_target="goal", actions=[0, 1], target_low=[-1, -1], target_high=[1, 1])
    if not goal_env:
        kwargs["target"] = [4, 5]
    return GymGoalAdapter(env, **{**kwargs, **overrides})


@pytest.mark.parametrize("goal_env", [False, True])
def test_an_adapted_env_keeps_the_contract_and_reports_the_saturating_cost(goal_env):
    env = point_mass(goal_env)
    check_goal_env(env)  # spaces, time limit, target option, info["cost"] == spec.cost of the state
    spec = env.goal_spec
    assert spec.state_names == ("x", "y", "vx", "vy") and spec.target_names == ("gx", "gy")
    np.testing.assert_array_equal(spec.target_embedding, [[1, 0], [0, 1], [0, 0], [0, 0]])
    np.testing.assert_array_equal(spec.action_bound, [1.0, 1.0])
    obs, info = env.reset(seed=1, options={"target": [0.5, -0.25]})
    np.testing.assert_array_equal(obs["desired_goal"], [0.5, -0.25])
    obs, reward, _, _, info = env.step(np.array([1.0, 0.0], np.float32))
    x = obs["observation"]
    d = np.hypot(x[0] - 0.5, x[1] + 0.25)
    assert info["distance"] == pytest.approx(d, rel=1e-12)
    assert info["cost"] == pytest.approx(1 - np.exp(-d**2 / (2 * 0.5**2)), rel=1e-12) and reward == -info["cost"]
    assert info["env_reward"] == pytest.approx(-d, rel=1e-12)  # the env's own reward, beside the cost
    if goal_env:
        assert "is_success" in info  # passes through, and the evaluation counts it


def test_the_undriven_action_entries_hold_their_fill_value():
    env = point_mass(action_fill=0.5)
    seen = []
    env.env.unwrapped.step = lambda a, f=env.env.unwrapped.step: (seen.append(np.array(a)), f(a))[1]
    env.reset(seed=0, options={"target": [0.0, 0.0]})
    env.step(np.array([0.25, -0.75], np.float32))
    np.testing.assert_allclose(seen[-1], [0.25, -0.75, 0.5])


def test_what_is_not_stated_is_estimated_from_the_envs_own_resets():
    env = point_mass(target_low=None, target_high=None)
    spec = env.goal_spec
    env2 = PointMass()
    starts, goals = [], []
    for k in range(50):
        o, _ = env2.reset(seed=k)
        starts.append(o[:4])
        goals.append(o[4:])
    np.testing.assert_allclose(spec.start_mean, np.mean(starts, 0), atol=1e-12)
    cov = np.cov(np.array(starts).T) + START_VARIANCE_FLOOR * np.eye(4)
    np.testing.assert_allclose(spec.start_cov, cov, atol=1e-12)
    np.testing.assert_allclose(spec.target_low, np.min(goals, 0))
    np.testing.assert_allclose(spec.target_high, np.max(goals, 0))
    assert spec.dt == PointMass.dt


def test_reset_without_a_target_tests_the_goal_the_env_draws_and_draw_targets_is_seeded():
    env = point_mass()
    obs, _ = env.reset(seed=7)
    raw = PointMass()
    np.testing.assert_array_equal(obs["desired_goal"], raw.reset(seed=7)[0][4:])
    a, b = env.draw_targets(5, 100), env.draw_targets(5, 100)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (5, 2) and len(np.unique(a[:, 0])) == 5


def test_action_repeat_steps_the_env_that_often_with_one_action():
    once, twice = point_mass(), point_mass(action_repeat=2)
    assert twice.goal_spec.dt == 2 * once.goal_spec.dt
    for env in (once, twice):
        env.reset(seed=0, options={"target": [0.5, 0.5]})
    a = np.array([1.0, -0.5], np.float32)
    rewards = [once.step(a)[4]["env_reward"] for _ in range(2)]
    obs, _, _, _, info = twice.step(a)
    np.testing.assert_allclose(obs["observation"], once.env.unwrapped.s, rtol=0, atol=0)
    assert info["env_reward"] == pytest.approx(sum(rewards), rel=1e-12)  # summed over the repeats
    with pytest.raises(ValueError, match="action_repeat must be a positive integer"):
        point_mass(action_repeat=0)


def test_an_env_that_cannot_be_told_a_target_says_so():
    env = point_mass(set_target=None)
    env.reset(seed=0)  # its own goals still work
    with pytest.raises(ValueError, match="cannot be told a target"):
        env.reset(seed=0, options={"target": [0.1, 0.1]})


def test_a_hook_that_does_not_set_the_target_is_caught():
    env = point_mass(set_target=lambda e, tau: e._obs())  # forgets to set it
    with pytest.raises(ValueError, match="did not set the target"):
        env.reset(seed=0, options={"target": [0.3, 0.3]})


@pytest.mark.parametrize("change, match", [
    (dict(state=[0, 1, 2, 9]), r"state \[9\] out of range: the observation vector has 6 entries"),
    (dict(state=[0, 1, 1, 2]), "repeats an index"),
    (dict(angles=("theta",)), r"angles \['theta'\] are not state entries"),
    (dict(target_embedding=np.zeros((4, 3))), r"target_embedding must be a \(4, 2\) matrix"),
    (dict(target_embedding={"z": "gx"}), "'z' is not a state entry"),
    (dict(target_embedding={"x": "gz"}), "'gz' is not a target coordinate"),
    (dict(cost_weight=np.diag([1.0, -1.0, 0.0, 0.0])), "positive semi-definite"),
    (dict(cost_weight=np.eye(3)), r"cost_weight must be a \(4, 4\) matrix"),
    (dict(cost_weight={"sin(x)": 1.0}), "not an entry of the augmented state"),
    (dict(target=[4, 6]), r"target \[6\] out of range"),
    (dict(target="desired_goal"), "needs a GoalEnv"),
    (dict(actions=[0, 3]), r"actions \[3\] out of range"),
    (dict(action_fill=2.0), r"action_fill must be finite and within the bounds of the held action entries \[2\]"),
    (dict(action_fill=float("nan")), "action_fill must be finite"),
    (dict(state_names=("x", "y")), "state_names names 2 entries, the state has 4"),
    (dict(target_names=("g",)), "target_names names 1 coordinates, the target has 2"),
    (dict(distance=0.05), "distance must be a function"),
])  # fmt: skip
def test_bad_statements_are_value_errors_when_the_adapter_is_made(change, match):
    with pytest.raises(ValueError, match=match):
        point_mass(**change)


def test_an_env_without_box_spaces_or_symmetric_bounds_is_refused():
    class Discrete(PointMass):
        def __init__(self):
            super().__init__()
            self.action_space = spaces.Discrete(3)

    with pytest.raises(ValueError, match="action space must be a one-dimensional gymnasium.spaces.Box"):
        GymGoalAdapter(Discrete(), state=[0], target=[4], target_embedding=[[1.0]], cost_weight=[[1.0]], cost_width=1)

    class Pixels(PointMass):
        def __init__(self):
            super().__init__()
            self.observation_space = spaces.Box(0, 255, (8, 8, 3), np.uint8)

    with pytest.raises(ValueError, match="observation space must be a one-dimensional gymnasium.spaces.Box"):
        GymGoalAdapter(Pixels(), state=[0], target=[4], target_embedding=[[1.0]], cost_weight=[[1.0]], cost_width=1)

    class Skewed(PointMass):
        def __init__(self):
            super().__init__()
            self.action_space = spaces.Box(np.array([0.0, -1, -1]), np.array([2.0, 1, 1]), dtype=np.float64)

    with pytest.raises(ValueError, match="symmetric bounds"):
        GymGoalAdapter(Skewed(), state=[0, 1], target=[4, 5], target_embedding=np.eye(2),
                               cost_weight=np.eye(2), cost_width=1, dt=0.1)
    with pytest.raises(ValueError, match="env must be a gymnasium.Env, got str"):
        GymGoalAdapter("CartPole-v1", state=[0], target=[0], target_embedding=[[1.0]], cost_weight=[[1.0]],
                       cost_width=1)


def test_an_env_without_dt_needs_it_stated():
    class NoDt(PointMass):
        dt = None

    with pytest.raises(ValueError, match="dt: the env has no dt"):
        GymGoalAdapter(NoDt(), state=[0, 1], target=[4, 5], target_embedding=np.eye(2), cost_weight=np.eye(2),
                       cost_width=1, target_low=[-1, -1], target_high=[1, 1])


def test_the_agent_learns_an_adapted_env_with_no_code_of_its_own(tmp_path):
    from spmt_rl.experiments.generic import evaluate_generic

    env = point_mass()
    agent = SPMTPILCO(env, training_targets=[[0.5, 0.5], [-0.5, 0.0]], policy="feedback", policy_iters=5,
                      horizon=8, gp_iters=20, random_rollouts=1, seed=0, progress=False).learn(2)
    obs, _ = env.reset(seed=5, options={"target": [0.5, 0.5]})
    action, _ = agent.predict(obs)
    assert action.shape == (2,) and np.all(np.abs(action) <= 1)
    assert np.isfinite(agent.history[-1]["cost_sum"])
    # the goal-conditioned protocol tests it on the goals the env draws itself, and reports the final distance
    res = evaluate_generic(tmp_path, [agent], env, None, rollouts=1, seed=0, test_targets=3)
    np.testing.assert_array_equal(res["split"]["test"], env.draw_targets(3, 1))
    assert res["split"]["test_from"].startswith("the goals the env draws itself")
    for r in res["test_targets"]:
        ep = rollout(env, agent_policy(agent), r["target"], 8, seed=None)  # any rollout: distance is the spec's
        assert ep.final_info["distance"] == pytest.approx(env.goal_spec.distance(ep.final_info["state"], r["target"]))
        assert 0 <= r["final_distance"] < 3


# --------------------------------------------------------------------------- the community's tasks
@needs_robotics
def test_fetch_reach_through_the_adapter_keeps_the_contract():
    env = gym.make("SPMTFetchReach-v4")
    check_goal_env(env)
    spec = env.unwrapped.goal_spec
    home = env.unwrapped.env.unwrapped.initial_gripper_xpos[:3]
    np.testing.assert_allclose(spec.target_low, home - 0.15)
    np.testing.assert_allclose(spec.target_high, home + 0.15)
    obs, info = env.reset(seed=0, options={"target": (home + [0.1, 0.0, -0.05]).tolist()})
    np.testing.assert_allclose(obs["desired_goal"], home + [0.1, 0.0, -0.05])
    np.testing.assert_allclose(obs["observation"], home, atol=1e-5)
    obs, _, _, _, info = env.step(np.array([1.0, 0.0, 0.0], np.float32))
    assert set(info) >= {"is_success", "env_reward", "cost", "distance", "state"}
    raw = env.unwrapped.env.unwrapped
    assert info["env_reward"] == raw.compute_reward(obs["observation"], raw.goal, {})  # the env's own reward
    assert info["distance"] == pytest.approx(np.linalg.norm(obs["observation"] - raw.goal), rel=1e-12)
    goals = env.unwrapped.draw_targets(20, 0)
    assert np.all(goals >= spec.target_low - 1e-9) and np.all(goals <= spec.target_high + 1e-9)


@pytest.mark.skipif(importlib.util.find_spec("mujoco") is None, reason="needs MuJoCo: pip install 'spmt-rl[robotics]'")
def test_reacher_through_the_adapter_keeps_the_contract_with_its_tip_in_the_state():
    env = gym.make("SPMTReacher-v5")
    check_goal_env(env)
    spec = env.unwrapped.goal_spec
    assert spec.angle_names == ("q1", "q2")
    obs, info = env.reset(seed=3, options={"target": [0.1, -0.05]})
    raw = env.unwrapped.env.unwrapped
    np.testing.assert_allclose(raw.get_body_com("target")[:2], [0.1, -0.05])
    for _ in range(5):
        obs, _, _, _, info = env.step(np.array([0.5, -0.5], np.float32))
    tip = raw.get_body_com("fingertip")[:2]
    np.testing.assert_allclose(obs["observation"][4:], tip)
    assert info["distance"] == pytest.approx(np.hypot(*(tip - [0.1, -0.05])), rel=1e-12)
    assert -info["reward_dist"] == pytest.approx(info["distance"], rel=1e-9)  # the env's own distance term
    with pytest.raises(ValueError, match="disc of radius 0.2"):
        env.reset(options={"target": [0.19, 0.19]})


def test_a_task_distance_of_its_own_is_reported_and_the_evaluation_reads_it(tmp_path):
    """``distance=`` replaces the cost's distance in ``info`` (the task's own measure), and the goal-conditioned
    protocol's final distance is that one."""
    from spmt_rl.experiments.generic import evaluate_targets

    env = point_mass(distance=lambda env, obs, target: 100.0 * float(np.linalg.norm(env.s[:2] - target)))
    obs, info = env.reset(seed=0, options={"target": [0.5, -0.5]})
    assert info["distance"] == pytest.approx(100 * np.linalg.norm(obs["observation"][:2] - [0.5, -0.5]))
    assert info["distance"] == pytest.approx(100 * env.goal_spec.distance(obs["observation"], [0.5, -0.5]))
    agent = SPMTPILCO(gym.wrappers.TimeLimit(env, 5), [[0.5, -0.5]], policy="feedback", policy_iters=1,
                      progress=False)
    res = evaluate_targets(agent, gym.wrappers.TimeLimit(env, 5), [[0.5, -0.5]], rollouts=1, seed=0)
    seed = int(np.random.default_rng(0).integers(2**31 - 1))  # the protocol's first rollout's
    ep = rollout(env, agent_policy(agent), np.array([0.5, -0.5]), 5, seed=seed)
    assert res[0]["final_distance"] == pytest.approx(ep.final_info["distance"])
    last = ep.final_info["state"]
    assert res[0]["final_distance"] == pytest.approx(100 * env.goal_spec.distance(last, [0.5, -0.5]))


@pytest.mark.skipif(importlib.util.find_spec("mujoco") is None, reason="needs MuJoCo: pip install 'spmt-rl[robotics]'")
def test_reacher_in_joint_angles_keeps_the_contract_and_reports_the_fingertips_distance():
    from spmt_rl.envs.robotics import REACHER_LINKS, reacher_fk, reacher_ik

    env = gym.make("SPMTReacherJoint-v5")
    check_goal_env(env)
    raw = env.unwrapped.env.unwrapped
    goals = np.random.default_rng(0).uniform(-0.2, 0.2, (200, 2))
    r = np.hypot(*goals.T)
    reach = (r > 0.02) & (r < 0.2)
    q = reacher_ik(goals)
    np.testing.assert_allclose(reacher_fk(q)[reach], goals[reach], atol=1e-12)  # every goal in reach is reached
    assert np.all((q[:, 1] >= 0) & (q[:, 1] <= REACHER_LINKS[2])) and np.all(np.abs(q[:, 0]) <= np.pi)
    far = reacher_fk(reacher_ik([0.3, 0.0]))  # out of reach: the stretched arm on its ray
    np.testing.assert_allclose(far, [0.21, 0.0], atol=1e-12)
    tau = reacher_ik([0.1, -0.05])
    obs, info = env.reset(seed=3, options={"target": tau})
    np.testing.assert_allclose(raw.get_body_com("target")[:2], [0.1, -0.05], atol=1e-12)
    np.testing.assert_allclose(obs["desired_goal"], tau, atol=1e-12)
    for _ in range(5):
        obs, _, _, _, info = env.step(np.array([0.5, -0.5], np.float32))
    tip = raw.get_body_com("fingertip")[:2]
    np.testing.assert_allclose(tip, reacher_fk(obs["observation"][:2]), atol=1e-5)  # MuJoCo's last kinematics
    assert info["distance"] == pytest.approx(np.hypot(*(tip - [0.1, -0.05])), rel=1e-12)  # metres, not radians
    assert -info["reward_dist"] == pytest.approx(info["distance"], rel=1e-9)
    drawn = env.unwrapped.draw_targets(3, 7)  # the env's own goals, in joint angles
    for k, t in enumerate(drawn):
        raw_obs, _ = raw.reset(seed=7 + k)
        np.testing.assert_allclose(reacher_fk(t), raw_obs[4:6], atol=1e-12)


def test_a_missing_robotics_extra_is_one_line_naming_it(monkeypatch):
    from spmt_rl.envs import robotics

    real = builtins.__import__

    def no_robotics(name, *args, **kwargs):
        if name.split(".")[0] in ("gymnasium_robotics", "mujoco"):
            raise ImportError(f"No module named {name!r}")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_robotics)
    with pytest.raises(ImportError, match=r"^FetchReach-v4 needs MuJoCo: pip install 'spmt-rl\[robotics\]'$"):
        robotics.fetch_reach()


def test_the_checker_still_catches_an_adapter_whose_cost_is_not_its_specs():
    env = point_mass()
    env._info = lambda obs, info: {**info, "cost": 0.0, "state": env._state(obs)}
    with pytest.raises(GoalEnvError, match="info\\['cost'\\] disagrees"):
        check_goal_env(env)


@needs_robotics
def test_the_guides_fetch_reach_snippet_runs_and_is_at_most_twenty_lines(monkeypatch):
    import re
    from pathlib import Path

    guide = (Path(__file__).resolve().parents[1] / "docs" / "guide" / "new-task.md").read_text()
    after = guide[guide.index("**FetchReach in seventeen lines.**"):]
    code = re.search(r"```python\n(.*?)```", after, re.DOTALL).group(1)
    lines = [ln for ln in code.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    assert len(lines) <= 20 and "learn(3)" in code
    learned = []
    monkeypatch.setattr(SPMTPILCO, "learn", lambda self, n, callback=None: learned.append(n) or self)
    namespace: dict = {}
    exec(compile(code, "new-task.md", "exec"), namespace)  # the snippet as a user runs it (learning skipped)
    env = namespace["env"]
    check_goal_env(env)  # the time limit is the wrapped env's
    assert learned == [3] and namespace["agent"].spec.target_dim == 3


@pytest.mark.slow
@needs_robotics
def test_the_fetch_reach_preset_trains_and_is_tested_on_the_goals_the_env_draws(tmp_path):
    import json

    from spmt_rl.experiments.cli import main
    from spmt_rl.experiments.presets import PRESETS

    run = tmp_path / "fetch"
    assert PRESETS["fetch-reach"].evaluation == {"rollouts": 1, "test_targets": 100}
    assert main(["train", "--preset", "fetch-reach", "--trials", "1", "--run-dir", str(run),
                 "--no-progress"]) == 0
    assert main(["evaluate", str(run), "--test-targets", "4"]) == 0  # the preset's one rollout per goal
    res = json.loads((run / "results.json").read_text())
    assert res["split"]["test_from"].startswith("the goals the env draws itself")
    env = gym.make("SPMTFetchReach-v4")
    np.testing.assert_array_equal(res["split"]["test"], env.unwrapped.draw_targets(4, res["test_target_seed"]))
    assert res["rollouts_per_target"] == 1 and len(res["test_targets"]) == 4
    for r in res["test_targets"]:
        assert 0 <= r["final_distance"] < 0.5 and r["success_rate"] in (0.0, 1.0)
    assert res["final_distance_test"] == pytest.approx(np.mean([r["final_distance"] for r in res["test_targets"]]))


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("mujoco") is None, reason="needs MuJoCo: pip install 'spmt-rl[robotics]'")
def test_the_joint_space_reacher_preset_reaches_drawn_goals_after_one_policy_episode(tmp_path):
    """The ``reacher-joint`` preset, one random and one policy episode, on a development seed: every one of a
    few goals the env draws is reached within 2 cm (the fingertip's distance, in metres)."""
    from spmt_rl.experiments.generic import evaluate_targets
    from spmt_rl.experiments.presets import PRESETS, make_env
    from spmt_rl.experiments.runs import train

    agent = train("reacher-joint", tmp_path / "run", trials=2, seed=0, progress=False)
    env = make_env(PRESETS["reacher-joint"].env_id)
    res = evaluate_targets(agent, env, env.unwrapped.draw_targets(5, 2024), rollouts=1, seed=0)
    assert max(r["final_distance"] for r in res) < 0.02
