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

Servos, grip and camera
-----------------------
Each command is executed as a linear move over ``move_duration`` (0.35 s of the 0.5 s period) by servos
with per-episode calibration errors, gear backlash and jitter (:mod:`spmt_rl.envs.lynx_servos`); joint
angles are never observed. The held block is attached to the gripper by a compliant, force-limited
constraint (:mod:`spmt_rl.envs.lynx_grip`); the finger tips end 4.5 mm above the block's bottom face, so
they clear the tower when the block is set down. The state is estimated from a noisy Kinect-like depth
frame by a colour/depth block tracker, good to about 1 mm (:mod:`spmt_rl.envs.lynx_vision`). When the
block is not seen (occluded, out of view) the last estimate is kept and ``info["tracked"]`` is False; at a
reset it starts from ``start_position``. The world itself is :mod:`spmt_rl.envs.lynx_scene`.

Observing the command
---------------------
With ``observe_command=True`` the observation is the block position followed by the last command sent
(the env's :attr:`~spmt_rl.spec.GoalEnvSpec.command_names`), as a controller of the real arm knows it.
The block then sits near ``FK(u_prev + calibration)``: the pair shows where this episode's calibration
puts the arm, which the block position alone cannot (a learner's model sees the calibration, and a
policy on ``[x, u_prev, tau - x]`` can correct its own error from one step to the next, like an
integrator). At a reset the arm is sent the command of the drawn start configuration and sits where the
episode's calibration puts it, so the block starts that far (0.2-1.4 cm) from the drawn point; the
spec's start distribution includes that spread (:func:`command_start_moments`, sampled once when the env is made).

The command also shows the gripper's pitch, which the block position leaves free (four servos, three
coordinates): nominally ``shoulder + elbow + wrist`` is the gripper's angle from vertical, pointing down
at ``u_1 + u_2 + u_3 = 0``. A block released from a tilted gripper lands on an edge and falls off a tall
tower. With ``level_weight = l > 0`` the spec's cost (the learner's) adds ``(l * pitch)^2`` to the
squared distance, ``pitch = 0.94 (u_1 + u_2 + u_3)`` rad the commanded tilt from pointing down: a tilt
of 10 degrees costs like ``0.17 l`` of distance. The env's reward and ``info["cost"]`` stay the distance's.

Release
-------
At ``release_time`` the grip constraint is removed and the fingers open; ``settle_time`` (1 s) of
physics follows, outside the 2 Hz clock, and the resting position is reported in ``info``. The cost
ignores the tower: a block swept sideways into it, or set down too low, knocks tower blocks off
(``info["tower_intact"]`` becomes False), as it would on the real arm.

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

import functools
import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from spmt_rl import _checks as check
from spmt_rl.cost import saturating
from spmt_rl.envs import lynx_kinematics as kin
from spmt_rl.envs.lynx_grip import FINGER_CLOSED, Grip
from spmt_rl.envs.lynx_scene import BLOCK_COLOURS, LynxScene
from spmt_rl.envs.lynx_servos import ServoModel
from spmt_rl.envs.lynx_vision import BlockVision
from spmt_rl.spec import GoalEnvSpec

__all__ = ["BLOCK_COLOURS", "COMMAND_NAMES", "SPMTLynxArmEnv", "command_start_moments", "tower_goal_rule"]

B = kin.BLOCK_SIZE
CHI2_3DOF_95 = 7.814727903251178  # 95 % quantile of chi^2 with 3 degrees of freedom
ACTION_NAMES = ("base", "shoulder", "elbow", "wrist")
COMMAND_NAMES = tuple(f"command_{a}" for a in ACTION_NAMES)  #: the state's command dims (``observe_command``)
#: the largest command a state reports: the joints' +-90 degrees in action units (a start configuration's
#: command may lie beyond the +-1 = +-54 degrees an action can send)
COMMAND_REACH = (np.pi / 2) / (kin.ACTION_SCALE_US * kin.RAD_PER_US)


