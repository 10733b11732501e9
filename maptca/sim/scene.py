"""Compiles a task scene: the task's MJCF from robot_models/ with the requested catalogue objects in its slots."""

from __future__ import annotations

import os
from pathlib import Path

import mujoco

from maptca.sim.objects import get_object

_GEOM_TYPES = {"sphere": mujoco.mjtGeom.mjGEOM_SPHERE, "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
               "box": mujoco.mjtGeom.mjGEOM_BOX, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER}
OBJECT_SLOTS = ("obj_a", "obj_b")
TABLE_TOP = 0.70


def models_dir() -> Path:
    """robot_models/ of this checkout (or $MAPTCA_MODELS)."""
    env = os.environ.get("MAPTCA_MODELS")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "robot_models"


def robot_model_path() -> Path:
    return models_dir() / "ur3_allegro_bimanual.xml"


def scene_path(task: str) -> Path:
    from maptca.sim.tasks import check_task

    check_task(task)
    return models_dir() / f"{task}.xml"


def compile_scene(task: str, objects: tuple[str, ...] = ()) -> mujoco.MjModel:
    """The compiled model of `task` with `objects` (catalogue names) in its object slots, in slot order.

    An empty `objects` keeps the scene file's own objects.
    """
    return scene_spec(task, objects).compile()


def scene_spec(task: str, objects: tuple[str, ...] = ()) -> mujoco.MjSpec:
    """The editable spec behind `compile_scene` (``spec.to_xml()`` gives the flattened scene)."""
    spec = mujoco.MjSpec.from_file(str(scene_path(task)))
    slots = [s for s in OBJECT_SLOTS if spec.body(s) is not None]
    if objects and len(objects) != len(slots):
        raise ValueError(f"task {task!r} has {len(slots)} object slots {slots}; got objects={list(objects)}")
    for slot, name in zip(slots, objects):
        obj = get_object(name)
        geom = spec.geom(f"{slot}_geom")
        geom.type = _GEOM_TYPES[obj.shape]
        geom.size = list(obj.size) + [0.0] * (3 - len(obj.size))
        geom.mass = obj.mass
        geom.rgba = list(obj.rgba)
        spec.body(slot).pos = [spec.body(slot).pos[0], spec.body(slot).pos[1], TABLE_TOP + obj.half_height + 0.001]
    return spec
