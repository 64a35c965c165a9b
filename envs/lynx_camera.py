"""A Kinect-v1-like RGB-D camera for PyBullet: pinhole model, metric depth and a depth-noise model.

Camera model
------------
A 640 x 480 pinhole camera with square pixels and a 43 degree *vertical* field of view (the Kinect
v1's 57 x 43 degrees; with square pixels and a 4:3 image the horizontal field of view comes out at
55.4 degrees). ``fx = fy = (H / 2) / tan(fov_v / 2)`` (609 px), principal point at the image centre.
Colour and depth are rendered from the same pose, i.e. perfectly registered (the Kinect's own
registration of its two cameras is assumed done). Pixel ``(u, v)`` (column, row; row 0 at the top)
covers ``[u, u + 1) x [v, v + 1)`` in OpenGL's convention and its centre ``(u + 0.5, v + 0.5)`` is
back-projected (:attr:`KinectCamera.pixel_offset`; PyBullet's TinyRenderer is shifted by half a
pixel in each direction, which is measured and accounted for).

The *camera frame* follows OpenCV: ``x`` right, ``y`` down, ``z`` along the optical axis. Depth is
*planar* (the ``z`` coordinate in that frame), recovered from PyBullet's OpenGL depth buffer ``d``
as ``far * near / (far - (far - near) * d)``.

Depth noise (:class:`KinectDepthNoise`)
---------------------------------------
The Kinect v1 measures disparity, quantised in sub-pixel steps, and converts it to depth
``z = c / D``. Here ``c = 1 / 2.85e-3`` m, so one disparity step is ``2.85e-3 z^2`` m (about 1 cm at
2 m, the resolution the paper quotes, 1.8 mm at 0.8 m). Gaussian noise is added in disparity units
before rounding, with a standard deviation chosen so that the depth noise is ``1.4e-3 z^2`` m (the
quadratic growth of the Kinect's random depth error that Khoshelham & Elberink, 2012, measured).
Pixels outside the sensor's range (0.5-4.5 m), pixels at depth discontinuities (where the
projector's pattern is lost) and a random fraction ``dropout`` of the remaining pixels read 0
("no depth"), as the Kinect reports them.
"""

from __future__ import annotations

import numpy as np

__all__ = ["KinectCamera", "KinectDepthNoise"]


