"""Bad inputs at the environments' boundary: every one a clear ``TypeError``/``ValueError`` naming the argument.

One parametrised table per public entry point (the cart-pole's constructor and ``CartPoleParams``, its
``reset`` and ``step``; the vector env's constructor, ``reset`` and ``step``; the arm's constructor, ``reset``
and ``step``; ``GoalEnvSpec.check_target`` with the arm's tower-goal rule). Each row asserts the exception
type and that the message names the argument. The inputs that are deliberately accepted (and documented)
are tested at the end.
"""

import dataclasses
import pickle
import types

import gymnasium as gym
import numpy as np
import pytest

import spmt_rl  # noqa: F401  (registers the environments)
from spmt_rl.envs import lynx_kinematics as kin
from spmt_rl.envs.cartpole import CartPoleParams, SPMTCartPoleEnv, SPMTCartPoleVectorEnv

B = kin.BLOCK_SIZE
NAN, INF = float("nan"), float("inf")
GOAL3 = [0.15, -0.06, 3.5 * B]  # the goal of a tower of 3 blocks


def _row(id_, *values):
    return pytest.param(*values, id=id_)


# ============================================================================= cart-pole: constructor
def _env(**kw):
    return lambda: SPMTCartPoleEnv(**kw)


def _params(**kw):
    return lambda: CartPoleParams(**kw)


CARTPOLE_CONSTRUCTOR = [
    # SPMTCartPoleEnv(...)
    _row("cost_width=inf", _env(cost_width=INF), ValueError, "cost_width"),
    _row("cost_width=nan", _env(cost_width=NAN), ValueError, "cost_width"),
    _row("cost_width=0", _env(cost_width=0.0), ValueError, "cost_width"),
    _row("cost_width=-1", _env(cost_width=-1.0), ValueError, "cost_width"),
    _row("cost_width='0.25'", _env(cost_width="0.25"), TypeError, "cost_width"),
    _row("cost_width=True", _env(cost_width=True), TypeError, "cost_width"),
    _row("cost_width=None", _env(cost_width=None), TypeError, "cost_width"),
    _row("cost_width=[0.25]", _env(cost_width=[0.25]), TypeError, "cost_width"),
    _row("obs_noise_std='abc'", _env(obs_noise_std="abc"), TypeError, "obs_noise_std"),
    _row("obs_noise_std=-0.1", _env(obs_noise_std=-0.1), ValueError, "obs_noise_std"),
    _row("obs_noise_std=nan", _env(obs_noise_std=NAN), ValueError, "obs_noise_std"),
    _row("obs_noise_std=inf", _env(obs_noise_std=INF), ValueError, "obs_noise_std"),
    _row("obs_noise_std=True", _env(obs_noise_std=True), TypeError, "obs_noise_std"),
    _row("obs_noise_std=complex", _env(obs_noise_std=0.01 + 0j), TypeError, "obs_noise_std"),
    _row("render_mode='video'", _env(render_mode="video"), ValueError, "render_mode"),
    _row("render_mode=1", _env(render_mode=1), TypeError, "render_mode"),
    _row("params=dict", _env(params={"pole_mass": 0.5}), TypeError, "params"),
    _row("params=None", _env(params=None), TypeError, "params"),
    _row("gym.make cost_width=inf", lambda: gym.make("SPMTCartPole-v0", cost_width=INF), ValueError, "cost_width"),
    # CartPoleParams(...)
    _row("pole_mass=-1", _params(pole_mass=-1.0), ValueError, "pole_mass"),
    _row("pole_mass=0", _params(pole_mass=0.0), ValueError, "pole_mass"),
    _row("pole_mass='0.5'", _params(pole_mass="0.5"), TypeError, "pole_mass"),
    _row("cart_mass=0", _params(cart_mass=0), ValueError, "cart_mass"),
    _row("cart_mass=nan", _params(cart_mass=NAN), ValueError, "cart_mass"),
    _row("cart_mass=True", _params(cart_mass=True), TypeError, "cart_mass"),
    _row("pole_length=0", _params(pole_length=0.0), ValueError, "pole_length"),
    _row("pole_length=-0.6", _params(pole_length=-0.6), ValueError, "pole_length"),
    _row("pole_length=inf", _params(pole_length=INF), ValueError, "pole_length"),
    _row("pole_length=[0.6]", _params(pole_length=[0.6]), TypeError, "pole_length"),
    _row("friction=-0.1", _params(friction=-0.1), ValueError, "friction"),
    _row("friction=inf", _params(friction=INF), ValueError, "friction"),
    _row("gravity=-9.82", _params(gravity=-9.82), ValueError, "gravity"),
    _row("gravity=nan", _params(gravity=NAN), ValueError, "gravity"),
    _row("max_force=nan", _params(max_force=NAN), ValueError, "max_force"),
    _row("max_force=0", _params(max_force=0.0), ValueError, "max_force"),
    _row("max_force=-10", _params(max_force=-10.0), ValueError, "max_force"),
    _row("max_force=10**400", _params(max_force=10**400), ValueError, "max_force"),
    _row("max_force=True", _params(max_force=True), TypeError, "max_force"),
    _row("dt=0", _params(dt=0.0), ValueError, "dt"),
    _row("dt=-0.1", _params(dt=-0.1), ValueError, "dt"),
    _row("dt=inf", _params(dt=INF), ValueError, "dt"),
    _row("dt=None", _params(dt=None), TypeError, "dt"),
    _row("replace(pole_length=0)", lambda: dataclasses.replace(CartPoleParams(), pole_length=0), ValueError,
         "pole_length"),
]  # fmt: skip


