"""LH teleoperation demos: whole LH tasks performed through the teleoperation module (the scripted operator on
the device interface, the stand-in for the paper's human operator), recorded in LH_demo's own format so that
the same loaders and trainers read both. Seen objects only; a failed recording is kept out of the dataset, as
a human operator would redo it."""

from __future__ import annotations

from maptca.baselines.handwritten import hand_written_reply
from maptca.planner.demo import LHDemo, record_demo
from maptca.sim.tasks import TASKS, check_task
from maptca.teleop.scripted import ScriptedOperator


def record_teleop_demo(task: str, seed: int) -> LHDemo:
    """One whole-task teleop demo of `task` (its seen objects) on the scene randomised from `seed`, scored by
    the task's hand-written reward."""
    check_task(task)
    return record_demo(task, TASKS[task].default_objects, hand_written_reply(task), seed,
                       lambda env, rng: ScriptedOperator(env))
