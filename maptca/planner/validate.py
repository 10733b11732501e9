"""The anti-hallucination layer: every check a plan must pass before anything downstream sees it.

In order: the JSON schema (pydantic), names (PA, arm, object, target exist in Env_d), the PA order of each
hand (no lift, move, hold, tilt or release before a grasp; no grasp with a full hand; a container pushed
only after everything was released into it), both arms never holding one object at once, the waits (known
ids, no cycle), the whole task within t_max, and each step's hand goal reachable by its arm (closed-form IK of
the UR3 on the actual scene, palm down, at a few headings). Returns the list of problems; empty means valid.
"""

from __future__ import annotations

import json

import mujoco
import numpy as np
from pydantic import ValidationError

from maptca.planner.rewards_default import goal_for
from maptca.planner.schedule import finish_times
from maptca.planner.schema import PlannerReply
from maptca.sim.geometry import palm_down_quat
from maptca.sim.ik import ArmIK
from maptca.sim.robot import ARMS, HOME_ARM
from maptca.sim.tasks import PRIMITIVE_ACTIONS

NEEDS_TARGET = ("move", "release", "tilt")
NEEDS_HELD = ("lift", "move", "release", "hold", "tilt")
CONTAINERS = ("bowl", "drawer", "tray")
HEADINGS = np.deg2rad([0, -30, 30, -60, 60, -90, 90])   # hand headings tried around the base-to-goal bearing
WORKSPACE = ((-0.5, 1.0), (-0.8, 0.8), (0.6, 1.4))       # x, y, z bounds of any goal, m
# horizontal reach from an arm's base for table-level work (robot_models/README.md: palm down the UR3 covers
# 0.33-0.55 m; IK alone also "reaches" farther points with the arm stretched flat and the hand tipped over)
REACH_MAX = 0.60


def parse_reply(text: str) -> tuple[PlannerReply | None, list[str]]:
    """The reply as a `PlannerReply`, or None and the schema errors (invalid JSON included)."""
    try:
        return PlannerReply.model_validate_json(text), []
    except ValidationError as e:
        errs = []
        for err in e.errors()[:12]:
            loc = ".".join(str(x) for x in err["loc"])
            errs.append(f"schema: {loc or 'reply'}: {err['msg']} (got {json.dumps(err.get('input'), default=str)[:80]})")
        return None, errs


class Reachability:
    """IK of both arms on one compiled scene."""

    def __init__(self, model: mujoco.MjModel):
        self.ik = {arm: ArmIK(model, arm) for arm in ARMS}

    def reachable(self, arm: str, pos: np.ndarray) -> bool:
        ik = self.ik[arm]
        if float(np.hypot(pos[0] - ik.base_p[0], pos[1] - ik.base_p[1])) > REACH_MAX:
            return False
        bearing = float(np.arctan2(pos[1] - ik.base_p[1], pos[0] - ik.base_p[0]))
        q0 = np.asarray(HOME_ARM[arm], dtype=float)
        return any(ik.solve(q0, pos, palm_down_quat(bearing + h)) is not None for h in HEADINGS)


def validate_reply(reply: PlannerReply, env_d: dict, reach: Reachability | None, t_max: float) -> list[str]:
    """Every problem of a schema-valid reply on the scene `env_d` (see the module docstring)."""
    errors: list[str] = []
    bodies = [o["body"] for o in env_d["objects"]]
    targets = list(env_d["targets"])
    ids = [s.id for s in reply.steps]
    for dup in sorted({i for i in ids if ids.count(i) > 1}):
        errors.append(f"step id {dup!r} is used more than once")
    for s in reply.steps:
        if s.object not in bodies:
            errors.append(f"step {s.id}: unknown object {s.object!r}; objects in this scene: {bodies}")
        if s.target is not None and s.target not in targets:
            errors.append(f"step {s.id}: unknown target {s.target!r}; targets in this scene: {targets}")
        if s.pa in NEEDS_TARGET and not s.target:
            errors.append(f"step {s.id}: PA {s.pa!r} needs a target")
        if s.pa == "pull" and s.object != "drawer":
            errors.append(f"step {s.id}: only the drawer can be pulled, not {s.object!r}")
    if errors:
        return errors
    try:
        ends = finish_times(reply.steps)
    except ValueError as e:
        return [str(e)]
    starts = {s.id: ends[s.id] - s.duration_s for s in reply.steps}
    total = max(ends.values())
    if total > t_max:
        errors.append(f"the plan takes {total:.1f} s; t_max is {t_max:g} s")
    errors += _order_errors(reply, starts, ends)
    errors += _reward_errors(reply, bodies)
    if reach is not None:
        # where each body will be when a step starts: a move / release / push puts it at its target
        placed: dict[str, list[float]] = {}
        for s in sorted(reply.steps, key=lambda s: (starts[s.id], ends[s.id])):
            goal = goal_for(s, env_d)
            body_pos = placed.get(goal.body) or (_pos(env_d, goal.body) if goal.frame == "body" else None)
            pos = np.array(goal.position) + (np.array(body_pos) if goal.frame == "body" else 0.0)
            if s.pa in ("move", "release", "push") and s.target in env_d["targets"]:
                placed[s.object] = env_d["targets"][s.target]["centre"]
            if not reach.reachable(s.arm, pos):
                errors.append(f"step {s.id}: the {s.arm} arm cannot reach {np.round(pos, 3).tolist()} "
                              f"({s.pa} {s.object}{' -> ' + s.target if s.target else ''})")
    return errors


