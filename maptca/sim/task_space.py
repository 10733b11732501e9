"""The task-space action layer: per arm an end-effector pose delta and a hand closure, mapped to the 44 joint
targets through IK. The operator devices and any policy that prefers task space use it.

Command layout, per arm (left then right): dx, dy, dz (m, world), drx, dry, drz (rad, world axis-angle),
closure in [0, 1]. 14 numbers in all.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from maptca.sim.geometry import mat_to_quat
from maptca.sim.ik import ArmIK
from maptca.sim.robot import ARMS, HAND_CLOSED, HAND_OPEN, arm_slice, hand_slice

CMD_PER_ARM = 7
CMD_DIM = 2 * CMD_PER_ARM
MAX_DPOS = 0.03     # m per control step (0.75 m/s at 25 Hz)
MAX_DROT = 0.15     # rad per control step


class TaskSpaceLayer:
    """Keeps a target pose and closure per arm; each command moves them and returns joint targets (44,)."""

    def __init__(self, model: mujoco.MjModel):
        self.ik = {arm: ArmIK(model, arm) for arm in ARMS}
        self.pos = {arm: np.zeros(3) for arm in ARMS}
        self.quat = {arm: np.array([1.0, 0, 0, 0]) for arm in ARMS}
        self.closure = {arm: 0.0 for arm in ARMS}
        # hand synergy per arm: closure keyframes (K,) and hand postures (K, 16), linearly interpolated
        self.synergy: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._synergy_changed = {arm: True for arm in ARMS}   # hand targets are recomputed only when needed
        for arm in ARMS:
            self.reset_synergy(arm)
        self.joints = np.zeros(2 * 22)
        self._tmp = np.zeros(4)

    def reset(self, joint_targets: np.ndarray) -> None:
        """Sets the target poses to where `joint_targets` (44,) put the hands."""
        self.joints = np.array(joint_targets, dtype=float)
        for arm in ARMS:
            p, R = self.ik[arm].forward(self.joints[arm_slice(arm)])
            self.pos[arm], self.quat[arm] = p, mat_to_quat(R)
            self.closure[arm] = 0.0
            self.reset_synergy(arm)

    def reset_synergy(self, arm: str) -> None:
        """The default closure map: open hand at 0, full power grasp (a fist when empty) at 1."""
        self.synergy[arm] = (np.array([0.0, 1.0]), np.stack([HAND_OPEN, HAND_CLOSED]))
        self._synergy_changed[arm] = True

    def set_synergy(self, arm: str, closures: np.ndarray, postures: np.ndarray) -> None:
        """Replaces one hand's closure -> posture map (a grasp-type preset, as on a teleoperation trigger)."""
        closures = np.asarray(closures, dtype=float)
        postures = np.asarray(postures, dtype=float)
        if closures.ndim != 1 or postures.shape != (len(closures), 16) or np.any(np.diff(closures) <= 0):
            raise ValueError(f"synergy needs increasing closures (K,) and postures (K, 16); got "
                             f"{closures.shape} and {postures.shape}")
        self.synergy[arm] = (closures, postures)
        self._synergy_changed[arm] = True

    def hand_targets(self, arm: str, closure: float) -> np.ndarray:
        c, P = self.synergy[arm]
        x = float(min(max(closure, c[0]), c[-1]))   # np.clip's arithmetic, without its overhead (every step)
        k = min(max(int(np.searchsorted(c, x)) - 1, 0), len(c) - 2)
        w = (x - c[k]) / (c[k + 1] - c[k])
        return (1 - w) * P[k] + w * P[k + 1]

    def set_pose(self, arm: str, pos: np.ndarray, quat: np.ndarray) -> bool:
        """Moves one arm's target to an absolute pose; False (and no change) when IK has no solution."""
        sl = arm_slice(arm)
        q = self.ik[arm].solve(self.joints[sl], pos, quat)
        if q is None:
            return False
        self.joints[sl] = q
        self.pos[arm], self.quat[arm] = np.array(pos, dtype=float), np.array(quat, dtype=float)
        return True

    def command(self, cmd: np.ndarray) -> np.ndarray:
        """Applies a 14-number command; returns the joint targets (44,)."""
        cmd = np.asarray(cmd, dtype=float)
        for k, arm in enumerate(ARMS):
            c = cmd[k * CMD_PER_ARM:(k + 1) * CMD_PER_ARM]
            dpos = c[:3]
            n = math.sqrt(dpos.dot(dpos))   # np.linalg.norm's own formula, without its call overhead (every step)
            if n > MAX_DPOS:
                dpos = dpos * (MAX_DPOS / n)
            drot = c[3:6]
            a = math.sqrt(drot.dot(drot))
            quat = self.quat[arm]
            if a > 1e-9:
                if a > MAX_DROT:
                    drot = drot * (MAX_DROT / a)
                dq = np.zeros(4)
                mujoco.mju_axisAngle2Quat(dq, drot / math.sqrt(drot.dot(drot)), min(a, MAX_DROT))
                mujoco.mju_mulQuat(self._tmp, dq, quat)
                quat = self._tmp.copy()
            if n > 0 or a > 1e-9:
                self.set_pose(arm, self.pos[arm] + dpos, quat)
            closure = float(np.clip(c[6], 0.0, 1.0))
            if closure != self.closure[arm] or self._synergy_changed[arm]:
                self.closure[arm] = closure
                self.joints[hand_slice(arm)] = self.hand_targets(arm, closure)
                self._synergy_changed[arm] = False
        return self.joints.copy()
