"""SPMTLynxArm-v0: Gymnasium API, goal spec, determinism, bad inputs, several envs, rendering."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.utils.passive_env_checker import env_render_passive_checker

import spmt_rl  # noqa: F401  (registers the environments)
from spmt_rl.envs import lynx_kinematics as kin
from spmt_rl.envs.lynx_arm import SPMTLynxArmEnv
from spmt_rl.spec import GoalEnvSpec

B = kin.BLOCK_SIZE


@pytest.fixture
def env():
    e = SPMTLynxArmEnv()
    yield e
    e.close()


def test_registered_with_time_limit():
    e = gym.make("SPMTLynxArm-v0")
    try:
        assert e.spec.max_episode_steps == 10
        assert isinstance(e.unwrapped, SPMTLynxArmEnv)
        obs, _ = e.reset(seed=0)
        steps, truncated = 0, False
        while not truncated:
            obs, _, terminated, truncated, info = e.step(np.zeros(4, dtype=np.float32))
            assert not terminated
            steps += 1
        assert steps == 10 and info["time"] == pytest.approx(5.0)
        assert info["released"], "the block is released at the end of the 5 s episode"
        assert "rest_position" in info
    finally:
        e.close()


def test_goal_spec(env):
    s = env.goal_spec
    assert isinstance(s, GoalEnvSpec)
    assert s.state_names == ("block_x", "block_y", "block_z") and s.angle_names == ()
    assert s.action_names == ("base", "shoulder", "elbow", "wrist")
    np.testing.assert_array_equal(s.action_bound, np.ones(4))
    np.testing.assert_array_equal(env.action_space.low, -s.action_bound)
    np.testing.assert_array_equal(env.action_space.high, s.action_bound)
    np.testing.assert_array_equal(s.target_embedding, np.eye(3))
    np.testing.assert_array_equal(s.target_offset, np.zeros(3))
    np.testing.assert_array_equal(s.goal_to_target, np.eye(3))
    np.testing.assert_array_equal(s.cost_weight, np.eye(3))
    assert s.cost_width == pytest.approx(2 * B) and s.dt == 0.5
    np.testing.assert_allclose(s.start_mean, [0.10, 0.08, 0.27])
    # 95 % of the start distribution inside a sphere of radius b (paper section 5.2)
    np.testing.assert_allclose(s.start_cov, B**2 / 7.814727903251178 * np.eye(3))
    np.testing.assert_allclose(s.target_low, [0.15, -0.06, 1.5 * B])
    np.testing.assert_allclose(s.target_high, [0.15, -0.06, 5.5 * B])
    for k in range(1, 6):
        obs, _ = env.reset(seed=k, options={"n_blocks": k})
        goal = obs["desired_goal"]
        np.testing.assert_allclose(goal, [0.15, -0.06, (k + 0.5) * B])
        tau = s.check_target(s.target_from_goal(goal))
        np.testing.assert_allclose(s.target_state(tau), goal)


def test_release_height_moves_the_learners_aim_not_the_goal():
    """``release_height``: the spec's target state (where a learner aims) is that far above the resting goal;
    the observation's goal and the reported distance are still those of the resting goal."""
    env = gym.make("SPMTLynxArm-v0", release_height=0.008).unwrapped
    try:
        obs, info = env.reset(seed=0, options={"n_blocks": 2})
        goal = obs["desired_goal"]
        np.testing.assert_allclose(goal, [0.15, -0.06, 2.5 * B])
        s = env.goal_spec
        np.testing.assert_allclose(s.target_state(s.target_from_goal(goal)), goal + [0, 0, 0.008])
        assert info["distance"] == pytest.approx(np.linalg.norm(obs["observation"] - goal))
        assert info["aim_distance"] == pytest.approx(np.linalg.norm(obs["observation"] - goal - [0, 0, 0.008]))
    finally:
        env.close()
    for bad in (-0.001, B):
        with pytest.raises(ValueError, match="release_height"):
            gym.make("SPMTLynxArm-v0", release_height=bad)
    with pytest.raises(TypeError, match="release_height"):
        gym.make("SPMTLynxArm-v0", release_height=True)


def test_check_env_passes_without_warnings():
    env = gym.make("SPMTLynxArm-v0").unwrapped  # has a spec, so the close check runs too
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            # "human" needs a display, so the render modes are checked one by one below
            check_env(env, skip_render_check=True)
    finally:
        env.close()


