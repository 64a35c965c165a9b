"""SPMTLynxArm-v0 mechanics: URDF geometry, servo model, command directions, release onto the tower."""

import numpy as np
import pybullet as p
import pytest
from helpers import ScriptedPlacer

import spmt_rl  # noqa: F401
from spmt_rl.envs import lynx_kinematics as kin
from spmt_rl.envs.lynx_arm import SPMTLynxArmEnv

B = kin.BLOCK_SIZE


@pytest.fixture
def ideal():
    """Ideal servos (no calibration error, backlash or jitter)."""
    e = SPMTLynxArmEnv(servo_noise=False)
    yield e
    e.close()


def test_urdf_matches_al5d_dimensions_and_kinematics(ideal):
    env = ideal
    env.reset(seed=0, options={"n_blocks": 1})
    c, arm = env.scene.client, env.scene.arm
    info = {
        p.getJointInfo(arm, j, physicsClientId=c)[1].decode(): p.getJointInfo(arm, j, physicsClientId=c)
        for j in range(p.getNumJoints(arm, physicsClientId=c))
    }
    assert set(kin.JOINT_NAMES) | {"wrist_rotate", "finger_left", "finger_right"} <= set(info)
    # with every joint at zero the arm points straight up: joint axes at the AL5D's link lengths
    env._teleport_arm(np.zeros(4))

    def height(joint):
        return p.getLinkState(arm, info[joint][0], computeForwardKinematics=True, physicsClientId=c)[4][2]

    assert height("shoulder") == pytest.approx(kin.BASE_HEIGHT)
    assert height("elbow") - height("shoulder") == pytest.approx(kin.UPPER_ARM)
    assert height("wrist") - height("elbow") == pytest.approx(kin.FOREARM)
    assert height("grip_site_joint") - height("wrist") == pytest.approx(kin.GRIP_DEPTH)
    finger = p.getLinkState(arm, info["finger_left"][0], physicsClientId=c)[4][2]
    assert finger + 0.040 - height("wrist") == pytest.approx(kin.GRIPPER_LENGTH)  # finger tips
    assert info["finger_left"][2] == p.JOINT_PRISMATIC
    for name in kin.JOINT_NAMES:
        assert 0.5 <= info[name][10] <= 2.5  # servo torque (N m)
        assert 4.0 <= info[name][11] <= 7.0  # hobby-servo speed (rad/s)
    # the servo range (centre -/+ 90 degrees) is the joint range
    lo = np.array([info[n][8] for n in kin.JOINT_NAMES])
    hi = np.array([info[n][9] for n in kin.JOINT_NAMES])
    np.testing.assert_allclose(lo, kin.pulse_to_angle(np.full(4, 500.0)), atol=1e-6)
    np.testing.assert_allclose(hi, kin.pulse_to_angle(np.full(4, 2500.0)), atol=1e-6)
    moving = sum(
        p.getDynamicsInfo(arm, j, physicsClientId=c)[0] for j in range(p.getNumJoints(arm, physicsClientId=c))
    )
    assert 0.3 < moving < 0.7  # links, servos and gripper of the AL5D (0.9 kg with its fixed base)
    assert p.getDynamicsInfo(env.scene.block, -1, physicsClientId=c)[0] < 0.01  # a foam block: grams
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = kin.JOINT_CENTRE + rng.uniform(-0.9, 0.9, 4)
        env._teleport_arm(q)
        np.testing.assert_allclose(env.block_position(), kin.forward_kinematics(q), atol=1e-6)


def test_inverse_kinematics_round_trip():
    for pos in ([0.15, -0.06, 0.0645], [0.15, -0.06, 0.2365], [0.10, 0.08, 0.27], [0.2, 0.1, 0.1]):
        q = kin.inverse_kinematics(pos)
        np.testing.assert_allclose(kin.forward_kinematics(q), pos, atol=1e-12)
        np.testing.assert_allclose(kin.action_to_angles(kin.angles_to_action(q)), q, atol=1e-12)
    assert kin.inverse_kinematics([0.5, 0.0, 0.2]) is None  # out of reach
    np.testing.assert_allclose(kin.forward_kinematics(kin.action_to_angles(np.zeros(4))), [0.187, 0, 0.135])


def test_servo_speed_and_torque_are_limited(ideal):
    env = ideal
    env.reset(seed=0, options={"n_blocks": 1})
    c = env.scene.client
    target = kin.action_to_angles(np.array([-1.0, 0.0, 0.0, 0.0]))  # a 90 degree base swing
    env.servos.hold(target, np.zeros(4))
    vmax = 0.0
    for _ in range(60):
        p.stepSimulation(physicsClientId=c)
        vmax = max(vmax, abs(p.getJointState(env.scene.arm, env.scene.ctrl_idx[0], physicsClientId=c)[1]))
    limit = p.getJointInfo(env.scene.arm, env.scene.ctrl_idx[0], physicsClientId=c)[11]
    assert 0.9 * limit < vmax <= limit * 1.02


