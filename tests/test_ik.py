"""The closed-form UR3 IK agrees with MuJoCo's kinematics of the generated arm."""

import mujoco
import numpy as np
import ur_analytic_ik

from maptca.sim.geometry import mat_to_quat, palm_down_quat, quat_angle
from maptca.sim.ik import ArmIK
from maptca.sim.robot import HOME_ARM
from maptca.sim.scene import compile_scene


def test_analytic_forward_kinematics_matches_the_mjcf_chain():
    m = compile_scene("lh1")
    ik = ArmIK(m, "right", site="grasp")
    d = ik.data
    base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "right_base")
    hand = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "right_hand")
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(-2.5, 2.5, 6)
        ik.forward(q)
        Rb, pb = d.xmat[base].reshape(3, 3), d.xpos[base]
        T = ur_analytic_ik.ur3.forward_kinematics(*q)
        np.testing.assert_allclose(Rb.T @ d.xmat[hand].reshape(3, 3), T[:3, :3], atol=1e-6)
        np.testing.assert_allclose(Rb.T @ (d.xpos[hand] - pb), T[:3, 3], atol=1e-6)


def test_solve_reaches_the_target_pose_and_stays_near_the_current_joints():
    m = compile_scene("lh1")
    for arm, y in (("left", 0.25), ("right", -0.25)):
        ik = ArmIK(m, arm)
        q0 = HOME_ARM[arm]
        target, quat = np.array([0.22, y, 0.76]), palm_down_quat(0.0)
        q = ik.solve(q0, target, quat)
        assert q is not None
        p, R = ik.forward(q)
        np.testing.assert_allclose(p, target, atol=1e-6)
        assert quat_angle(mat_to_quat(R), quat) < 1e-5
        # a small Cartesian step is a small joint step: no branch flip
        q2 = ik.solve(q, target + [0.01, 0, 0], quat)
        assert np.abs(q2 - q).max() < 0.1


def test_unreachable_targets_return_none():
    ik = ArmIK(compile_scene("lh1"), "right")
    assert ik.solve(HOME_ARM["right"], np.array([1.5, 0.0, 0.8]), palm_down_quat(0.0)) is None