@pytest.mark.parametrize("make, exc, match", CARTPOLE_CONSTRUCTOR)
def test_cartpole_constructor_rejects(make, exc, match):
    with pytest.raises(exc, match=match):
        make()


# ============================================================================= cart-pole: reset
@pytest.fixture(scope="module")
def cartpole():
    return SPMTCartPoleEnv()


CARTPOLE_RESET = [
    _row("misspelt option", dict(options={"targte": 0.5}), ValueError, "targte"),
    _row("two unknown options", dict(options={"target": 0.5, "n_blocks": 2}), ValueError, "n_blocks"),
    _row("options=list", dict(options=[("target", 0.5)]), TypeError, "options"),
    _row("options='target'", dict(options="target"), TypeError, "options"),
    _row("target='0.5'", dict(options={"target": "0.5"}), TypeError, "target"),
    _row("target=True", dict(options={"target": True}), TypeError, "target"),
    _row("target=np.True_", dict(options={"target": np.True_}), TypeError, "target"),
    _row("target=[True]", dict(options={"target": [True]}), TypeError, "target"),
    _row("target=complex", dict(options={"target": 0.5 + 0j}), TypeError, "target"),
    _row("target=object", dict(options={"target": object()}), TypeError, "target"),
    _row("target=nan", dict(options={"target": NAN}), ValueError, "target"),
    _row("target=inf", dict(options={"target": INF}), ValueError, "target"),
    _row("target=1.6", dict(options={"target": 1.6}), ValueError, "target"),
    _row("target=-1.5000001", dict(options={"target": -1.5000001}), ValueError, "target"),
    _row("target=[0, 1]", dict(options={"target": [0.0, 1.0]}), ValueError, "target"),
    _row("target=[[0.5]]", dict(options={"target": [[0.5]]}), ValueError, "target"),
    _row("target=ragged", dict(options={"target": [[0.5], [0.5, 1.0]]}), ValueError, "target"),
    _row("seed=-1", dict(seed=-1), ValueError, "seed"),
    _row("seed=1.5", dict(seed=1.5), TypeError, "seed"),
    _row("seed=True", dict(seed=True), TypeError, "seed"),
    _row("seed='0'", dict(seed="0"), TypeError, "seed"),
]


@pytest.mark.parametrize("kwargs, exc, match", CARTPOLE_RESET)
def test_cartpole_reset_rejects(cartpole, kwargs, exc, match):
    with pytest.raises(exc, match=match):
        cartpole.reset(**kwargs)


# ============================================================================= cart-pole: step
CARTPOLE_STEP = [
    _row("nan", np.array([NAN]), ValueError, "action"),
    _row("inf", np.array([INF]), ValueError, "action"),
    _row("-inf", [-INF], ValueError, "action"),
    _row("shape (2,)", np.zeros(2), ValueError, "action"),
    _row("shape (1, 1)", np.zeros((1, 1)), ValueError, "action"),
    _row("scalar", 0.5, ValueError, "action"),
    _row("empty", [], ValueError, "action"),
    _row("ragged", [[0.1], [0.2, 0.3]], ValueError, "action"),
    _row("[True]", [True], TypeError, "action"),
    _row("bool array", np.array([False]), TypeError, "action"),
    _row("['0.5']", ["0.5"], TypeError, "action"),
    _row("'up'", "up", TypeError, "action"),
    _row("complex", np.array([0.5 + 1j]), TypeError, "action"),
    _row("[None]", [None], TypeError, "action"),
    _row("None", None, TypeError, "action"),
]


