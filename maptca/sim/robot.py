"""The robot's fixed joint and actuator order, its home pose and the hand synergy.

Order (used by every action and observation in the project):
    0-5    left arm   shoulder_pan, shoulder_lift, elbow, wrist_1, wrist_2, wrist_3
    6-21   left hand  index j0-j3, middle j0-j3, ring j0-j3, thumb j0-j3
    22-27  right arm
    28-43  right hand
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

ARMS = ("left", "right")
ARM_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
HAND_JOINTS = tuple(f"{f}_j{j}" for f in ("ff", "mf", "rf", "th") for j in range(4))
NUM_ARM, NUM_HAND = len(ARM_JOINTS), len(HAND_JOINTS)
PER_SIDE = NUM_ARM + NUM_HAND
NUM_ACTUATORS = 2 * PER_SIDE  # 44
JOINT_NAMES = tuple(f"{s}_{j}" for s in ARMS for j in ARM_JOINTS + HAND_JOINTS)

# Home: both hands palm-down 0.2 m above the table at (0.2, +-0.2), fingers pointing away from the shoulder, on
# the elbow-up, wrist-up IK branch that covers the table workspace (see robot_models/README.md).
HOME_ARM = {
    "left": np.array([-0.8933, -1.608, 2.4016, -0.7937, 0.8962, 1.5708]),
    "right": np.array([-0.4559, -1.608, 2.4016, -0.7937, 0.8962, 1.5708]),
}

# Hand synergy, per joint of HAND_JOINTS: the open posture and the closed power grasp. The thumb is kept in
# opposition (j0 high) and curls toward the fingers as the hand closes.
_FINGER_OPEN = [0.0, 0.05, 0.05, 0.05]
_FINGER_CLOSED = [0.0, 1.3, 1.2, 1.0]
_THUMB_OPEN = [1.35, 0.2, 0.1, 0.1]
_THUMB_CLOSED = [1.35, 0.5, 1.1, 1.0]
HAND_OPEN = np.array(_FINGER_OPEN * 3 + _THUMB_OPEN)
HAND_CLOSED = np.array(_FINGER_CLOSED * 3 + _THUMB_CLOSED)
_SYNERGY = HAND_CLOSED - HAND_OPEN
_SYNERGY_NORM2 = float(np.dot(_SYNERGY, _SYNERGY))


def hand_closure(hand_qpos: np.ndarray) -> float:
    """How far a hand's 16 joints (`HAND_JOINTS` order) are along the synergy from `HAND_OPEN` (0) to `HAND_CLOSED`
    (1): the projection of the posture on that line (a hand wrapped round an object stops short of 1)."""
    return float(np.dot(np.asarray(hand_qpos, float) - HAND_OPEN, _SYNERGY) / _SYNERGY_NORM2)


def arm_slice(arm: str) -> slice:
    """Slice of the 44-vector that holds one arm's 6 joints."""
    k = check_arm(arm)
    return slice(k * PER_SIDE, k * PER_SIDE + NUM_ARM)


def hand_slice(arm: str) -> slice:
    """Slice of the 44-vector that holds one hand's 16 joints."""
    k = check_arm(arm)
    return slice(k * PER_SIDE + NUM_ARM, (k + 1) * PER_SIDE)


def check_arm(arm: str) -> int:
    if arm not in ARMS:
        raise ValueError(f"unknown arm {arm!r}; valid arms: {list(ARMS)}")
    return ARMS.index(arm)


def _as_index(addresses: list[int]) -> np.ndarray | slice:
    """A slice when the addresses are consecutive (a view, cheaper on the step path), else an index array."""
    a = np.asarray(addresses, dtype=int)
    if np.array_equal(a, np.arange(a[0], a[0] + len(a))):
        return slice(int(a[0]), int(a[0]) + len(a))
    return a


@dataclass(frozen=True)
class RobotIndex:
    """Addresses of the robot's joints and actuators in one compiled model (scenes differ in objects), in
    JOINT_NAMES order: slices where consecutive (the generated scenes put the robot first), else arrays."""

    qpos: np.ndarray | slice       # (44,) qpos addresses
    dof: np.ndarray | slice        # (44,) qvel addresses
    actuator: np.ndarray | slice   # (44,) actuator ids

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> "RobotIndex":
        jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINT_NAMES]
        aids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in JOINT_NAMES]
        if min(jids) < 0 or min(aids) < 0:
            missing = [n for n, j, a in zip(JOINT_NAMES, jids, aids) if j < 0 or a < 0]
            raise ValueError(f"model lacks robot joints/actuators: {missing[:5]}")
        return cls(qpos=_as_index(model.jnt_qposadr[jids].tolist()), dof=_as_index(model.jnt_dofadr[jids].tolist()),
                   actuator=_as_index(aids))


def home_qpos() -> np.ndarray:
    """The 44 joint positions of the home pose."""
    q = np.zeros(NUM_ACTUATORS)
    for arm in ARMS:
        q[arm_slice(arm)] = HOME_ARM[arm]
        q[hand_slice(arm)] = HAND_OPEN
    return q
