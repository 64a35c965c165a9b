"""The arm's PyBullet world and grip without the env: building, teleporting, tower check, grasp, release."""

import os

import numpy as np
import pybullet as p
import pytest

from spmt_rl.envs import lynx_kinematics as kin
from spmt_rl.envs.lynx_grip import FINGER_CLOSED, FINGER_OPEN, Grip
from spmt_rl.envs.lynx_scene import SIM_DT, LynxScene, quiet_c_output
from spmt_rl.envs.lynx_servos import ServoModel

B = kin.BLOCK_SIZE
TOWER = np.array([0.15, -0.06])
Q_START = kin.holding_configuration(np.array([0.10, 0.08, 0.27]))


@pytest.fixture
def world():
    """A scene with a 3-block tower and block 4 held, built the way the env builds it."""
    scene = LynxScene()
    servos, grip = ServoModel(scene, noise=False), Grip(scene)
    scene.load_arm(Q_START, FINGER_CLOSED)
    servos.teleport(Q_START)
    grip.close()
    servos.centre_wrist_rotate()
    grip.attach(scene.add_blocks(3, TOWER))
    scene.finish()
    yield scene, servos, grip
    scene.close()


def test_world_layout(world):
    scene, _, grip = world
    assert scene.built and scene.renderer == "tiny" and len(scene.tower) == 3
    assert grip.block == scene.block and not grip.released
    for i, body in enumerate(scene.tower):
        pos, _ = p.getBasePositionAndOrientation(body, physicsClientId=scene.client)
        np.testing.assert_allclose(pos, [*TOWER, (i + 0.5) * B], atol=1e-3)
    for name in ("finger_left", "finger_right"):
        opening = p.getJointState(scene.arm, scene.joints[name].index, physicsClientId=scene.client)[0]
        assert opening == pytest.approx(FINGER_CLOSED)
    np.testing.assert_allclose(scene.q_low, kin.JOINT_CENTRE - np.pi / 2, atol=1e-6)
    np.testing.assert_allclose(scene.q_high, kin.JOINT_CENTRE + np.pi / 2, atol=1e-6)
    truth = scene.block_position()
    assert truth.shape == (3,) and truth.dtype == np.float64
    np.testing.assert_allclose(truth, kin.forward_kinematics(Q_START), atol=1e-6)


def test_set_arm_and_follow_move_the_held_block(world):
    scene, _, grip = world
    q = kin.inverse_kinematics([0.2, 0.05, 0.12])
    scene.set_arm(q)
    np.testing.assert_allclose(scene.grip_site_pose()[0], kin.forward_kinematics(q), atol=1e-6)
    assert np.linalg.norm(scene.block_position() - kin.forward_kinematics(q)) > 0.05  # not yet moved
    grip.follow()
    np.testing.assert_allclose(scene.block_position(), kin.forward_kinematics(q), atol=1e-6)


def test_tower_stands_until_a_block_is_knocked_off(world):
    scene, servos, _ = world
    servos.simulate(0.25)
    assert scene.tower_stands() is True
    c = scene.client
    pos, orn = p.getBasePositionAndOrientation(scene.tower[1], physicsClientId=c)
    p.resetBasePositionAndOrientation(scene.tower[1], np.add(pos, [B / 3, 0, 0]), orn, physicsClientId=c)
    assert scene.tower_stands() is False


def test_release_drops_the_block_and_opens_the_fingers(world):
    scene, servos, grip = world
    grip.release()
    assert grip.released and grip.constraint is None
    grip.follow()  # a no-op once released
    servos.simulate(1.0)
    assert scene.block_position()[2] == pytest.approx(B / 2, abs=0.003)  # fell onto the table
    for name in ("finger_left", "finger_right"):
        opening = p.getJointState(scene.arm, scene.joints[name].index, physicsClientId=scene.client)[0]
        assert opening == pytest.approx(FINGER_OPEN, abs=2e-3)


def test_overview_render_and_close_are_idempotent():
    scene = LynxScene()
    scene.load_arm(Q_START, FINGER_CLOSED)
    scene.add_blocks(1, TOWER)
    scene.finish()
    frame = scene.render_overview()
    assert frame.shape == (480, 640, 3) and frame.dtype == np.uint8 and frame.std() > 10
    client = scene.client
    scene.close()
    scene.close()
    assert scene.client is None and not scene.built and not p.isConnected(physicsClientId=client)
    assert SIM_DT == pytest.approx(1 / 240)


def test_quiet_c_output_silences_file_descriptor_writes(capfd):
    with quiet_c_output((1, 2)):
        os.write(1, b"hidden out\n")
        os.write(2, b"hidden err\n")
    os.write(1, b"shown\n")
    out, err = capfd.readouterr()
    assert out == "shown\n" and "hidden" not in err