@pytest.mark.parametrize("action, exc, match", CARTPOLE_STEP)
def test_cartpole_step_rejects(cartpole, action, exc, match):
    cartpole.reset(seed=0)
    with pytest.raises(exc, match=match):
        cartpole.step(action)


# ============================================================================= vector env: constructor
def _venv(**kw):
    return lambda: SPMTCartPoleVectorEnv(**kw)


VECTOR_CONSTRUCTOR = [
    _row("num_envs=0", _venv(num_envs=0), ValueError, "num_envs"),
    _row("num_envs=-1", _venv(num_envs=-1), ValueError, "num_envs"),
    _row("num_envs=2.0", _venv(num_envs=2.0), TypeError, "num_envs"),
    _row("num_envs=2.7", _venv(num_envs=2.7), TypeError, "num_envs"),
    _row("num_envs='3'", _venv(num_envs="3"), TypeError, "num_envs"),
    _row("num_envs=True", _venv(num_envs=True), TypeError, "num_envs"),
    _row("num_envs=None", _venv(num_envs=None), TypeError, "num_envs"),
    _row("max_episode_steps=0", _venv(max_episode_steps=0), ValueError, "max_episode_steps"),
    _row("max_episode_steps=-5", _venv(max_episode_steps=-5), ValueError, "max_episode_steps"),
    _row("max_episode_steps=2.5", _venv(max_episode_steps=2.5), TypeError, "max_episode_steps"),
    _row("max_episode_steps=True", _venv(max_episode_steps=True), TypeError, "max_episode_steps"),
    _row("max_episode_steps='40'", _venv(max_episode_steps="40"), TypeError, "max_episode_steps"),
    _row("render_mode='human'", _venv(render_mode="human"), ValueError, "render_mode"),
    _row("cost_width=inf", _venv(cost_width=INF), ValueError, "cost_width"),
    _row("obs_noise_std='abc'", _venv(obs_noise_std="abc"), TypeError, "obs_noise_std"),
    _row("params=dict", _venv(params={}), TypeError, "params"),
    _row("gym.make_vec num_envs=0",
         lambda: gym.make_vec("SPMTCartPole-v0", num_envs=0, vectorization_mode="vector_entry_point"),
         ValueError, "num_envs"),
]  # fmt: skip


@pytest.mark.parametrize("make, exc, match", VECTOR_CONSTRUCTOR)
def test_vector_constructor_rejects(make, exc, match):
    with pytest.raises(exc, match=match):
        make()


# ============================================================================= vector env: reset
@pytest.fixture(scope="module")
def venv():
    return SPMTCartPoleVectorEnv(num_envs=3)


VECTOR_RESET = [
    _row("2 seeds for 3 envs", dict(seed=[1, 2]), ValueError, "seed"),
    _row("negative seed in list", dict(seed=[1, -2, 3]), ValueError, r"seed\[1\]"),
    _row("float seed in list", dict(seed=[1, 2.5, 3]), TypeError, r"seed\[1\]"),
    _row("bool seed in list", dict(seed=[1, True, 3]), TypeError, r"seed\[1\]"),
    _row("seed='abc'", dict(seed="abc"), TypeError, "seed"),
    _row("seed=dict", dict(seed={0: 1, 1: 2, 2: 3}), TypeError, "seed"),
    _row("seed=-1", dict(seed=-1), ValueError, "seed"),
    _row("seed=1.5", dict(seed=1.5), TypeError, "seed"),
    _row("seed=True", dict(seed=True), TypeError, "seed"),
    _row("seed=0-d array", dict(seed=np.array(3)), TypeError, "seed"),
    _row("misspelt option", dict(options={"targte": 0.0}), ValueError, "targte"),
    _row("options='target'", dict(options="target"), TypeError, "options"),
    _row("target out of range", dict(options={"target": [0.0, 2.0, 0.0]}), ValueError, r"target\[1\]"),
    _row("target nan", dict(options={"target": [0.0, NAN, 0.0]}), ValueError, r"target\[1\]"),
    _row("target inf", dict(options={"target": INF}), ValueError, "target"),
    _row("target strings", dict(options={"target": ["0", "0", "0"]}), TypeError, "target"),
    _row("target bool", dict(options={"target": [True, 0.0, 0.0]}), TypeError, "target"),
    _row("target True", dict(options={"target": True}), TypeError, "target"),
    _row("target complex", dict(options={"target": np.array([1j, 0, 0])}), TypeError, "target"),
    _row("target shape (2,)", dict(options={"target": [0.0, 0.0]}), ValueError, "target"),
    _row("target shape (3, 2)", dict(options={"target": np.zeros((3, 2))}), ValueError, "target"),
    _row("target shape (1, 3)", dict(options={"target": np.zeros((1, 3))}), ValueError, "target"),
    _row("target shape (3, 1, 1)", dict(options={"target": np.zeros((3, 1, 1))}), ValueError, "target"),
    _row("target ragged", dict(options={"target": [[0.0], [0.0, 1.0], [0.0]]}), ValueError, "target"),
]


