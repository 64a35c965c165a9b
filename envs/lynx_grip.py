"""The two-finger gripper: finger motors, grasp and release of the held block.

The held block is attached to the gripper by a fixed constraint between the block's centre and the
``grip_site`` link, with the fingers closed 0.5 mm clear of its faces (a foam block squeezed by the
gripper does not slip; a friction grip of a 4 g body is not stable in PyBullet). The constraint's force
is limited to :data:`GRIP_FORCE` (1 N, 25 times the block's weight), so the grip is compliant like foam:
pressed against the tower or the table, the block yields (and springs back) rather than transmitting the
servos' force. At the release the constraint is removed and the fingers open to :data:`FINGER_OPEN`.
"""

from __future__ import annotations

from spmt_rl.envs import lynx_kinematics as kin
from spmt_rl.envs.lynx_scene import LynxScene
from spmt_rl.envs.lynx_servos import drive

__all__ = ["FINGER_CLOSED", "FINGER_OPEN", "GRIP_FORCE", "Grip"]

FINGER_CLOSED = kin.BLOCK_SIZE / 2 + 0.0005  #: inner finger face from the gripper axis when holding (m)
FINGER_OPEN = 0.034  #: the same, open (m)
GRIP_FORCE = 1.0  #: maxForce of the grip constraint (N): 25 times the block weight
FINGERS = ("finger_left", "finger_right")


class Grip:
    """The gripper of the arm in ``scene`` and the block it holds.

    Attributes:
        block: body id of the held block (``None`` before the first :meth:`attach`).
        constraint: id of the grip constraint, ``None`` when nothing is held.
    """

    def __init__(self, scene: LynxScene):
        self.scene = scene
        self.block: int | None = None
        self.constraint: int | None = None

    @property
    def released(self) -> bool:
        """Whether no block is held (after :meth:`release`)."""
        return self.constraint is None

    def set_opening(self, opening: float) -> None:
        """Drive both fingers to ``opening`` (m from the gripper axis)."""
        for name in FINGERS:
            drive(self.scene, name, opening)

    def close(self) -> None:
        """Drive the fingers to the holding width :data:`FINGER_CLOSED`."""
        self.set_opening(FINGER_CLOSED)

    def attach(self, block: int) -> None:
        """Hold ``block`` (already centred on the grip site) with the force-limited fixed constraint."""
        s, p = self.scene, self.scene.p
        self.block = block
        self.constraint = p.createConstraint(
            s.arm,
            s.grip_link,
            block,
            -1,
            p.JOINT_FIXED,
            [0, 0, 0],
            [0, 0, 0],
            [0, 0, 0],
            physicsClientId=s.client,
        )
        p.changeConstraint(self.constraint, maxForce=GRIP_FORCE, physicsClientId=s.client)

    def release(self) -> None:
        """Remove the constraint and open the fingers; the block drops when the physics runs."""
        self.scene.p.removeConstraint(self.constraint, physicsClientId=self.scene.client)
        self.constraint = None
        self.set_opening(FINGER_OPEN)

    def follow(self) -> None:
        """Put the held block back on the grip site, e.g. after the arm was teleported (no-op once released)."""
        if not self.released:
            position, orientation = self.scene.grip_site_pose()
            self.scene.p.resetBasePositionAndOrientation(
                self.block, position, orientation, physicsClientId=self.scene.client
            )
