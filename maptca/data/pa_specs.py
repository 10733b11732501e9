"""The DPA's per-PA knowledge as data: sparse reward function, success conditions, and language template.

The paper's Bi-RAG retrieves, per primitive action, demonstrations *and* "a sparse reward function". Here the
sparse reward of PA p by arm a on object o (toward target t) is ``1.0`` on a step whose resulting state
satisfies the success predicate ``maptca.sim.predicates.Predicates.<p>(a, o, t)`` and ``0.0`` otherwise.
The conditions below spell out that predicate with the same thresholds (imported, not retyped), so the planner
can read them and the dataset carries them (``meta/dpa.json``).
"""

from __future__ import annotations

import numpy as np

from maptca.sim import predicates as P
from maptca.sim.tasks import PA_DESCRIPTIONS, PRIMITIVE_ACTIONS

HELD = {"term": "held", "text": "the arm's thumb and at least one finger touch the object"}


def _above(value: float, what: str = "the object") -> dict:
    return {"term": "rise", "op": ">=", "value": value, "unit": "m",
            "text": f"{what} is at least {value:g} m above its resting height"}


def pa_specs() -> dict[str, dict]:
    """Per PA: description (Table I), language template, whether it needs a target, sparse reward, conditions."""
    sparse = {"type": "sparse", "on_success": 1.0, "otherwise": 0.0,
              "text": "1 on a step whose resulting state meets every success condition, else 0"}
    conditions = {
        "grasp": [HELD, _above(P.GRASP_RISE)],
        "lift": [HELD, _above(P.LIFT_HEIGHT)],
        "move": [HELD, _above(0.03),
                 {"term": "over_target", "op": "inside_xy", "margin": P.MOVE_MARGIN, "unit": "m",
                  "text": f"the object is over the target region, {P.MOVE_MARGIN:g} m inside its edge"}],
        "release": [{"term": "not_touched", "text": "no part of the arm's hand touches the object"},
                    {"term": "in_target", "op": "inside", "text": "the object lies inside the target region"},
                    {"term": "speed", "op": "<=", "value": P.REST_SPEED, "unit": "m/s",
                     "text": f"the object has settled (speed <= {P.REST_SPEED:g} m/s)"}],
        "pull": [{"term": "drawer_opening", "op": ">=", "value": P.DRAWER_OPEN, "unit": "m",
                  "text": f"the drawer is open at least {P.DRAWER_OPEN:g} m"}],
        "push": [{"term": "drawer_opening", "op": "<=", "value": P.DRAWER_CLOSED, "unit": "m", "applies_to": "drawer",
                  "text": f"(drawer) the drawer is closed to within {P.DRAWER_CLOSED:g} m"},
                 {"term": "in_target", "op": "inside_xy", "applies_to": "other",
                  "text": "(other objects) the object stands inside the target zone"},
                 {"term": "upright", "op": "<=", "value": round(float(P.UPRIGHT), 4), "unit": "rad",
                  "applies_to": "other", "text": f"(other objects) tilted at most {P.UPRIGHT:g} rad"},
                 {"term": "rise", "op": "<=", "value": 0.012, "unit": "m", "applies_to": "other",
                  "text": "(other objects) resting on the surface, at most 0.012 m above its resting height"}],
        "hold": [HELD, _above(0.03),
                 {"term": "speed", "op": "<=", "value": P.HOLD_SPEED, "unit": "m/s",
                  "text": f"the object is steady (speed <= {P.HOLD_SPEED:g} m/s)"}],
        "tilt": [HELD,
                 {"term": "tilt", "op": ">=", "value": round(float(np.rad2deg(P.POUR_ANGLE)), 2), "unit": "deg",
                  "text": f"the kettle is tilted past {np.rad2deg(P.POUR_ANGLE):g} degrees"},
                 {"term": "spout_over_target", "op": "<=", "value": P.SPOUT_TOL, "unit": "m",
                  "text": f"its spout tip is above the cup's mouth, within {P.SPOUT_TOL:g} m horizontally"}],
    }
    return {pa: {"description": PA_DESCRIPTIONS[pa], "language": LANGUAGE[pa], "needs_target": pa in NEEDS_TARGET,
                 "reward": sparse, "success_conditions": conditions[pa]} for pa in PRIMITIVE_ACTIONS}


LANGUAGE = {
    "grasp": "grasp the {object} with the {arm} hand",
    "lift": "lift the {object} with the {arm} hand",
    "move": "move the {object} over the {target} with the {arm} hand",
    "release": "release the {object} into the {target} with the {arm} hand",
    "pull": "pull the {object} open with the {arm} hand",
    "push": "push the {object} {target_phrase} with the {arm} hand",
    "hold": "hold the {object} steady with the {arm} hand",
    "tilt": "tilt the {object} to pour into the {target} with the {arm} hand",
}
NEEDS_TARGET = ("move", "release", "tilt")


def pa_language(pa: str, arm: str, obj: str, target: str | None) -> str:
    """The language task of one PA demonstration, e.g. ``"grasp the apple with the right hand"``."""
    if pa not in LANGUAGE:
        raise ValueError(f"unknown primitive action {pa!r}; valid: {list(PRIMITIVE_ACTIONS)}")
    if pa in NEEDS_TARGET and not target:
        raise ValueError(f"PA {pa!r} needs a target; got {target!r}")
    tgt = (target or "").replace("_", " ")
    phrase = "closed" if obj == "drawer" else f"to the {tgt}" if tgt else "away"
    return LANGUAGE[pa].format(object=obj.replace("_", " "), arm=arm, target=tgt, target_phrase=phrase)
