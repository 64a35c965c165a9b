"""The arm's hobby servos: normalised actions to joint set-points, and the motors that follow them.

Servo model
-----------
An action ``u`` `(4,)` in ``[-1, 1]`` commands the pulse widths ``1500 + 600 u`` us, which map to joint
angles as ``q = centre + (pulse - 1500) * pi / 2000 * gain + offset`` with per-episode calibration
errors (``offset ~ N(0, 1.5 deg)``, ``gain ~ N(1, 0.02)``), gear backlash (a dead zone of half-width
``U(0.25, 0.75) deg`` per servo: the output moves only when the command leaves it) and a per-command
jitter of 0.2 degrees. Each command is executed as a linear move over ``move_duration`` (0.35 s of the
0.5 s control period) by PyBullet ``POSITION_CONTROL`` with the servo's torque and speed limits
(``force`` and ``maxVelocity`` from the URDF's ``effort`` and ``velocity``: 0.6-2.4 N m, 4.5-5.2 rad/s).
Joint angles are never observed. :class:`ServoModel` holds that state (calibration, the gear
position) and steps the physics; :func:`drive` is the motor of any one joint, fingers included.
"""

from __future__ import annotations

import numpy as np

from spmt_rl.envs import lynx_kinematics as kin
from spmt_rl.envs.lynx_scene import SIM_DT, LynxScene

__all__ = ["POSITION_GAIN", "VELOCITY_GAIN", "ServoModel", "drive"]

POSITION_GAIN, VELOCITY_GAIN = 0.3, 1.0


def drive(scene: LynxScene, name: str, target: float, velocity: float = 0.0) -> None:
    """Set the position motor of joint ``name`` to ``target`` (rad, or m for a finger) at ``velocity``."""
    j, _, _, force, vmax = scene.joints[name]
    p = scene.p
    p.setJointMotorControl2(
        scene.arm,
        j,
        p.POSITION_CONTROL,
        targetPosition=float(target),
        targetVelocity=float(velocity),
        force=force,
        maxVelocity=vmax,
        positionGain=POSITION_GAIN,
        velocityGain=VELOCITY_GAIN,
        physicsClientId=scene.client,
    )


class ServoModel:
    """The four commanded servos (base, shoulder, elbow, wrist) of the arm in ``scene``.

    Args:
        scene: the world whose arm the servos drive.
        noise: calibration errors, backlash and jitter (False: ideal servos).
        move_duration: time (s) over which a command's set-point moves linearly to its target.

    Attributes:
        offset, gain, backlash: ``(4,)`` calibration of the episode (rad, 1, rad), see :meth:`calibrate`.
        gear: ``(4,)`` joint angles (rad) the gears were last commanded to.
    """

    OFFSET_STD = np.radians(1.5)
    GAIN_STD = 0.02
    BACKLASH = (np.radians(0.25), np.radians(0.75))  #: range of the dead-zone half-width
    JITTER_STD = np.radians(0.2)

    def __init__(self, scene: LynxScene, noise: bool = True, move_duration: float = 0.35):
        self.scene = scene
        self.noise = bool(noise)
        self.move_duration = float(move_duration)
        self.offset, self.gain, self.backlash = np.zeros(4), np.ones(4), np.zeros(4)
        self.gear: np.ndarray | None = None

    def calibrate(self, rng: np.random.Generator) -> None:
        """Draw the episode's calibration errors (offset, then gain, then backlash); ideal without noise."""
        if self.noise:
            self.offset = self.OFFSET_STD * rng.standard_normal(4)
            self.gain = 1.0 + self.GAIN_STD * rng.standard_normal(4)
            self.backlash = rng.uniform(*self.BACKLASH, size=4)
        else:
            self.offset, self.gain, self.backlash = np.zeros(4), np.ones(4), np.zeros(4)

    def calibrated_angles(self, action: np.ndarray) -> np.ndarray:
        """Joint angles `(4,)` (rad) an action `(4,)` maps to with this episode's calibration (offset and gain;
        no jitter, no backlash, no joint limits)."""
        pulse = kin.PULSE_MID_US + kin.ACTION_SCALE_US * np.asarray(action, dtype=np.float64)
        return kin.JOINT_CENTRE + (pulse - kin.PULSE_MID_US) * kin.RAD_PER_US * self.gain + self.offset

    def target(self, action: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Joint set-points `(4,)` (rad) the servos settle at for a clipped action `(4,)`.

        Applies calibration, jitter (drawn from ``rng`` when noisy) and backlash, then the joint limits;
        updates :attr:`gear`.
        """
        q = self.calibrated_angles(action)
        if self.noise:
            q = q + self.JITTER_STD * rng.standard_normal(4)
        g, h = self.gear, self.backlash  # backlash: the output follows the input with play +-h
        g = np.where(q > g + h, q - h, np.where(q < g - h, q + h, g))
        self.gear = np.clip(g, self.scene.q_low, self.scene.q_high)
        return self.gear.copy()

    def hold(self, q: np.ndarray, qdot: np.ndarray) -> None:
        """Set the four motors to angles ``q`` `(4,)` (rad) moving at ``qdot`` `(4,)` (rad/s)."""
        for name, target, vel in zip(kin.JOINT_NAMES, q, qdot, strict=True):
            drive(self.scene, name, target, vel)

    def centre_wrist_rotate(self) -> None:
        """Keep the (uncommanded) wrist-rotate servo at mid-pulse."""
        drive(self.scene, "wrist_rotate", 0.0)

    def teleport(self, q: np.ndarray) -> None:
        """Reset the gears to ``q`` `(4,)` (rad) and hold there (the joints themselves are set by the scene)."""
        self.gear = q.copy()
        self.hold(q, np.zeros(4))

    def command(self, action: np.ndarray, rng: np.random.Generator, seconds: float) -> None:
        """Execute one absolute command `(4,)`: its set-points, reached over ``move_duration`` of ``seconds``."""
        q_from = self.gear.copy()
        q_to = self.target(action, rng)
        self.simulate(seconds, q_from, q_to)

    def simulate(self, seconds: float, q_from: np.ndarray | None = None, q_to: np.ndarray | None = None) -> None:
        """Run the physics; with ``q_from``/``q_to`` `(4,)`, move the set-points linearly over ``move_duration``."""
        p, c = self.scene.p, self.scene.client
        n = int(round(seconds / SIM_DT))
        if q_from is None:
            for _ in range(n):
                p.stepSimulation(physicsClientId=c)
            return
        n_move = max(1, int(round(self.move_duration / SIM_DT)))
        rate = (q_to - q_from) / (n_move * SIM_DT)
        for k in range(n):
            if k < n_move:
                self.hold(q_from + (k + 1) / n_move * (q_to - q_from), rate)
            elif k == n_move:
                self.hold(q_to, np.zeros(4))
            p.stepSimulation(physicsClientId=c)
