"""Name -> id lookups of one compiled scene, resolved once (the step loop never searches names)."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from maptca.sim.robot import ARMS, RobotIndex


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    return mujoco.mj_name2id(model, kind, name)


@dataclass
class SceneHandles:
    """Ids the env, the predicates and the operator use."""

    robot: RobotIndex
    table_z: float
    task_bodies: tuple[str, ...]          # bodies whose 6-DoF pose is observed, in observation order
    body_id: dict[str, int]
    free_qpos: dict[str, int]             # body -> qpos address of its free joint
    free_dof: dict[str, int]
    thumb_geoms: dict[str, np.ndarray]    # arm -> geom ids
    finger_geoms: dict[str, np.ndarray]
    hand_geoms: dict[str, np.ndarray]     # every geom of the hand (palm, fingers, thumb)
    robot_geoms: dict[str, np.ndarray]    # every geom of that side (arm and hand)
    body_geoms: dict[str, np.ndarray]     # task body -> its geoms
    site_id: dict[str, int]
    drawer_qpos: int                      # -1 when the scene has no drawer
    drawer_dof: int

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> "SceneHandles":
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(model.ngeom)]
        def geoms_with(prefixes):
            return np.array([g for g, n in enumerate(names) if any(n.startswith(p) for p in prefixes)], dtype=int)

        candidates = ("obj_a", "obj_b", "kettle", "cup", "tray", "drawer", "bowl", "cabinet")
        task_bodies = tuple(b for b in candidates if _id(model, mujoco.mjtObj.mjOBJ_BODY, b) >= 0)
        body_id = {b: _id(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in task_bodies}
        for arm in ARMS:
            body_id[f"{arm}_palm"] = _id(model, mujoco.mjtObj.mjOBJ_BODY, f"{arm}_palm")
            body_id[f"{arm}_base"] = _id(model, mujoco.mjtObj.mjOBJ_BODY, f"{arm}_base")
        free_qpos, free_dof = {}, {}
        for b in task_bodies:
            j = _id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{b}_free")
            if j >= 0:
                free_qpos[b] = int(model.jnt_qposadr[j])
                free_dof[b] = int(model.jnt_dofadr[j])
        body_geoms = {b: np.flatnonzero(model.geom_bodyid == body_id[b]) for b in task_bodies}
        sites = {}
        for s in range(model.nsite):
            sites[mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, s)] = s
        dj = _id(model, mujoco.mjtObj.mjOBJ_JOINT, "drawer_slide")
        table = _id(model, mujoco.mjtObj.mjOBJ_GEOM, "table_top")
        if table < 0:
            raise ValueError("scene has no 'table_top' geom")
        # the table geom sits in a body at the table's centre height
        table_z = float(model.body_pos[model.geom_bodyid[table]][2] + model.geom_size[table][2])
        return cls(
            robot=RobotIndex.from_model(model), table_z=table_z,
            task_bodies=tuple(b for b in task_bodies if b not in ("bowl", "cabinet")),
            body_id=body_id, free_qpos=free_qpos, free_dof=free_dof,
            thumb_geoms={a: geoms_with([f"{a}_th_"]) for a in ARMS},
            finger_geoms={a: geoms_with([f"{a}_ff_", f"{a}_mf_", f"{a}_rf_"]) for a in ARMS},
            hand_geoms={a: geoms_with([f"{a}_th_", f"{a}_ff_", f"{a}_mf_", f"{a}_rf_", f"{a}_palm"]) for a in ARMS},
            robot_geoms={a: geoms_with([f"{a}_"]) for a in ARMS},
            body_geoms=body_geoms, site_id=sites,
            drawer_qpos=int(model.jnt_qposadr[dj]) if dj >= 0 else -1,
            drawer_dof=int(model.jnt_dofadr[dj]) if dj >= 0 else -1,
        )
