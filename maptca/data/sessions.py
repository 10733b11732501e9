"""The DPA recording plan: which scripted-operator sessions produce the primitive-action demonstrations.

A *session* is one run of the scripted operator on a freshly randomised scene: a few plan steps in order (for
one arm, or both arms where the task needs the other hand, as LH#3's pour does). Every step of a session is
cut out as one PA demonstration: the frames recorded while that step's skill ran, starting from the state the
earlier steps left (a release starts with the object over its container, as it does inside an LH task).

Every primitive action of Table I comes out for each arm:

| session | steps | PAs |
|---|---|---|
| lh1, lh2, lh4 per arm | grasp, lift, move, release a seen object (lh2: then push the drawer shut; lh4: then push the tray to the serving zone) | grasp lift move release push |
| lh3 both arms | the whole pour | grasp lift move hold push (left, cup); grasp lift tilt hold (right, kettle) |
| lh3_mirror both arms | the pour with the sides swapped | tilt hold (left, kettle); grasp lift move hold push (right, cup) |
| lh2 pull per arm | pull the closed drawer open | pull |
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from maptca.sim.env import DRAWER_START
from maptca.sim.objects import SEEN
from maptca.sim.plans import PAStep, reference_plan
from maptca.sim.robot import ARMS
from maptca.sim.tasks import TASKS


@dataclass(frozen=True)
class Session:
    """One kind of recording run.

    Attributes:
        name: e.g. ``"lh1/left"``.
        task: the LH task scene it runs in.
        steps: the plan steps, in the order the operator performs them (``after`` waits kept only between
            steps of this session).
        drawer_start: LH#2's drawer opening at reset (0: closed, for pulls).
    """

    name: str
    task: str
    steps: tuple[PAStep, ...]
    drawer_start: float = DRAWER_START

    def sample_objects(self, rng: np.random.Generator) -> tuple[str, ...]:
        """Two distinct seen objects of the task's kind for its slots (``()`` for LH#3's fixed kettle and cup)."""
        kind = TASKS[self.task].object_kind
        if kind is None:
            return ()
        return tuple(str(o) for o in rng.choice(SEEN[kind], size=2, replace=False))


def _own_steps(task: str, arm: str) -> tuple[PAStep, ...]:
    """The arm's steps of a task's reference plan, with the waits on the other arm dropped."""
    return tuple(replace(s, after=()) for s in reference_plan(task) if s.arm == arm)


def recording_sessions() -> tuple[Session, ...]:
    """Every session of one recording round (see the module docstring)."""
    sessions = []
    for task in ("lh1", "lh2", "lh4"):
        for arm in ARMS:
            steps = _own_steps(task, arm)
            if task in ("lh2", "lh4") and not any(s.pa == "push" for s in steps):
                # the reference plans push with one arm only; the DPA demonstrates pushing with both
                push = next(s for s in reference_plan(task) if s.pa == "push")
                steps += (PAStep(arm, "push", push.body, push.target),)
            sessions.append(Session(f"{task}/{arm}", task, steps))
    sessions.append(Session("lh3/both", "lh3", reference_plan("lh3")))
    sessions.append(Session("lh3_mirror/both", "lh3_mirror", reference_plan("lh3_mirror")))
    for arm in ARMS:
        sessions.append(Session(f"lh2_pull/{arm}", "lh2", (PAStep(arm, "pull", "drawer"),), drawer_start=0.0))
    return tuple(sessions)


def covered_pairs(sessions: tuple[Session, ...] | None = None) -> list[tuple[str, str]]:
    """The (PA, arm) pairs the sessions demonstrate, sorted."""
    sessions = recording_sessions() if sessions is None else sessions
    return sorted({(s.pa, s.arm) for sess in sessions for s in sess.steps})
