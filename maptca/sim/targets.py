"""Target regions of the task scenes (bowl, drawer, tray, zones), read from the live simulation state."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

TARGETS = ("bowl", "drawer", "tray", "serve_zone", "person_zone", "cup", "pour_spot")
POUR_HEIGHT = 0.10                   # cup bottom above the table while pouring
# containers that slide on the table: the operator lets go into them gently (opens part-way, rises, then opens
# fully: `maptca.teleop.scripted.ScriptedOperator._let_go`), as straightening the fingers would shove them
MOVABLE_CONTAINERS = ("drawer", "tray")


@dataclass(frozen=True)
class Region:
    """A target region: centre (3,), half extents along its x/y (or a radius), floor and top heights, and
    the height a carried object must clear to get in (a drawer's front stands above its walls)."""

    centre: np.ndarray
    half: tuple[float, float] | None
    radius: float | None
    yaw: float
    floor: float
    top: float
    clear: float = 0.0

    @property
    def entry_height(self) -> float:
        return max(self.top, self.clear)

    def contains_xy(self, p: np.ndarray, margin: float = 0.0) -> bool:
        d = np.asarray(p[:2]) - self.centre[:2]
        if self.radius is not None:
            return float(np.hypot(*d)) <= self.radius - margin
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        lx, ly = c * d[0] + s * d[1], -s * d[0] + c * d[1]
        return abs(lx) <= self.half[0] - margin and abs(ly) <= self.half[1] - margin

    def contains(self, p: np.ndarray, margin: float = 0.0) -> bool:
        return self.contains_xy(p, margin) and self.floor - 0.01 <= p[2] <= self.top + 0.03


def _yaw(xmat: np.ndarray) -> float:
    return float(np.arctan2(xmat[3], xmat[0]))


def region(model: mujoco.MjModel, data: mujoco.MjData, target: str, table_z: float) -> Region:
    """The region of `target` now (drawer and tray move)."""
    def body(name):
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        if i < 0:
            raise ValueError(f"target {target!r} is not in this scene")
        return i
    if target == "bowl":
        b = body("bowl")
        return Region(data.xpos[b].copy(), None, 0.065, 0.0, table_z, table_z + 0.045)
    if target == "drawer":
        b = body("drawer")
        front = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "drawer_front")
        front_top = float(data.geom_xpos[front][2] + model.geom_size[front][2])
        return Region(data.xpos[b].copy(), (0.075, 0.12), None, _yaw(data.xmat[b]), data.xpos[b][2],
                      data.xpos[b][2] + 0.06, clear=front_top)
    if target == "tray":
        b = body("tray")
        return Region(data.xpos[b].copy(), (0.08, 0.115), None, _yaw(data.xmat[b]), data.xpos[b][2] - 0.005,
                      data.xpos[b][2] + 0.02)
    if target in ("serve_zone", "person_zone"):
        b = body(target)
        g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, target)
        return Region(data.xpos[b].copy(), None, float(model.geom_size[g][0]), 0.0, table_z, table_z + 0.3)
    if target == "cup":
        b = body("cup")
        return Region(data.xpos[b].copy(), None, 0.03, 0.0, data.xpos[b][2], data.xpos[b][2] + 0.2)
    if target == "pour_spot":   # where the cup is held while the kettle pours: a site of the LH#3 scenes
        site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "pour_spot")
        if site < 0:
            raise ValueError(f"target {target!r} is not in this scene")
        return Region(data.site_xpos[site].copy(), None, 0.055, 0.0, table_z, table_z + 0.4)
    raise ValueError(f"unknown target {target!r}; valid targets: {list(TARGETS)}")