def test_commands_move_the_block_as_the_kinematics_predict(ideal):
    """Base rotation moves the block sideways, the shoulder forward and down, etc. (tracked positions)."""
    env = ideal
    env.reset(seed=1, options={"n_blocks": 1})
    u0 = np.array([-0.2, 0.0, 0.0, 0.0])
    x0 = env.step(u0)[0]["observation"]
    du = 0.15
    for i, expect in enumerate(["+y (turn left)", "forward and down", "down and back", "back"]):
        u = u0.copy()
        u[i] += du
        x = env.step(u)[0]["observation"]
        q0, q = kin.action_to_angles(u0), kin.action_to_angles(u)
        predicted = kin.forward_kinematics(q) - kin.forward_kinematics(q0)
        moved = x - x0
        assert np.linalg.norm(moved - predicted) < 0.2 * np.linalg.norm(predicted) + 0.002, expect
        r0, r = np.hypot(*x0[:2]), np.hypot(*x[:2])
        if i == 0:
            angle = np.arctan2(x[1], x[0]) - np.arctan2(x0[1], x0[0])
            assert angle == pytest.approx(du * kin.ACTION_SCALE_US * kin.RAD_PER_US, rel=0.1)
        elif i == 1:
            assert r > r0 + 0.005 and x[2] < x0[2] - 0.02
        elif i == 2:
            assert r < r0 - 0.005 and x[2] < x0[2] - 0.02
        else:
            assert r < r0 - 0.005
        x0 = env.step(u0)[0]["observation"]  # back to the reference


def test_commands_are_absolute_configurations(ideal):
    """The same command ends at the same place whatever the previous configuration."""
    env = ideal
    u = np.array([-0.3, 0.1, 0.0, 0.2])
    env.reset(seed=2, options={"n_blocks": 1})
    a = env.step(u)[0]["observation"]
    env.step(np.array([0.4, -0.3, 0.4, -0.2]))
    b = env.step(u)[0]["observation"]
    assert np.linalg.norm(a - b) < 0.002


def test_servo_imprecision():
    """Calibration errors differ per episode; backlash makes the approach direction matter."""
    env = SPMTLynxArmEnv()
    try:
        u = np.array([-0.3, 0.1, 0.0, 0.2])
        ends = []
        for seed in range(3):
            env.reset(seed=seed, options={"n_blocks": 1})
            ends.append(env.step(u)[-1]["block_position"])
        spread = max(np.linalg.norm(ends[i] - ends[j]) for i in range(3) for j in range(i))
        assert 0.002 < spread < 0.05
        env.reset(seed=0, options={"n_blocks": 1})
        env.servos.JITTER_STD = 0.0  # isolate the backlash
        env.step(u - 0.2)
        from_below = env.step(u)[-1]["block_position"]
        env.step(u + 0.2)
        from_above = env.step(u)[-1]["block_position"]
        assert np.linalg.norm(from_below - from_above) > 0.0005
    finally:
        env.close()


def stack(env, k, seed):
    """Reset to a tower of ``k`` blocks and place the held block on it (:func:`place`)."""
    obs, info = env.reset(seed=seed, options={"n_blocks": k})
    return place(env, obs)


def place(env, obs):
    """Drive the held block onto the tower for one episode with :class:`~helpers.ScriptedPlacer`."""
    goal, placer = obs["desired_goal"], ScriptedPlacer()
    for _ in range(10):
        obs, _, _, _, info = env.step(placer.act(obs["observation"][None], goal[None])[0])
    return goal, info


@pytest.mark.parametrize("k", [2])
def test_release_drops_the_block_onto_the_tower(k):
    env = SPMTLynxArmEnv()
    try:
        goal, info = stack(env, k, seed=k)
        assert info["released"] and info["time"] == pytest.approx(5.0)
        assert info["true_distance"] < 0.01
        rest = info["rest_position"]
        assert np.linalg.norm(rest[:2] - env.tower_position) < B / 2
        assert rest[2] == pytest.approx((k + 0.5) * B, abs=0.004)
        assert info["stacked"]
        for i, block in enumerate(env.scene.tower):  # the tower still stands
            pos = p.getBasePositionAndOrientation(block, physicsClientId=env.scene.client)[0]
            assert pos[2] == pytest.approx((i + 0.5) * B, abs=0.003)
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("k", [1, 3, 4, 5])
def test_release_drops_the_block_onto_every_tower_height(k):
    test_release_drops_the_block_onto_the_tower(k)


