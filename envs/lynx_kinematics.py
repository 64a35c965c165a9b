"""Geometry, servo map and closed-form kinematics of the simulated Lynxmotion AL5D arm.

The numbers here describe ``assets/lynx_al5d.urdf`` (a test checks that PyBullet's forward
kinematics of the URDF agrees with :func:`forward_kinematics`). Frames: the *table frame* has its
origin on the table top below the base-rotate axis, ``x`` forward, ``y`` left, ``z`` up (metres).

Joint angles (radians), in the URDF's convention where every link points straight up at zero:

========  ==============  ========================================================================
joint     servo mid-pulse meaning
========  ==============  ========================================================================
base      0               rotation about the vertical axis (positive turns ``+x`` toward ``+y``)
shoulder  0               tilt of the upper arm from vertical (positive leans forward)
elbow     pi/2            bend of the forearm relative to the upper arm (positive bends down/forward)
wrist     pi/2            bend of the gripper relative to the forearm
========  ==============  ========================================================================

At mid-pulse (1500 us on every servo) the upper arm is vertical, the forearm horizontal and the
gripper points straight down. Servo pulses map linearly onto the joint angle, 500-2500 us onto
``centre -/+ pi/2`` (a 180 degree hobby servo): :func:`pulse_to_angle`.

The block held in the gripper has its centre on the gripper axis, :data:`GRIP_DEPTH` from the wrist
pitch axis; :func:`forward_kinematics` returns that point, the quantity the environment tracks.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "ACTION_SCALE_US",
    "BASE_HEIGHT",
    "BLOCK_SIZE",
    "FOREARM",
    "GRIPPER_LENGTH",
    "GRIP_DEPTH",
    "JOINT_CENTRE",
    "JOINT_NAMES",
    "PULSE_MID_US",
    "RAD_PER_US",
    "UPPER_ARM",
    "action_to_angles",
    "angle_to_pulse",
    "angles_to_action",
    "forward_kinematics",
    "holding_configuration",
    "inverse_kinematics",
    "pulse_to_angle",
]

BLOCK_SIZE = 0.043  #: foam block edge length b (m)
BASE_HEIGHT = 0.067  #: shoulder pitch axis above the table (m)
UPPER_ARM = 0.146  #: shoulder to elbow axis (m)
FOREARM = 0.187  #: elbow to wrist pitch axis (m)
GRIPPER_LENGTH = 0.095  #: wrist pitch axis to finger tips (m)
GRIP_DEPTH = 0.078  #: wrist pitch axis to the centre of the held block (m)

#: the four servos the policy commands, in action order (URDF joint names)
JOINT_NAMES = ("base_rotate", "shoulder", "elbow", "wrist")
#: joint angle (rad) at the servo mid-pulse, per controlled joint
JOINT_CENTRE = np.array([0.0, 0.0, np.pi / 2, np.pi / 2])
PULSE_MID_US = 1500.0  #: servo mid-pulse (microseconds)
RAD_PER_US = np.pi / 2000.0  #: 500-2500 us span 180 degrees
ACTION_SCALE_US = 600.0  #: pulse offset of a normalised action u = +-1 (+-54 degrees)


def pulse_to_angle(pulse_us: np.ndarray) -> np.ndarray:
    """Nominal joint angles (rad) of the four servos for pulse widths (us), ``(..., 4) -> (..., 4)``."""
    return JOINT_CENTRE + (np.asarray(pulse_us, dtype=np.float64) - PULSE_MID_US) * RAD_PER_US


def angle_to_pulse(q: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pulse_to_angle`."""
    return PULSE_MID_US + (np.asarray(q, dtype=np.float64) - JOINT_CENTRE) / RAD_PER_US


def action_to_angles(u: np.ndarray) -> np.ndarray:
    """Nominal joint angles commanded by normalised actions ``u`` (pulse ``1500 + 600 u`` us)."""
    return pulse_to_angle(PULSE_MID_US + ACTION_SCALE_US * np.asarray(u, dtype=np.float64))


