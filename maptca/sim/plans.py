"""Reference PA sequences of the LH tasks: per arm, in order, with the waits that coordinate the two arms.

The scripted operator performs these (the paper's "LH human demonstrations"), and evaluation counts PA
success against them. The planner (later) produces plans of the same shape.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property


@dataclass(frozen=True)
class PAStep:
    """One primitive action of a plan.

    Attributes:
        key: unique id, ``"{arm}/{pa}/{body}"``.
        arm, pa, body, target: who does what to which object, toward which target (or None).
        after: keys of steps (usually of the other arm) that must have finished first.
    """

    arm: str
    pa: str
    body: str
    target: str | None = None
    after: tuple[str, ...] = ()

    @cached_property
    def key(self) -> str:
        return f"{self.arm}/{self.pa}/{self.body}"


def _relocate(arm: str, body: str, target: str, after_move: tuple[str, ...] = ()) -> list[PAStep]:
    return [PAStep(arm, "grasp", body), PAStep(arm, "lift", body),
            PAStep(arm, "move", body, target, after=after_move), PAStep(arm, "release", body, target)]


REFERENCE_PLANS: dict[str, tuple[PAStep, ...]] = {
    # both arms pick at once; the right arm enters the shared bowl only after the left has released
    "lh1": tuple(_relocate("left", "obj_a", "bowl") + _relocate("right", "obj_b", "bowl", ("left/release/obj_a",))),
    "lh2": tuple(_relocate("left", "obj_a", "drawer")
                 + _relocate("right", "obj_b", "drawer", ("left/release/obj_a",))
                 + [PAStep("right", "push", "drawer", None, after=("right/release/obj_b",))]),
    # left: grasp-lift-move-hold-push (cup); right: grasp-lift-tilt-hold (kettle), as in the paper
    "lh3": (PAStep("left", "grasp", "cup"), PAStep("left", "lift", "cup"),
            PAStep("left", "move", "cup", "pour_spot"),
            PAStep("right", "grasp", "kettle"), PAStep("right", "lift", "kettle"),
            PAStep("right", "tilt", "kettle", "cup", after=("left/move/cup",)),
            PAStep("left", "hold", "cup", after=("left/move/cup",)),
            PAStep("right", "hold", "kettle", after=("right/tilt/kettle",)),
            PAStep("left", "push", "cup", "person_zone", after=("right/hold/kettle",))),
    "lh4": tuple(_relocate("left", "obj_a", "tray") + _relocate("right", "obj_b", "tray", ("left/release/obj_a",))
                 + [PAStep("left", "push", "tray", "serve_zone", after=("right/release/obj_b",))]),
}


def _mirrored(plan: tuple[PAStep, ...]) -> tuple[PAStep, ...]:
    """The same plan with the arms swapped (for a scene laid out mirror-image)."""
    other = {"left": "right", "right": "left"}

    def swap_key(k: str) -> str:
        arm, rest = k.split("/", 1)
        return f"{other[arm]}/{rest}"

    return tuple(PAStep(other[s.arm], s.pa, s.body, s.target, tuple(swap_key(k) for k in s.after)) for s in plan)


REFERENCE_PLANS["lh3_mirror"] = _mirrored(REFERENCE_PLANS["lh3"])


def reference_plan(task: str) -> tuple[PAStep, ...]:
    from maptca.sim.tasks import check_task

    check_task(task)
    return REFERENCE_PLANS[task]