@pytest.mark.parametrize("kwargs, exc, match", VECTOR_RESET)
def test_vector_reset_rejects(venv, kwargs, exc, match):
    with pytest.raises(exc, match=match):
        venv.reset(**kwargs)


# ============================================================================= vector env: step
VECTOR_STEP = [
    _row("shape (2, 1)", np.zeros((2, 1)), ValueError, "action"),
    _row("shape (3,)", np.zeros(3), ValueError, "action"),
    _row("shape (3, 2)", np.zeros((3, 2)), ValueError, "action"),
    _row("nan", np.array([[0.0], [NAN], [0.0]]), ValueError, "action"),
    _row("inf", np.array([[0.0], [0.0], [-INF]]), ValueError, "action"),
    _row("bool", np.zeros((3, 1), dtype=bool), TypeError, "action"),
    _row("bool in list", [[0.0], [True], [0.0]], TypeError, "action"),
    _row("strings", [["0"], ["0"], ["0"]], TypeError, "action"),
    _row("complex", np.zeros((3, 1), dtype=complex), TypeError, "action"),
]


@pytest.mark.parametrize("actions, exc, match", VECTOR_STEP)
def test_vector_step_rejects(venv, actions, exc, match):
    venv.reset(seed=0)
    with pytest.raises(exc, match=match):
        venv.step(actions)


# ============================================================================= arm (PyBullet)
@pytest.fixture(scope="module")
def arm():
    from spmt_rl.envs.lynx_arm import SPMTLynxArmEnv

    e = SPMTLynxArmEnv()
    e.reset(seed=0, options={"n_blocks": 1})
    yield e
    e.close()


def _arm(**kw):
    def make():
        from spmt_rl.envs.lynx_arm import SPMTLynxArmEnv

        SPMTLynxArmEnv(**kw).close()  # every row fails before a PyBullet client is made

    return make


