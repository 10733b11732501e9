"""Grasp planning for the scripted operator: where the palm goes and how the thumb and fingers close.

The strategy is the prototype's lesson made general (see robot_models/README.md): a palm-down power grasp
with the hand's axis along the object's narrow side; the thumb is first placed behind the object's near side,
then the fingers wrap the far side and pull the object back against it (their targets are fully curled: the
force limit sets the squeeze), then the thumb presses to a tip target about 1.5 cm inside the object. Thumb targets come from a table of the
thumb's own forward kinematics in the palm frame, so they adapt to every object size.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import mujoco
import numpy as np

from maptca.sim.geometry import palm_down_quat
from maptca.sim.objects import ObjectSpec
from maptca.sim.robot import HAND_JOINTS

PALM_FACE = -0.02          # x of the palm face in the palm frame (palm faces -x)
SITE_IN_PALM = np.array([-0.058, 0.0, 0.012])   # the grasp site (robot_models/generate.py)
THUMB_J0, THUMB_J1 = 1.396, -0.105               # full opposition, twist that centres the thumb on the hand
NEAR_SIDE_Z = 0.02         # z (along the hand) where the object's near side sits, in reach of the thumb
CLEARANCE = 0.004          # palm face above the object top
THUMB_LINE_Y = 0.018       # y of the closed thumb tip: objects are centred on it so the thumb pushes through them
FINGERS_CLOSED = np.array([0.0, 1.45, 1.4, 1.2])
FINGERS_PRE = np.array([0.0, 0.1, 0.05, 0.05])


@dataclass(frozen=True)
class GraspPlan:
    """How one hand grasps one object.

    Attributes:
        yaw: heading of the hand axis (rad).
        quat: palm orientation (w, x, y, z) for the grasp site.
        site_pos: grasp-site position at the grasp (world).
        object_in_site: object centre relative to the grasp site, in the world frame.
        hand_pre, hand_fingers, hand_closed: (16,) hand joint targets of the three phases: thumb placed
            behind the object, fingers wrapped (pulling it back against the thumb), thumb pressed in.
    """

    yaw: float
    quat: np.ndarray
    site_pos: np.ndarray
    object_in_site: np.ndarray
    hand_pre: np.ndarray
    hand_fingers: np.ndarray
    hand_closed: np.ndarray


@lru_cache(maxsize=2)
def _thumb_table(side_sign: int) -> tuple[np.ndarray, np.ndarray]:
    """Thumb tip (x, z) in the palm frame over a grid of (j2, j3), at full opposition. Pure kinematics of the
    generated hand, evaluated on the robot model alone."""
    from maptca.sim.scene import robot_model_path

    m = mujoco.MjModel.from_xml_path(str(robot_model_path()))
    d = mujoco.MjData(m)
    side = "right" if side_sign < 0 else "left"
    jn = [f"{side}_th_j{k}" for k in range(4)]
    adr = [m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in jn]
    palm = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{side}_palm")
    tip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"{side}_th_tip")
    j2s = np.linspace(-0.18, 1.6, 46)
    j3s = np.linspace(-0.15, 1.7, 46)
    joints, tips = [], []
    for a in j2s:
        for b in j3s:
            d.qpos[adr] = [THUMB_J0, THUMB_J1, a, b]
            mujoco.mj_kinematics(m, d)
            R = d.xmat[palm].reshape(3, 3)
            p = R.T @ (d.site_xpos[tip] - d.xpos[palm])
            joints.append((a, b))
            tips.append((p[0], p[2]))
    return np.array(joints), np.array(tips)


def thumb_joints_for(tip_x: float, tip_z: float, side: str) -> np.ndarray:
    """(4,) thumb joints whose tip lands nearest (tip_x, tip_z) in the palm frame."""
    joints, tips = _thumb_table(-1 if side == "right" else 1)
    k = int(np.argmin((tips[:, 0] - tip_x) ** 2 + (tips[:, 1] - tip_z) ** 2))
    return np.array([THUMB_J0, THUMB_J1, *joints[k]])


def _hand(fingers: np.ndarray, thumb: np.ndarray) -> np.ndarray:
    h = np.concatenate([fingers, fingers, fingers, thumb])
    assert h.shape == (len(HAND_JOINTS),)
    return h


def grasp_yaw(obj: ObjectSpec, obj_yaw: float, radial: float) -> float:
    """Hand heading: along the object's narrow horizontal side, as near the arm's radial direction as the
    object's symmetry allows (round objects: radial)."""
    if obj.shape == "box" or obj.shape == "ellipsoid":
        hx, hy, _ = obj.half_extents
        if abs(hx - hy) > 1e-3:
            base = obj_yaw if hx < hy else obj_yaw + np.pi / 2
            cands = base + np.pi * np.arange(-3, 4)
            return float(cands[np.argmin(np.abs(cands - radial))])
    return float(radial)


