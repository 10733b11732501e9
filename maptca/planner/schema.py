"""The one JSON schema every planner backend answers in: the plan (LH_plan) and the reward spec (R_LLM).

Pydantic models: ``PlannerReply.model_json_schema()`` is what constrained decoding gets, and
``PlannerReply.model_validate_json`` is the first (schema) layer of validation. Every list and string is
bounded, so a small model under a grammar cannot loop until its token limit.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from maptca.sim.tasks import PRIMITIVE_ACTIONS

Arm = Literal["left", "right"]
PA = Literal[PRIMITIVE_ACTIONS]  # type: ignore[valid-type]


class PlanStep(BaseModel):
    """One primitive action of one arm."""

    model_config = ConfigDict(extra="forbid")

    id: str = Field(max_length=48, description='unique id, by convention "{arm}/{pa}/{object}"')
    arm: Arm
    pa: PA
    object: str = Field(max_length=32, description="body name from Env_d")
    target: str | None = Field(default=None, max_length=32, description="target name from Env_d, or null")
    duration_s: float = Field(gt=0, le=60)
    after: list[str] = Field(default_factory=list, max_length=4, description="ids of steps that must finish first")


class Goal(BaseModel):
    """Where the hand should be for a step (p_g): a fixed world point, or a point that moves with a body."""

    model_config = ConfigDict(extra="forbid")

    frame: Literal["world", "body"]
    body: str | None = Field(default=None, max_length=32, description="the body the goal moves with (frame=body)")
    position: list[float] = Field(min_length=3, max_length=3, description="world point, or offset from the body")


class RewardTerm(BaseModel):
    """The reward of one plan step: eq. (2)'s R_dist, R_align and the step's success bonus."""

    model_config = ConfigDict(extra="forbid")

    step: str = Field(max_length=48)
    goal: Goal
    goal_tilt_deg: float | None = Field(default=None, ge=0, le=180,
                                        description="R_g: wanted tilt of the object's z axis (null: no R_align)")
    w_dist: float = Field(default=1.0, ge=0, le=10)
    w_align: float = Field(default=0.0, ge=0, le=10)
    w_success: float = Field(default=1.0, ge=0, le=100)
    dist_scale: float = Field(default=0.1, gt=0, le=1, description="m; R_dist = w_dist (1 - tanh(d / scale))")


class Penalties(BaseModel):
    """P_pen: weights of the penalties that apply at every step."""

    model_config = ConfigDict(extra="forbid")

    collision: float = Field(default=0.1, ge=0, le=10, description="per robot contact with the table or fixtures")
    joint_limit: float = Field(default=0.1, ge=0, le=10, description="per joint within 5% of its range's end")


class PlannerReply(BaseModel):
    """What a backend returns: the plan, its reward spec and a note on the arms' coordination."""

    model_config = ConfigDict(extra="forbid")

    steps: list[PlanStep] = Field(min_length=1, max_length=24)
    rewards: list[RewardTerm] = Field(max_length=24)
    penalties: Penalties = Field(default_factory=Penalties)
    coordination: str = Field(default="", max_length=400)


def reply_schema() -> dict:
    """The JSON schema handed to constrained decoding."""
    return PlannerReply.model_json_schema()
