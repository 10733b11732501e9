"""The baselines' fixed task definition: the reference plan of each LH task with a hand-written dense reward.

What a person writes once per LH task before training a policy on LH teleoperation demos (the paper's TCA and
DA-MAT baselines). It has the form of eq. (2) so that the same compiler scores it, but nothing in it comes
from the planner or from the objects: the goals are fixed offsets chosen by hand on the task's seen scene as
it is laid out at `LAYOUT_SEED`, the same numbers for every object (no grasp height from an affordance, no
object-specific lift or drop height) and for every randomised scene. That is the difference the paper tests
on unseen objects: R_LLM is re-derived from the new objects' affordances, this reward is not.
"""

from __future__ import annotations

import functools

from maptca.planner.schema import Goal, PlannerReply, PlanStep, RewardTerm
from maptca.sim.plans import reference_plan
from maptca.sim.tasks import LH_TASKS

LAYOUT_SEED = 0        # the scene the reward's world goals were read off, once
STEP_SECONDS = 4.0     # a nominal duration per PA (the plan's schema wants one; nothing times out on it)
LIFT_HEIGHT = 0.12     # m above where the object stood: one height for every object
CARRY_HEIGHT = 0.10    # m above a target's centre while carrying over it
DROP_HEIGHT = 0.04     # m above a target's centre when letting go
HANDLE = (-0.13, 0.0, 0.08)   # m: the drawer's handle from the drawer body, measured once on the model
POUR_GOAL = (0.0, 0.0, 0.12)  # m above the cup for the spout hand
POUR_TILT_DEG = 70.0
W_DIST, W_SUCCESS, DIST_SCALE = 1.0, 2.0, 0.1


def _goal(step, layout: dict) -> tuple[Goal, float | None]:
    objects = {o["body"]: o["position"] for o in layout["objects"]}
    target = layout["targets"].get(step.target) if step.target else None
    if step.pa in ("grasp", "hold"):
        return Goal(frame="body", body=step.body, position=[0.0, 0.0, 0.0]), None
    if step.pa == "lift":
        x, y, z = objects[step.body]
        return Goal(frame="world", position=[x, y, round(z + LIFT_HEIGHT, 4)]), None
    if step.pa == "tilt":
        return Goal(frame="body", body=step.target, position=list(POUR_GOAL)), POUR_TILT_DEG
    if step.body == "drawer":
        x, y, z = objects["drawer"]
        return Goal(frame="world", position=[round(x + HANDLE[0], 4), y, round(z + HANDLE[2], 4)]), None
    if target is not None:
        x, y, z = target["centre"]
        above = {"move": CARRY_HEIGHT, "release": DROP_HEIGHT}.get(step.pa, 0.05)
        return Goal(frame="world", position=[x, y, round(z + above, 4)]), None
    return Goal(frame="body", body=step.body, position=[0.0, 0.0, 0.0]), None


@functools.cache
def hand_written_reply(task: str) -> PlannerReply:
    """The reference plan of `task` (one of LH#1-4) and its hand-written reward, as a planner-shaped reply."""
    if task not in LH_TASKS:
        raise ValueError(f"hand-written rewards exist for the LH tasks {LH_TASKS}; got task {task!r}")
    from maptca.sim.env import BimanualEnv, EnvConfig

    env = BimanualEnv(EnvConfig(task=task))
    try:
        env.reset(seed=LAYOUT_SEED)
        layout = env.scene_descriptor()
    finally:
        env.close()
    steps, rewards = [], []
    for s in reference_plan(task):
        steps.append(PlanStep(id=s.key, arm=s.arm, pa=s.pa, object=s.body, target=s.target, duration_s=STEP_SECONDS,
                              after=list(s.after)))
        goal, tilt = _goal(s, layout)
        rewards.append(RewardTerm(step=s.key, goal=goal, goal_tilt_deg=tilt, w_dist=W_DIST,
                                  w_align=0.5 if tilt is not None else 0.0, w_success=W_SUCCESS,
                                  dist_scale=DIST_SCALE))
    return PlannerReply(steps=steps, rewards=rewards, coordination="the reference plan of the task (hand-written)")
