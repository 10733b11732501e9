"""The composer's reward spec: one eq. (2) term per plan step, its goal p_g read off Env_d."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from maptca.planner.schema import Goal, PlanStep, RewardTerm

CARRY_ABOVE = 0.08     # m above a target's top while carrying over it
LIFT_ABOVE = 0.10      # m above the object's start when lifted
RELEASE_ABOVE = 0.05   # m above a target's floor when letting go
HANDLE_OFFSET = (-0.131, 0.0, 0.08)   # the drawer handle relative to the drawer body (robot_models/generate.py)
POUR_TILT_DEG = 70.0
UPRIGHT_BODIES = ("cup", "kettle")


def _obj(env_d: dict, body: str) -> dict:
    return next(o for o in env_d["objects"] if o["body"] == body)


def goal_for(step: PlanStep, env_d: dict) -> Goal:
    """p_g of one step: where the hand should get to."""
    pos = np.array(_obj(env_d, step.object)["position"]) if any(
        o["body"] == step.object for o in env_d["objects"]) else None
    tgt = env_d["targets"].get(step.target) if step.target else None
    if step.pa in ("grasp", "hold"):
        return Goal(frame="body", body=step.object, position=[0.0, 0.0, 0.0])
    if step.pa == "lift":
        return Goal(frame="world", position=(pos + [0, 0, LIFT_ABOVE]).round(4).tolist())
    if step.pa == "move" and tgt:
        c = tgt["centre"]
        return Goal(frame="world", position=[c[0], c[1], round(tgt["top"] + CARRY_ABOVE, 4)])
    if step.pa == "release" and tgt:
        c = tgt["centre"]
        return Goal(frame="world", position=[c[0], c[1], round(tgt["floor"] + RELEASE_ABOVE, 4)])
    if step.pa == "tilt" and step.target:
        return Goal(frame="body", body=step.target, position=[0.0, 0.0, 0.12])
    if step.object == "drawer":
        opening = _obj(env_d, "drawer").get("opening", 0.0)
        # pull: the handle drawn 0.13 m toward the robot; push: the handle where it is with the drawer shut
        shift = -0.13 if step.pa == "pull" else opening
        return Goal(frame="world", position=(pos + HANDLE_OFFSET + [shift, 0, 0]).round(4).tolist())
    if step.pa == "push" and tgt:
        c = tgt["centre"]
        return Goal(frame="world", position=[c[0], c[1], round(c[2] + 0.05, 4)])
    return Goal(frame="body", body=step.object, position=[0.0, 0.0, 0.0])


def default_reward_terms(steps: Sequence[PlanStep], env_d: dict) -> list[RewardTerm]:
    terms = []
    for s in steps:
        tilt = POUR_TILT_DEG if s.pa == "tilt" else (0.0 if s.object in UPRIGHT_BODIES else None)
        terms.append(RewardTerm(step=s.id, goal=goal_for(s, env_d), goal_tilt_deg=tilt,
                                w_dist=1.0, w_align=0.5 if tilt is not None else 0.0, w_success=1.0))
    return terms
