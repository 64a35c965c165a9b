"""SPMTLynxArm-v0 perception: Kinect camera model, depth noise model and the block tracker."""

import numpy as np
import pybullet as p
import pytest
from scipy.spatial.transform import Rotation

import spmt_rl  # noqa: F401
from spmt_rl.envs import lynx_kinematics as kin
from spmt_rl.envs.lynx_arm import BLOCK_COLOURS, SPMTLynxArmEnv
from spmt_rl.envs.lynx_camera import KinectCamera, KinectDepthNoise
from spmt_rl.envs.lynx_tracker import BlockTracker

B = kin.BLOCK_SIZE


def held_block_poses(n, seed):
    """Configurations that put the held block at random places of the workspace, gripper tilted."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        pos = np.array([rng.uniform(0.06, 0.24), rng.uniform(-0.15, 0.18), rng.uniform(0.07, 0.30)])
        q = kin.inverse_kinematics(pos, np.pi + rng.uniform(-0.4, 0.4))
        if q is not None:
            out.append(q)
    return out


def tracking_errors(env, n, seed, require_tracked=False):
    """Tracker errors against ground truth over ``n`` random held-block poses, then close the env."""
    try:
        env.reset(seed=2, options={"n_blocks": 2})
        errors = []
        for q in held_block_poses(n, seed=seed):
            env._teleport_arm(q)
            env._track()
            if require_tracked:
                assert env._tracked
            errors.append(np.linalg.norm(env._estimate - env.block_position()))
    finally:
        env.close()
    return errors


def test_camera_intrinsics_and_projection_round_trip():
    cam = KinectCamera()
    assert (cam.width, cam.height) == (640, 480)
    assert cam.fx == pytest.approx(240 / np.tan(np.radians(21.5)))
    assert cam.fov_h_deg == pytest.approx(55.4, abs=0.1)  # Kinect v1: about 57 x 43 degrees
    np.testing.assert_allclose(cam.R_cam_world @ cam.R_cam_world.T, np.eye(3), atol=1e-12)
    # the same extrinsics as PyBullet's (float32) view matrix: OpenGL eye axes are (x, -y, -z)
    V = np.asarray(cam.view_matrix).reshape(4, 4, order="F")
    np.testing.assert_allclose(np.diag([1, -1, -1]) @ V[:3, :3], cam.R_cam_world, atol=1e-6)
    np.testing.assert_allclose(np.diag([1, -1, -1]) @ V[:3, 3], cam.t_cam_world, atol=1e-6)
    # the optical axis points at the look-at target, which projects onto the principal point
    uvz = cam.project(cam.target)
    np.testing.assert_allclose(uvz[:2], [320, 240], atol=1e-9)
    assert uvz[2] == pytest.approx(np.linalg.norm(cam.target - cam.eye))
    pts = np.random.default_rng(0).uniform([0, -0.2, 0], [0.3, 0.2, 0.3], (50, 3))
    uvz = cam.project(pts)
    np.testing.assert_allclose(cam.backproject(uvz[:, 0], uvz[:, 1], uvz[:, 2]), pts, atol=1e-12)
    # image up is world up: a higher point appears on a smaller row
    assert cam.project([0.15, 0, 0.3])[1] < cam.project([0.15, 0, 0.1])[1]


@pytest.mark.parametrize("renderer", ["tiny", "egl"])
def test_rendered_depth_and_pixels_match_the_camera_model(renderer):
    """A plate facing the camera: its pixels back-project onto the plate, at the right metric depth."""
    client = p.connect(p.DIRECT)
    try:
        mode = p.ER_TINY_RENDERER
        if renderer == "egl":
            import importlib.util

            spec = importlib.util.find_spec("eglRenderer")
            if spec is None or p.loadPlugin(spec.origin, "_eglRendererPlugin", physicsClientId=client) < 0:
                pytest.skip("EGL renderer plugin not available")
            mode = p.ER_BULLET_HARDWARE_OPENGL
        cam = KinectCamera()
        cam.pixel_offset = KinectCamera.PIXEL_OFFSET[renderer]
        R = cam.R_world_cam  # plate axes = camera axes: its face is normal to the optical axis
        w, d = 0.015, 0.0005
        quat = Rotation.from_matrix(R).as_quat()
        for centre in ([0.15, -0.02, 0.14], [0.05, 0.15, 0.3], [0.25, -0.15, 0.08]):
            p.resetSimulation(physicsClientId=client)
            vis = p.createVisualShape(
                p.GEOM_BOX, halfExtents=[w, w, d], rgbaColor=[1, 0, 0, 1], physicsClientId=client
            )
            body = p.createMultiBody(
                0, -1, vis, basePosition=centre, baseOrientation=quat, physicsClientId=client
            )
            _, _, _, buf, seg = p.getCameraImage(
                640, 480, cam.view_matrix, cam.projection_matrix, renderer=mode, physicsClientId=client
            )
            seg = np.asarray(seg).reshape(480, 640)
            depth = cam.buffer_to_depth(np.asarray(buf).reshape(480, 640))
            rows, cols = np.nonzero(seg == body)
            pts = cam.backproject_pixels(rows, cols, depth[rows, cols])
            front = np.asarray(centre) - d * R[:, 2]  # the face toward the camera
            np.testing.assert_allclose(np.median(depth[rows, cols]), cam.project(front)[2], atol=2e-4)
            np.testing.assert_allclose(pts.mean(0), front, atol=5e-4)  # sub-millimetre
    finally:
        p.disconnect(physicsClientId=client)


def test_depth_noise_model_statistics():
    noise = KinectDepthNoise(dropout=0.01)
    rng = np.random.default_rng(0)
    z0 = 0.8
    out = noise(np.full((300, 300), z0), rng)
    valid = out[out > 0]
    assert abs(1 - valid.size / out.size - 0.01) < 0.003  # dropout fraction
    # disparity-quantised: every value is c / integer
    disparity = noise.c / valid
    np.testing.assert_allclose(disparity, np.round(disparity), atol=1e-6)
    assert noise.step(z0) == pytest.approx(2.85e-3 * z0**2)
    assert noise.step(2.0) == pytest.approx(0.0114)  # "about 1 cm at 2 m" (paper)
    assert abs(valid.mean() - z0) < 2e-4
    expected = np.sqrt(noise.std(z0) ** 2 + noise.step(z0) ** 2 / 12)
    assert valid.std() == pytest.approx(expected, rel=0.15)
    # out of range and depth edges are invalid
    img = np.full((20, 20), 0.9)
    img[:, 10:] = 1.2
    img[0, 0], img[19, 0] = 0.3, 5.0
    out = KinectDepthNoise(dropout=0.0)(img, rng)
    assert out[0, 0] == 0 and out[19, 0] == 0
    assert np.all(out[:, 9:11] == 0) and np.all(out[1:-1, 3:8] > 0) and np.all(out[1:-1, 12:18] > 0)


def test_back_projecting_the_held_block_recovers_its_centre():
    """Noise off: within a few millimetres (spec: 1 cm); noise on: within the noise model's error."""
    env = SPMTLynxArmEnv(depth_noise=False, servo_noise=False)
    noisy = KinectDepthNoise()
    try:
        env.reset(seed=0, options={"n_blocks": 1})
        for q in held_block_poses(4, seed=1):
            env._teleport_arm(q)
            truth = env.block_position()
            np.testing.assert_allclose(truth, kin.forward_kinematics(q), atol=1e-6)
            rgb, depth = env.camera.capture(env.scene.client, env.scene.renderer_id)
            clean = env.tracker.locate(rgb, depth, BLOCK_COLOURS[1])
            assert clean.found
            err_clean = np.linalg.norm(clean.position - truth)
            assert err_clean < 0.003
            z = env.camera.project(truth)[2]
            pixel_sigma = np.sqrt(noisy.std(z) ** 2 + noisy.step(z) ** 2 / 12)
            for seed in range(3):
                res = env.tracker.locate(rgb, noisy(depth, np.random.default_rng(seed)), BLOCK_COLOURS[1])
                assert np.linalg.norm(res.position - truth) < err_clean + 3 * pixel_sigma
    finally:
        env.close()