def _pos(env_d: dict, body: str) -> list[float]:
    return next(o["position"] for o in env_d["objects"] if o["body"] == body)


def _order_errors(reply: PlannerReply, starts: dict[str, float], ends: dict[str, float]) -> list[str]:
    """Replays the steps in time order on a symbolic state: who holds what, what is lifted."""
    errors = []
    holding: dict[str, str | None] = {arm: None for arm in ARMS}
    holder: dict[str, str] = {}
    lifted: set[str] = set()
    releases_into: dict[str, list[str]] = {}
    for s in reply.steps:
        if s.pa == "release" and s.target:
            releases_into.setdefault(s.target, []).append(s.id)
    for s in sorted(reply.steps, key=lambda s: (starts[s.id], ends[s.id])):
        obj, arm = s.object, s.arm
        if s.pa == "grasp":
            if holding[arm] is not None:
                errors.append(f"step {s.id}: the {arm} hand still holds {holding[arm]!r}")
            elif obj in holder:
                errors.append(f"step {s.id}: both arms claim {obj!r} (the {holder[obj]} hand holds it)")
            else:
                holding[arm], holder[obj] = obj, arm
        elif s.pa in NEEDS_HELD:
            if holding[arm] != obj:
                errors.append(f"step {s.id}: {s.pa} {obj!r} before the {arm} hand has grasped it")
                continue
            if s.pa in ("move", "tilt", "release") and obj not in lifted:
                errors.append(f"step {s.id}: {s.pa} {obj!r} before it was lifted")
            if s.pa == "lift":
                lifted.add(obj)
            if s.pa == "release":
                holding[arm] = None
                holder.pop(obj, None)
                lifted.discard(obj)
        elif s.pa == "push":
            if holding[arm] == obj:   # a held object slid along the table, then let go
                holding[arm] = None
                holder.pop(obj, None)
                lifted.discard(obj)
            elif holding[arm] is not None:
                errors.append(f"step {s.id}: push {obj!r} with the {arm} hand still holding {holding[arm]!r}")
            if obj in CONTAINERS:
                late = [r for r in releases_into.get(obj, []) if ends[r] > starts[s.id] + 1e-9]
                if late:
                    errors.append(f"step {s.id}: pushes the {obj} before {late} released into it "
                                  "(make it wait for them)")
        elif s.pa == "pull":
            if holding[arm] is not None:
                errors.append(f"step {s.id}: pull with the {arm} hand holding {holding[arm]!r}")
        elif s.pa not in PRIMITIVE_ACTIONS:   # the schema already forbids it; kept for plans built in code
            errors.append(f"step {s.id}: unknown PA {s.pa!r}")
    return errors


def _reward_errors(reply: PlannerReply, bodies: list[str]) -> list[str]:
    errors = []
    ids = {s.id for s in reply.steps}
    covered = {t.step for t in reply.rewards}
    for t in reply.rewards:
        if t.step not in ids:
            errors.append(f"reward term for unknown step {t.step!r}")
        if t.goal.frame == "body" and t.goal.body not in bodies:
            errors.append(f"reward term {t.step}: goal body {t.goal.body!r} is not in the scene; objects: {bodies}")
        if t.goal.frame == "world":
            for v, (lo, hi), axis in zip(t.goal.position, WORKSPACE, "xyz"):
                if not lo <= v <= hi:
                    errors.append(f"reward term {t.step}: goal {axis}={v:g} m lies outside the workspace [{lo}, {hi}]")
    missing = sorted(ids - covered)
    if missing:
        errors.append(f"no reward term for step(s) {missing}")
    return errors