@pytest.mark.parametrize("mode", ["rgb_array", "depth_array"])
def test_render_modes(mode):
    env = gym.make("SPMTLynxArm-v0", render_mode=mode)
    try:
        env.reset(seed=0, options={"n_blocks": 2})
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            frame = env_render_passive_checker(env.unwrapped)
        if mode == "rgb_array":
            assert frame.shape == (480, 640, 3) and frame.dtype == np.uint8
            assert frame.std() > 10  # not a blank image
        else:
            assert frame.shape == (480, 640) and frame.dtype == np.float32
            u = env.unwrapped
            uvz = u.camera.project(u.block_position())
            patch = frame[int(uvz[1]) - 3 : int(uvz[1]) + 3, int(uvz[0]) - 3 : int(uvz[0]) + 3]
            valid = patch[patch > 0]
            assert valid.size > 10
            # the camera sees the block's near faces: within a block diagonal in front of its centre
            assert np.all(valid < uvz[2] + 0.005) and np.all(valid > uvz[2] - B)
    finally:
        env.close()


def test_human_mode_without_display_is_a_clear_error(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match="display"):
        SPMTLynxArmEnv(render_mode="human")


def test_seeded_determinism():
    actions = [
        np.array([-0.3, 0.1, -0.2, 0.2]),
        np.array([-0.4, 0.0, 0.1, 0.1]),
        np.array([0.2, -0.1, 0.3, 0.0]),
    ]

    def rollout(seed):
        e = SPMTLynxArmEnv()
        try:
            obs, info = e.reset(seed=seed, options={"n_blocks": 3})
            out = [obs["observation"], info["block_position"]]
            for a in actions:
                obs, r, *_, info = e.step(a)
                out += [obs["observation"], info["block_position"], np.array([r])]
            return np.concatenate(out)
        finally:
            e.close()

    a, b, c = rollout(7), rollout(7), rollout(8)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_fresh_observation_arrays(env):
    obs1, _ = env.reset(seed=0)
    obs2, *_ = env.step(np.zeros(4))
    for key in obs1:
        assert obs1[key] is not obs2[key]
    assert obs1["observation"] is not obs1["achieved_goal"]


def test_compute_reward_batched_and_consistent(env):
    obs, info = env.reset(seed=3, options={"n_blocks": 2})
    obs, r, _, _, info = env.step(np.zeros(4))
    assert r == pytest.approx(-info["cost"])
    assert r == pytest.approx(float(env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info)))
    rng = np.random.default_rng(0)
    ach = rng.normal(0.15, 0.1, (7, 3))
    des = np.tile(obs["desired_goal"], (7, 1))
    rew = env.compute_reward(ach, des, [info] * 7)
    assert rew.shape == (7,)
    d = np.linalg.norm(ach - des, axis=1)
    np.testing.assert_allclose(rew, -(1 - np.exp(-(d**2) / (2 * env.cost_width**2))))
    # the learner's view of the same cost
    np.testing.assert_allclose(-rew, env.goal_spec.cost(ach, env.goal_spec.target_from_goal(des)))
    for fn in (env.compute_terminated, env.compute_truncated):
        out = fn(ach, des, [info] * 7)
        assert out.shape == (7,) and out.dtype == bool and not out.any()
    assert rew.max() <= 0 and env.compute_reward(des, des, None).max() == 0


def test_info_contents(env):
    obs, info = env.reset(seed=1, options={"n_blocks": 4})
    for key in (
        "block_position",
        "tracked",
        "tracked_pixels",
        "distance",
        "cost",
        "true_distance",
        "aim_distance",
        "n_blocks",
    ):
        assert key in info
    assert info["tracked"] is True and info["n_blocks"] == 4
    assert info["distance"] == pytest.approx(np.linalg.norm(obs["observation"] - obs["desired_goal"]))
    assert info["aim_distance"] == info["distance"]  # release_height 0: the aim is the resting goal
    # ground truth is only in info; the observation is the (close) tracked estimate
    assert np.linalg.norm(obs["observation"] - info["block_position"]) < 0.01


