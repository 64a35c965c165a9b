"""SPMTCartPole-v0: API conformance, physics against an independent reference, reward, vector env."""

import os
import subprocess
import sys
import warnings

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # human rendering without a display
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

import spmt_rl  # noqa: E402,F401
from spmt_rl.envs.cartpole import (  # noqa: E402
    CartPoleParams,
    SPMTCartPoleEnv,
    cartpole_spec,
    cartpole_step,
)

P = CartPoleParams()


# ----------------------------------------------------------------------------- independent reference
def reference_rhs(p: CartPoleParams, force: float):
    """The cart-pole ODE written out again, from the Lagrangian of a cart with a uniform rod.

    Unknowns ``(x_ddot, theta_ddot)`` solve the 2x2 linear system of the Euler-Lagrange equations
    (mass matrix form), independent of the closed-form expressions in the package.
    """
    M, m, l, b, g = p.cart_mass, p.pole_mass, p.pole_length, p.friction, p.gravity

    def rhs(t, y):
        x, xd, thd, th = y
        s, c = np.sin(th), np.cos(th)
        # L = 1/2 (M+m) xd^2 + 1/2 m l xd thd c + 1/6 m l^2 thd^2 + 1/2 m g l c
        mass = np.array([[M + m, 0.5 * m * l * c], [0.5 * m * l * c, m * l**2 / 3]])
        rhs_ = np.array([force - b * xd + 0.5 * m * l * thd**2 * s, -0.5 * m * g * l * s])
        xdd, thdd = np.linalg.solve(mass, rhs_)
        return [xd, xdd, thdd, thd]

    return rhs


def energy(state, p: CartPoleParams):
    M, m, l, g = p.cart_mass, p.pole_mass, p.pole_length, p.gravity
    x, xd, thd, th = state
    kin = 0.5 * (M + m) * xd**2 + 0.5 * m * l * xd * thd * np.cos(th) + m * l**2 * thd**2 / 6
    return kin - 0.5 * m * g * l * np.cos(th)


# ----------------------------------------------------------------------------- API
@pytest.mark.parametrize("render_mode", [None, "rgb_array", "human"])
def test_check_env_passes_without_warnings(render_mode):
    env = gym.make("SPMTCartPole-v0", render_mode=render_mode)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    env.close()