ARM_CONSTRUCTOR = [
    _row("render_mode='video'", _arm(render_mode="video"), ValueError, "render_mode"),
    _row("render_mode=3", _arm(render_mode=3), TypeError, "render_mode"),
    _row("renderer='vulkan'", _arm(renderer="vulkan"), ValueError, "renderer"),
    _row("renderer=None", _arm(renderer=None), TypeError, "renderer"),
    _row("release_time=0", _arm(release_time=0.0), ValueError, "release_time"),
    _row("release_time=-1", _arm(release_time=-1.0), ValueError, "release_time"),
    _row("release_time=nan", _arm(release_time=NAN), ValueError, "release_time"),
    _row("release_time=inf", _arm(release_time=INF), ValueError, "release_time"),
    _row("release_time='5'", _arm(release_time="5"), TypeError, "release_time"),
    _row("release_time=True", _arm(release_time=True), TypeError, "release_time"),
    _row("settle_time=-1", _arm(settle_time=-1.0), ValueError, "settle_time"),
    _row("settle_time=nan", _arm(settle_time=NAN), ValueError, "settle_time"),
    _row("settle_time=inf", _arm(settle_time=INF), ValueError, "settle_time"),
    _row("settle_time='1'", _arm(settle_time="1"), TypeError, "settle_time"),
    _row("move_duration=0", _arm(move_duration=0.0), ValueError, "move_duration"),
    _row("move_duration=0.6", _arm(move_duration=0.6), ValueError, "move_duration"),
    _row("move_duration=nan", _arm(move_duration=NAN), ValueError, "move_duration"),
    _row("move_duration=True", _arm(move_duration=True), TypeError, "move_duration"),
    _row("servo_noise='no'", _arm(servo_noise="no"), TypeError, "servo_noise"),
    _row("servo_noise=0", _arm(servo_noise=0), TypeError, "servo_noise"),
    _row("servo_noise=None", _arm(servo_noise=None), TypeError, "servo_noise"),
    _row("depth_noise='yes'", _arm(depth_noise="yes"), TypeError, "depth_noise"),
    _row("depth_noise=1", _arm(depth_noise=1), TypeError, "depth_noise"),
    _row("cost_width=0", _arm(cost_width=0.0), ValueError, "cost_width"),
    _row("cost_width=inf", _arm(cost_width=INF), ValueError, "cost_width"),
    _row("cost_width=nan", _arm(cost_width=NAN), ValueError, "cost_width"),
    _row("cost_width='0.1'", _arm(cost_width="0.1"), TypeError, "cost_width"),
    _row("max_blocks=True", _arm(max_blocks=True), TypeError, "max_blocks"),
    _row("max_blocks=2.0", _arm(max_blocks=2.0), TypeError, "max_blocks"),
    _row("max_blocks='3'", _arm(max_blocks="3"), TypeError, "max_blocks"),
    _row("max_blocks=0", _arm(max_blocks=0), ValueError, "max_blocks"),
    _row("max_blocks=6", _arm(max_blocks=6), ValueError, "max_blocks"),
    _row("tower_position out of reach", _arm(tower_position=(0.4, 0.0)), ValueError, "tower_position"),
    _row("tower_position 1 number", _arm(tower_position=(0.15,)), ValueError, "tower_position"),
    _row("tower_position scalar", _arm(tower_position=0.15), ValueError, "tower_position"),
    _row("tower_position nan", _arm(tower_position=(NAN, 0.0)), ValueError, "tower_position"),
    _row("tower_position strings", _arm(tower_position=("0.15", "0")), TypeError, "tower_position"),
    _row("tower_position bool", _arm(tower_position=(True, 0.0)), TypeError, "tower_position"),
    _row("start_position out of reach", _arm(start_position=(0.5, 0.0, 0.3)), ValueError, "start_position"),
    _row("start_position 2 numbers", _arm(start_position=(0.1, 0.08)), ValueError, "start_position"),
    _row("start_position inf", _arm(start_position=(0.1, 0.08, INF)), ValueError, "start_position"),
    _row("start_position below b/2", _arm(start_position=(0.1, 0.08, 0.0)), ValueError, "start_position"),
    _row("start_position 'abc'", _arm(start_position="abc"), TypeError, "start_position"),
    _row("start_position ragged", _arm(start_position=[[0.1], [0.08, 0.27]]), ValueError, "start_position"),
]


@pytest.mark.parametrize("make, exc, match", ARM_CONSTRUCTOR)
def test_arm_constructor_rejects(make, exc, match):
    with pytest.raises(exc, match=match):
        make()


ARM_RESET = [
    _row("misspelt option", dict(options={"nblocks": 2}), ValueError, "nblocks"),
    _row("options=list", dict(options=[("n_blocks", 2)]), TypeError, "options"),
    _row("n_blocks=0", dict(options={"n_blocks": 0}), ValueError, "n_blocks"),
    _row("n_blocks=6", dict(options={"n_blocks": 6}), ValueError, "n_blocks"),
    _row("n_blocks=-1", dict(options={"n_blocks": -1}), ValueError, "n_blocks"),
    _row("n_blocks=True", dict(options={"n_blocks": True}), TypeError, "n_blocks"),
    _row("n_blocks=np.True_", dict(options={"n_blocks": np.True_}), TypeError, "n_blocks"),
    _row("n_blocks=2.5", dict(options={"n_blocks": 2.5}), TypeError, "n_blocks"),
    _row("n_blocks='3'", dict(options={"n_blocks": "3"}), TypeError, "n_blocks"),
    _row("target between goals", dict(options={"target": [0.15, -0.06, 3.2 * B]}), ValueError, "target"),
    _row("target beside the tower", dict(options={"target": [0.2, -0.06, 3.5 * B]}), ValueError, "target"),
    _row("target above the tallest", dict(options={"target": [0.15, -0.06, 6.5 * B]}), ValueError, "target"),
    _row("target nan", dict(options={"target": [0.15, -0.06, NAN]}), ValueError, "target"),
    _row("target shape (2,)", dict(options={"target": [0.15, -0.06]}), ValueError, "target"),
    _row("target 'abc'", dict(options={"target": "abc"}), TypeError, "target"),
    _row("target bool", dict(options={"target": [True, -0.06, 3.5 * B]}), TypeError, "target"),
    _row("target complex", dict(options={"target": np.array(GOAL3, dtype=complex)}), TypeError, "target"),
    _row("target vs n_blocks", dict(options={"target": GOAL3, "n_blocks": 2}), ValueError, "n_blocks=3, not 2"),
    _row("seed=-1", dict(seed=-1), ValueError, "seed"),
    _row("seed='1'", dict(seed="1"), TypeError, "seed"),
    _row("seed=True", dict(seed=True), TypeError, "seed"),
]


