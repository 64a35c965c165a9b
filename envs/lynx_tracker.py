"""Colour-and-depth tracking of one coloured foam block in a registered RGB-D image (OpenCV).

Pipeline of :meth:`BlockTracker.locate`:

1. **Segmentation.** The RGB image goes to HSV; pixels within ``hue_tolerance`` of the block's hue
   (OpenCV's 0-180 hue scale, wrapping around red) with enough saturation and value form a mask.
2. **Clean-up.** A morphological opening (3 x 3) removes speckle and a closing (5 x 5) fills small
   holes; the largest connected component is kept together with the pieces within two block widths
   of it (a finger in front of the block splits its image). Fewer than ``min_pixels`` pixels means
   "not seen".
3. **Back-projection.** Mask pixels with a valid depth (the Kinect reports 0 where it has none) are
   back-projected through the camera intrinsics and extrinsics into the table frame.
4. **Robust centroid.** The per-coordinate median of these surface points (robust to depth outliers
   and to stray pixels of other objects).
5. **Surface correction.** The camera sees the block's surface, not its centre: the median surface
   point is pushed along the viewing ray (from the camera centre through it) by ``surface_offset``.
   For a face seen head-on the centre lies ``b / 2`` behind the surface; when two or three faces are
   visible the pixel-weighted surface centroid is closer to the centre (``b / (2 sqrt 3)`` for a view
   along a cube diagonal). The default, ``0.42 b``, is the average measured over the arm's workspace
   as the fixed camera sees it. This coarse estimate is good to about 1 cm: the fingers and the palm
   hide parts of the block, which shifts the visible surface's median sideways.
6. **Cube fit** (``fit_cube=True``, :meth:`BlockTracker.refine`). The block in the gripper lies in
   the arm's vertical plane, so its face normals are known up to the gripper's pitch. For pitches on
   a grid, each surface point is assigned to the face it lies on, the centre is put ``b / 2`` behind
   the median of each face's points, and the pitch whose cube fits the points best wins. This
   removes the occlusion bias: the error is about a millimetre with the Kinect noise model.
7. **Sanity.** Estimates outside ``workspace`` (a box in the table frame) are rejected.

The tracker is stateless; keeping the last estimate when the block is not seen is the caller's
business (the environment does it and says so in ``info["tracked"]``).
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np

__all__ = ["BlockTracker", "TrackResult"]


@dataclass(frozen=True)
class TrackResult:
    """Outcome of one tracking attempt.

    Attributes:
        position: ``(3,)`` estimated block centre in the table frame, or ``None`` when not found.
        n_pixels: size of the colour segment that was used (0 when none).
        n_depth: how many of those pixels had a valid depth.
    """

    position: np.ndarray | None
    n_pixels: int
    n_depth: int

    @property
    def found(self) -> bool:
        return self.position is not None


class BlockTracker:
    """Locate a block of known colour and size in a registered RGB-D image.

    Args:
        camera: the :class:`~spmt_rl.envs.lynx_camera.KinectCamera` the images come from.
        block_size: edge length ``b`` of the cube (m).
        surface_offset: distance (m) the median surface point is pushed along the viewing ray;
            default ``0.42 * block_size`` (see the module docstring).
        hue_tolerance: half-width of the hue window (OpenCV units, 0-180 scale).
        min_saturation, min_value: lower bounds on S and V (0-255).
        min_pixels: fewest segment pixels (and valid depths) that count as "seen".
        workspace: ``(low, high)`` corners of the box in the table frame that estimates must lie in.
        fit_cube: refine the coarse estimate by fitting a cube to the surface points (step 6).
    """

    def __init__(
        self,
        camera,
        block_size: float = 0.043,
        surface_offset: float | None = None,
        hue_tolerance: int = 8,
        min_saturation: int = 90,
        min_value: int = 40,
        min_pixels: int = 20,
        workspace=((-0.5, -0.5, -0.05), (0.6, 0.5, 0.6)),
        fit_cube: bool = True,
    ):
        self.camera = camera
        self.block_size = float(block_size)
        self.surface_offset = 0.42 * self.block_size if surface_offset is None else float(surface_offset)
        self.hue_tolerance = int(hue_tolerance)
        self.min_saturation, self.min_value = int(min_saturation), int(min_value)
        self.min_pixels = int(min_pixels)
        self.fit_cube = bool(fit_cube)
        self.workspace = (
            np.asarray(workspace[0], dtype=np.float64),
            np.asarray(workspace[1], dtype=np.float64),
        )

    @staticmethod
    def hue_of(rgb) -> int:
        """OpenCV hue (0-180) of an RGB colour given as floats in ``[0, 1]``."""
        h, _, _ = colorsys.rgb_to_hsv(*(float(c) for c in rgb[:3]))
        return int(round(h * 180.0)) % 180

    def segment(self, rgb: np.ndarray, colour) -> np.ndarray:
        """Cleaned-up ``uint8`` mask (0/1) of the largest segment of ``colour`` in an RGB image."""
        import cv2

        hsv = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2HSV)
        h0, tol = self.hue_of(colour), self.hue_tolerance
        lo_sv, hi_sv = (self.min_saturation, self.min_value), (255, 255)
        lo, hi = h0 - tol, h0 + tol
        if lo < 0 or hi > 179:  # the hue window wraps around red
            m1 = cv2.inRange(hsv, (lo % 180, *lo_sv), (179, *hi_sv))
            m2 = cv2.inRange(hsv, (0, *lo_sv), (hi % 180, *hi_sv))
            mask = cv2.bitwise_or(m1, m2)
        else:
            mask = cv2.inRange(hsv, (lo, *lo_sv), (hi, *hi_sv))
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
        n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n <= 1:
            return np.zeros(mask.shape, dtype=np.uint8)
        # the largest segment and the pieces near it (a finger across the block splits its image)
        areas = stats[1:, cv2.CC_STAT_AREA].astype(np.float64)
        biggest = int(np.argmax(areas))
        reach = 2.0 * np.sqrt(areas[biggest])  # about two block widths in pixels
        near = np.hypot(*(centroids[1:] - centroids[1 + biggest]).T) < reach
        keep = np.flatnonzero(near & (areas >= max(0.05 * areas[biggest], self.min_pixels / 4))) + 1
        return np.isin(labels, keep).astype(np.uint8)

    def locate(self, rgb: np.ndarray, depth: np.ndarray, colour) -> TrackResult:
        """Estimate the centre of the block of ``colour`` (RGB in ``[0, 1]``) from an RGB-D image.

        ``depth`` is metric planar depth with 0 for invalid pixels.
        """
        mask = self.segment(rgb, colour)
        rows, cols = np.nonzero(mask)
        n_pixels = int(rows.size)
        if n_pixels < self.min_pixels:
            return TrackResult(None, n_pixels, 0)
        z = depth[rows, cols]
        ok = z > 0
        n_depth = int(np.count_nonzero(ok))
        if n_depth < self.min_pixels:
            return TrackResult(None, n_pixels, n_depth)
        points = self.camera.backproject_pixels(rows[ok], cols[ok], z[ok])
        # coarse: the median surface point, pushed along the viewing ray by surface_offset
        surface = np.median(points, axis=0)
        ray = surface - self.camera.eye
        centre = surface + self.surface_offset * ray / np.linalg.norm(ray)
        if self.fit_cube:
            centre = self.refine(points, centre)
        if np.any(centre < self.workspace[0]) or np.any(centre > self.workspace[1]):
            return TrackResult(None, n_pixels, n_depth)
        return TrackResult(centre, n_pixels, n_depth)

    def refine(self, points: np.ndarray, centre: np.ndarray) -> np.ndarray:
        """Fit a cube of edge ``b`` to visible surface points, starting from the estimate ``centre``.

        The block in the gripper lies in the arm's vertical plane, so its faces are ``R e_k`` with
        ``R = Rz(yaw) Ry(pitch)``, ``yaw = atan2(y, x)`` of the centre and an unknown pitch (the gripper's
        tilt). For each pitch on a grid (period 90 degrees: a cube's symmetry), the centre is found by
        assigning each point to the face axis where it lies farthest out and setting the centre
        ``b / 2`` behind the median of each axis's points (the median of all points along an axis
        without a visible face); the pitch with the smallest median point-to-surface distance wins.
        """
        half = 0.5 * self.block_size
        best_err, best_c, best_pitch = np.inf, centre, 0.0
        for grid in (self._coarse_pitch, None):
            pitches = grid if grid is not None else best_pitch + self._fine_pitch
            for pitch in pitches:
                c = centre.copy()
                R = _rotation(float(np.arctan2(c[1], c[0])), float(pitch))
                for _ in range(3):
                    local = (points - c) @ R
                    axis = np.argmax(np.abs(local), axis=1)
                    shift = np.empty(3)
                    for a in range(3):
                        on_face = local[axis == a, a]
                        if on_face.size >= self.min_pixels:
                            shift[a] = np.median(on_face - np.sign(on_face) * half)
                        else:
                            shift[a] = np.median(local[:, a])
                    c = c + R @ shift
                local = (points - c) @ R
                err = float(np.median(np.abs(np.max(np.abs(local), axis=1) - half)))
                if err < best_err:
                    best_err, best_c, best_pitch = err, c, float(pitch)
        return best_c

    _coarse_pitch = np.radians(np.arange(-45.0, 45.0, 5.0))
    _fine_pitch = np.radians(np.arange(-2.0, 2.5, 1.0))


def _rotation(yaw: float, pitch: float) -> np.ndarray:
    """``Rz(yaw) @ Ry(pitch)``."""
    cz, sz, cy, sy = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    Rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    return Rz @ Ry