def test_continue_tower_builds_one_tower_block_after_block():
    env = SPMTLynxArmEnv()
    try:
        with pytest.raises(ValueError, match="no episode yet"):
            env.reset(options={"continue_tower": True})
        obs, info = env.reset(seed=3, options={"n_blocks": 1})
        placed = []
        for k in (1, 2, 3):
            assert info["n_blocks"] == k and not info["released"]
            assert obs["desired_goal"][2] == pytest.approx((k + 0.5) * B)
            goal, info = place(env, obs)
            assert info["stacked"] and info["tower_intact"], k
            placed.append(info["rest_position"])
            if k < 3:
                obs, info = env.reset(options={"continue_tower": True})
                assert info["tower_intact"] and np.linalg.norm(obs["observation"] - env.start_position) < 2 * B
        assert len(env.scene.tower) == 3  # blocks 1-3; block 4 lies on top of them
        for ref, body in zip(env.scene.tower_ref[1:], env.scene.tower[1:], strict=True):
            pos = p.getBasePositionAndOrientation(body, physicsClientId=env.scene.client)[0]
            assert np.linalg.norm(np.subtract(pos, ref)) < 0.003  # where each placed block came to rest
        np.testing.assert_allclose(env.scene.tower_ref[1:], placed[:2])
        with pytest.raises(ValueError, match="grows the tower to n_blocks=4"):
            env.reset(options={"continue_tower": True, "n_blocks": 2})
        with pytest.raises(TypeError, match="continue_tower must be True or False"):
            env.reset(options={"continue_tower": 1})
        env.reset(seed=0, options={"n_blocks": 1})  # a block released away from the tower is not stacked
        for _ in range(10):
            info = env.step(np.zeros(4))[-1]
        assert info["released"] and not info["stacked"]
        with pytest.raises(ValueError, match="not stacked"):
            env.reset(options={"continue_tower": True})
    finally:
        env.close()


def test_release_time_is_configurable_and_block_falls_when_not_above_tower():
    env = SPMTLynxArmEnv(release_time=1.0)
    try:
        env.reset(seed=0, options={"n_blocks": 1})
        _, _, _, _, info = env.step(np.zeros(4))
        assert not info["released"]
        _, _, _, _, info = env.step(np.zeros(4))  # t = 1 s: released, away from the tower
        assert info["released"] and not info["stacked"]
        assert info["rest_position"][2] == pytest.approx(B / 2, abs=0.003)  # on the table
        obs, _, _, _, info = env.step(np.zeros(4))  # still tracked where it lies
        assert info["tracked"] and np.linalg.norm(obs["observation"] - info["rest_position"]) < 0.01
    finally:
        env.close()
    never = SPMTLynxArmEnv(release_time=None)
    try:
        never.reset(seed=0)
        for _ in range(11):
            info = never.step(np.zeros(4))[-1]
        assert not info["released"]
    finally:
        never.close()


@pytest.mark.slow
def test_an_affine_policy_on_state_and_target_error_reaches_every_goal():
    """``u = A_x x + A_e (tau - x) + b`` can solve the task: fit the feed-forward part to inverse
    kinematics over the target range and add proportional feedback through the action Jacobian."""
    env = SPMTLynxArmEnv()  # noisy servos and camera
    s = env.goal_spec
    taus = np.linspace(s.target_low, s.target_high, 21)
    U = np.array([kin.angles_to_action(kin.inverse_kinematics(t + [0, 0, 0.002])) for t in taus])
    C, a = np.split(np.linalg.lstsq(np.c_[taus, np.ones(len(taus))], U, rcond=None)[0], [3])
    u_mid = kin.angles_to_action(kin.inverse_kinematics(taus[10]))

    def fk(u):
        return kin.forward_kinematics(kin.action_to_angles(u))

    J = np.stack([(fk(u_mid + 1e-5 * e) - fk(u_mid)) / 1e-5 for e in np.eye(4)], axis=1)
    A_x, A_e, b = C.T, C.T + 0.5 * np.linalg.pinv(J), a[0]  # u = C tau + a + G (tau - x)
    finals = []
    try:
        for k in range(1, 6):
            obs, _ = env.reset(seed=10 * k, options={"n_blocks": k})
            tau = s.target_from_goal(obs["desired_goal"])
            for _ in range(10):
                x = obs["observation"]
                obs, _, _, _, info = env.step(A_x @ x + A_e @ (tau - x) + b)
            finals.append(info["true_distance"])
    finally:
        env.close()
    assert max(finals) < 0.02 and np.mean(finals) < 0.012
