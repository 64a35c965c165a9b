"""The PyBullet world of the arm env: the physics client, the table, the arm, the tower and the held block.

:class:`LynxScene` owns one PyBullet client (``DIRECT``, or the GUI for ``render_mode="human"``), with the
EGL renderer plugin loaded into it where asked and available. Each episode it rebuilds the world from
scratch, so that seeded resets are exact: :meth:`~LynxScene.load_arm` (fresh simulation, table, arm),
:meth:`~LynxScene.add_blocks` (tower and held block), :meth:`~LynxScene.finish`. It sets joint states
and reads poses; it applies no forces: the servo motors belong to :mod:`spmt_rl.envs.lynx_servos`, the
grip constraint to :mod:`spmt_rl.envs.lynx_grip`.

The world: a 1.6 m x 1.6 m table whose top is ``z = 0``; ``assets/lynx_al5d.urdf`` on a fixed base at
the origin; a tower of ``k`` foam cubes (edge ``b``, 4 g, friction 1.0, :data:`BLOCK_COLOURS`) at
``tower_position``, faces aligned with the arm's reach direction; block ``k + 1`` centred on the
``grip_site`` link. Units: metres, radians, seconds; positions in the table frame of
:mod:`spmt_rl.envs.lynx_kinematics`. PyBullet is imported when a scene is made, not with this module.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib.util
import os
import sys
from typing import NamedTuple

import numpy as np

from spmt_rl.envs import lynx_kinematics as kin

__all__ = ["BLOCK_COLOURS", "OVERVIEW_CAMERA", "SIM_DT", "JointInfo", "LynxScene", "quiet_c_output"]

B = kin.BLOCK_SIZE
SIM_DT = 1.0 / 240.0  #: physics time step (s)
#: RGBA colour of blocks 1..6 (index 0 is block 1, at the bottom of the tower)
BLOCK_COLOURS = (
    (0.00, 0.75, 0.85, 1.0),  # 1 cyan
    (0.15, 0.75, 0.15, 1.0),  # 2 green
    (0.15, 0.30, 0.95, 1.0),  # 3 blue
    (0.90, 0.10, 0.10, 1.0),  # 4 red
    (0.95, 0.85, 0.10, 1.0),  # 5 yellow
    (0.65, 0.15, 0.85, 1.0),  # 6 purple
)
BLOCK_MASS = 0.004  #: kg (polyurethane foam, ~50 kg/m^3)
BLOCK_FRICTION = 1.0
#: the GUI's and the ``rgb_array`` view: target (m), distance (m), yaw and pitch (degrees)
OVERVIEW_CAMERA = ((0.12, 0.0, 0.14), 0.75, 20.0, -15.0)
_ASSETS = os.path.join(os.path.dirname(__file__), "assets")


class JointInfo(NamedTuple):
    """A URDF joint as PyBullet reports it: index, limits (rad or m), max force (N m or N), max velocity."""

    index: int
    lower: float
    upper: float
    force: float
    max_velocity: float


class LynxScene:
    """One PyBullet client holding the arm's world.

    Args:
        renderer: ``"tiny"``, ``"egl"`` (``RuntimeError`` if its plugin does not load) or ``"auto"``
            (EGL if it loads, else tiny).
        gui: open the PyBullet GUI (needs a display; EGL is not used then) instead of a ``DIRECT`` client.
        view: the GUI's camera, ``(target, distance, yaw, pitch)`` as :data:`OVERVIEW_CAMERA`.

    Attributes:
        p: the ``pybullet`` module. client: the client id (``None`` once closed).
        renderer: ``"tiny"`` or ``"egl"``; renderer_id: the matching ``pybullet.ER_*`` constant.
        built: whether a world has been built (and the client not closed since).

    After :meth:`load_arm`: ``table``, ``arm`` (body ids), ``joints`` (URDF joint name ->
    :class:`JointInfo`), ``ctrl_idx`` (joint indices of :data:`~spmt_rl.envs.lynx_kinematics.JOINT_NAMES`),
    ``q_low``, ``q_high`` (``(4,)`` joint limits, rad), ``grip_link`` (link index of the grip site).
    After :meth:`add_blocks`: ``tower`` (body ids, bottom first) and ``block`` (the block that started
    in the gripper).
    """

    def __init__(self, renderer: str = "tiny", gui: bool = False, view=OVERVIEW_CAMERA):
        import pybullet as p

        self.p = p
        self.gui = bool(gui)
        self.client: int | None = self._connect(view)
        self.renderer_id = p.ER_TINY_RENDERER
        if renderer in ("egl", "auto") and self._load_egl():
            self.renderer_id = p.ER_BULLET_HARDWARE_OPENGL
        elif renderer == "egl":
            self.close()
            raise RuntimeError("renderer='egl': PyBullet's EGL renderer plugin could not be loaded")
        self.renderer = "egl" if self.renderer_id == p.ER_BULLET_HARDWARE_OPENGL else "tiny"
        self.built = False

    # ------------------------------------------------------------------ client
    def _connect(self, view) -> int:
        p = self.p
        if not self.gui:
            return p.connect(p.DIRECT)
        if os.name == "posix" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise RuntimeError(
                "render_mode='human' needs a display for the PyBullet GUI (DISPLAY is not set); "
                "use render_mode='rgb_array' or 'depth_array' instead"
            )
        client = p.connect(p.GUI)
        if client < 0:
            raise RuntimeError("render_mode='human': could not open the PyBullet GUI (only one per process)")
        p.configureDebugVisualizer(p.COV_ENABLE_GUI, 0, physicsClientId=client)
        target, distance, yaw, pitch = view
        p.resetDebugVisualizerCamera(distance, yaw, pitch, list(target), physicsClientId=client)
        return client

    def _load_egl(self) -> bool:
        """Load the EGL renderer plugin into this client (before any body); True on success."""
        spec = importlib.util.find_spec("eglRenderer")
        if spec is None or spec.origin is None or self.gui:
            return False
        with quiet_c_output((1, 2)):  # the plugin reports its GL set-up on stdout and stderr
            plugin = self.p.loadPlugin(spec.origin, "_eglRendererPlugin", physicsClientId=self.client)
        return plugin >= 0

    def quiet(self):
        """The EGL plugin prints its GL vendor on stdout when it renders new shapes: keep it quiet."""
        return quiet_c_output() if getattr(self, "renderer", None) == "egl" else contextlib.nullcontext()

    def close(self) -> None:
        """Disconnect the client (idempotent)."""
        client = self.client
        if client is not None and client >= 0:
            try:
                if self.p.isConnected(physicsClientId=client):
                    with self.quiet():  # the EGL plugin says goodbye on stdout
                        self.p.disconnect(physicsClientId=client)
            finally:
                self.client = None
                self.built = False

    # ------------------------------------------------------------------ building the world
    def load_arm(self, q_start: np.ndarray, finger_opening: float) -> None:
        """Start a fresh simulation with the table and the arm, its joints at ``q_start`` `(4,)` (rad).

        The fingers are put ``finger_opening`` (m) from the gripper axis. No motor is set here.
        """
        p, c = self.p, self.client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0.0, 0.0, -9.81, physicsClientId=c)
        p.setPhysicsEngineParameter(
            fixedTimeStep=SIM_DT,
            numSolverIterations=50,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        if self.gui:
            p.configureDebugVisualizer(p.COV_ENABLE_RENDERING, 0, physicsClientId=c)
        # table: a 1.6 m x 1.6 m grey slab whose top is z = 0
        half = [0.8, 0.8, 0.01]
        self.table = p.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c),
            baseVisualShapeIndex=p.createVisualShape(
                p.GEOM_BOX, halfExtents=half, rgbaColor=[0.62, 0.62, 0.6, 1.0], physicsClientId=c
            ),
            basePosition=[0.2, 0.0, -0.01],
            physicsClientId=c,
        )
        p.changeDynamics(self.table, -1, lateralFriction=0.8, physicsClientId=c)
        self.arm = p.loadURDF(
            os.path.join(_ASSETS, "lynx_al5d.urdf"), [0, 0, 0], useFixedBase=True, physicsClientId=c
        )
        self.joints: dict[str, JointInfo] = {}
        for j in range(p.getNumJoints(self.arm, physicsClientId=c)):
            info = p.getJointInfo(self.arm, j, physicsClientId=c)
            self.joints[info[1].decode()] = JointInfo(j, info[8], info[9], info[10], info[11])
        self.ctrl_idx = [self.joints[n].index for n in kin.JOINT_NAMES]
        self.q_low = np.array([self.joints[n].lower for n in kin.JOINT_NAMES])
        self.q_high = np.array([self.joints[n].upper for n in kin.JOINT_NAMES])
        self.grip_link = self.joints["grip_site_joint"].index  # link index = index of its parent joint
        self.set_arm(q_start)
        self._set_fingers(finger_opening)

    def add_blocks(self, n_blocks: int, tower_position: np.ndarray) -> int:
        """Stack blocks ``1..n_blocks`` at ``tower_position`` `(2,)` and put block ``n_blocks + 1`` on the
        grip site; returns that block's body id (also :attr:`block`)."""
        p = self.p
        self.tower_position = np.asarray(tower_position)
        tower_yaw = float(np.arctan2(self.tower_position[1], self.tower_position[0]))
        tower_orn = p.getQuaternionFromEuler([0.0, 0.0, tower_yaw])
        self.tower = [
            self._make_block(i, [*self.tower_position, (i + 0.5) * B + 1e-4 * (i + 1)], tower_orn)
            for i in range(n_blocks)
        ]
        self.tower_ref = [np.array([*self.tower_position, (i + 0.5) * B]) for i in range(n_blocks)]
        self.block = self._make_block(n_blocks, *self.grip_site_pose())
        return self.block

    def grow_tower(self, q_start: np.ndarray, finger_opening: float) -> int:
        """Continue the tower: the released block, where it rests, becomes the tower's top, and a new block
        is put on the grip site with the arm teleported to ``q_start`` `(4,)` (rad) and the fingers to
        ``finger_opening`` (m). Returns the new block's body id (also :attr:`block`).

        The world is not rebuilt: the tower keeps every displacement it has. The placed block's reference
        position (for :meth:`tower_stands`) is where it rests now."""
        if len(self.tower) + 1 >= len(BLOCK_COLOURS):
            raise ValueError(f"the tower has {len(self.tower) + 1} blocks: no block is left for the gripper")
        self.tower.append(self.block)
        self.tower_ref.append(self.block_position())
        self.set_arm(q_start)
        self._set_fingers(finger_opening)
        self.block = self._make_block(len(self.tower), *self.grip_site_pose())
        return self.block

    def finish(self) -> None:
        """Mark the world built (and let the GUI draw it)."""
        if self.gui:
            self.p.configureDebugVisualizer(self.p.COV_ENABLE_RENDERING, 1, physicsClientId=self.client)
        self.built = True

    def _make_block(self, index: int, position, orientation) -> int:
        p, c = self.p, self.client
        half = [B / 2] * 3
        body = p.createMultiBody(
            baseMass=BLOCK_MASS,
            baseCollisionShapeIndex=p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c),
            baseVisualShapeIndex=p.createVisualShape(
                p.GEOM_BOX, halfExtents=half, rgbaColor=list(BLOCK_COLOURS[index]), physicsClientId=c
            ),
            basePosition=list(position),
            baseOrientation=list(orientation),
            physicsClientId=c,
        )
        p.changeDynamics(
            body,
            -1,
            lateralFriction=BLOCK_FRICTION,
            spinningFriction=1e-3,
            rollingFriction=1e-4,
            restitution=0.0,
            physicsClientId=c,
        )
        return body

    # ------------------------------------------------------------------ state
    def set_arm(self, q: np.ndarray) -> None:
        """Teleport the four controlled joints to the angles ``q`` `(4,)` (rad), without dynamics."""
        for i, qi in zip(self.ctrl_idx, q, strict=True):
            self.p.resetJointState(self.arm, i, float(qi), physicsClientId=self.client)

    def _set_fingers(self, opening: float) -> None:
        """Teleport both fingers to ``opening`` (m from the gripper axis), without dynamics."""
        for name in ("finger_left", "finger_right"):
            self.p.resetJointState(self.arm, self.joints[name].index, opening, physicsClientId=self.client)

    def grip_site_pose(self) -> tuple[tuple, tuple]:
        """World position `(3,)` and orientation (quaternion `(4,)`) of the grip site."""
        site = self.p.getLinkState(
            self.arm, self.grip_link, computeForwardKinematics=True, physicsClientId=self.client
        )
        return site[4], site[5]

    def block_position(self) -> np.ndarray:
        """Ground-truth centre `(3,)` (m, ``float64``) of the block that started in the gripper."""
        pos, _ = self.p.getBasePositionAndOrientation(self.block, physicsClientId=self.client)
        return np.array(pos, dtype=np.float64)

    def tower_stands(self) -> bool:
        """Whether every tower block is still within ``b / 4`` of where it was placed (a block added by
        :meth:`grow_tower`: of where it came to rest)."""
        for body, ref in zip(self.tower, self.tower_ref, strict=True):
            pos, _ = self.p.getBasePositionAndOrientation(body, physicsClientId=self.client)
            if np.linalg.norm(np.subtract(pos, ref)) > B / 4:
                return False
        return True

    def render_overview(self, view=OVERVIEW_CAMERA) -> np.ndarray:
        """A ``(480, 640, 3)`` ``uint8`` RGB view of the scene from ``view`` (as :data:`OVERVIEW_CAMERA`)."""
        p = self.p
        target, distance, yaw, pitch = view
        view_matrix = p.computeViewMatrixFromYawPitchRoll(list(target), distance, yaw, pitch, 0.0, 2)
        proj = p.computeProjectionMatrixFOV(50.0, 640 / 480, 0.05, 5.0)
        with self.quiet():
            _, _, rgba, _, _ = p.getCameraImage(
                640,
                480,
                view_matrix,
                proj,
                renderer=self.renderer_id,
                flags=p.ER_NO_SEGMENTATION_MASK,
                physicsClientId=self.client,
            )
        return np.asarray(rgba, dtype=np.uint8).reshape(480, 640, 4)[..., :3].copy()


@contextlib.contextmanager
def quiet_c_output(fds=(1,)):
    """Silence C-level writes to the given file descriptors inside the block (no-op where impossible).

    PyBullet's EGL plugin reports its OpenGL set-up with ``printf``; library code should not print.
    """
    try:
        libc = ctypes.CDLL(None)
        sys.stdout.flush()
        sys.stderr.flush()
        saved = [os.dup(fd) for fd in fds]
    except (OSError, AttributeError, TypeError, ValueError):
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in fds:
            os.dup2(devnull, fd)
        yield
    finally:
        libc.fflush(None)
        for fd, keep in zip(fds, saved, strict=True):
            os.dup2(keep, fd)
            os.close(keep)
        os.close(devnull)
