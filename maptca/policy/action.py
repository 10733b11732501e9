"""The policy's action: per arm an absolute target pose of the grasp site and a hand closure, converted to the
env's task-space command (a pose delta from the layer's current target, which the layer clips per step).

Layout, per arm (left then right): x, y, z (m, world), the first two columns of the target rotation matrix (the
continuous 6-D rotation representation of Zhou et al.; a palm-down hand sits near 180 degrees, where a rotation
vector jumps), closure. 20 numbers in all.

Why absolute targets rather than the command deltas the demos were recorded with: a cloned delta policy's
millimetre errors add up over hundreds of steps (measured in the README), while an absolute target is anchored
on what the policy sees (the objects' poses) and an error in one step does not carry into the next.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from maptca.sim.geometry import mat_to_quat, quat_to_mat
from maptca.sim.robot import ARMS
from maptca.sim.task_space import CMD_PER_ARM

PER_ARM = 10
ACTION_DIM = 2 * PER_ARM


def rot6d_to_mat(r6: np.ndarray) -> np.ndarray:
    """(6,) two columns -> (3, 3) rotation matrix by Gram-Schmidt.

    Written out on three-vectors (called twice per env step): `np.linalg.norm`, `np.cross` and `np.stack` cost
    more in call overhead than their arithmetic, and these are the same operations (the same numbers)."""
    a, b = r6[:3], r6[3:]
    x = a / max(math.sqrt(a.dot(a)), 1e-9)
    b = b - x.dot(b) * x
    y = b / max(math.sqrt(b.dot(b)), 1e-9)
    m = np.empty((3, 3))
    m[:, 0], m[:, 1] = x, y
    m[0, 2] = x[1] * y[2] - x[2] * y[1]
    m[1, 2] = x[2] * y[0] - x[0] * y[2]
    m[2, 2] = x[0] * y[1] - x[1] * y[0]
    return m


def pose_action(target_pose: np.ndarray, closure: np.ndarray) -> np.ndarray:
    """Actions (T, 20) from target poses (T, 2, 7) = per arm position and quaternion (w, x, y, z), and
    closures (T, 2)."""
    out = np.zeros((len(target_pose), ACTION_DIM), np.float32)
    for t in range(len(target_pose)):
        for k in range(len(ARMS)):
            R = quat_to_mat(target_pose[t, k, 3:7])
            out[t, k * PER_ARM:(k + 1) * PER_ARM] = [*target_pose[t, k, :3], *R[:, 0], *R[:, 1], closure[t, k]]
    return out


def command_from_action(action: np.ndarray, layer) -> np.ndarray:
    """The task-space command (14,) that moves `layer` (a `TaskSpaceLayer`) toward the action's targets."""
    cmd = np.zeros(2 * CMD_PER_ARM)
    qneg, qerr, rv = np.zeros(4), np.zeros(4), np.zeros(3)
    for k, arm in enumerate(ARMS):
        a = action[k * PER_ARM:(k + 1) * PER_ARM]
        c = cmd[k * CMD_PER_ARM:(k + 1) * CMD_PER_ARM]
        c[:3] = a[:3] - layer.pos[arm]
        mujoco.mju_negQuat(qneg, layer.quat[arm])
        mujoco.mju_mulQuat(qerr, mat_to_quat(rot6d_to_mat(a[3:9])), qneg)
        mujoco.mju_quat2Vel(rv, qerr, 1.0)
        c[3:6] = rv
        c[6] = a[9]
    return cmd