class KinectCamera:
    """A fixed pinhole RGB-D camera looking from ``eye`` at ``target`` (table frame, metres).

    Args:
        eye: camera centre.
        target: a point on the optical axis.
        up: a vector that appears pointing up in the image.
        width, height: image size in pixels.
        fov_v_deg: vertical field of view (degrees), as ``computeProjectionMatrixFOV`` takes it.
        near, far: clipping planes of the renderer (m).
    """

    #: centre of pixel (0, 0) in continuous image coordinates, per PyBullet renderer
    PIXEL_OFFSET = {"tiny": (0.0, 1.0), "egl": (0.5, 0.5)}

    def __init__(
        self,
        eye=(0.70, -0.26, 0.42),
        target=(0.14, 0.0, 0.17),
        up=(0.0, 0.0, 1.0),
        width: int = 640,
        height: int = 480,
        fov_v_deg: float = 43.0,
        near: float = 0.05,
        far: float = 5.0,
    ):
        import pybullet as p

        self.eye = np.asarray(eye, dtype=np.float64)
        self.target = np.asarray(target, dtype=np.float64)
        self.width, self.height = int(width), int(height)
        self.fov_v_deg = float(fov_v_deg)
        self.near, self.far = float(near), float(far)
        self.view_matrix = p.computeViewMatrix(list(self.eye), list(self.target), list(up))
        self.projection_matrix = p.computeProjectionMatrixFOV(
            self.fov_v_deg, self.width / self.height, self.near, self.far
        )
        # intrinsics (pixels)
        self.fy = 0.5 * self.height / np.tan(np.radians(self.fov_v_deg) / 2)
        self.fx = self.fy
        self.cx, self.cy = 0.5 * self.width, 0.5 * self.height
        #: image coordinates of the centre of pixel (0, 0): (0.5, 0.5) for OpenGL (EGL); PyBullet's
        #: TinyRenderer rasterises half a pixel left of and half a pixel below that (measured)
        self.pixel_offset = self.PIXEL_OFFSET["tiny"]
        # extrinsics in float64 (PyBullet's view matrix is float32): the look-at frame, OpenCV axes
        forward = self.target - self.eye
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, np.asarray(up, dtype=np.float64))
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        self.R_world_cam = np.stack([right, down, forward], axis=1)  # camera -> world rotation
        self.R_cam_world = self.R_world_cam.T  # world -> camera rotation
        self.t_cam_world = -self.R_cam_world @ self.eye

    @property
    def fov_h_deg(self) -> float:
        """Horizontal field of view (degrees) implied by square pixels."""
        return float(np.degrees(2 * np.arctan(0.5 * self.width / self.fx)))

    @property
    def K(self) -> np.ndarray:
        """The 3 x 3 intrinsic matrix (pixel-centre convention: the centre of pixel 0 is at 0.5)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    # ------------------------------------------------------------------ rendering
    def buffer_to_depth(self, buffer: np.ndarray) -> np.ndarray:
        """Planar metric depth (m) from PyBullet's non-linear depth buffer in ``[0, 1]``."""
        d = np.asarray(buffer, dtype=np.float64)
        return self.far * self.near / (self.far - (self.far - self.near) * d)

    def capture(self, client: int, renderer: int) -> tuple[np.ndarray, np.ndarray]:
        """Render ``(rgb (H, W, 3) uint8, depth (H, W) float64 metres, noise-free)`` from PyBullet."""
        import pybullet as p

        _, _, rgba, buf, _ = p.getCameraImage(
            self.width,
            self.height,
            self.view_matrix,
            self.projection_matrix,
            renderer=renderer,
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=client,
        )
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(self.height, self.width, 4)
        depth = self.buffer_to_depth(np.asarray(buf, dtype=np.float64).reshape(self.height, self.width))
        return np.ascontiguousarray(rgba[..., :3]), depth

    # ------------------------------------------------------------------ geometry
    def project(self, points: np.ndarray) -> np.ndarray:
        """Table-frame points ``(..., 3)`` -> ``(..., 3)`` of pixel coordinates ``(u, v)`` and depth ``z``."""
        pc = np.asarray(points, dtype=np.float64) @ self.R_cam_world.T + self.t_cam_world
        z = pc[..., 2]
        u = self.fx * pc[..., 0] / z + self.cx
        v = self.fy * pc[..., 1] / z + self.cy
        return np.stack([u, v, z], axis=-1)

    def backproject(self, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Continuous image coordinates ``(u, v)`` and planar depth ``z`` -> table-frame points."""
        z = np.asarray(z, dtype=np.float64)
        x = (np.asarray(u, dtype=np.float64) - self.cx) * z / self.fx
        y = (np.asarray(v, dtype=np.float64) - self.cy) * z / self.fy
        pc = np.stack([x, y, z], axis=-1)
        return (pc - self.t_cam_world) @ self.R_cam_world

    def backproject_pixels(self, rows: np.ndarray, cols: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Back-project the centres of pixels ``(rows, cols)`` with depths ``depth`` to the table frame."""
        du, dv = self.pixel_offset
        return self.backproject(np.asarray(cols) + du, np.asarray(rows) + dv, depth)


class KinectDepthNoise:
    """Kinect-v1 depth noise: disparity-quantised depth with noise ``sigma * z^2`` and invalid pixels.

    Args:
        sigma_coeff: depth noise standard deviation is ``sigma_coeff * z^2`` (m, z in m).
        step_coeff: one disparity step is ``step_coeff * z^2`` of depth.
        min_range, max_range: depths outside read 0 (invalid).
        edge_threshold: pixels whose depth differs from a 4-neighbour's by more than this (m) read 0
            (``None`` disables it).
        dropout: probability that any other pixel reads 0.
    """

    def __init__(
        self,
        sigma_coeff: float = 1.4e-3,
        step_coeff: float = 2.85e-3,
        min_range: float = 0.5,
        max_range: float = 4.5,
        edge_threshold: float | None = 0.02,
        dropout: float = 0.005,
    ):
        if not (sigma_coeff >= 0 and step_coeff > 0 and 0 <= dropout < 1):
            raise ValueError("KinectDepthNoise needs sigma_coeff >= 0, step_coeff > 0 and 0 <= dropout < 1")
        self.sigma_coeff = float(sigma_coeff)
        self.step_coeff = float(step_coeff)
        self.min_range, self.max_range = float(min_range), float(max_range)
        self.edge_threshold = edge_threshold
        self.dropout = float(dropout)
        self.c = 1.0 / self.step_coeff  # z = c / D with D in disparity steps
        self.sigma_disparity = self.sigma_coeff * self.c  # sigma_z = sigma_D * z^2 / c

    def std(self, z):
        """Depth noise standard deviation at depth ``z`` (before quantisation)."""
        return self.sigma_coeff * np.asarray(z, dtype=np.float64) ** 2

    def step(self, z):
        """Depth quantisation step at depth ``z``."""
        return self.step_coeff * np.asarray(z, dtype=np.float64) ** 2

    def __call__(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy copy of a metric depth image (0 marks invalid pixels)."""
        depth = np.asarray(depth, dtype=np.float64)
        valid = (depth >= self.min_range) & (depth <= self.max_range)
        if self.edge_threshold is not None:
            jump = np.zeros(depth.shape, dtype=bool)
            dy = np.abs(np.diff(depth, axis=0)) > self.edge_threshold
            dx = np.abs(np.diff(depth, axis=1)) > self.edge_threshold
            jump[1:] |= dy
            jump[:-1] |= dy
            jump[:, 1:] |= dx
            jump[:, :-1] |= dx
            valid &= ~jump
        if self.dropout > 0:
            valid &= rng.random(depth.shape) >= self.dropout
        disparity = self.c / np.where(valid, depth, 1.0)
        disparity = np.round(disparity + self.sigma_disparity * rng.standard_normal(depth.shape))
        return np.where(valid & (disparity > 0), self.c / np.maximum(disparity, 1.0), 0.0)
