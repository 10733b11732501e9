"""Inverse kinematics for one UR3 arm, to a pose of a site on its hand.

The UR3 has a closed-form IK (8 branches): `ur_analytic_ik` solves it in C++ (about 25 us) from the same
standard DH parameters the MJCF is written from. Of the branches we take the one nearest the current joints
(the library's own nearest-branch search, falling back to all 8 when that one breaks a limit after unwrapping
each joint by 2 pi), so Cartesian motions stay on one branch and never flip
the wrist. A test checks that the analytic forward kinematics and MuJoCo's agree.
"""

from __future__ import annotations

import mujoco
import numpy as np
import ur_analytic_ik

from maptca.sim.geometry import quat_to_mat
from maptca.sim.robot import ARM_JOINTS, check_arm

TWO_PI = 2 * np.pi
# joint-space distance used to pick the branch nearest the current joints (wrists count less)
_BRANCH_WEIGHTS = np.array([1, 1, 1, 0.5, 0.5, 0.3])


class ArmIK:
    """IK and FK for one arm of a compiled scene.

    Args:
        model: the compiled scene.
        arm: ``"left"`` or ``"right"``.
        site: suffix of the controlled site on the hand (``"grasp"`` by default).
    """

    def __init__(self, model: mujoco.MjModel, arm: str, site: str = "grasp"):
        check_arm(arm)
        self.model = model
        self.data = mujoco.MjData(model)
        self.site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"{arm}_{site}")
        if self.site_id < 0:
            raise ValueError(f"model has no site {arm}_{site!r}")
        jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{arm}_{j}") for j in ARM_JOINTS]
        self.qadr = model.jnt_qposadr[jids]
        self.lo = model.jnt_range[jids, 0]
        self.hi = model.jnt_range[jids, 1]
        self._lo_list, self._hi_list = self.lo.tolist(), self.hi.tolist()
        mujoco.mj_kinematics(model, self.data)
        base = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{arm}_base")
        hand = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{arm}_hand")
        self.base_R = self.data.xmat[base].reshape(3, 3).copy()
        self.base_p = self.data.xpos[base].copy()
        # The site's fixed pose in the flange (hand body) frame; the flange target is site target * inverse.
        Rh = self.data.xmat[hand].reshape(3, 3)
        Rs = self.data.site_xmat[self.site_id].reshape(3, 3)
        self.site_in_flange_R = Rh.T @ Rs
        self.site_in_flange_p = Rh.T @ (self.data.site_xpos[self.site_id] - self.data.xpos[hand])
        self._T = np.eye(4)            # flange target in the base frame, reused between calls
        self._quat_key: tuple | None = None
        self._site_offset = np.zeros(3)

    def forward(self, q_arm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Site position (3,) and rotation matrix (3, 3) in the world for arm joints q_arm (6,)."""
        self.data.qpos[self.qadr] = q_arm
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site_id].copy(), self.data.site_xmat[self.site_id].reshape(3, 3).copy()

    def solve(self, q_arm: np.ndarray, pos: np.ndarray, quat: np.ndarray) -> np.ndarray | None:
        """Joint solution (6,) nearest q_arm that puts the site at (pos, quat), or None when unreachable."""
        T = self._T
        quat_key = tuple(quat)
        if quat_key != self._quat_key:   # Cartesian moves mostly keep the orientation: reuse its rotation part
            R_fl = quat_to_mat(quat) @ self.site_in_flange_R.T
            T[:3, :3] = self.base_R.T @ R_fl
            self._site_offset = R_fl @ self.site_in_flange_p + self.base_p
            self._quat_key = quat_key
        T[:3, 3] = self.base_R.T @ (np.asarray(pos, dtype=float) - self._site_offset)
        # fast path: the library's own nearest branch (8 us), accepted when it unwraps into the joint limits
        closest = ur_analytic_ik.ur3.inverse_kinematics_closest(T, *q_arm)
        if not closest:
            return None
        q = self._unwrap_one(closest[0], q_arm)
        if q is not None:
            return q
        sols = np.asarray(ur_analytic_ik.ur3.inverse_kinematics(T), dtype=float).reshape(-1, 6)   # (<=8, 6)
        q = self._unwrap(sols[np.all(np.isfinite(sols), axis=1)], q_arm)
        if len(q) == 0:
            return None
        cost = ((q - q_arm) ** 2 * _BRANCH_WEIGHTS).sum(axis=1)
        return q[int(np.argmin(cost))]

    def _unwrap_one(self, sol, q_arm: np.ndarray) -> np.ndarray | None:
        """`_unwrap` for one solution in plain floats: six joints are cheaper as scalars than as arrays, and
        this runs twice every control step."""
        out = []
        for s_j, q_j, lo, hi in zip(sol.tolist(), q_arm.tolist(), self._lo_list, self._hi_list):
            v = q_j + (s_j - q_j + np.pi) % TWO_PI - np.pi
            if v < lo:
                v += TWO_PI
            elif v > hi:
                v -= TWO_PI
            if not lo <= v <= hi:
                return None
            out.append(v)
        return np.array(out)

    def _unwrap(self, sols: np.ndarray, q_arm: np.ndarray) -> np.ndarray:
        """Each solution (K, 6) moved joint-wise to the 2-pi copy nearest q_arm and folded back into the limits
        when that copy lies past one; those that still break a limit are dropped."""
        q = q_arm + (sols - q_arm + np.pi) % TWO_PI - np.pi
        q = np.where(q < self.lo, q + TWO_PI, q)
        q = np.where(q > self.hi, q - TWO_PI, q)
        return q[((q >= self.lo) & (q <= self.hi)).all(axis=1)]