def plan_grasp(obj: ObjectSpec, obj_pos: np.ndarray, obj_yaw: float, base_pos: np.ndarray,
               side: str, table_z: float, thumb_back: float = 0.0) -> GraspPlan:
    """Plans a palm-down power grasp of `obj` lying at (obj_pos, obj_yaw). `thumb_back` (m) sets the thumb's
    placed (pre) pose that much further behind the object's near side, for objects whose top its middle link
    would strike on the way down (`HANDLES` in `maptca.teleop.scripted`)."""
    radial = float(np.arctan2(obj_pos[1] - base_pos[1], obj_pos[0] - base_pos[0]))
    yaw = grasp_yaw(obj, obj_yaw, radial)
    quat = palm_down_quat(yaw)
    zdir = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    ydir = np.cross(zdir, [0.0, 0.0, 1.0])
    hx, hy, hz = obj.half_extents
    # half-width of the object along the hand axis
    dyaw = yaw - obj_yaw
    r_axis = abs(np.cos(dyaw)) * hx + abs(np.sin(dyaw)) * hy if obj.shape == "box" else min(hx, hy)
    top = obj_pos[2] + hz
    palm_face_z = top + CLEARANCE                       # world height of the palm face
    # object centre in the palm frame: below the palm face, near side at NEAR_SIDE_Z along the hand
    # the left hand mirrors the right through the palm x-z plane, so its thumb line is at -y
    thumb_y = THUMB_LINE_Y if side == "right" else -THUMB_LINE_Y
    centre_palm = np.array([PALM_FACE - CLEARANCE - hz, thumb_y, NEAR_SIDE_Z + r_axis])
    # world = site_pos + R (p_palm - site_in_palm); R maps palm x->world z, palm z->zdir, palm y->ydir
    off = centre_palm - SITE_IN_PALM
    object_in_site = off[0] * np.array([0, 0, 1.0]) + off[1] * ydir + off[2] * zdir
    site_pos = np.asarray(obj_pos, dtype=float) - object_in_site
    # thumb: behind the near side, its tip ~1 cm above the table, then 1.5 cm into the object at the depth of
    # its widest section (the equator for round objects, at most 5 cm below the palm face for tall ones)
    # palm-frame x of a world height h is h - (palm_face_z - PALM_FACE)
    depth_table = table_z + 0.012 - (palm_face_z - PALM_FACE)   # 1.2 cm above the table
    contact_x = max(PALM_FACE - CLEARANCE - min(hz, 0.05), depth_table)
    pre_x = max(contact_x - 0.01, depth_table)
    thumb_pre = thumb_joints_for(pre_x, NEAR_SIDE_Z - 0.018 - thumb_back, side)
    thumb_in = thumb_joints_for(contact_x, NEAR_SIDE_Z + 0.015, side)
    return GraspPlan(yaw=yaw, quat=quat, site_pos=site_pos, object_in_site=object_in_site,
                     hand_pre=_hand(FINGERS_PRE, thumb_pre), hand_fingers=_hand(FINGERS_CLOSED, thumb_pre),
                     hand_closed=_hand(FINGERS_CLOSED, thumb_in))

