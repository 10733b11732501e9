"""What the rerun recordings share: the robot's link segments from joint positions, and writing a recording
file atomically."""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import mujoco
import numpy as np
import rerun as rr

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

    def log(self, rec: rr.RecordingStream, qpos: np.ndarray) -> None:
        """Logs both arms' links at `qpos` as ``world/robot/<arm>`` line strips."""
        for arm, segs in self.links(qpos).items():
            rec.log(f"world/robot/{arm}", rr.LineStrips3D(segs, colors=LINK_COLORS[arm], radii=0.008))


@contextmanager
def atomic_recording(out_path: str | Path, application_id: str) -> Iterator[rr.RecordingStream]:
    """A rerun recording stream saving to a hidden temp file beside `out_path`, renamed onto it when the block
    returns (a failed or killed write leaves the previous recording)."""
    out_path = Path(out_path).resolve()
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f".{out_path.name}.tmp-{os.getpid()}")
    rec = rr.RecordingStream(application_id)
    rec.save(str(tmp))
    try:
        yield rec
        rec.flush()
    finally:
        rec.disconnect()
    os.replace(tmp, out_path)