def angles_to_action(q: np.ndarray) -> np.ndarray:
    """Normalised action commanding joint angles ``q`` on ideal servos (inverse of ``action_to_angles``)."""
    return (angle_to_pulse(q) - PULSE_MID_US) / ACTION_SCALE_US


def forward_kinematics(q: np.ndarray) -> np.ndarray:
    """Centre of the held block in the table frame for joint angles ``q = (base, shoulder, elbow, wrist)``.

    Batched: ``(..., 4) -> (..., 3)``. The arm is planar after the base rotation: with cumulative
    pitch angles ``a1 = shoulder``, ``a2 = a1 + elbow``, ``a3 = a2 + wrist`` (measured from vertical),
    the radial distance and height are ``r = L1 sin a1 + L2 sin a2 + d sin a3`` and
    ``z = h + L1 cos a1 + L2 cos a2 + d cos a3``.
    """
    q = np.asarray(q, dtype=np.float64)
    phi, a1 = q[..., 0], q[..., 1]
    a2 = a1 + q[..., 2]
    a3 = a2 + q[..., 3]
    r = UPPER_ARM * np.sin(a1) + FOREARM * np.sin(a2) + GRIP_DEPTH * np.sin(a3)
    z = BASE_HEIGHT + UPPER_ARM * np.cos(a1) + FOREARM * np.cos(a2) + GRIP_DEPTH * np.cos(a3)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def inverse_kinematics(position: np.ndarray, gripper_pitch: float = np.pi) -> np.ndarray | None:
    """Joint angles that put the held block's centre at ``position`` with the gripper at a given pitch.

    ``gripper_pitch`` is the cumulative angle ``a3`` of the gripper from vertical (``pi``: pointing
    straight down, the stacking pose). Uses the elbow-up solution. Returns ``None`` when the point is
    out of reach or the solution violates the joint ranges of the servos (``centre -/+ pi/2``).
    """
    x, y, z = (float(v) for v in np.asarray(position, dtype=np.float64))
    phi = float(np.arctan2(y, x))
    r = float(np.hypot(x, y))
    # wrist pitch axis in the arm plane, relative to the shoulder axis
    wr = r - GRIP_DEPTH * np.sin(gripper_pitch)
    wz = z - GRIP_DEPTH * np.cos(gripper_pitch) - BASE_HEIGHT
    d2 = wr * wr + wz * wz
    c2 = (d2 - UPPER_ARM**2 - FOREARM**2) / (2 * UPPER_ARM * FOREARM)
    if not -1.0 <= c2 <= 1.0:
        return None
    elbow = float(np.arccos(c2))  # elbow-up: the forearm bends forward/down
    shoulder = float(
        np.arctan2(wr, wz) - np.arctan2(FOREARM * np.sin(elbow), UPPER_ARM + FOREARM * np.cos(elbow))
    )
    wrist = gripper_pitch - shoulder - elbow
    q = np.array([phi, shoulder, elbow, wrist])
    if np.any(np.abs(q - JOINT_CENTRE) > np.pi / 2 + 1e-9):
        return None
    return q


#: gripper tilts (rad from pointing down) tried by :func:`holding_configuration`, in order: outward first
HOLDING_TILTS = (0.0, -0.2, -0.4, -0.6, 0.2, 0.4)


def holding_configuration(position: np.ndarray) -> np.ndarray | None:
    """Joint angles `(4,)` that hold the block's centre at ``position`` `(3,)` with the gripper pointing down.

    Where that is out of reach the gripper is tilted (:data:`HOLDING_TILTS`, the tip outward first);
    ``None`` when no tilt reaches ``position``.
    """
    for tilt in HOLDING_TILTS:
        q = inverse_kinematics(position, np.pi + tilt)
        if q is not None:
            return q
    return None
