"""The arm's servo model on its own: the action map, calibration draws, backlash and jitter."""

from types import SimpleNamespace

import numpy as np
import pytest

from spmt_rl.envs import lynx_kinematics as kin
from spmt_rl.envs.lynx_servos import ServoModel

# ServoModel.target only reads the joint limits of its scene
LIMITS = SimpleNamespace(q_low=kin.JOINT_CENTRE - np.pi / 2, q_high=kin.JOINT_CENTRE + np.pi / 2)


def test_ideal_servos_follow_the_nominal_action_map():
    servos = ServoModel(LIMITS, noise=False)
    rng = np.random.default_rng(0)
    servos.calibrate(rng)
    servos.gear = kin.JOINT_CENTRE.copy()
    for u in np.random.default_rng(1).uniform(-1, 1, (5, 4)):
        q = servos.target(u, rng)
        np.testing.assert_array_equal(q, kin.action_to_angles(u))
        np.testing.assert_array_equal(servos.gear, q)
        assert q is not servos.gear
    assert rng.bit_generator.state == np.random.default_rng(0).bit_generator.state  # no draws


def test_calibration_draws_offset_gain_backlash_in_order():
    servos = ServoModel(LIMITS)
    servos.calibrate(np.random.default_rng(3))
    ref = np.random.default_rng(3)
    np.testing.assert_array_equal(servos.offset, ServoModel.OFFSET_STD * ref.standard_normal(4))
    np.testing.assert_array_equal(servos.gain, 1.0 + ServoModel.GAIN_STD * ref.standard_normal(4))
    np.testing.assert_array_equal(servos.backlash, ref.uniform(*ServoModel.BACKLASH, size=4))
    assert np.all((servos.backlash >= ServoModel.BACKLASH[0]) & (servos.backlash <= ServoModel.BACKLASH[1]))


def nominal(servos, u):
    """The calibrated joint angles `(4,)` an action `(4,)` asks for, before jitter and backlash."""
    return kin.JOINT_CENTRE + (kin.action_to_angles(u) - kin.JOINT_CENTRE) * servos.gain + servos.offset


def test_backlash_dead_zone():
    servos = ServoModel(LIMITS)
    servos.calibrate(np.random.default_rng(0))
    servos.JITTER_STD = 0.0
    rng = np.random.default_rng(1)
    u, h = np.array([0.1, -0.2, 0.3, 0.0]), servos.backlash
    servos.gear = nominal(servos, u)
    inside = u + 0.3 * h / (kin.ACTION_SCALE_US * kin.RAD_PER_US)  # within the play: the output stays
    np.testing.assert_array_equal(servos.target(inside, rng), nominal(servos, u))
    np.testing.assert_allclose(servos.target(u + 0.02, rng), nominal(servos, u + 0.02) - h, atol=1e-12)  # lags
    np.testing.assert_allclose(servos.target(u - 0.02, rng), nominal(servos, u - 0.02) + h, atol=1e-12)


def test_jitter_is_drawn_per_command():
    servos = ServoModel(LIMITS)
    servos.calibrate(np.random.default_rng(0))
    servos.backlash = np.zeros(4)
    rng = np.random.default_rng(2)
    u = np.array([0.1, -0.2, 0.3, 0.0])
    errors = []
    for _ in range(300):
        servos.gear = nominal(servos, u)
        errors.append(servos.target(u, rng) - nominal(servos, u))
    assert np.std(errors) == pytest.approx(ServoModel.JITTER_STD, rel=0.1)
    assert np.abs(np.mean(errors)) < 0.1 * ServoModel.JITTER_STD