def test_tracker_error_over_random_arm_poses():
    errors = tracking_errors(SPMTLynxArmEnv(), 12, seed=3, require_tracked=True)  # Kinect noise on
    assert np.median(errors) < 0.015  # the requirement
    assert np.median(errors) < 0.003 and max(errors) < 0.01  # what the cube fit achieves


def test_surface_offset_only_estimate_is_within_spec():
    """The coarse estimate alone (median surface point pushed along the ray) is good to ~1 cm."""
    env = SPMTLynxArmEnv(depth_noise=False)
    env.tracker.fit_cube = False
    errors = tracking_errors(env, 8, seed=4)
    assert np.median(errors) < 0.015


def test_lost_block_keeps_last_estimate_and_says_so():
    env = SPMTLynxArmEnv()
    try:
        obs0, info0 = env.reset(seed=4, options={"n_blocks": 1})
        assert info0["tracked"]
        # paint the block grey, like the arm: the tracker cannot find it any more
        p.changeVisualShape(env.scene.block, -1, rgbaColor=[0.4, 0.4, 0.4, 1], physicsClientId=env.scene.client)
        obs, _, _, _, info = env.step(np.array([0.2, 0.0, 0.0, 0.1]))
        assert info["tracked"] is False and info["tracked_pixels"] == 0
        np.testing.assert_array_equal(obs["observation"], obs0["observation"])  # the last estimate
        assert np.linalg.norm(info["block_position"] - obs0["observation"]) > 0.02  # it did move
    finally:
        env.close()


def test_segmentation_distinguishes_every_block_colour():
    cam = KinectCamera()
    tracker = BlockTracker(cam)
    hues = [tracker.hue_of(c) for c in BLOCK_COLOURS]
    gaps = [min(abs(a - b), 180 - abs(a - b)) for i, a in enumerate(hues) for b in hues[i + 1 :]]
    assert min(gaps) > 2 * tracker.hue_tolerance
    # a synthetic image: one square per colour; each mask finds exactly its own square
    img = np.full((60, 60 * len(BLOCK_COLOURS), 3), 150, np.uint8)
    for i, c in enumerate(BLOCK_COLOURS):
        img[10:50, 60 * i + 10 : 60 * i + 50] = (0.8 * 255 * np.array(c[:3])).astype(np.uint8)  # shaded
    for i, c in enumerate(BLOCK_COLOURS):
        rows, cols = np.nonzero(tracker.segment(img, c))
        assert rows.size == 40 * 40 and cols.min() == 60 * i + 10 and cols.max() == 60 * i + 49


@pytest.mark.slow
def test_egl_renderer_tracks_like_tiny():
    try:
        env = SPMTLynxArmEnv(renderer="egl")
    except RuntimeError:
        pytest.skip("EGL renderer plugin not available")
    errors = tracking_errors(env, 6, seed=3)
    assert np.median(errors) < 0.003
