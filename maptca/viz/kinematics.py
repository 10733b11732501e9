"""Robot link segments from joint positions, for drawing the robot in rerun recordings."""

from __future__ import annotations

import mujoco
import numpy as np

from maptca.sim.robot import ARMS, RobotIndex
from maptca.sim.scene import compile_scene

LINK_COLORS = {"left": (60, 130, 230), "right": (230, 110, 50)}


class RobotKinematics:
    """Robot link positions from joint positions, on the compiled scene of a task."""

    def __init__(self, task: str):
        self.model = compile_scene(task)
        self.data = mujoco.MjData(self.model)
        self.robot = RobotIndex.from_model(self.model)
        names = [mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(self.model.nbody)]
        self.bodies = {arm: [b for b, n in enumerate(names) if n.startswith(f"{arm}_")] for arm in ARMS}
        self.segments = {arm: [(int(self.model.body_parentid[b]), b) for b in ids
                               if int(self.model.body_parentid[b]) in ids] for arm, ids in self.bodies.items()}

    def links(self, qpos: np.ndarray) -> dict[str, np.ndarray]:
        """Per arm: (n_links, 2, 3) segments from each body to its child."""
        self.data.qpos[self.robot.qpos] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        x = self.data.xpos
        return {arm: np.array([[x[p], x[c]] for p, c in segs]) for arm, segs in self.segments.items()}
