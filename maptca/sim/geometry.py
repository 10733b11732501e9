"""Small rotation helpers (w, x, y, z quaternions, as MuJoCo uses)."""

from __future__ import annotations

import mujoco
import numpy as np


def mat_to_quat(mat: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(mat, dtype=float).reshape(9))
    return q


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(quat, dtype=float))
    return m.reshape(3, 3)


def palm_down_quat(yaw: float, roll: float = 0.0) -> np.ndarray:
    """Orientation of a hand whose palm faces the table and whose fingers point along `yaw` (rad, world z).

    Palm frame: fingers along +z, palm face toward -x. `roll` turns the hand about its own axis (the pour).
    """
    z = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    x = np.array([0.0, 0.0, 1.0])
    y = np.cross(z, x)
    R = np.column_stack([x, y, z])
    if roll:
        c, s = np.cos(roll), np.sin(roll)
        R = R @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return mat_to_quat(R)


def quat_angle(q1: np.ndarray, q2: np.ndarray) -> float:
    """Angle (rad) between two orientations."""
    d = abs(float(np.dot(q1, q2)))
    return 2.0 * float(np.arccos(min(1.0, d)))


def yaw_of(quat: np.ndarray) -> float:
    """Heading of a body's x axis in the world x-y plane."""
    R = quat_to_mat(quat)
    return float(np.arctan2(R[1, 0], R[0, 0]))


def tilt_of(quat: np.ndarray) -> float:
    """Angle (rad) between a body's z axis and the world vertical."""
    R = quat_to_mat(quat)
    return float(np.arccos(np.clip(R[2, 2], -1.0, 1.0)))


def slerp(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions (shortest way round)."""
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + t * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - t) * theta) * q0 + np.sin(t * theta) * q1) / np.sin(theta)