@pytest.mark.parametrize("kwargs, exc, match", ARM_RESET)
def test_arm_reset_rejects(arm, kwargs, exc, match):
    with pytest.raises(exc, match=match):
        arm.reset(**kwargs)  # every row fails before the world is rebuilt


ARM_STEP = [
    _row("complex", np.array([1j, 0, 0, 0]), TypeError, "action"),
    _row("complex list", [0.5 + 0.5j, 0.0, 0.0, 0.0], TypeError, "action"),
    _row("bool array", np.array([True, False, False, False]), TypeError, "action"),
    _row("bool in list", [True, 0.0, 0.0, 0.0], TypeError, "action"),
    _row("strings", ["0.1", "0", "0", "0"], TypeError, "action"),
    _row("'up'", "up", TypeError, "action"),
    _row("None", None, TypeError, "action"),
    _row("nan", np.array([NAN, 0, 0, 0]), ValueError, "action"),
    _row("inf", np.array([0, INF, 0, 0]), ValueError, "action"),
    _row("shape (3,)", np.zeros(3), ValueError, "action"),
    _row("shape (1, 4)", np.zeros((1, 4)), ValueError, "action"),
    _row("scalar", 0.0, ValueError, "action"),
    _row("ragged", [[0.0, 0.0], [0.0]], ValueError, "action"),
]


@pytest.mark.parametrize("action, exc, match", ARM_STEP)
def test_arm_step_rejects(arm, action, exc, match):
    time = arm._time
    with pytest.raises(exc, match=match):
        arm.step(action)
    assert arm._time == time  # rejected before anything moved


# ============================================================================= GoalEnvSpec.check_target, arm rule
CHECK_TARGET_ARM = [
    _row("between goals", [0.15, -0.06, 2.0 * B], ValueError, "target .* is not a tower goal"),
    _row("between goals (top)", [0.15, -0.06, 5.4 * B], ValueError, "target .* is not a tower goal"),
    _row("just off a goal", [0.15, -0.06, 3.5 * B + 1e-5], ValueError, "target .* is not a tower goal"),
    _row("below the lowest goal", [0.15, -0.06, 0.5 * B], ValueError, "target"),
    _row("beside the tower", [0.15, -0.0599, 2.5 * B], ValueError, "target"),
    _row("nan", [0.15, -0.06, NAN], ValueError, "target"),
    _row("2 numbers", [0.15, -0.06], ValueError, "target"),
    _row("scalar", 0.15, ValueError, "target"),
    _row("'abc'", "abc", TypeError, "target"),
    _row("True", True, TypeError, "target"),
    _row("bool in list", [0.15, -0.06, True], TypeError, "target"),
    _row("complex", np.array(GOAL3) + 0j, TypeError, "target"),
    _row("None", None, TypeError, "target"),
]


@pytest.mark.parametrize("target, exc, match", CHECK_TARGET_ARM)
def test_arm_check_target_rejects(arm, target, exc, match):
    with pytest.raises(exc, match=match):
        arm.goal_spec.check_target(target)


# ============================================================================= the same rule in one place
def test_arm_spec_carries_its_tower_rule_and_stays_picklable(arm):
    spec = arm.goal_spec
    assert spec.target_rule is not None
    for k in range(1, 6):
        goal = [0.15, -0.06, (k + 0.5) * B]
        np.testing.assert_array_equal(spec.check_target(goal), goal)
        assert spec.target_rule(np.array(goal)) is None
    bad = [0.15, -0.06, 3.2 * B]
    with pytest.raises(ValueError) as from_spec:
        spec.check_target(bad)
    with pytest.raises(ValueError) as from_reset:
        arm.reset(options={"target": bad})
    assert str(from_spec.value) == str(from_reset.value)  # reset applies the spec's rule
    copy = pickle.loads(pickle.dumps(spec))
    with pytest.raises(ValueError, match="not a tower goal"):
        copy.check_target(bad)
    np.testing.assert_array_equal(copy.check_target(GOAL3), GOAL3)