def command_start_moments(start_position, start_cov, servo_noise: bool = True, samples: int = 4096,
                          seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Mean `(7,)` and covariance `(7, 7)` of the start state ``[block position, command]`` with
    ``observe_command=True``, estimated from ``samples`` draws of the env's own start procedure (a local
    generator seeded with ``seed``, so the estimate is a fixed function of the arguments).

    A draw: the point ``p ~ N(start_position, start_cov)`` (redrawn where out of reach), its holding
    configuration ``q`` (:func:`~spmt_rl.envs.lynx_kinematics.holding_configuration`) and nominal command
    ``u0``; the block starts at ``FK(q + e)``, ``e`` the calibration's angle error
    ``offset + (q - centre)(gain - 1)`` (:class:`~spmt_rl.envs.lynx_servos.ServoModel`; zero without
    ``servo_noise``). The maps curve over the start's spread (the elbow command's mean moves by 0.04 against
    the command of ``start_position``), so the moments are sampled rather than linearised: with 4096 draws a
    mean is good to 1/64 of its sd.
    """
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(np.asarray(start_cov, dtype=np.float64))
    rows = []
    while len(rows) < samples:
        q = kin.holding_configuration(np.asarray(start_position, dtype=np.float64) + L @ rng.standard_normal(3))
        if q is None:
            continue
        e = ServoModel.OFFSET_STD * rng.standard_normal(4) + (q - kin.JOINT_CENTRE) * ServoModel.GAIN_STD \
            * rng.standard_normal(4)
        rows.append(np.r_[kin.forward_kinematics(q + e * servo_noise), kin.angles_to_action(q)])
    X = np.array(rows)
    cov = np.cov(X.T)
    return X.mean(0), 0.5 * (cov + cov.T)


def tower_goal_rule(target: np.ndarray, tower_position: tuple[float, float], max_blocks: int) -> str | None:
    """The arm's target rule: ``None`` if ``target`` `(3,)` is the goal of a tower, else why it is not.

    The goal of a tower of ``k`` blocks (``1 <= k <= max_blocks``) at ``tower_position`` ``(x, y)`` is
    ``(x, y, (k + 0.5) b)``, to 1e-6 m. It is the env's :attr:`~spmt_rl.spec.GoalEnvSpec.target_rule`
    (bound to its tower by :func:`functools.partial`), so ``goal_spec.check_target`` and ``reset`` apply
    the same rule.
    """
    t = np.asarray(target, dtype=np.float64)
    k = int(round(t[2] / B - 0.5))
    goal = np.array([*tower_position, (k + 0.5) * B])
    if 1 <= k <= max_blocks and np.abs(t - goal).max() <= 1e-6:
        return None
    goals = [round((j + 0.5) * B, 4) for j in range(1, max_blocks + 1)]
    return f"target {t.tolist()} is not a tower goal: (x, y) = {list(tower_position)}, z in {goals}"


# ----------------------------------------------------------------------------- argument checks
def _point(name: str, value, n: int, accepted: str) -> np.ndarray:
    """``n`` finite real numbers as a float64 `(n,)` array (any shape with ``n`` elements)."""
    return check.real_array(name, value, accepted, lambda s: math.prod(s) == n).reshape(n)


class SPMTLynxArmEnv(gym.Env):
    """Stack foam blocks with an AL5D-like arm observed only by a Kinect-like RGB-D camera.

    ## Observation (``Dict``, all ``float64``, table frame in metres)

    | key             | shape | meaning                                                        |
    |-----------------|-------|----------------------------------------------------------------|
    | `observation`   | (3,)  | tracked centre of the block in the gripper (`block_x, y, z`)    |
    | `achieved_goal` | (3,)  | the same tracked position                                      |
    | `desired_goal`  | (3,)  | where the block should rest: `b` above the topmost tower block |

    With ``observe_command=True``, ``observation`` is `(7,)`: the tracked centre, then the last command sent
    (``command_base, ..., command_wrist``: the clipped action; at a reset, the command of the start
    configuration, which may lie beyond ``[-1, 1]``, up to the joints' +-90 degrees, +-1.67).

    Bounds: ``x in [-0.5, 0.6]``, ``y in [-0.5, 0.5]``, ``z in [-0.05, 0.6]``. The table frame's
    origin is on the table below the base axis, ``x`` forward, ``y`` left, ``z`` up.

    ## Action (``Box(-1, 1, (4,), float32)``): absolute, normalised servo commands

    | index | servo    | pulse (us)       | joint angle at `u = 0` | `u = +1`                   |
    |-------|----------|------------------|------------------------|----------------------------|
    | 0     | base     | `1500 + 600 u_0` | 0 (facing `+x`)        | +54 deg (toward `+y`)       |
    | 1     | shoulder | `1500 + 600 u_1` | 0 (upper arm vertical) | +54 deg (leaning forward)  |
    | 2     | elbow    | `1500 + 600 u_2` | 90 deg (forearm level)  | +54 deg (bending down)     |
    | 3     | wrist    | `1500 + 600 u_3` | 90 deg (gripper down)   | +54 deg (bending further)  |

    Out-of-range finite actions are clipped to ``[-1, 1]``; NaN/inf or a wrong shape raise ``ValueError``,
    non-real values (bools, strings, complex numbers) ``TypeError``. Any real dtype is accepted.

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
    ``distance`` and ``cost`` (of the tracked position), ``true_distance``, ``aim_distance`` (of the tracked
    position to the point ``release_height`` above the resting goal, where a learner aims; equal to
    ``distance`` when ``release_height`` is 0), ``n_blocks``, ``time``,
    ``tower_intact`` (no tower block moved by more than ``b / 4``), ``released``, ``stacked`` (the
    released block rests on the intact tower, within ``b / 2`` of its axis and ``b / 4`` of the goal
    height) and, from the release on, ``rest_position`` (ground truth after settling).

    ## Arguments

    ``render_mode`` (``"human"``, ``"rgb_array"``, ``"depth_array"`` or ``None``), ``renderer`` (``"tiny"``,
    ``"egl"``, ``"auto"``: EGL if it loads, else tiny), ``release_time`` (s, finite and > 0; ``None`` never
    releases), ``settle_time`` (s, finite, >= 0), ``move_duration`` (s, in ``(0, 0.5]``), ``servo_noise``
    (``True``/``False``: calibration errors, backlash and jitter; False gives ideal servos), ``depth_noise``
    (``True``/``False``; False: exact depth), ``cost_width`` (m, finite, > 0), ``max_blocks`` (an integer
    in ``[1, 5]``), ``tower_position`` (2 finite numbers, m; every goal height must be in reach),
    ``start_position`` (3 finite numbers, m; in reach and at least ``b / 2`` above the table) and
    ``release_height`` (m, in ``[0, b / 2]``, default 0: where a learner should hold the block before the
    release, this far above its resting goal; it is the spec's ``target_offset``, so a learner aims there,
    while ``desired_goal``, the reward and the distances stay those of the resting goal) and
    ``observe_command`` (``True``/``False``, default False: the observation includes the last command, see
    the module docstring) and ``level_weight`` (m per rad, finite, >= 0, default 0; needs
    ``observe_command``: the spec's cost asks for a gripper pointing down, see the module docstring). Numbers
    are real numbers and switches are bools (a numpy scalar of the same kind too): a wrong type raises
    ``TypeError``, a value out of range ``ValueError``.

    ``reset`` takes ``seed`` (``None`` or an integer >= 0) and ``options``, a dict with the keys
    ``n_blocks`` (an integer in ``[1, max_blocks]``), ``target`` (a tower goal, see
    :func:`tower_goal_rule`) and ``continue_tower`` (a bool), all optional; another key raises
    ``ValueError``. With ``continue_tower=True`` the world is not rebuilt: the block of the last episode,
    which must have been stacked, stays where it rests as the tower's new top, and the next block starts
    in the gripper (from a fresh start state and servo calibration), so that one tower is built block
    after block; ``n_blocks`` and ``target``, if given, must then be those of the grown tower.
    ``goal_spec.check_target`` applies the same tower-goal rule, so a learner's targets are checked before
    its first rollout.

    ## Parts

    ``scene`` (:class:`~spmt_rl.envs.lynx_scene.LynxScene`: the PyBullet client and bodies), ``servos``
    (:class:`~spmt_rl.envs.lynx_servos.ServoModel`), ``grip`` (:class:`~spmt_rl.envs.lynx_grip.Grip`) and
    ``vision`` (:class:`~spmt_rl.envs.lynx_vision.BlockVision`: ``camera``, ``depth_noise``, ``tracker``).
    """

    metadata = {"render_modes": ["human", "rgb_array", "depth_array"], "render_fps": 2}

    DT = 0.5  #: control period (s)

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
        release_height: float = 0.0,
        observe_command: bool = False,
        level_weight: float = 0.0,
    ):
        check.choice("render_mode", render_mode, tuple(self.metadata["render_modes"]), allow_none=True)
        check.choice("renderer", renderer, ("tiny", "egl", "auto"))
        if release_time is not None:
            check.real("release_time", release_time, "a finite number > 0 (s) or None (never release)", lambda v: v > 0)
        check.real("settle_time", settle_time, "a finite number >= 0 (s)", lambda v: v >= 0)
        check.real("move_duration", move_duration, f"a number in (0, {self.DT}] (s)", lambda v: 0 < v <= self.DT)
        check.flag("servo_noise", servo_noise)
        check.flag("depth_noise", depth_noise)
        check.flag("observe_command", observe_command)
        check.real("level_weight", level_weight, "a finite number >= 0 (m per rad)", lambda v: v >= 0)
        if level_weight and not observe_command:
            raise ValueError(f"level_weight={level_weight} needs observe_command=True: the pitch is read from the "
                             "commands in the state")
        check.real("cost_width", cost_width, "a finite number > 0 (m)", lambda v: v > 0)
        check.real("release_height", release_height, f"a finite number in [0, {B / 2}] (m)", lambda v: 0 <= v <= B / 2)
        n_max = len(BLOCK_COLOURS) - 1
        check.count("max_blocks", max_blocks, f"an integer in [1, {n_max}]", lambda v: 1 <= v <= n_max)
        tower_position = _point("tower_position", tower_position, 2, "2 numbers (x, y) in m")
        start_position = _point("start_position", start_position, 3, "3 numbers (x, y, z) in m")
        if not start_position[2] >= B / 2:
            raise ValueError(
                f"start_position {start_position.tolist()}: the block's centre must be at least b/2 = {B / 2} m "
                f"above the table (z >= {B / 2})"
            )
        self.render_mode = render_mode
        self.release_time = None if release_time is None else float(release_time)
        self.settle_time = float(settle_time)
        self.cost_width = float(cost_width)
        self.release_height = float(release_height)
        self.observe_command = bool(observe_command)
        self.level_weight = float(level_weight)
        self.max_blocks = int(max_blocks)
        self.tower_position = tower_position
        self.start_position = start_position
        self.start_cov = (B**2 / CHI2_3DOF_95) * np.eye(3)
        if kin.holding_configuration(self.start_position) is None:
            raise ValueError(f"start_position {self.start_position.tolist()} is out of the arm's reach")
        for z in ((1.5 * B), (self.max_blocks + 0.5) * B):
            if kin.inverse_kinematics(np.r_[self.tower_position, z]) is None:
                raise ValueError(
                    f"tower_position {self.tower_position.tolist()}: goal height {z:.3f} m out of reach"
                )

        lo, hi = np.array([-0.5, -0.5, -0.05]), np.array([0.6, 0.5, 0.6])
        box = spaces.Box(lo, hi, shape=(3,), dtype=np.float64)
        c = 4 if self.observe_command else 0  # command dims after the block position
        reach = np.full(c, COMMAND_REACH)
        state_box = spaces.Box(np.r_[lo, -reach], np.r_[hi, reach], shape=(3 + c,), dtype=np.float64)
        self.observation_space = spaces.Dict({"observation": state_box, "achieved_goal": box, "desired_goal": box})
        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)

        if self.observe_command:
            start_mean, start_cov = command_start_moments(self.start_position, self.start_cov, servo_noise)
        else:
            start_mean, start_cov = self.start_position, self.start_cov
        self.goal_spec = GoalEnvSpec(
            state_names=("block_x", "block_y", "block_z") + (COMMAND_NAMES if c else ()),
            angle_names=(),
            action_names=ACTION_NAMES,
            action_bound=np.ones(4),
            target_names=("goal_x", "goal_y", "goal_z"),
            target_embedding=np.vstack([np.eye(3), np.zeros((c, 3))]),
            target_offset=np.r_[0.0, 0.0, self.release_height, np.zeros(c)],
            goal_to_target=np.eye(3),
            cost_weight=self._cost_weight(c),
            cost_width=self.cost_width,
            dt=self.DT,
            start_mean=start_mean,
            start_cov=start_cov,
            command_names=COMMAND_NAMES if c else (),
            target_low=np.r_[self.tower_position, 1.5 * B],
            target_high=np.r_[self.tower_position, (self.max_blocks + 0.5) * B],
            target_rule=functools.partial(
                tower_goal_rule,
                tower_position=tuple(float(v) for v in self.tower_position),
                max_blocks=self.max_blocks,
            ),
        )

        self.vision = BlockVision(workspace=(lo, hi), depth_noise=depth_noise)
        self.scene = LynxScene(renderer=renderer, gui=render_mode == "human")
        self.vision.use_renderer(self.scene.renderer)
        self.servos = ServoModel(self.scene, noise=servo_noise, move_duration=move_duration)
        self.grip = Grip(self.scene)

    def _cost_weight(self, c: int) -> np.ndarray:
        """The spec's cost weight: the block position's squared distance, plus with commands in the state
        ``(level_weight * pitch)^2``, ``pitch = s (u_1 + u_2 + u_3)`` (``s`` rad per unit command)."""
        W = np.diag(np.r_[np.ones(3), np.zeros(c)])
        if c:
            v = np.r_[0.0, 1.0, 1.0, 1.0] * self.level_weight * kin.ACTION_SCALE_US * kin.RAD_PER_US
            W[3:, 3:] = np.outer(v, v)
        return W

    # ------------------------------------------------------------------ components
    @property
    def renderer(self) -> str:
        """The PyBullet renderer in use: ``"tiny"`` or ``"egl"``."""
        return self.scene.renderer

    @property
    def servo_noise(self) -> bool:
        """Whether the servos have calibration errors, backlash and jitter."""
        return self.servos.noise

    @property
    def move_duration(self) -> float:
        """Time (s) over which a command's set-points move to their targets."""
        return self.servos.move_duration

    @property
    def camera(self):
        """The :class:`~spmt_rl.envs.lynx_camera.KinectCamera` (of :attr:`vision`)."""
        return self.vision.camera

    @property
    def depth_noise(self):
        """The :class:`~spmt_rl.envs.lynx_camera.KinectDepthNoise` (of :attr:`vision`; ``None``: exact depth)."""
        return self.vision.depth_noise

    @property
    def tracker(self):
        """The :class:`~spmt_rl.envs.lynx_tracker.BlockTracker` (of :attr:`vision`)."""
        return self.vision.tracker

    @property
    def _client(self) -> int | None:
        """The PyBullet client id; ``None`` once closed."""
        scene = getattr(self, "scene", None)
        return None if scene is None else scene.client

    def _build_scene(self, q_start: np.ndarray) -> None:
        """(Re)create the whole world, the arm at ``q_start`` `(4,)` holding block ``n_blocks + 1``."""
        self.scene.load_arm(q_start, FINGER_CLOSED)
        self.servos.teleport(q_start)
        self.grip.close()
        self.servos.centre_wrist_rotate()
        self.grip.attach(self.scene.add_blocks(self._n_blocks, self.tower_position))
        self.scene.finish()

    def _grow_tower(self, q_start: np.ndarray) -> None:
        """The last released block becomes the tower's top; the arm at ``q_start`` `(4,)` holds the next one."""
        block = self.scene.grow_tower(q_start, FINGER_CLOSED)
        self.servos.teleport(q_start)
        self.grip.close()
        self.servos.centre_wrist_rotate()
        self.grip.attach(block)

    def _tower_to_continue(self, k: int | None) -> int:
        """The tower height of a ``continue_tower`` reset (the current one plus the placed block); raises
        ``ValueError`` where the last episode did not end with a stacked block or ``k`` disagrees."""
        if not (self.scene.built and self.grip.released and self._stacked):
            state = "no episode yet" if not self.scene.built else (
                "its block was not released" if not self.grip.released else "its block was not stacked")
            raise ValueError(f"continue_tower=True needs the last episode's block stacked on an intact tower "
                             f"({state}); reset without it to build a new tower")
        k_next = self._n_blocks + 1
        if k_next > self.max_blocks:
            raise ValueError(
                f"continue_tower=True: the tower already has {k_next} blocks, max_blocks={self.max_blocks}"
            )
        if k is not None and k != k_next:
            raise ValueError(f"continue_tower=True grows the tower to n_blocks={k_next}, but the options ask for {k}")
        return k_next

    def _teleport_arm(self, q: np.ndarray) -> None:
        """Put the controlled joints at angles ``q`` `(4,)` (and the held block with them) without dynamics.

        For tests and calibration only: the servos are told to hold ``q``; the servo state is reset.
        """
        q = np.asarray(q, dtype=np.float64)
        self.scene.set_arm(q)
        self.servos.teleport(q)
        self.grip.follow()
        self._command = kin.angles_to_action(q)

    def _sample_start(self, rng: np.random.Generator) -> np.ndarray:
        """Start configuration `(4,)`: the block at ``N(start_position, start_cov)``, resampled if out of reach."""
        L = np.linalg.cholesky(self.start_cov)
        for _ in range(100):
            q0 = kin.holding_configuration(self.start_position + L @ rng.standard_normal(3))
            if q0 is not None:
                return q0
        return kin.holding_configuration(self.start_position)

    # ------------------------------------------------------------------ observation
    def _track(self) -> None:
        """Observe: render the Kinect frame, track the block; remember the ground truth of that instant."""
        self._truth = self.block_position()
        self._tower_intact = self.scene.tower_stands()
        result = self.vision.observe(self.scene, BLOCK_COLOURS[self._n_blocks], self.np_random)
        self._tracked = result.found
        self._tracked_pixels = result.n_depth
        if result.found:
            self._estimate = result.position.copy()

    def block_position(self) -> np.ndarray:
        """Ground-truth centre `(3,)` (m) of the block that started in the gripper (evaluation only)."""
        return self.scene.block_position()

    def _obs(self) -> dict[str, np.ndarray]:
        state = np.r_[self._estimate, self._command] if self.observe_command else self._estimate.copy()
        return {
            "observation": state,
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
            "cost": float(saturating(d**2, self.cost_width)),
            "true_distance": float(np.linalg.norm(truth - self._goal)),
            "aim_distance": float(np.linalg.norm(self._estimate - self._goal - [0.0, 0.0, self.release_height])),
            "n_blocks": self._n_blocks,
            "time": self._time,
            "tower_intact": self._tower_intact,
            "released": self.grip.released,
            "stacked": self._stacked,
        }
        if self._rest_position is not None:
            info["rest_position"] = self._rest_position.copy()
        return info

    def _n_blocks_for_target(self, target) -> int:
        """The tower height whose goal is ``target`` `(3,)`; the spec's check (its tower-goal rule) raises otherwise."""
        t = self.goal_spec.check_target(target)
        return int(round(t[2] / B - 0.5))

    # ------------------------------------------------------------------ Gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if self._client is None:
            raise RuntimeError("the environment is closed")
        seed = check.seed(seed)
        options = check.options(options, ("n_blocks", "target", "continue_tower"))
        grow = check.flag("continue_tower", options.get("continue_tower", False))
        k = options.get("n_blocks")
        if k is not None:
            n = self.max_blocks
            accepted = f"an integer in [1, {n}] (the tower height; the gripper holds block n_blocks + 1)"
            k = check.count("n_blocks", k, accepted, lambda v: 1 <= v <= n)
        if options.get("target") is not None:  # the learners' convention: a goal position selects the tower
            k_t = self._n_blocks_for_target(options["target"])
            if k is not None and k != k_t:
                raise ValueError(f"target {options['target']} is the goal of n_blocks={k_t}, not {k}")
            k = k_t
        if grow:
            k = self._tower_to_continue(k)
        super().reset(seed=seed)
        if k is None:
            k = int(self.np_random.integers(1, self.max_blocks + 1))
        self._n_blocks = int(k)
        self.servos.calibrate(self.np_random)
        q_start = self._sample_start(self.np_random)
        self._command = kin.angles_to_action(q_start)  # what the arm was sent to reach the start
        if self.observe_command:  # ... and where this episode's calibration puts it
            q_start = self.servos.calibrated_angles(self._command)
        if grow:
            self._grow_tower(q_start)
        else:
            self._build_scene(q_start)
        self.servos.simulate(0.25)  # let the tower and the arm settle
        self._goal = np.array([*self.tower_position, (self._n_blocks + 0.5) * B])
        self._time = 0.0
        self._stacked = False
        self._rest_position: np.ndarray | None = None
        self._estimate = self.start_position.copy()  # fallback if the block is not seen at the start
        self._track()
        return self._obs(), self._info()

    def step(self, action):
        if self._client is None:
            raise RuntimeError("the environment is closed")
        if not self.scene.built:
            raise RuntimeError("call reset() before step()")
        a = self._check_action(action)
        self._command = a
        self.servos.command(a, self.np_random, self.DT)
        self._time = round(self._time + self.DT, 9)
        self._track()
        if self.release_time is not None and not self.grip.released and self._time >= self.release_time - 1e-9:
            self._release()
        obs, info = self._obs(), self._info()
        reward = -info["cost"]
        return obs, reward, False, False, info

    def _check_action(self, action) -> np.ndarray:
        a = check.real_array(
            "action", action, "4 real numbers (base, shoulder, elbow, wrist), shape (4,)", lambda s: s == (4,)
        )
        return np.clip(a, -1.0, 1.0)

    def _release(self) -> None:
        """Open the gripper, let the block drop and settle; record where it comes to rest."""
        self.grip.release()
        self.servos.simulate(self.settle_time)
        rest = self.block_position()
        self._rest_position = rest
        horizontal = np.linalg.norm(rest[:2] - self.tower_position)
        self._stacked = bool(
            horizontal < B / 2 and abs(rest[2] - self._goal[2]) < B / 4 and self.scene.tower_stands()
        )

    # ------------------------------------------------------------------ goal-env API (batched)
    def compute_reward(self, achieved_goal, desired_goal, info=None) -> np.ndarray:
        """``-(1 - exp(-|a - g|^2 / (2 w^2)))`` for goals of shape ``(..., 3)``; returns ``(...)``."""
        a = np.asarray(achieved_goal, dtype=np.float64)
        g = np.asarray(desired_goal, dtype=np.float64)
        d2 = np.sum((a - g) ** 2, axis=-1)
        return -saturating(d2, self.cost_width)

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
        if not self.scene.built:
            raise RuntimeError("call reset() before render()")
        if self.render_mode == "human":
            return None
        if self.render_mode == "depth_array":
            return self.vision.last_depth.astype(np.float32)
        return self.scene.render_overview()

    def close(self):
        scene = getattr(self, "scene", None)
        if scene is not None:
            scene.close()
