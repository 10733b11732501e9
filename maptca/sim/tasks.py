"""The four long-horizon tasks of the paper's Table I and their scene variants (the partitions)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from maptca.sim.objects import SEEN, UNSEEN

PRIMITIVE_ACTIONS = ("grasp", "release", "pull", "push", "hold", "lift", "move", "tilt")
PA_DESCRIPTIONS = {
    "grasp": "Grasp Object", "release": "Release Object", "pull": "Pull Object", "push": "Push Object",
    "hold": "Hold Object", "lift": "Lift Object", "move": "Move Object", "tilt": "Tilt Object",
}


@dataclass(frozen=True)
class TaskSpec:
    """One LH task.

    Attributes:
        name: ``"lh1"`` .. ``"lh4"``.
        request: the human request T_d (Table I).
        object_kind: catalogue kind of its slot objects (``None`` for LH#3's fixed kettle and cup).
        default_objects: seen objects placed in the slots by default.
        slot_arms: which arm handles each slot object.
        fixtures: named fixtures (for Env_d).
    """

    name: str
    request: str
    object_kind: str | None
    default_objects: tuple[str, ...]
    slot_arms: tuple[str, ...]
    fixtures: tuple[str, ...] = field(default_factory=tuple)

    def scene_objects(self, objects: Sequence[str] = ()) -> tuple[str, ...]:
        """The slot objects of a scene of this task: `objects`, or () for the task's own."""
        return tuple(objects) or self.default_objects


TASKS: dict[str, TaskSpec] = {
    "lh1": TaskSpec("lh1", "Relocate two objects in the bowl.", "fruit", ("apple", "orange"),
                    ("left", "right"), ("bowl",)),
    "lh2": TaskSpec("lh2", "Pick up two objects, relocate them into the drawer, and then push the drawer door.",
                    "household", ("box", "soap"), ("left", "right"), ("cabinet", "drawer")),
    "lh3": TaskSpec("lh3", "Pick up a kettle and a cup, pour water into the cup, and push it to the person.",
                    None, (), (), ("kettle", "cup", "person_zone")),
    # LH#3 with the sides swapped (the left arm pours, the right holds the cup): not a task of Table I, a scene
    # for recording left-handed tilts in the DPA
    "lh3_mirror": TaskSpec("lh3_mirror", "Pick up a kettle and a cup, pour water into the cup, and push it to the person.",
                           None, (), (), ("kettle", "cup", "person_zone")),
    "lh4": TaskSpec("lh4", "Relocate two objects in the tray, and push serve.", "fruit", ("peach", "pear"),
                    ("left", "right"), ("tray", "serve_zone")),
}

LH_TASKS = ("lh1", "lh2", "lh3", "lh4")   # the long-horizon tasks of Table I

# The Dagster partitions: each task with its seen objects, and LH#1/LH#2 with held-out objects.
VARIANTS: dict[str, tuple[str, tuple[str, ...]]] = {
    "lh1": ("lh1", TASKS["lh1"].default_objects),
    "lh2": ("lh2", TASKS["lh2"].default_objects),
    "lh3": ("lh3", ()),
    "lh4": ("lh4", TASKS["lh4"].default_objects),
    "lh1_unseen": ("lh1", UNSEEN["fruit"]),
    "lh2_unseen": ("lh2", UNSEEN["household"]),
}


def check_task(task: str) -> TaskSpec:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {sorted(TASKS)}")
    return TASKS[task]


def variant(name: str) -> tuple[str, tuple[str, ...]]:
    """(task, objects) of a scene variant such as ``"lh1_unseen"``."""
    if name not in VARIANTS:
        raise ValueError(f"unknown scene variant {name!r}; valid variants: {sorted(VARIANTS)}")
    return VARIANTS[name]


def seen_objects(kind: str) -> tuple[str, ...]:
    return SEEN[kind]