def test_bad_inputs_raise(env):
    env.reset(seed=0)
    for bad, match in [
        (np.array([np.nan, 0, 0, 0]), "finite"),
        (np.array([0, np.inf, 0, 0]), "finite"),
        (np.zeros(3), "shape"),
        (np.zeros((1, 4)), "shape"),
    ]:
        with pytest.raises(ValueError, match=match):
            env.step(bad)
    with pytest.raises(TypeError, match="real numbers"):  # not a number at all: a type error
        env.step("up")
    for k in (0, 6, -1):
        with pytest.raises(ValueError, match=r"\[1, 5\]"):
            env.reset(options={"n_blocks": k})
    for k in (2.5, "3", True):  # not an integer: a type error
        with pytest.raises(TypeError, match=r"\[1, 5\]"):
            env.reset(options={"n_blocks": k})
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"nblocks": 2})
    for kwargs in (
        dict(render_mode="video"),
        dict(renderer="vulkan"),
        dict(release_time=0.0),
        dict(max_blocks=6),
        dict(start_position=(0.5, 0.0, 0.3)),
        dict(tower_position=(0.4, 0.0)),
    ):
        with pytest.raises(ValueError):
            SPMTLynxArmEnv(**kwargs)


def test_out_of_range_actions_are_clipped():
    results = []
    for a in (np.array([3.0, -0.2, 7.0, -9.0]), np.array([1.0, -0.2, 1.0, -1.0])):
        e = SPMTLynxArmEnv()
        try:
            e.reset(seed=5, options={"n_blocks": 1})
            results.append(e.step(a)[0]["observation"])
        finally:
            e.close()
    np.testing.assert_array_equal(results[0], results[1])


def test_several_envs_in_one_process_and_close_twice():
    envs = [SPMTLynxArmEnv() for _ in range(3)]
    try:
        assert len({e._client for e in envs}) == 3
        for i, e in enumerate(envs):
            e.reset(seed=11, options={"n_blocks": 1 + i})
        # interleaved stepping: the first two are independent copies of the same episode...
        envs[0].reset(seed=11, options={"n_blocks": 2})
        envs[1].reset(seed=11, options={"n_blocks": 2})
        a = np.array([-0.3, 0.0, 0.2, 0.1])
        o0 = envs[0].step(a)[0]["observation"]
        envs[2].step(-a)
        o1 = envs[1].step(a)[0]["observation"]
        np.testing.assert_array_equal(o0, o1)
        assert envs[2].step(a)[-1]["n_blocks"] == 3
    finally:
        for e in envs:
            e.close()
            e.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        envs[0].step(np.zeros(4))
    with pytest.raises(RuntimeError, match="closed"):
        envs[0].reset()


def test_start_distribution_matches_spec():
    e = SPMTLynxArmEnv()
    try:
        starts = np.array(
            [e.reset(seed=100 + i, options={"n_blocks": 1})[0]["observation"] for i in range(16)]
        )
    finally:
        e.close()
    sigma = np.sqrt(np.diag(e.goal_spec.start_cov))
    assert np.all(np.abs(starts.mean(0) - e.goal_spec.start_mean) < 3 * sigma / np.sqrt(len(starts)))
    std = starts.std(0, ddof=1)
    assert np.all(std > 0.5 * sigma) and np.all(std < 1.6 * sigma)


def test_reset_target_option_selects_the_tower():
    env = gym.make("SPMTLynxArm-v0").unwrapped
    try:
        b = 0.043
        obs, info = env.reset(seed=0, options={"target": [0.15, -0.06, 3.5 * b]})
        assert info["n_blocks"] == 3
        np.testing.assert_allclose(obs["desired_goal"], [0.15, -0.06, 3.5 * b])
        with pytest.raises(ValueError, match="not a tower goal"):
            env.reset(options={"target": [0.15, -0.06, 3.2 * b]})
        with pytest.raises(ValueError, match="n_blocks=3, not 2"):
            env.reset(options={"target": [0.15, -0.06, 3.5 * b], "n_blocks": 2})
    finally:
        env.close()


# ----------------------------------------------------------------------------- observe_command
def test_observe_command_reports_the_last_command():
    """The observation ends with the command sent: the start configuration's at a reset, then the clipped
    action; the spec names those dims as commands, so that a learner's dataset takes them as known."""
    from spmt_rl.data import transition_dataset
    from spmt_rl.envs.lynx_arm import COMMAND_NAMES, COMMAND_REACH

    env = gym.make("SPMTLynxArm-v0", observe_command=True)
    try:
        s = env.unwrapped.goal_spec
        assert s.state_names[3:] == COMMAND_NAMES and s.command_dims == (3, 4, 5, 6) and s.modelled_dims == (0, 1, 2)
        np.testing.assert_array_equal(s.cost_weight, np.diag([1.0, 1, 1, 0, 0, 0, 0]))
        np.testing.assert_array_equal(s.target_state(np.array([0.15, -0.06, 2.5 * B]))[3:], np.zeros(4))
        obs, _ = env.reset(seed=3, options={"n_blocks": 2})
        assert obs["observation"].shape == (7,) and obs["achieved_goal"].shape == (3,)
        np.testing.assert_array_equal(obs["observation"][:3], obs["achieved_goal"])
        assert np.all(np.abs(obs["observation"][3:]) <= COMMAND_REACH)
        rng = np.random.default_rng(0)
        S, A, S1 = [], [], []
        for _ in range(4):
            a = rng.uniform(-1.2, 1.2, 4)
            nxt, *_ = env.step(a)
            np.testing.assert_array_equal(nxt["observation"][3:], np.clip(a, -1, 1))
            S.append(obs["observation"]), A.append(np.clip(a, -1, 1)), S1.append(nxt["observation"])
            obs = nxt
        X, Y = transition_dataset(np.array(S), np.array(A), np.array(S1), s)
        assert X.shape == (4, 11) and Y.shape == (4, 3)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()
    with pytest.raises(TypeError, match="observe_command"):
        gym.make("SPMTLynxArm-v0", observe_command=1)