def test_make_with_module_prefix_without_prior_import():
    code = (
        "import sys, gymnasium as gym\n"
        "assert 'spmt_rl' not in sys.modules\n"
        "env = gym.make('spmt_rl:SPMTCartPole-v0')\n"
        "print(env.spec.max_episode_steps)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "40"


def test_time_limit_truncates_at_40_steps():
    env = gym.make("SPMTCartPole-v0")
    env.reset(seed=0)
    for t in range(40):
        *_, terminated, truncated, _ = env.step(np.zeros(1))
        assert not terminated
        assert truncated == (t == 39)


def rollout(env, seed, actions, options=None):
    obs, _ = env.reset(seed=seed, options=options)
    obs_list, rewards = [obs["observation"]], []
    for a in actions:
        obs, r, *_ = env.step(a)
        obs_list.append(obs["observation"])
        rewards.append(r)
    return np.array(obs_list), np.array(rewards)


def test_same_seed_same_trajectory_and_different_seed_differs():
    actions = np.random.default_rng(0).uniform(-1, 1, size=(30, 1))
    o1, r1 = rollout(SPMTCartPoleEnv(), 7, actions)
    o2, r2 = rollout(SPMTCartPoleEnv(), 7, actions)
    o3, _ = rollout(SPMTCartPoleEnv(), 8, actions)
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(r1, r2)
    assert np.abs(o1 - o3).max() > 1e-3


def test_reset_target_option_and_default_range():
    env = SPMTCartPoleEnv()
    obs, info = env.reset(seed=0, options={"target": -0.7})
    assert info["target"] == -0.7
    np.testing.assert_allclose(obs["desired_goal"], [-0.7, P.pole_length])
    drawn = [env.reset(seed=s)[1]["target"] for s in range(200)]
    assert -1.5 <= min(drawn) < -1.3 and 1.3 < max(drawn) <= 1.5


def test_start_state_distribution():
    env = SPMTCartPoleEnv(obs_noise_std=0.0)
    starts = np.array([env.reset(seed=s)[0]["observation"] for s in range(2000)])
    np.testing.assert_allclose(starts.mean(0), 0.0, atol=4 * 0.1 / np.sqrt(2000))
    np.testing.assert_allclose(starts.std(0), 0.1, rtol=0.08)


def test_observation_noise_is_configurable():
    env0 = SPMTCartPoleEnv(obs_noise_std=0.0)
    obs, _ = env0.reset(seed=3)
    np.testing.assert_array_equal(obs["observation"], env0.state)
    env1 = SPMTCartPoleEnv(obs_noise_std=0.05)
    diffs = []
    for s in range(300):
        obs, _ = env1.reset(seed=s)
        diffs.append(obs["observation"] - env1.state)
    np.testing.assert_allclose(np.std(diffs, axis=0), 0.05, rtol=0.15)


# ----------------------------------------------------------------------------- physics
def test_physics_matches_reference_integrator_per_step():
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(40):
        s0 = rng.normal(size=4) * np.array([1.0, 2.0, 10.0, 3.0])
        force = rng.uniform(-P.max_force, P.max_force)
        ref = solve_ivp(reference_rhs(P, force), (0.0, P.dt), s0, method="DOP853", rtol=1e-10, atol=1e-12)
        worst = max(worst, np.abs(cartpole_step(s0, force, P) - ref.y[:, -1]).max())
    assert worst < 1e-6


def test_env_step_matches_reference_along_a_trajectory():
    env = SPMTCartPoleEnv(obs_noise_std=0.0)
    env.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(40):
        a = rng.uniform(-1.2, 1.2, size=1)  # some beyond the bound: clipped
        s0 = env.state.copy()
        env.step(a)
        force = P.max_force * np.clip(a[0], -1, 1)
        ref = solve_ivp(reference_rhs(P, force), (0.0, P.dt), s0, method="DOP853", rtol=1e-10, atol=1e-12)
        assert np.abs(env.state - ref.y[:, -1]).max() < 1e-6


def test_energy_conserved_without_friction_and_force():
    p = CartPoleParams(friction=0.0)
    state = np.array([0.0, 0.3, 4.0, 0.5])
    e0 = energy(state, p)
    for _ in range(20):  # 2 s
        state = cartpole_step(state, 0.0, p)
    assert abs(energy(state, p) - e0) / abs(e0) < 1e-6


def test_friction_dissipates_energy():
    state = np.array([0.0, 0.3, 4.0, 0.5])
    e0 = energy(state, P)
    for _ in range(20):
        state = cartpole_step(state, 0.0, P)
    assert energy(state, P) < e0


# ----------------------------------------------------------------------------- reward and spec
def test_reward_closed_form_at_hand_computed_states():
    env = SPMTCartPoleEnv(obs_noise_std=0.0)
    l, w = P.pole_length, 0.25
    for tau in (-1.0, 0.0, 0.5):
        env.reset(seed=0, options={"target": tau})
        upright = np.array([tau, 0.0, 0.0, np.pi])
        down = np.array([tau, 0.0, 0.0, 0.0])
        goal = np.array([tau, l])
        tip_up = np.array([tau + l * np.sin(np.pi), -l * np.cos(np.pi)])
        assert env.compute_reward(tip_up, goal, {}) == pytest.approx(0.0, abs=1e-15)
        tip_down = np.array([tau, -l])
        expected_down = -(1 - np.exp(-((2 * l) ** 2) / (2 * w**2)))
        assert env.compute_reward(tip_down, goal, {}) == pytest.approx(expected_down, rel=1e-12)
        assert expected_down == pytest.approx(-0.99999, abs=1e-5)
        spec = env.goal_spec
        assert spec.cost(upright, [tau]) == pytest.approx(0.0, abs=1e-15)
        assert spec.cost(down, [tau]) == pytest.approx(-expected_down, rel=1e-12)


def test_step_reward_equals_compute_reward_and_spec_cost():
    env = SPMTCartPoleEnv()
    obs, _ = env.reset(seed=5, options={"target": 0.5})
    rng = np.random.default_rng(5)
    for _ in range(25):
        obs, r, _, _, info = env.step(rng.uniform(-1, 1, size=1))
        assert r == pytest.approx(
            env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info), abs=1e-15
        )
        assert r == pytest.approx(-env.goal_spec.cost(env.state, [0.5]), abs=1e-12)
        assert info["cost"] == pytest.approx(-r)
        d = np.hypot(env.state[0] + 0.6 * np.sin(env.state[3]) - 0.5, 0.6 * (np.cos(env.state[3]) + 1))
        assert info["tip_distance"] == pytest.approx(d, rel=1e-12)


def test_compute_reward_is_vectorised_for_her():
    env = SPMTCartPoleEnv()
    rng = np.random.default_rng(0)
    achieved, desired = rng.normal(size=(64, 2)), rng.normal(size=(64, 2))
    batch = env.compute_reward(achieved, desired, [{} for _ in range(64)])
    assert batch.shape == (64,)
    single = [env.compute_reward(a, d, {}) for a, d in zip(achieved, desired, strict=True)]
    np.testing.assert_allclose(batch, single, rtol=0, atol=0)
    assert env.compute_terminated(achieved, desired, None).shape == (64,)
    assert not env.compute_truncated(achieved, desired, None).any()


