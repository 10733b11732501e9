"""The ``scene`` asset: one compiled MuJoCo scene per scene variant (partition)."""

# No `from __future__ import annotations` here: Dagster checks the `context` annotation at definition time and
# rejects it as a string.
import hashlib

import mujoco
from dagster import AssetExecutionContext, DataVersion, MaterializeResult, MetadataValue, asset

from assets_defs.code_version import code_version_of
from assets_defs.partitions import variant_partitions
from assets_defs.resources import Storage
from maptca.sim import scene as sim_scene
from maptca.sim.objects import get_object
from maptca.sim.robot import NUM_ACTUATORS
from maptca.sim.tasks import check_task, variant

MJB_NAME, XML_NAME = "scene.mjb", "scene.xml"
SCENE_CODE_VERSION = code_version_of("maptca.sim.scene", "maptca.sim.objects", "maptca.sim.tasks",
                                     "maptca.sim.robot", extra_files=["robot_models/*.xml"])


@asset(partitions_def=variant_partitions, code_version=SCENE_CODE_VERSION, group_name="sim", kinds={"mujoco"})
def scene(context: AssetExecutionContext, storage: Storage) -> MaterializeResult:
    """Compiled MuJoCo task scene (robot, table, fixtures, objects) of one LH task variant, as MJB and flat XML."""
    task, objects = variant(context.partition_key)
    spec = sim_scene.scene_spec(task, objects)
    xml = spec.to_xml()
    model = spec.compile()
    if model.nu != NUM_ACTUATORS:
        raise ValueError(f"scene {context.partition_key!r} has nu={model.nu} actuators; expected {NUM_ACTUATORS}")
    with storage.atomic_dir("scene", context.partition_key) as tmp:
        mujoco.mj_saveModel(model, str(tmp / MJB_NAME), None)
        (tmp / XML_NAME).write_text(xml)
        mjb_hash = hashlib.sha256((tmp / MJB_NAME).read_bytes()).hexdigest()[:16]
    out = storage.path("scene", context.partition_key)
    return MaterializeResult(
        data_version=DataVersion(mjb_hash),
        metadata={
            "path": MetadataValue.path(str(out)),
            "mjb": MetadataValue.path(str(out / MJB_NAME)),
            "xml": MetadataValue.path(str(out / XML_NAME)),
            "task": task,
            "request": check_task(task).request,
            "objects": MetadataValue.json(list(objects)),
            "nq": model.nq, "nv": model.nv, "nu": model.nu, "ngeom": model.ngeom, "nbody": model.nbody,
            "object_table": MetadataValue.md(_objects_table(objects)),
        },
    )


def _objects_table(objects: tuple[str, ...]) -> str:
    """Markdown table of the slot objects (the scene file's own objects when there are none)."""
    if not objects:
        return "No catalogue objects: the scene keeps its own objects."
    rows = ["| slot | name | kind | shape | mass [kg] |", "|---|---|---|---|---|"]
    for slot, name in zip(sim_scene.OBJECT_SLOTS, objects):
        o = get_object(name)
        rows.append(f"| {slot} | {o.name} | {o.kind} | {o.shape} | {o.mass:g} |")
    return "\n".join(rows)