def test_observe_command_start_moments_match_sampling():
    """The spec's start moments (:func:`command_start_moments`, 4096 draws) against 20000 independent draws
    of the start as the env makes it, and against the env's own resets. Tolerances: 4 standard errors of
    the 4096-draw mean, sds within 5 % (the error of a 4096-draw sd is 1.1 %), correlations within 0.05."""
    from spmt_rl.envs.lynx_arm import command_start_moments

    env = SPMTLynxArmEnv(observe_command=True)
    try:
        mean, cov = env.goal_spec.start_mean, env.goal_spec.start_cov
        p0, S = env.start_position, env.start_cov
        resets = np.array([env.reset(seed=50 + i, options={"n_blocks": 1})[0]["observation"] for i in range(12)])
    finally:
        env.close()
    m_ref, c_ref = command_start_moments(p0, S)
    np.testing.assert_array_equal(mean, m_ref)
    np.testing.assert_array_equal(cov, c_ref)
    m2, c2 = command_start_moments(p0, S, samples=20000, seed=1)
    sd, sd2 = np.sqrt(np.diag(cov)), np.sqrt(np.diag(c2))
    assert np.all(np.abs(mean - m2) < 4 * sd / np.sqrt(4096))
    np.testing.assert_allclose(sd, sd2, rtol=0.05)
    np.testing.assert_allclose(cov / np.outer(sd, sd), c2 / np.outer(sd2, sd2), atol=0.05)
    # the env's resets (tracked positions, 12 of them) lie in that distribution
    z = (resets - mean) / sd
    assert np.all(np.abs(z.mean(0)) < 4 / np.sqrt(len(resets))) and np.all(np.abs(z) < 4.5)
    # without servo noise the block's spread is the drawn point's alone
    _, c0 = command_start_moments(p0, S, servo_noise=False)
    assert np.all(np.diag(c0)[:3] < np.diag(cov)[:3]) and np.allclose(np.diag(c0)[:3], np.diag(S), rtol=0.1)


def test_level_weight_costs_the_commanded_gripper_pitch():
    """With ``level_weight = l`` the spec's cost adds ``(l * pitch)^2``, ``pitch`` the commanded tilt from
    pointing down, ``0.94 (u_1 + u_2 + u_3)`` rad; the base command and the block position's part are as before."""
    env = SPMTLynxArmEnv(observe_command=True, level_weight=B)
    try:
        s = env.goal_spec
        goal = np.array([0.15, -0.06, 2.5 * B])
        level = np.r_[goal, 0.3, 0.2, -0.5, 0.3]  # u1 + u2 + u3 = 0: pointing down
        assert s.cost(level, goal) == pytest.approx(0.0, abs=1e-15)
        tilted = np.r_[goal + [0.01, 0, 0], 0.9, 0.2, -0.5, 0.4]  # 1 cm off, u1 + u2 + u3 = 0.1
        pitch = 0.1 * 600 * np.pi / 2000
        d2 = 0.01**2 + (B * pitch) ** 2
        assert s.cost(tilted, goal) == pytest.approx(1 - np.exp(-0.5 * d2 / s.cost_width**2), rel=1e-12)
        obs, info = env.reset(seed=0, options={"n_blocks": 2})
        assert info["distance"] == pytest.approx(np.linalg.norm(obs["observation"][:3] - goal))
    finally:
        env.close()
    with pytest.raises(ValueError, match="needs observe_command=True"):
        SPMTLynxArmEnv(level_weight=B)
    with pytest.raises(ValueError, match="level_weight"):
        SPMTLynxArmEnv(observe_command=True, level_weight=-1.0)