def test_arm_rule_follows_max_blocks():
    from spmt_rl.envs.lynx_arm import SPMTLynxArmEnv

    e = SPMTLynxArmEnv(max_blocks=2)
    try:
        e.goal_spec.check_target([0.15, -0.06, 2.5 * B])
        with pytest.raises(ValueError, match="target"):  # the tower of 3 is beyond max_blocks
            e.goal_spec.check_target(GOAL3)
    finally:
        e.close()


def test_cartpole_spec_has_no_extra_rule():
    assert SPMTCartPoleEnv().goal_spec.target_rule is None


# ============================================================================= accepted, as documented
def _first_obs(env, **reset):
    return env.reset(**reset)[0]["observation"]


def _after_step(action, seed=0, **kw):
    env = SPMTCartPoleEnv(**kw)
    env.reset(seed=seed, options={"target": 0.5})
    return env.step(action)[0]["observation"]


@pytest.mark.parametrize(
    "action, same_as",
    [
        pytest.param(np.array([1.0 + 1e-6]), np.array([1.0]), id="slightly above 1: clipped"),
        pytest.param(np.array([-1.0 - 1e-9]), np.array([-1.0]), id="slightly below -1: clipped"),
        pytest.param(np.array([7.0]), np.array([1.0]), id="far above 1: clipped"),
        pytest.param(np.array([0], dtype=np.int64), np.array([0.0]), id="integer dtype"),
        pytest.param([0.25], np.array([0.25]), id="list"),
        pytest.param(np.array([0.25], dtype=np.float32), np.array([np.float32(0.25)], dtype=np.float64),
                     id="float32 (action_space.sample)"),
    ],
)  # fmt: skip
def test_cartpole_accepted_actions(action, same_as):
    np.testing.assert_array_equal(_after_step(action), _after_step(same_as))


@pytest.mark.parametrize(
    "options, same_as",
    [
        pytest.param({"target": np.float32(0.25)}, {"target": 0.25}, id="float32 target"),
        pytest.param({"target": np.array([0.5])}, {"target": 0.5}, id="(1,) target"),
        pytest.param({"target": np.array(0.5)}, {"target": 0.5}, id="0-d target"),
        pytest.param({"target": 1}, {"target": 1.0}, id="int target"),
        pytest.param({"target": 1.5}, {"target": 1.5}, id="the range's end"),
        pytest.param({"target": None}, None, id="target None: drawn"),
        pytest.param(types.MappingProxyType({"target": 0.5}), {"target": 0.5}, id="a read-only mapping"),
    ],
)
def test_cartpole_accepted_reset_options(options, same_as):
    e1, e2 = SPMTCartPoleEnv(), SPMTCartPoleEnv()
    o1, i1 = e1.reset(seed=3, options=options)
    o2, i2 = e2.reset(seed=3, options=same_as)
    np.testing.assert_array_equal(o1["observation"], o2["observation"])
    assert i1["target"] == i2["target"]


def test_cartpole_accepted_numbers():
    e1 = SPMTCartPoleEnv(cost_width=np.float64(0.25), obs_noise_std=np.array(0.01), params=CartPoleParams(cart_mass=1))
    e2 = SPMTCartPoleEnv(cost_width=0.25, obs_noise_std=0.01, params=CartPoleParams(cart_mass=1.0))
    np.testing.assert_array_equal(_first_obs(e1, seed=np.int64(4)), _first_obs(e2, seed=4))
    assert SPMTCartPoleEnv(obs_noise_std=0).obs_noise_std == 0.0  # zero noise is allowed