def test_spec_describes_the_env():
    spec = cartpole_spec()
    assert spec.state_names == ("x", "x_dot", "theta_dot", "theta")
    assert spec.angle_dims == (3,)
    assert spec.augmented_names[-2:] == ("sin(theta)", "cos(theta)")
    np.testing.assert_allclose(spec.target_state([0.3]), [0.3, 0, 0, np.pi])
    np.testing.assert_allclose(spec.target_from_goal([0.3, 0.6]), [0.3])
    assert spec.cost_width == 0.25 and spec.dt == 0.1
    np.testing.assert_allclose(spec.start_cov, 0.01 * np.eye(4))


# ----------------------------------------------------------------------------- vector env
def test_vector_env_equals_single_envs():
    n, seed, steps = 4, 11, 45  # past the 40-step limit: exercises truncation and autoreset
    venv = gym.make_vec("SPMTCartPole-v0", num_envs=n, vectorization_mode="vector_entry_point")
    actions = np.random.default_rng(2).uniform(-1.5, 1.5, size=(steps, n, 1))
    vobs, _ = venv.reset(seed=seed, options={"target": np.array([-1.0, 0.0, 0.5, 1.0])})
    vo, vr, vtrunc = [vobs["observation"]], [], []
    for a in actions:
        vobs, r, term, trunc, _ = venv.step(a)
        vo.append(vobs["observation"])
        vr.append(r)
        vtrunc.append(trunc)
    vo, vr, vtrunc = np.array(vo), np.array(vr), np.array(vtrunc)
    assert vtrunc[39].all() and not vtrunc[:39].any() and not vtrunc[40:].any()
    for i, tau in enumerate([-1.0, 0.0, 0.5, 1.0]):
        o, r = rollout(SPMTCartPoleEnv(), seed + i, actions[:40, i], options={"target": tau})
        np.testing.assert_allclose(vo[:41, i], o, rtol=0, atol=1e-12)
        np.testing.assert_allclose(vr[:40, i], r, rtol=0, atol=1e-12)
    # step 41 is the NEXT_STEP autoreset: a fresh start state, zero reward
    assert (vr[40] == 0).all()
    assert np.abs(vo[41, :, 0]).max() < 0.5


def test_vector_env_thousands_of_rollouts():
    venv = gym.make_vec("SPMTCartPole-v0", num_envs=3100, vectorization_mode="vector_entry_point")
    obs, _ = venv.reset(seed=0)
    obs, r, *_ = venv.step(np.zeros((3100, 1)))
    assert obs["observation"].shape == (3100, 4) and r.shape == (3100,)
    assert np.isfinite(r).all()


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "action, match",
    [
        (np.array([np.nan]), "finite"),
        (np.array([np.inf]), "finite"),
        (np.zeros(2), "shape"),
        (np.zeros((1, 1)), "shape"),
        (0.5, "shape"),
    ],
)
def test_bad_actions_raise(action, match):
    env = SPMTCartPoleEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_vector_env_bad_actions_raise():
    venv = gym.make_vec("SPMTCartPole-v0", num_envs=3, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((2, 1)))
    with pytest.raises(ValueError, match="finite"):
        venv.step(np.array([[0.0], [np.nan], [0.0]]))
    with pytest.raises(ValueError, match=r"\[-1.5"):
        venv.reset(options={"target": [0.0, 2.0, 0.0]})


def test_out_of_range_actions_are_clipped():
    e1, e2 = SPMTCartPoleEnv(), SPMTCartPoleEnv()
    e1.reset(seed=0)
    e2.reset(seed=0)
    o1, *_ = e1.step(np.array([7.0]))
    o2, *_ = e2.step(np.array([1.0]))
    np.testing.assert_array_equal(o1["observation"], o2["observation"])


@pytest.mark.parametrize("target", [1.6, -2.0, np.nan])
def test_target_out_of_range_raises(target):
    env = SPMTCartPoleEnv()
    with pytest.raises(ValueError, match=r"\[-1.5|finite"):
        env.reset(options={"target": target})


def test_step_before_reset_raises():
    with pytest.raises(RuntimeError, match="reset"):
        SPMTCartPoleEnv().step(np.zeros(1))


def test_rgb_render():
    env = SPMTCartPoleEnv(render_mode="rgb_array")
    env.reset(seed=0, options={"target": 1.0})
    frame = env.render()
    assert frame.shape == (400, 600, 3) and frame.dtype == np.uint8
    assert (frame < 128).any(axis=-1).sum() > 500  # the cart and the pole are drawn
    venv = gym.make_vec(
        "SPMTCartPole-v0", num_envs=2, vectorization_mode="vector_entry_point", render_mode="rgb_array"
    )
    venv.reset(seed=0)
    frames = venv.render()
    assert len(frames) == 2 and frames[0].shape == (400, 600, 3)
