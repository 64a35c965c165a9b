"""What the arm env sees: a Kinect-like RGB-D frame of the scene and the tracked block in it.

:class:`BlockVision` joins a :class:`~spmt_rl.envs.lynx_scene.LynxScene` to the camera model of
:mod:`spmt_rl.envs.lynx_camera` and the tracker of :mod:`spmt_rl.envs.lynx_tracker`.

Camera noise and tracking
-------------------------
Depth is disparity-quantised with noise ``1.4e-3 z^2`` m (step ``2.85e-3 z^2`` m), invalid pixels at
depth edges and 0.5 % dropout (:class:`~spmt_rl.envs.lynx_camera.KinectDepthNoise`). The tracker segments
the held block's colour in HSV, cleans the mask, back-projects its pixels' depths, takes their median and
pushes it along the viewing ray by ``0.42 b`` (the camera sees the surface, not the centre), then refines
that by fitting a cube of edge ``b`` to the surface points (each visible face lies ``b / 2`` from the
centre). Its error is about 1 mm here (the real Kinect has correlated depth errors and RGB-depth
misregistration that are not modelled).
"""

from __future__ import annotations

import numpy as np

from spmt_rl.envs import lynx_kinematics as kin
from spmt_rl.envs.lynx_camera import KinectCamera, KinectDepthNoise
from spmt_rl.envs.lynx_scene import LynxScene
from spmt_rl.envs.lynx_tracker import BlockTracker, TrackResult

__all__ = ["BlockVision"]


class BlockVision:
    """A fixed Kinect-like camera over the workspace and a block tracker on its frames.

    Args:
        workspace: ``(low, high)`` `(3,)` corners (m, table frame) that estimates must lie in.
        depth_noise: apply :class:`~spmt_rl.envs.lynx_camera.KinectDepthNoise` (False: exact depth).

    Attributes:
        camera, depth_noise (``None`` without noise), tracker.
        last_rgb, last_depth: the latest frame, ``(480, 640, 3)`` ``uint8`` and ``(480, 640)`` ``float64``
            metres with 0 for "no depth" (``None`` before the first :meth:`observe`).
    """

    def __init__(self, workspace, depth_noise: bool = True):
        self.camera = KinectCamera()
        self.depth_noise = KinectDepthNoise() if depth_noise else None
        self.tracker = BlockTracker(self.camera, block_size=kin.BLOCK_SIZE, workspace=workspace)
        self.last_rgb: np.ndarray | None = None
        self.last_depth: np.ndarray | None = None

    def use_renderer(self, renderer: str) -> None:
        """Match the camera's pixel convention to the PyBullet renderer (``"tiny"`` or ``"egl"``)."""
        self.camera.pixel_offset = KinectCamera.PIXEL_OFFSET[renderer]

    def capture(self, scene: LynxScene, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Render ``(rgb (H, W, 3) uint8, depth (H, W) float64 m)`` of ``scene``; depth noise drawn from ``rng``."""
        with scene.quiet():
            rgb, depth = self.camera.capture(scene.client, scene.renderer_id)
        if self.depth_noise is not None:
            depth = self.depth_noise(depth, rng)
        return rgb, depth

    def observe(self, scene: LynxScene, colour, rng: np.random.Generator) -> TrackResult:
        """Capture a frame (kept as :attr:`last_rgb`, :attr:`last_depth`) and locate the block of ``colour``."""
        rgb, depth = self.capture(scene, rng)
        self.last_rgb, self.last_depth = rgb, depth
        return self.tracker.locate(rgb, depth, colour)