def test_vector_reset_with_a_list_of_seeds_reproduces_single_envs():
    seeds, n, steps = [7, 3, 123456789], 3, 12
    venv = gym.make_vec("SPMTCartPole-v0", num_envs=n, vectorization_mode="vector_entry_point")
    actions = np.random.default_rng(1).uniform(-1.2, 1.2, size=(steps, n, 1))
    vobs, vinfo = venv.reset(seed=seeds)
    vo = [vobs["observation"]]
    for a in actions:
        vo.append(venv.step(a)[0]["observation"])
    vo = np.array(vo)
    for i, s in enumerate(seeds):
        env = SPMTCartPoleEnv()
        obs, info = env.reset(seed=s)
        assert info["target"] == vinfo["target"][i]
        o = [obs["observation"]] + [env.step(a)[0]["observation"] for a in actions[:, i]]
        np.testing.assert_allclose(vo[:, i], np.array(o), rtol=0, atol=1e-12)
    # a tuple, a numpy array and numpy integers work the same; later unseeded resets are reproducible
    for same in (tuple(seeds), np.array(seeds), [np.int64(s) for s in seeds]):
        np.testing.assert_array_equal(venv.reset(seed=same)[0]["observation"], vo[0])
    venv.reset(seed=seeds)
    again = venv.reset()[0]["observation"]
    venv.reset(seed=seeds)
    np.testing.assert_array_equal(venv.reset()[0]["observation"], again)


def test_vector_accepted_targets_and_counts():
    venv = SPMTCartPoleVectorEnv(num_envs=np.int64(3), max_episode_steps=np.int32(5))
    assert venv.num_envs == 3 and venv.max_episode_steps == 5
    t = [-1.5, 0.0, 1.5]
    a = venv.reset(seed=0, options={"target": np.array(t).reshape(3, 1)})[1]["target"]  # (num_envs, 1)
    b = venv.reset(seed=0, options={"target": t})[1]["target"]
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(venv.reset(seed=0, options={"target": [0.5]})[1]["target"], [0.5] * 3)
    np.testing.assert_array_equal(venv.reset(seed=0, options={"target": 0.5})[1]["target"], [0.5] * 3)
    obs, *_ = venv.step(np.full((3, 1), 1.0 + 1e-6))  # clipped, as in the single env
    assert np.isfinite(obs["observation"]).all()


def test_arm_accepted_actions(arm):
    """Slightly (or far) out-of-range actions are clipped, integer dtypes and lists work (one env, resets)."""
    results = []
    for a in ([1.0 + 1e-9, -0.2, 7.0, -1.0 - 1e-6], np.array([1.0, -0.2, 1.0, -1.0], dtype=np.float32)):
        arm.reset(seed=5, options={"n_blocks": 1})
        results.append(arm.step(a)[0]["observation"])
    np.testing.assert_array_equal(results[0], results[1])
    arm.reset(seed=5, options={"n_blocks": np.int64(2)})
    assert arm.step(np.zeros(4, dtype=np.int64))[-1]["n_blocks"] == 2


def test_arm_accepted_constructor_values():
    from spmt_rl.envs.lynx_arm import SPMTLynxArmEnv

    e = SPMTLynxArmEnv(servo_noise=np.False_, depth_noise=np.bool_(True), max_blocks=np.int64(3),
                       release_time=None, settle_time=0, tower_position=[0.15, -0.06],
                       start_position=np.array([[0.10, 0.08, 0.27]]))  # fmt: skip
    try:
        assert e.servo_noise is False and e.depth_noise is not None and e.max_blocks == 3
        np.testing.assert_array_equal(e.start_position, [0.10, 0.08, 0.27])
    finally:
        e.close()


# ============================================================================= the shared array check
def test_real_array_returns_a_float64_copy_and_names_the_first_bad_element():
    from spmt_rl import _checks as check

    src = np.array([[1, 2], [3, 4]])
    out = check.real_array("x", src, "a 2x2 array", lambda s: s == (2, 2))
    assert out.dtype == np.float64 and out.tolist() == [[1.0, 2.0], [3.0, 4.0]]
    src[0, 0] = 9
    assert out[0, 0] == 1.0  # a copy, not a view of the caller's array
    with pytest.raises(ValueError, match=r"x\[1, 0\] is nan$"):
        check.real_array("x", [[0.0, 1.0], [NAN, INF]], "a 2x2 array")
    with pytest.raises(ValueError, match=r"; x is inf$"):
        check.real_array("x", INF, "a number")
    with pytest.raises(ValueError, match=r"^x must be a 2x2 array, got shape \(4,\)$"):
        check.real_array("x", np.zeros(4), "a 2x2 array", lambda s: s == (2, 2))
    with pytest.raises(TypeError, match="booleans are not numbers here"):
        check.real_array("x", [1.0, np.True_], "numbers")
    with pytest.raises(TypeError, match="dtype complex128"):
        check.real_array("x", np.zeros(2, dtype=complex), "numbers")
    with pytest.raises(ValueError, match="x must be numbers, got"):
        check.real_array("x", [[1.0], [1.0, 2.0]], "numbers")  # ragged
