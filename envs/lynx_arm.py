"""Block stacking with a low-cost arm seen by a depth camera (paper section 5.2), in PyBullet.

The simulated setting
---------------------
A Lynxmotion AL5D-like arm (``assets/lynx_al5d.urdf``: base rotate, shoulder, elbow, wrist, wrist
rotate and a two-finger parallel gripper; primitive shapes, AL5D dimensions) stands on a table.
A tower of ``k`` foam cubes (edge ``b = 4.3 cm``, 4 g, friction 1.0, each block a distinct colour)
stands at a fixed place in front of it; block ``k + 1`` starts in the gripper. The arm has no joint
sensors: the only feedback is a fixed Kinect-v1-like RGB-D camera (640 x 480, 43 degrees vertical
field of view, :mod:`spmt_rl.envs.lynx_camera`) about 0.65 m in front of the workspace and a
colour/depth :class:`~spmt_rl.envs.lynx_tracker.BlockTracker` that estimates the 3-D position of the
block in the gripper. That estimate is the state. Control runs at 2 Hz; after ``release_time``
(5 s, the end of an episode) the gripper opens and the block drops, ideally onto the tower.

Action convention: absolute servo commands
------------------------------------------
The action ``u in [-1, 1]^4`` commands the base, shoulder, elbow and wrist servos with the pulse
widths ``1500 + 600 u`` microseconds: ``u = 0`` is every servo's mid-pulse, the *home
configuration* (upper arm vertical, forearm horizontal, gripper pointing down, block at
``(0.187, 0, 0.135)``) and ``u = +-1`` is +-600 us = +-54 degrees (servos map 500-2500 us onto 180
degrees). Actions outside ``[-1, 1]`` are clipped; wrist rotate stays at mid-pulse and the gripper
stays closed until the release. Commands are *absolute configurations*, as on the real arm (an
SSC-32 style controller receives target pulses and a move duration), not increments: the state is
only the block position, and the 4 joint angles cannot be recovered from 3 coordinates, so with
increments ``x_{t+1}`` would depend on a hidden configuration and the GP model ``(x_t, u_t) ->
x_{t+1} - x_t`` would not be a function. With absolute commands the block comes to rest at (nearly)
``FK(u)`` whatever the previous state, a smooth function of ``u`` that an affine policy on
``[x, tau - x]`` can invert well over the range of targets (a 3-D target above the tower is
reached by a configuration that varies smoothly with the tower height).

Servo model
-----------
Pulse widths map to joint angles as ``q = centre + (pulse - 1500) * pi / 2000 * gain + offset``
with per-episode calibration errors (``offset ~ N(0, 1.5 deg)``, ``gain ~ N(1, 0.02)``), gear
backlash (a dead zone of half-width ``U(0.25, 0.75) deg`` per servo: the output moves only when the
command leaves it) and a per-command jitter of 0.2 degrees. Each command is executed as a linear
move over ``move_duration`` (0.35 s of the 0.5 s period) by PyBullet ``POSITION_CONTROL`` with the
servo's torque and speed limits (``force`` and ``maxVelocity`` from the URDF's ``effort`` and
``velocity``: 0.6-2.4 N m, 4.5-5.2 rad/s). Joint angles are never observed.

Grip
----
The held block is attached to the gripper by a fixed constraint between the block's centre and the
``grip_site`` link, with the fingers closed 0.5 mm clear of its faces (a foam block squeezed by the
gripper does not slip; a friction grip of a 4 g body is not stable in PyBullet). The constraint's
force is limited to 1 N (25 times the block's weight), so the grip is compliant like foam: pressed
against the tower or the table, the block yields (and springs back) rather than transmitting the
servos' force. The finger tips end 4.5 mm above the block's bottom face, so they clear the tower
when the block is set down. At the release the constraint is removed and the fingers open;
``settle_time`` (1 s) of physics follows, outside the 2 Hz clock, and the resting position is
reported in ``info``. The cost ignores the tower: a block swept sideways into it, or set down too
low, knocks tower blocks off (``info["tower_intact"]`` becomes False), as it would on the real arm.

Camera noise and tracking
-------------------------
Depth is disparity-quantised with noise ``1.4e-3 z^2`` m (step ``2.85e-3 z^2`` m), invalid pixels at
depth edges and 0.5 % dropout (:class:`~spmt_rl.envs.lynx_camera.KinectDepthNoise`). The tracker
(:mod:`spmt_rl.envs.lynx_tracker`) segments the held block's colour in HSV, cleans the mask,
back-projects its pixels' depths, takes their median and pushes it along the viewing ray by
``0.42 b`` (the camera sees the surface, not the centre), then refines that by fitting a cube of
edge ``b`` to the surface points (each visible face lies ``b / 2`` from the centre). Its error is
about 1 mm here (the real Kinect has correlated depth errors and RGB-depth misregistration that are
not modelled). When the block is not seen (occluded, out of view) the last estimate is kept and
``info["tracked"]`` is False; at a reset it starts from ``start_position``.

Cost
----
``c = 1 - exp(-d^2 / (2 w^2))`` with ``d`` the distance of the tracked block from the goal and
``w = 2 b = 8.6 cm``: the start is 15-25 cm from the goals, where a width of ``b`` would saturate
(``c > 0.998``) and leave the learner almost no gradient, while ``w = 2 b`` still rewards
centimetre precision (``c = 0.007`` at 1 cm, ``0.12`` at ``b``).

Start state
-----------
The held block starts around ``(0.10, 0.08, 0.27)``, to the side of the tower and above the goal
of the tallest one (``5.5 b = 0.24`` m), so that every goal can be approached without sweeping
through the tower; the start spread is the paper's (95 % within a sphere of radius ``b``).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from spmt_rl.envs import lynx_kinematics as kin
from spmt_rl.envs.lynx_camera import KinectCamera, KinectDepthNoise
from spmt_rl.envs.lynx_tracker import BlockTracker
from spmt_rl.spec import GoalEnvSpec

__all__ = ["BLOCK_COLOURS", "SPMTLynxArmEnv"]

B = kin.BLOCK_SIZE
#: RGBA colour of blocks 1..6 (index 0 is block 1, at the bottom of the tower)
BLOCK_COLOURS = (
    (0.00, 0.75, 0.85, 1.0),  # 1 cyan
    (0.15, 0.75, 0.15, 1.0),  # 2 green
    (0.15, 0.30, 0.95, 1.0),  # 3 blue
    (0.90, 0.10, 0.10, 1.0),  # 4 red
    (0.95, 0.85, 0.10, 1.0),  # 5 yellow
    (0.65, 0.15, 0.85, 1.0),  # 6 purple
)
CHI2_3DOF_95 = 7.814727903251178  # 95 % quantile of chi^2 with 3 degrees of freedom
_ASSETS = os.path.join(os.path.dirname(__file__), "assets")


class SPMTLynxArmEnv(gym.Env):
    """Stack foam blocks with an AL5D-like arm observed only by a Kinect-like RGB-D camera.

    ## Observation (``Dict``, all ``float64``, table frame in metres)

    | key             | shape | meaning                                                        |
    |-----------------|-------|----------------------------------------------------------------|
    | `observation`   | (3,)  | tracked centre of the block in the gripper (`block_x, y, z`)    |
    | `achieved_goal` | (3,)  | the same tracked position                                      |
    | `desired_goal`  | (3,)  | where the block should rest: `b` above the topmost tower block |

    Bounds: ``x in [-0.5, 0.6]``, ``y in [-0.5, 0.5]``, ``z in [-0.05, 0.6]``. The table frame's
    origin is on the table below the base axis, ``x`` forward, ``y`` left, ``z`` up.

    ## Action (``Box(-1, 1, (4,), float32)``): absolute, normalised servo commands

    | index | servo    | pulse (us)       | joint angle at `u = 0` | `u = +1`                   |
    |-------|----------|------------------|------------------------|----------------------------|
    | 0     | base     | `1500 + 600 u_0` | 0 (facing `+x`)        | +54 deg (toward `+y`)       |
    | 1     | shoulder | `1500 + 600 u_1` | 0 (upper arm vertical) | +54 deg (leaning forward)  |
    | 2     | elbow    | `1500 + 600 u_2` | 90 deg (forearm level)  | +54 deg (bending down)     |
    | 3     | wrist    | `1500 + 600 u_3` | 90 deg (gripper down)   | +54 deg (bending further)  |

    Out-of-range actions are clipped to ``[-1, 1]``; NaN/inf or a wrong shape raise ``ValueError``.

    ## Reward

    ``-(1 - exp(-d^2 / (2 w^2)))``, ``d`` the distance between ``achieved_goal`` and
    ``desired_goal``, ``w = cost_width`` (default ``2 b = 0.086`` m); see :meth:`compute_reward`.

    ## Start state

    Block ``k + 1`` is held with the gripper pointing down (tilted outward where the point is out
    of reach otherwise) at a position drawn from ``N(start_position, b^2 / 7.81 I)`` (95 % within a
    sphere of radius ``b``, as in the paper; redrawn if out of reach), realised by inverse
    kinematics; servo calibration errors are drawn per episode. ``k`` is ``options["n_blocks"]``
    (1..``max_blocks``), or the tower whose goal is ``options["target"]`` (a 3-D goal position, the
    learners' convention shared with the cart-pole; anything but a tower goal raises ``ValueError``),
    or drawn uniformly from that range.

    ## Episode end

    Never terminates; ``gym.make`` truncates after 10 steps (5 s). At ``release_time`` the block is
    released (see the module docstring) and ``info`` gains its resting position.

    ## Info

    ``block_position`` (ground truth when the observation was taken), ``tracked``, ``tracked_pixels``,
    ``distance`` and ``cost`` (of the tracked position), ``true_distance``, ``n_blocks``, ``time``,
    ``tower_intact`` (no tower block moved by more than ``b / 4``), ``released``, ``stacked`` (the
    released block rests on the intact tower, within ``b / 2`` of its axis and ``b / 4`` of the goal
    height) and, from the release on, ``rest_position`` (ground truth after settling).

    ## Arguments

    ``render_mode`` (``"human"``, ``"rgb_array"``, ``"depth_array"``), ``renderer`` (``"tiny"``,
    ``"egl"``, ``"auto"``: EGL if it loads, else tiny), ``release_time`` (s, ``None`` never),
    ``settle_time``, ``move_duration``, ``servo_noise`` (calibration errors, backlash and jitter;
    False gives ideal servos), ``depth_noise`` (False: exact depth), ``cost_width``, ``max_blocks``,
    ``tower_position``, ``start_position``.
    """

    metadata = {"render_modes": ["human", "rgb_array", "depth_array"], "render_fps": 2}

    DT = 0.5  #: control period (s)
    SIM_DT = 1.0 / 240.0  #: physics time step (s)
    ACTION_SCALE_US = kin.ACTION_SCALE_US  #: pulse offset (us) of u = +-1
    SERVO_OFFSET_STD = np.radians(1.5)
    SERVO_GAIN_STD = 0.02
    SERVO_BACKLASH = (np.radians(0.25), np.radians(0.75))  #: range of the dead-zone half-width
    SERVO_JITTER_STD = np.radians(0.2)
    FINGER_CLOSED = B / 2 + 0.0005  #: inner finger face from the gripper axis when holding (m)
    FINGER_OPEN = 0.034
    BLOCK_MASS = 0.004  #: kg (polyurethane foam, ~50 kg/m^3)
    BLOCK_FRICTION = 1.0
    GRIP_FORCE = 1.0  #: maxForce of the grip constraint (N): 25 times the block weight
    POSITION_GAIN, VELOCITY_GAIN = 0.3, 1.0
    #: the ``rgb_array`` / GUI view: target, distance (m), yaw and pitch (degrees)
    OVERVIEW_CAMERA = ((0.12, 0.0, 0.14), 0.75, 20.0, -15.0)

    def __init__(
        self,
        render_mode: str | None = None,
        renderer: str = "tiny",
        release_time: float | None = 5.0,
        settle_time: float = 1.0,
        move_duration: float = 0.35,
        servo_noise: bool = True,
        depth_noise: bool = True,
        cost_width: float = 2 * B,
        max_blocks: int = 5,
        tower_position=(0.15, -0.06),
        start_position=(0.10, 0.08, 0.27),
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}"
            )
        if renderer not in ("tiny", "egl", "auto"):
            raise ValueError(f"renderer must be 'tiny', 'egl' or 'auto', got {renderer!r}")
        if release_time is not None and not release_time > 0:
            raise ValueError(f"release_time must be positive or None, got {release_time}")
        if not 0 < move_duration <= self.DT:
            raise ValueError(f"move_duration must be in (0, {self.DT}], got {move_duration}")
        if not settle_time >= 0:
            raise ValueError(f"settle_time must be >= 0, got {settle_time}")
        if not cost_width > 0:
            raise ValueError(f"cost_width must be positive, got {cost_width}")
        if not (isinstance(max_blocks, (int, np.integer)) and 1 <= max_blocks <= len(BLOCK_COLOURS) - 1):
            raise ValueError(
                f"max_blocks must be an integer in [1, {len(BLOCK_COLOURS) - 1}], got {max_blocks}"
            )
        self.render_mode = render_mode
        self.release_time = None if release_time is None else float(release_time)
        self.settle_time = float(settle_time)
        self.move_duration = float(move_duration)
        self.servo_noise = bool(servo_noise)
        self.cost_width = float(cost_width)
        self.max_blocks = int(max_blocks)
        self.tower_position = np.asarray(tower_position, dtype=np.float64).reshape(2)
        self.start_position = np.asarray(start_position, dtype=np.float64).reshape(3)
        self.start_cov = (B**2 / CHI2_3DOF_95) * np.eye(3)
        if self._start_configuration(self.start_position) is None:
            raise ValueError(f"start_position {self.start_position.tolist()} is out of the arm's reach")
        for z in ((1.5 * B), (self.max_blocks + 0.5) * B):
            if kin.inverse_kinematics(np.r_[self.tower_position, z]) is None:
                raise ValueError(
                    f"tower_position {self.tower_position.tolist()}: goal height {z:.3f} m out of reach"
                )

        lo, hi = np.array([-0.5, -0.5, -0.05]), np.array([0.6, 0.5, 0.6])
        box = spaces.Box(lo, hi, shape=(3,), dtype=np.float64)
        self.observation_space = spaces.Dict({"observation": box, "achieved_goal": box, "desired_goal": box})
        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)

        self.goal_spec = GoalEnvSpec(
            state_names=("block_x", "block_y", "block_z"),
            angle_names=(),
            action_names=("base", "shoulder", "elbow", "wrist"),
            action_bound=np.ones(4),
            target_names=("goal_x", "goal_y", "goal_z"),
            target_embedding=np.eye(3),
            target_offset=np.zeros(3),
            goal_to_target=np.eye(3),
            cost_weight=np.eye(3),
            cost_width=self.cost_width,
            dt=self.DT,
            start_mean=self.start_position,
            start_cov=self.start_cov,
            target_low=np.r_[self.tower_position, 1.5 * B],
            target_high=np.r_[self.tower_position, (self.max_blocks + 0.5) * B],
        )

        self.camera = KinectCamera()
        self.depth_noise = KinectDepthNoise() if depth_noise else None
        self.tracker = BlockTracker(self.camera, block_size=B, workspace=(lo, hi))

        import pybullet as p

        self._p = p
        self._client = self._connect()
        self._renderer = p.ER_TINY_RENDERER
        if renderer in ("egl", "auto") and self._load_egl():
            self._renderer = p.ER_BULLET_HARDWARE_OPENGL
        elif renderer == "egl":
            self.close()
            raise RuntimeError("renderer='egl': PyBullet's EGL renderer plugin could not be loaded")
        self.renderer = "egl" if self._renderer == p.ER_BULLET_HARDWARE_OPENGL else "tiny"
        self.camera.pixel_offset = KinectCamera.PIXEL_OFFSET[self.renderer]
        self._built = False
        self._last_rgb: np.ndarray | None = None
        self._last_depth: np.ndarray | None = None

    # ------------------------------------------------------------------ PyBullet plumbing
    def _connect(self) -> int:
        p = self._p
        if self.render_mode == "human":
            if os.name == "posix" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
                raise RuntimeError(
                    "render_mode='human' needs a display for the PyBullet GUI (DISPLAY is not set); "
                    "use render_mode='rgb_array' or 'depth_array' instead"
                )
            client = p.connect(p.GUI)
            if client < 0:
                raise RuntimeError(
                    "render_mode='human': could not open the PyBullet GUI (only one per process)"
                )
            p.configureDebugVisualizer(p.COV_ENABLE_GUI, 0, physicsClientId=client)
            target, distance, yaw, pitch = self.OVERVIEW_CAMERA
            p.resetDebugVisualizerCamera(distance, yaw, pitch, list(target), physicsClientId=client)
        else:
            client = p.connect(p.DIRECT)
        return client

    def _load_egl(self) -> bool:
        """Load the EGL renderer plugin into this client (before any body); True on success."""
        import importlib.util

        spec = importlib.util.find_spec("eglRenderer")
        if spec is None or spec.origin is None or self.render_mode == "human":
            return False
        with _quiet_c_output((1, 2)):  # the plugin reports its GL set-up on stdout and stderr
            plugin = self._p.loadPlugin(spec.origin, "_eglRendererPlugin", physicsClientId=self._client)
        return plugin >= 0

    def _quiet_renderer(self):
        """The EGL plugin prints its GL vendor on stdout when it renders new shapes: keep it quiet."""
        return _quiet_c_output() if getattr(self, "renderer", None) == "egl" else contextlib.nullcontext()

    def _build_scene(self, n_blocks: int, q_start: np.ndarray) -> None:
        """(Re)create the whole world: a fresh simulation each episode makes seeded resets exact."""
        p, c = self._p, self._client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0.0, 0.0, -9.81, physicsClientId=c)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.SIM_DT,
            numSolverIterations=50,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        if self.render_mode == "human":
            p.configureDebugVisualizer(p.COV_ENABLE_RENDERING, 0, physicsClientId=c)
        # table: a 1.6 m x 1.6 m grey slab whose top is z = 0
        half = [0.8, 0.8, 0.01]
        self._table = p.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c),
            baseVisualShapeIndex=p.createVisualShape(
                p.GEOM_BOX, halfExtents=half, rgbaColor=[0.62, 0.62, 0.6, 1.0], physicsClientId=c
            ),
            basePosition=[0.2, 0.0, -0.01],
            physicsClientId=c,
        )
        p.changeDynamics(self._table, -1, lateralFriction=0.8, physicsClientId=c)
        self._arm = p.loadURDF(
            os.path.join(_ASSETS, "lynx_al5d.urdf"), [0, 0, 0], useFixedBase=True, physicsClientId=c
        )
        self._joint = {}  # joint name -> (index, lower limit, upper limit, max force, max velocity)
        for j in range(p.getNumJoints(self._arm, physicsClientId=c)):
            info = p.getJointInfo(self._arm, j, physicsClientId=c)
            self._joint[info[1].decode()] = (j, info[8], info[9], info[10], info[11])
        self._ctrl_idx = [self._joint[n][0] for n in kin.JOINT_NAMES]
        self._q_low = np.array([self._joint[n][1] for n in kin.JOINT_NAMES])
        self._q_high = np.array([self._joint[n][2] for n in kin.JOINT_NAMES])
        self._grip_link = self._joint["grip_site_joint"][0]  # link index = index of its parent joint
        for i, q in zip(self._ctrl_idx, q_start, strict=True):
            p.resetJointState(self._arm, i, float(q), physicsClientId=c)
        for name in ("finger_left", "finger_right"):
            p.resetJointState(self._arm, self._joint[name][0], self.FINGER_CLOSED, physicsClientId=c)
        self._hold(q_start, np.zeros(4))
        self._set_gripper(self.FINGER_CLOSED)
        self._motor("wrist_rotate", 0.0)

        # the tower: blocks 1..k, stacked on the table, faces aligned with the arm's reach direction
        tower_yaw = float(np.arctan2(self.tower_position[1], self.tower_position[0]))
        tower_orn = p.getQuaternionFromEuler([0.0, 0.0, tower_yaw])
        self._tower = [
            self._make_block(i, [*self.tower_position, (i + 0.5) * B + 1e-4 * (i + 1)], tower_orn)
            for i in range(n_blocks)
        ]
        # the block in the gripper: block k + 1, its centre on the grip site
        site = p.getLinkState(self._arm, self._grip_link, computeForwardKinematics=True, physicsClientId=c)
        self._block = self._make_block(n_blocks, site[4], site[5])
        self._grip = p.createConstraint(
            self._arm,
            self._grip_link,
            self._block,
            -1,
            p.JOINT_FIXED,
            [0, 0, 0],
            [0, 0, 0],
            [0, 0, 0],
            physicsClientId=c,
        )
        p.changeConstraint(self._grip, maxForce=self.GRIP_FORCE, physicsClientId=c)
        if self.render_mode == "human":
            p.configureDebugVisualizer(p.COV_ENABLE_RENDERING, 1, physicsClientId=c)
        self._built = True

    def _make_block(self, index: int, position, orientation) -> int:
        p, c = self._p, self._client
        half = [B / 2] * 3
        body = p.createMultiBody(
            baseMass=self.BLOCK_MASS,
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
            lateralFriction=self.BLOCK_FRICTION,
            spinningFriction=1e-3,
            rollingFriction=1e-4,
            restitution=0.0,
            physicsClientId=c,
        )
        return body

    def _motor(self, name: str, target: float, velocity: float = 0.0) -> None:
        j, _, _, force, vmax = self._joint[name]
        self._p.setJointMotorControl2(
            self._arm,
            j,
            self._p.POSITION_CONTROL,
            targetPosition=float(target),
            targetVelocity=float(velocity),
            force=force,
            maxVelocity=vmax,
            positionGain=self.POSITION_GAIN,
            velocityGain=self.VELOCITY_GAIN,
            physicsClientId=self._client,
        )

    def _hold(self, q: np.ndarray, qdot: np.ndarray) -> None:
        for name, target, vel in zip(kin.JOINT_NAMES, q, qdot, strict=True):
            self._motor(name, target, vel)

    def _set_gripper(self, opening: float) -> None:
        for name in ("finger_left", "finger_right"):
            self._motor(name, opening)

    def _simulate(
        self, seconds: float, q_from: np.ndarray | None = None, q_to: np.ndarray | None = None
    ) -> None:
        """Run the physics; with ``q_from``/``q_to``, move the set-points linearly over ``move_duration``."""
        n = int(round(seconds / self.SIM_DT))
        if q_from is None:
            for _ in range(n):
                self._p.stepSimulation(physicsClientId=self._client)
            return
        n_move = max(1, int(round(self.move_duration / self.SIM_DT)))
        rate = (q_to - q_from) / (n_move * self.SIM_DT)
        for k in range(n):
            if k < n_move:
                self._hold(q_from + (k + 1) / n_move * (q_to - q_from), rate)
            elif k == n_move:
                self._hold(q_to, np.zeros(4))
            self._p.stepSimulation(physicsClientId=self._client)

    @staticmethod
    def _start_configuration(position: np.ndarray) -> np.ndarray | None:
        for tilt in (0.0, -0.2, -0.4, -0.6, 0.2, 0.4):
            q = kin.inverse_kinematics(position, np.pi + tilt)
            if q is not None:
                return q
        return None

    def _teleport_arm(self, q: np.ndarray) -> None:
        """Put the controlled joints at angles ``q`` (and the held block with them) without dynamics.

        For tests and calibration only: the servos are told to hold ``q``; the servo state is reset.
        """
        p, c = self._p, self._client
        q = np.asarray(q, dtype=np.float64)
        for i, qi in zip(self._ctrl_idx, q, strict=True):
            p.resetJointState(self._arm, i, float(qi), physicsClientId=c)
        self._gear = q.copy()
        self._hold(q, np.zeros(4))
        if not self._released:
            site = p.getLinkState(
                self._arm, self._grip_link, computeForwardKinematics=True, physicsClientId=c
            )
            p.resetBasePositionAndOrientation(self._block, site[4], site[5], physicsClientId=c)

    # ------------------------------------------------------------------ servos
    def _servo_target(self, action: np.ndarray) -> np.ndarray:
        """Joint set-points the servos settle at for a (clipped) action: calibration, jitter, backlash."""
        pulse = kin.PULSE_MID_US + self.ACTION_SCALE_US * action
        q = kin.JOINT_CENTRE + (pulse - kin.PULSE_MID_US) * kin.RAD_PER_US * self._gain + self._offset
        if self.servo_noise:
            q = q + self.SERVO_JITTER_STD * self.np_random.standard_normal(4)
        g, h = self._gear, self._backlash  # backlash: the output follows the input with play +-h
        g = np.where(q > g + h, q - h, np.where(q < g - h, q + h, g))
        self._gear = np.clip(g, self._q_low, self._q_high)
        return self._gear.copy()

    # ------------------------------------------------------------------ observation
    def _capture(self) -> tuple[np.ndarray, np.ndarray]:
        with self._quiet_renderer():
            rgb, depth = self.camera.capture(self._client, self._renderer)
        if self.depth_noise is not None:
            depth = self.depth_noise(depth, self.np_random)
        return rgb, depth

    def _track(self) -> None:
        """Observe: render the Kinect frame, track the block; remember the ground truth of that instant."""
        self._truth = self.block_position()
        self._tower_intact = self._tower_stands()
        rgb, depth = self._capture()
        self._last_rgb, self._last_depth = rgb, depth
        result = self.tracker.locate(rgb, depth, BLOCK_COLOURS[self._n_blocks])
        self._tracked = result.found
        self._tracked_pixels = result.n_depth
        if result.found:
            self._estimate = result.position.copy()

    def _tower_stands(self) -> bool:
        """Whether every tower block is still within ``b / 4`` of where it was placed."""
        for i, body in enumerate(self._tower):
            pos, _ = self._p.getBasePositionAndOrientation(body, physicsClientId=self._client)
            if np.linalg.norm(np.subtract(pos, [*self.tower_position, (i + 0.5) * B])) > B / 4:
                return False
        return True

    def block_position(self) -> np.ndarray:
        """Ground-truth centre of the block that started in the gripper (evaluation only)."""
        pos, _ = self._p.getBasePositionAndOrientation(self._block, physicsClientId=self._client)
        return np.array(pos, dtype=np.float64)

    def _obs(self) -> dict[str, np.ndarray]:
        return {
            "observation": self._estimate.copy(),
            "achieved_goal": self._estimate.copy(),
            "desired_goal": self._goal.copy(),
        }

    def _info(self) -> dict[str, Any]:
        truth = self._truth.copy()  # at the time of the observation (before a release in this step)
        d = float(np.linalg.norm(self._estimate - self._goal))
        info = {
            "block_position": truth,
            "tracked": bool(self._tracked),
            "tracked_pixels": int(self._tracked_pixels),
            "distance": d,
            "cost": float(1.0 - np.exp(-0.5 * d**2 / self.cost_width**2)),
            "true_distance": float(np.linalg.norm(truth - self._goal)),
            "n_blocks": self._n_blocks,
            "time": self._time,
            "tower_intact": self._tower_intact,
            "released": self._released,
            "stacked": self._stacked,
        }
        if self._rest_position is not None:
            info["rest_position"] = self._rest_position.copy()
        return info

    def _n_blocks_for_target(self, target) -> int:
        """The tower height whose goal is ``target`` `(3,)` (``ValueError`` if it is no tower's goal)."""
        t = self.goal_spec.check_target(target)
        k = int(round(t[2] / B - 0.5))
        goal = np.array([*self.tower_position, (k + 0.5) * B])
        if not 1 <= k <= self.max_blocks or np.abs(t - goal).max() > 1e-6:
            goals = [round((j + 0.5) * B, 4) for j in range(1, self.max_blocks + 1)]
            raise ValueError(
                f"target {t.tolist()} is not a tower goal: (x, y) = {list(self.tower_position)}, z in {goals}"
            )
        return k

    # ------------------------------------------------------------------ Gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if self._client is None:
            raise RuntimeError("the environment is closed")
        super().reset(seed=seed)
        options = {} if options is None else dict(options)
        unknown = set(options) - {"n_blocks", "target"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; known: ['n_blocks', 'target']")
        k = options.get("n_blocks")
        if options.get("target") is not None:  # the learners' convention: a goal position selects the tower
            k_t = self._n_blocks_for_target(options["target"])
            if k is not None and k != k_t:
                raise ValueError(f"target {options['target']} is the goal of n_blocks={k_t}, not {k}")
            k = k_t
        if k is None:
            k = int(self.np_random.integers(1, self.max_blocks + 1))
        elif isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= self.max_blocks:
            raise ValueError(
                f"n_blocks (the tower height; the gripper holds block n_blocks + 1) must be an integer in "
                f"[1, {self.max_blocks}], got {k!r}"
            )
        self._n_blocks = int(k)
        rng = self.np_random
        if self.servo_noise:
            self._offset = self.SERVO_OFFSET_STD * rng.standard_normal(4)
            self._gain = 1.0 + self.SERVO_GAIN_STD * rng.standard_normal(4)
            self._backlash = rng.uniform(*self.SERVO_BACKLASH, size=4)
        else:
            self._offset, self._gain, self._backlash = np.zeros(4), np.ones(4), np.zeros(4)
        # start: block position ~ N(start_position, start_cov), realised by inverse kinematics with
        # the gripper pointing down (tilted outward if needed to reach); resampled if out of reach
        L = np.linalg.cholesky(self.start_cov)
        q0 = None
        for _ in range(100):
            q0 = self._start_configuration(self.start_position + L @ rng.standard_normal(3))
            if q0 is not None:
                break
        if q0 is None:
            q0 = self._start_configuration(self.start_position)
        self._gear = q0.copy()
        self._build_scene(self._n_blocks, q0)
        self._simulate(0.25)  # let the tower and the arm settle
        self._goal = np.array([*self.tower_position, (self._n_blocks + 0.5) * B])
        self._time = 0.0
        self._released = False
        self._stacked = False
        self._rest_position: np.ndarray | None = None
        self._estimate = self.start_position.copy()  # fallback if the block is not seen at the start
        self._track()
        return self._obs(), self._info()

    def step(self, action):
        if self._client is None:
            raise RuntimeError("the environment is closed")
        if not self._built:
            raise RuntimeError("call reset() before step()")
        a = self._check_action(action)
        q_from = self._gear.copy()
        q_to = self._servo_target(a)
        self._simulate(self.DT, q_from, q_to)
        self._time = round(self._time + self.DT, 9)
        self._track()
        if self.release_time is not None and not self._released and self._time >= self.release_time - 1e-9:
            self._release()
        obs, info = self._obs(), self._info()
        reward = -info["cost"]
        return obs, reward, False, False, info

    def _check_action(self, action) -> np.ndarray:
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"action must be a numeric array of shape (4,), got {action!r}") from e
        if a.shape != (4,):
            raise ValueError(
                f"action must have shape (4,) (base, shoulder, elbow, wrist), got shape {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite (no NaN/inf), got {a.tolist()}")
        return np.clip(a, -1.0, 1.0)

    def _release(self) -> None:
        """Open the gripper, let the block drop and settle; record where it comes to rest."""
        p, c = self._p, self._client
        p.removeConstraint(self._grip, physicsClientId=c)
        self._set_gripper(self.FINGER_OPEN)
        self._simulate(self.settle_time)
        self._released = True
        rest = self.block_position()
        self._rest_position = rest
        horizontal = np.linalg.norm(rest[:2] - self.tower_position)
        self._stacked = bool(
            horizontal < B / 2 and abs(rest[2] - self._goal[2]) < B / 4 and self._tower_stands()
        )

    # ------------------------------------------------------------------ goal-env API (batched)
    def compute_reward(self, achieved_goal, desired_goal, info=None) -> np.ndarray:
        """``-(1 - exp(-|a - g|^2 / (2 w^2)))`` for goals of shape ``(..., 3)``; returns ``(...)``."""
        a = np.asarray(achieved_goal, dtype=np.float64)
        g = np.asarray(desired_goal, dtype=np.float64)
        d2 = np.sum((a - g) ** 2, axis=-1)
        return -(1.0 - np.exp(-0.5 * d2 / self.cost_width**2))

    def compute_terminated(self, achieved_goal, desired_goal, info=None) -> np.ndarray:
        """Never terminates (fixed-horizon task): ``False`` of shape ``(...)``."""
        shape = np.broadcast_shapes(np.shape(achieved_goal), np.shape(desired_goal))[:-1]
        return np.zeros(shape, dtype=bool)

    def compute_truncated(self, achieved_goal, desired_goal, info=None) -> np.ndarray:
        """Time limits come from the ``TimeLimit`` wrapper: ``False`` of shape ``(...)``."""
        shape = np.broadcast_shapes(np.shape(achieved_goal), np.shape(desired_goal))[:-1]
        return np.zeros(shape, dtype=bool)

    # ------------------------------------------------------------------ rendering
    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode to the constructor")
            return None
        if not self._built:
            raise RuntimeError("call reset() before render()")
        if self.render_mode == "human":
            return None
        if self.render_mode == "depth_array":
            return self._last_depth.astype(np.float32)
        p = self._p
        target, distance, yaw, pitch = self.OVERVIEW_CAMERA
        view = p.computeViewMatrixFromYawPitchRoll(list(target), distance, yaw, pitch, 0.0, 2)
        proj = p.computeProjectionMatrixFOV(50.0, 640 / 480, 0.05, 5.0)
        with self._quiet_renderer():
            _, _, rgba, _, _ = p.getCameraImage(
                640,
                480,
                view,
                proj,
                renderer=self._renderer,
                flags=p.ER_NO_SEGMENTATION_MASK,
                physicsClientId=self._client,
            )
        return np.asarray(rgba, dtype=np.uint8).reshape(480, 640, 4)[..., :3].copy()

    def close(self):
        client = getattr(self, "_client", None)
        if client is not None and client >= 0:
            try:
                if self._p.isConnected(physicsClientId=client):
                    with self._quiet_renderer():  # the EGL plugin says goodbye on stdout
                        self._p.disconnect(physicsClientId=client)
            finally:
                self._client = None
                self._built = False


@contextlib.contextmanager
def _quiet_c_output(fds=(1,)):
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
